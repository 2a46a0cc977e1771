"""The vectorised linearisation equals GTSAM's, and optimize() gives the same answer with it."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from singlelink import factors
from singlelink.factors import (
    PlanarOdometryFactor,
    PolarAnchorFactor,
    SingleRangeFactor,
    linear_system,
)
from singlelink.factors.se2 import expmap_compose, logmap_between
from singlelink.factors.vectorized import MIN_FACTORS, FactorGraph, build_system

X = gtsam.symbol_shorthand.X
B = gtsam.symbol("b", 0)
K = gtsam.symbol("k", 0)
A = gtsam.symbol("a", 0)
L = gtsam.symbol("l", 0)
STATIONS = np.array([[10.0, 5.0], [-4.0, 12.0], [30.0, -8.0]])


def _noise(rng: np.random.Generator, dim: int, kind: str) -> gtsam.noiseModel.Base:
    sig = rng.uniform(0.05, 0.5, dim)
    if kind == "full" and dim > 1:
        q = np.linalg.qr(rng.normal(size=(dim, dim)))[0]
        base: gtsam.noiseModel.Base = gtsam.noiseModel.Gaussian.Covariance(
            q @ np.diag(sig**2) @ q.T
        )
    elif dim == 1:
        base = gtsam.noiseModel.Isotropic.Sigma(1, float(sig[0]))
    else:
        base = gtsam.noiseModel.Diagonal.Sigmas(sig)
    if kind == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345), base)
    if kind == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(0.8), base)
    if kind == "tukey":  # not vectorised: left to GTSAM
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Tukey.Create(4.0), base)
    return base


KINDS = ["gaussian", "full", "huber", "cauchy", "tukey"]


def _mixed_graph(seed: int, n: int = 12, kinds: list[str] = KINDS):
    """Our ranges (bias, scale, lever arms, near-zero ranges) and odometry with every noise kind,
    mixed with GTSAM's prior, between and range factors and a PolarAnchorFactor."""
    rng = np.random.default_rng(seed)
    graph = FactorGraph()
    values = gtsam.Values()
    truth = [gtsam.Pose2(0.0, 0.0, np.pi - 1e-7)]
    for _ in range(1, n):
        truth.append(truth[-1].compose(gtsam.Pose2(1.0, 0.1 * rng.normal(), 0.3 * rng.normal())))
    for k, p in enumerate(truth):
        noisy = p.retract(rng.normal(0.0, [0.3, 0.3, 0.05]))
        values.insert(X(k), noisy)
    values.insert(B, np.array([0.4]))
    values.insert(K, np.array([0.02]))
    values.insert(A, np.array([8.0, 0.5]))  # a PolarAnchorFactor's zeta (a Point2)
    values.insert(L, np.array([3.0, 4.0]))  # a landmark of GTSAM's RangeFactor2D
    graph.add(gtsam.PriorFactorPose2(X(0), truth[0], gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    graph.add(gtsam.PriorFactorPoint2(L, np.array([3.0, 4.0]), gtsam.noiseModel.Unit.Create(2)))
    for k in range(1, n):
        kind = kinds[k % len(kinds)]
        m = truth[k - 1].between(truth[k]).retract(rng.normal(0.0, 0.01, 3))
        graph.add(PlanarOdometryFactor(X(k - 1), X(k), m, _noise(rng, 3, kind)))
    graph.add(gtsam.BetweenFactorPose2(X(0), X(2), truth[0].between(truth[2]), _noise(rng, 3, "")))
    for k, p in enumerate(truth):
        for j in range(2):
            kind = kinds[(k + j) % len(kinds)]
            station = STATIONS[(k + j) % len(STATIONS)]
            if k == 5 and j == 0:
                station = values.atPose2(X(k)).translation() + 1e-12  # a station at the pose
            rho = abs(np.linalg.norm(p.translation() - station) + rng.normal(0.0, 0.5))
            offset = (0.0, 0.0) if j else tuple(rng.uniform(-0.5, 0.5, 2))
            graph.add(
                SingleRangeFactor(
                    X(k),
                    station,
                    rho,
                    _noise(rng, 1, kind),
                    bias_key=B if k % 2 else None,
                    antenna_offset=offset,
                    scale_key=K if k % 3 == 0 else None,
                )
            )
        graph.add(gtsam.RangeFactor2D(X(k), L, 5.0, gtsam.noiseModel.Isotropic.Sigma(1, 1.0)))
        graph.add(PolarAnchorFactor(A, X(k), 7.0 + 0.1 * k, gtsam.noiseModel.Isotropic.Sigma(1, 1)))
    return graph, values


def _normal_equations(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return a.T @ a, a.T @ b  # invariant to the order of the rows


@pytest.mark.parametrize("seed", range(8))
def test_linear_system_equals_gtsams(seed: int) -> None:
    graph, values = _mixed_graph(seed)
    system = build_system(graph, values)
    assert system is not None
    kinds = {type(b).__name__ for b in system.blocks}
    assert kinds == {"_RangeBlock", "_OdometryBlock"}
    assert system.rest.size() > 0  # the C++ factors, PolarAnchorFactor and the Tukey ones
    state = system.initial_state()
    ours = system.linearize(state)
    order = gtsam.Ordering()
    for k in system.layout.keys:
        order.push_back(k)
    a_ref, b_ref = graph.linearize(values).jacobian(order)
    h, g = _normal_equations(ours.jac.toarray(), ours.rhs)
    h_ref, g_ref = _normal_equations(a_ref, b_ref)
    np.testing.assert_allclose(h, h_ref, rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-8)
    assert system.error(state) == pytest.approx(graph.error(values), rel=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_whitened_system_is_gtsams_row_for_row(seed: int) -> None:
    """The whitened system the variance components and fault tests use, built vectorised, is
    GTSAM's linearisation in its own row (factor) and column (key) order, with its leverages."""
    graph, values = _mixed_graph(seed)
    ours = linear_system.whitened_system(graph, values)
    ref = linear_system._gtsam_system(graph, values)
    assert ours is not None and ref is not None and ours.trace is not None
    np.testing.assert_array_equal(ours.starts, ref.starts)
    np.testing.assert_allclose(ours.a.toarray(), ref.a.toarray(), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ours.b, ref.b, rtol=1e-9, atol=1e-9)
    assert ours.logdet == pytest.approx(ref.logdet, rel=1e-9)
    rows = ours.a[ours.rows(range(5, 15))]
    dense = rows.toarray() @ np.linalg.inv((ours.a.T @ ours.a).toarray()) @ rows.toarray().T
    assert ours.trace(rows) == pytest.approx(np.trace(dense), rel=1e-8)


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_optimize_gives_the_gtsam_path_answer(method: str) -> None:
    graph, values = _mixed_graph(3, n=40)
    if method == "gn":
        # undamped Gauss-Newton needs a start near the minimum and no zero-weight (Tukey)
        # residuals, on either path
        graph, values = _mixed_graph(3, n=40, kinds=KINDS[:4])
        values = _perturbed(factors.optimize(graph, values, "lm", vectorize=False).values)
    fast = factors.optimize(graph, values, method, vectorize=True)
    slow = factors.optimize(graph, values, method, vectorize=False)
    assert fast.iterations == slow.iterations
    assert fast.error == pytest.approx(slow.error, rel=1e-9)
    assert fast.error == pytest.approx(graph.error(fast.values), rel=1e-12)
    for key in list(slow.values.keys()):
        if key in (B, K, A, L):
            np.testing.assert_allclose(_vec(fast.values, key), _vec(slow.values, key), atol=1e-7)
        else:
            p, q = fast.values.atPose2(key), slow.values.atPose2(key)
            np.testing.assert_allclose(gtsam.Pose2.Logmap(p.between(q)), 0.0, atol=1e-7)


def _perturbed(values: gtsam.Values) -> gtsam.Values:
    rng = np.random.default_rng(9)
    out = gtsam.Values(values)
    for key in list(values.keys()):
        if key not in (B, K, A, L):
            out.update(key, values.atPose2(key).retract(rng.normal(0.0, 0.01, 3)))
    return out


def _vec(values: gtsam.Values, key: int) -> np.ndarray:
    return values.atPoint2(key) if key in (A, L) else values.atVector(key)


def test_matches_gtsams_own_optimiser_on_the_equivalent_cpp_graph() -> None:
    rng = np.random.default_rng(5)
    n = 60
    ours, cpp, values = FactorGraph(), gtsam.NonlinearFactorGraph(), gtsam.Values()
    odo = gtsam.noiseModel.Diagonal.Sigmas([0.05, 0.05, 0.01])
    rn = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(1.345), gtsam.noiseModel.Isotropic.Sigma(1, 0.3)
    )
    prior = gtsam.noiseModel.Isotropic.Sigma(3, 0.1)
    for g in (ours, cpp):
        g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), prior))
    pose = gtsam.Pose2()
    for k in range(n):
        values.insert(X(k), pose.retract(rng.normal(0, 0.2, 3)))
        if k:
            m = gtsam.Pose2(1.0, 0.0, 0.05)
            ours.add(PlanarOdometryFactor(X(k - 1), X(k), m, odo))
            cpp.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), m, odo))
        s = STATIONS[k % 3]
        rho = float(np.linalg.norm(pose.translation() - s) + rng.normal(0, 0.3))
        ours.add(SingleRangeFactor(X(k), s, rho, rn))
        cpp.add(_cpp_range(k, s, rho, rn))
        pose = pose.compose(gtsam.Pose2(1.0, 0.0, 0.05))
    with_l = gtsam.Values(values)
    for j, s in enumerate(STATIONS):
        with_l.insert(gtsam.symbol("s", j), s)
        cpp.add(
            gtsam.PriorFactorPoint2(
                gtsam.symbol("s", j), s, gtsam.noiseModel.Isotropic.Sigma(2, 1e-9)
            )
        )
    ref = gtsam.LevenbergMarquardtOptimizer(cpp, with_l).optimize()
    got = factors.optimize(ours, values, "lm", vectorize=True).values
    for k in range(n):
        np.testing.assert_allclose(
            got.atPose2(X(k)).translation(), ref.atPose2(X(k)).translation(), atol=1e-5
        )


def _cpp_range(k: int, station: np.ndarray, rho: float, noise) -> gtsam.NonlinearFactor:
    j = int(np.flatnonzero((STATIONS == station).all(axis=1))[0])
    return gtsam.RangeFactor2D(X(k), gtsam.symbol("s", j), rho, noise)


def test_dead_factor_wrappers_fall_back_to_gtsam() -> None:
    graph, values = _mixed_graph(1)
    plain = gtsam.NonlinearFactorGraph()
    plain.push_back(graph)
    del graph  # our Python objects die with it: plain.at(i) is a bare CustomFactor now
    assert build_system(plain, values) is None
    with pytest.raises(ValueError, match="vectorize=True"):
        factors.optimize(plain, values, "lm", vectorize=True)
    with pytest.raises(ValueError, match="dogleg"):
        factors.optimize(plain, values, "dogleg", vectorize=True)
    assert factors.optimize(plain, values, "lm").converged


def test_unconstrained_variable_is_named_by_gauss_newton() -> None:
    graph = FactorGraph()
    graph.add(SingleRangeFactor(X(0), (3.0, 4.0), 5.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose2(1.0, 1.0, 0.0))
    with pytest.raises(RuntimeError, match="x0"):
        factors.optimize(graph, values, "gn", vectorize=True)


def test_factor_graph_keeps_factors_through_push_back() -> None:
    inner = FactorGraph()
    inner.add(SingleRangeFactor(X(0), (3.0, 4.0), 5.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    outer = FactorGraph()
    outer.push_back(inner)
    del inner
    assert type(outer.at(0)) is SingleRangeFactor


def test_expmap_and_logmap_match_gtsam() -> None:
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.normal(0, 5, (50, 2)), rng.uniform(-np.pi, np.pi, 50)])
    xi = np.column_stack([rng.normal(0, 1, (50, 2)), rng.normal(0, 1, 50)])
    xi[:5, 2] = 0.0  # the small-angle branch
    out = expmap_compose(poses, xi)
    for p, x, o in zip(poses, xi, out, strict=True):
        ref = gtsam.Pose2(*p).compose(gtsam.Pose2.Expmap(x))
        np.testing.assert_allclose(o, [ref.x(), ref.y(), ref.theta()], atol=1e-12)
    back = logmap_between(poses, out)
    for p, o, b in zip(poses, out, back, strict=True):
        ref = gtsam.Pose2.Logmap(gtsam.Pose2(*p).between(gtsam.Pose2(*o)))
        np.testing.assert_allclose(b, ref, atol=1e-10)


def test_small_graphs_stay_on_the_gtsam_path_unless_asked() -> None:
    graph, values = _mixed_graph(2, n=4)  # 3 odometry + 8 range factors of ours
    assert build_system(graph, values, min_factors=MIN_FACTORS) is None
    assert build_system(graph, values) is not None
    auto = factors.optimize(graph, values, "lm")
    forced = factors.optimize(graph, values, "lm", vectorize=True)
    assert auto.iterations == forced.iterations
    assert auto.error == pytest.approx(forced.error, rel=1e-9)


def test_a_given_ordering_is_used_and_checked() -> None:
    graph, values = _mixed_graph(4, n=30)
    natural = gtsam.Ordering()
    for key in sorted(set(graph.keyVector())):
        natural.push_back(key)
    ordered = factors.optimize(graph, values, "lm", ordering=natural, vectorize=True)
    default = factors.optimize(graph, values, "lm", vectorize=True)
    assert ordered.error == pytest.approx(default.error, rel=1e-9)
    partial = gtsam.Ordering()
    partial.push_back(X(0))
    with pytest.raises(ValueError, match="ordering"):
        factors.optimize(graph, values, "lm", ordering=partial, vectorize=True)
