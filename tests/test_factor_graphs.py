"""Our factors inside GTSAM graphs give the answers of the equivalent all-C++ graphs.

``SingleRangeFactor`` ≡ ``RangeFactor2D`` to a landmark held fixed by a tight prior;
``PlanarOdometryFactor`` ≡ ``BetweenFactorPose2`` with the same noise; ``PolarAnchorFactor``
reparametrises a free ``Point2`` landmark, so its optimum is the same station. Every graph is
solved with GTSAM's LM, Gauss-Newton, Dogleg and iSAM2 and with :func:`factors.optimize`.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
import pytest

from singlelink import factors
from singlelink.factors import PlanarOdometryFactor, PolarAnchorFactor, SingleRangeFactor

X = gtsam.symbol_shorthand.X
L = gtsam.symbol_shorthand.L
Z = gtsam.symbol_shorthand.Z
K = 40
STATIONS = np.array([[8.0, -6.0], [30.0, 12.0]])
ODO_NOISE = gtsam.noiseModel.Diagonal.Sigmas([0.05, 0.05, 0.01])
RANGE_NOISE = gtsam.noiseModel.Isotropic.Sigma(1, 0.3)
HUBER = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345), RANGE_NOISE)
PRIOR_NOISE = gtsam.noiseModel.Diagonal.Sigmas([0.1, 0.1, 0.05])
FIXED = gtsam.noiseModel.Isotropic.Sigma(2, 1e-7)

# These tests drive plain GTSAM graphs on purpose (interoperability), so the slow-path hint
# optimize() gives for them is expected.
pytestmark = pytest.mark.filterwarnings("ignore::singlelink.factors.SlowPathWarning")


@dataclass
class Drive:
    truth: list[gtsam.Pose2]
    odometry: list[gtsam.Pose2]
    ranges: list[tuple[int, int, float]]  # (pose index, station index, metres)


def make_drive(seed: int = 7) -> Drive:
    """A curved drive; the first half hears station 0, the second half station 1."""
    rng = np.random.default_rng(seed)
    truth = [gtsam.Pose2(0.0, 0.0, 0.3)]
    for k in range(1, K):
        truth.append(truth[-1].compose(gtsam.Pose2(1.0, 0.0, 0.12 * np.sin(k / 6.0))))
    odometry = [
        truth[k - 1]
        .between(truth[k])
        .compose(gtsam.Pose2(*(rng.normal(size=3) * [0.03, 0.03, 0.005])))
        for k in range(1, K)
    ]
    ranges = []
    for k in range(K):
        s = 0 if k < K // 2 else 1
        d = np.linalg.norm(truth[k].translation() - STATIONS[s])
        ranges.append((k, s, d + rng.normal(0.0, 0.3)))
    return Drive(truth, odometry, ranges)


def initial_values(drive: Drive, with_landmarks: bool) -> gtsam.Values:
    values = gtsam.Values()
    pose = drive.truth[0]
    for k in range(K):
        values.insert(X(k), pose.compose(gtsam.Pose2(0.2, -0.1, 0.02)))
        if k + 1 < K:
            pose = pose.compose(drive.odometry[k])
    if with_landmarks:
        for s, xy in enumerate(STATIONS):
            values.insert(L(s), xy)
    return values


def build(drive: Drive, ours_range: bool, ours_odo: bool, range_noise=RANGE_NOISE):
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(X(0), drive.truth[0], PRIOR_NOISE))
    for k, m in enumerate(drive.odometry):
        if ours_odo:
            graph.add(PlanarOdometryFactor(X(k), X(k + 1), m, ODO_NOISE))
        else:
            graph.add(gtsam.BetweenFactorPose2(X(k), X(k + 1), m, ODO_NOISE))
    for k, s, rho in drive.ranges:
        if ours_range:
            graph.add(SingleRangeFactor(X(k), STATIONS[s], rho, range_noise))
        else:
            graph.add(gtsam.RangeFactor2D(X(k), L(s), rho, range_noise))
    if not ours_range:
        for s, xy in enumerate(STATIONS):
            graph.add(gtsam.PriorFactorPoint2(L(s), xy, FIXED))
    return graph, initial_values(drive, with_landmarks=not ours_range)


def gtsam_solve(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, name: str) -> gtsam.Values:
    if name == "lm":
        return gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    if name == "gn":
        return gtsam.GaussNewtonOptimizer(graph, values).optimize()
    if name == "dogleg":
        return gtsam.DoglegOptimizer(graph, values).optimize()
    if name == "isam2":
        return isam2_one_by_one(graph, values, gtsam.ISAM2())
    raise AssertionError(name)


def isam2_one_by_one(graph, values, isam) -> gtsam.Values:
    """Feed the graph to iSAM2 one keyframe at a time, as a vehicle would."""
    by_pose: dict[int, list] = {}
    for i in range(graph.size()):
        f = graph.at(i)
        idx = max(
            (gtsam.Symbol(k).index() for k in f.keys() if gtsam.Symbol(k).chr() == ord("x")),
            default=0,
        )
        by_pose.setdefault(idx, []).append(f)
    landmarks = [k for k in values.keys() if gtsam.Symbol(k).chr() == ord("l")]
    for k in range(K):
        new_f = gtsam.NonlinearFactorGraph()
        for f in by_pose.get(k, []):
            new_f.add(f)
        new_v = gtsam.Values()
        new_v.insert(X(k), values.atPose2(X(k)))
        if k == 0:
            for key in landmarks:
                new_v.insert(key, values.atPoint2(key))
        isam.update(new_f, new_v)
    for _ in range(5):
        isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values())
    return (
        isam.estimate()
        if isinstance(isam, factors.IncrementalSmoother)
        else isam.calculateEstimate()
    )


def poses(values: gtsam.Values) -> np.ndarray:
    return np.array([[p.x(), p.y(), p.theta()] for p in (values.atPose2(X(k)) for k in range(K))])


CASES = [(True, False), (False, True), (True, True)]
OPTIMIZERS = ["lm", "gn", "dogleg", "isam2"]


@pytest.fixture(scope="module")
def drive() -> Drive:
    return make_drive()


@pytest.mark.parametrize("ours_range,ours_odo", CASES)
@pytest.mark.parametrize("optimizer", OPTIMIZERS)
def test_same_answer_as_cpp_graph(drive, ours_range, ours_odo, optimizer) -> None:
    cpp = poses(gtsam_solve(*build(drive, False, False), optimizer))
    mixed = poses(gtsam_solve(*build(drive, ours_range, ours_odo), optimizer))
    np.testing.assert_allclose(mixed, cpp, atol=1e-5)


@pytest.mark.parametrize("method", ["lm", "gn", "dogleg"])
def test_optimize_matches_gtsam(drive, method) -> None:
    graph, values = build(drive, True, True)
    ref_graph, ref_values = build(drive, False, False)
    reference = gtsam.LevenbergMarquardtOptimizer(ref_graph, ref_values).optimize()
    result = factors.optimize(graph, values, method)
    assert result.converged
    assert result.error < result.initial_error
    assert result.error == pytest.approx(ref_graph.error(reference), rel=1e-6)
    np.testing.assert_allclose(poses(result.values), poses(reference), atol=1e-5)


def test_optimize_robust_matches_gtsam(drive) -> None:
    outliers = [(k, s, rho + (8.0 if k % 9 == 0 else 0.0)) for k, s, rho in drive.ranges]
    bad = Drive(drive.truth, drive.odometry, outliers)
    graph, values = build(bad, True, True, HUBER)
    ref_graph, ref_values = build(bad, False, False, HUBER)
    reference = gtsam.LevenbergMarquardtOptimizer(ref_graph, ref_values).optimize()
    result = factors.optimize(graph, values, "lm")
    np.testing.assert_allclose(poses(result.values), poses(reference), atol=1e-5)


def test_incremental_smoother_matches_isam2(drive) -> None:
    graph, values = build(drive, True, True)
    ours = poses(isam2_one_by_one(graph, values, factors.IncrementalSmoother()))
    cpp = poses(isam2_one_by_one(*build(drive, False, False), gtsam.ISAM2()))
    np.testing.assert_allclose(ours, cpp, atol=1e-5)
    # relinearising every variable at every update, iSAM2 reaches the batch optimum
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(1e-6)
    params.relinearizeSkip = 1
    tight = poses(isam2_one_by_one(graph, values, factors.IncrementalSmoother(params)))
    batch = poses(factors.optimize(graph, values).values)
    np.testing.assert_allclose(tight, batch, atol=1e-5)  # LM stops at a 1e-5 relative decrease


def test_incremental_marginals(drive) -> None:
    graph, values = build(drive, True, True)
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(1e-6)
    params.relinearizeSkip = 1
    smoother = factors.IncrementalSmoother(params)
    isam2_one_by_one(graph, values, smoother)
    ref_graph, ref_values = build(drive, False, False)
    ref = gtsam.Marginals(
        ref_graph, gtsam.LevenbergMarquardtOptimizer(ref_graph, ref_values).optimize()
    )
    np.testing.assert_allclose(
        smoother.marginal_covariance(X(K - 1)),
        ref.marginalCovariance(X(K - 1)),
        rtol=1e-3,
        atol=1e-9,
    )


def test_marginals_equal_cpp(drive) -> None:
    graph, values = build(drive, True, True)
    ref_graph, ref_values = build(drive, False, False)
    ours = gtsam.Marginals(graph, factors.optimize(graph, values).values)
    ref = gtsam.Marginals(
        ref_graph, gtsam.LevenbergMarquardtOptimizer(ref_graph, ref_values).optimize()
    )
    for k in (0, K // 2, K - 1):
        np.testing.assert_allclose(
            ours.marginalCovariance(X(k)), ref.marginalCovariance(X(k)), rtol=1e-6, atol=1e-12
        )


def test_polar_anchor_reparametrises_a_free_landmark(drive) -> None:
    """Station 0 unknown: a polar anchor about the first pose finds the same point as a free
    ``Point2`` landmark with ``RangeFactor2D`` (the MLE is invariant to reparametrisation)."""
    first_contact = [(k, rho) for k, s, rho in drive.ranges if s == 0]
    graph = gtsam.NonlinearFactorGraph()
    ref = gtsam.NonlinearFactorGraph()
    for g in (graph, ref):
        g.add(gtsam.PriorFactorPose2(X(0), drive.truth[0], PRIOR_NOISE))
        for k, m in enumerate(drive.odometry[: len(first_contact) - 1]):
            g.add(gtsam.BetweenFactorPose2(X(k), X(k + 1), m, ODO_NOISE))
    for k, rho in first_contact:
        graph.add(PolarAnchorFactor(Z(0), X(k), rho, RANGE_NOISE, center_key=X(0)))
        ref.add(gtsam.RangeFactor2D(X(k), L(0), rho, RANGE_NOISE))
    values = gtsam.Values()
    pose = drive.truth[0]
    for k in range(len(first_contact)):
        values.insert(X(k), pose)
        if k + 1 < len(first_contact):
            pose = pose.compose(drive.odometry[k])
    rel = STATIONS[0] + [1.0, -1.0] - drive.truth[0].translation()
    ref_values = gtsam.Values(values)
    ref_values.insert(L(0), STATIONS[0] + [1.0, -1.0])
    values.insert(Z(0), np.array([np.linalg.norm(rel), np.arctan2(rel[1], rel[0])]))
    tight = {"relative_error_tol": 1e-12, "absolute_error_tol": 1e-12}
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    expected = gtsam.LevenbergMarquardtOptimizer(ref, ref_values, params).optimize().atPoint2(L(0))
    solutions = [factors.optimize(graph, values, m, **tight).values for m in ("lm", "gn", "dogleg")]
    solutions.append(gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize())
    for ours in solutions:
        r, phi = ours.atPoint2(Z(0))
        station = ours.atPose2(X(0)).translation() + r * np.array([np.cos(phi), np.sin(phi)])
        np.testing.assert_allclose(station, expected, atol=1e-6)


def test_optimize_rejects_missing_variables(drive) -> None:
    graph, values = build(drive, True, True)
    partial = gtsam.Values()
    partial.insert(X(0), values.atPose2(X(0)))
    with pytest.raises(ValueError, match="lack 39 variable"):
        factors.optimize(graph, partial)
    with pytest.raises(ValueError, match="method"):
        factors.optimize(graph, values, "newton")  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -0.5, "far"])
def test_bad_ranges_raise(bad) -> None:
    with pytest.raises(ValueError, match="measured_range"):
        SingleRangeFactor(X(0), (0.0, 0.0), bad, RANGE_NOISE)
    with pytest.raises(ValueError, match="measured_range"):
        PolarAnchorFactor(Z(0), X(0), bad, RANGE_NOISE)


def test_bad_construction_raises() -> None:
    with pytest.raises(ValueError, match="dimension 1"):
        SingleRangeFactor(X(0), (0.0, 0.0), 1.0, ODO_NOISE)
    with pytest.raises(ValueError, match="station_xy"):
        SingleRangeFactor(X(0), (np.nan, 0.0), 1.0, RANGE_NOISE)
    with pytest.raises(ValueError, match="distinct"):
        SingleRangeFactor(X(0), (0.0, 0.0), 1.0, RANGE_NOISE, bias_key=X(0))
    with pytest.raises(ValueError, match="distinct"):
        SingleRangeFactor(X(0), (0.0, 0.0), 1.0, RANGE_NOISE, bias_key=Z(0), scale_key=Z(0))
    with pytest.raises(ValueError, match="dimension 3"):
        PlanarOdometryFactor(X(0), X(1), gtsam.Pose2(), RANGE_NOISE)
    with pytest.raises(ValueError, match="finite"):
        PlanarOdometryFactor(X(0), X(1), gtsam.Pose2(np.nan, 0.0, 0.0), ODO_NOISE)
    with pytest.raises(ValueError, match="distinct"):
        PlanarOdometryFactor(X(0), X(0), gtsam.Pose2(), ODO_NOISE)


def test_vo_noise_is_proportional_with_floor() -> None:
    np.testing.assert_allclose(factors.vo_sigmas(gtsam.Pose2(3.0, 4.0, 0.1)), [0.05, 0.05, 0.005])
    np.testing.assert_allclose(factors.vo_sigmas(gtsam.Pose2()), [1e-3, 1e-3, 1e-4])
    model = factors.vo_noise(gtsam.Pose2(10.0, 0.0, 0.0), fraction=0.02)
    np.testing.assert_allclose(model.sigmas(), [0.2, 0.2, 0.02])  # one level: heading too
    model = factors.vo_noise(gtsam.Pose2(10.0, 0.0, 0.0), fraction=0.02, heading_rad_per_m=1e-3)
    np.testing.assert_allclose(model.sigmas(), [0.2, 0.2, 0.01])
