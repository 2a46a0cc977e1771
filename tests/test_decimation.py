"""factors.decimation (pose variables at a lower rate than keyframes): the SE(2) functions
against GTSAM, and the fixed-lag smoother with inner keyframes against the one with a variable
per keyframe (same accuracy, a fifth of the variables, exact resume, late keyframes used)."""

from __future__ import annotations

import json

import gtsam
import numpy as np
import pytest

from singlelink.factors import (
    FixedLagConfig,
    FixedLagFusion,
    OnlineConfig,
    OnlineSession,
    simulation,
)
from singlelink.factors.decimation import blend, compound_motion, place
from singlelink.factors.se2 import compose_covariance
from tests.test_fixed_lag import _ate, _batches, _run


def _pose(a: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(*map(float, a))


def _array(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def test_compose_covariance_is_the_adjoint_of_the_inverse_motion() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        motion = rng.normal(size=3) * [3.0, 3.0, 1.0]
        a = rng.normal(size=(3, 3))
        p, q = a @ a.T, np.diag(rng.uniform(0.01, 0.1, 3))
        ad = _pose(motion).inverse().AdjointMap()
        np.testing.assert_allclose(compose_covariance(p, motion, q), ad @ p @ ad.T + q, atol=1e-12)


def test_compound_motion_equals_the_marginal_of_the_chain() -> None:
    """The compounded covariance is what GTSAM's marginal of the chain's end pose is, with the
    start pose held (a linear-Gaussian identity for the linearised chain)."""
    rng = np.random.default_rng(1)
    steps = np.column_stack(
        [rng.uniform(0.3, 0.6, 5), rng.normal(0, 0.05, 5), rng.normal(0, 0.1, 5)]
    )
    sigmas = np.column_stack([rng.uniform(0.005, 0.02, (5, 2)), rng.uniform(1e-3, 5e-3, 5)])
    motion, cov = compound_motion(steps, sigmas)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)))
    pose = gtsam.Pose2()
    values.insert(0, pose)
    for k, (m, s) in enumerate(zip(steps, sigmas, strict=True)):
        noise = gtsam.noiseModel.Diagonal.Sigmas(s)
        graph.add(gtsam.BetweenFactorPose2(k, k + 1, _pose(m), noise))
        pose = pose.compose(_pose(m))
        values.insert(k + 1, pose)
    np.testing.assert_allclose(motion, _array(pose), atol=1e-12)
    marginal = gtsam.Marginals(graph, values).marginalCovariance(5)
    np.testing.assert_allclose(cov, marginal, rtol=1e-6, atol=1e-15)
    # one step: its own diagonal, exactly
    _, one = compound_motion(steps[:1], sigmas[:1])
    np.testing.assert_array_equal(one, np.diag(sigmas[0] ** 2))


def test_place_and_blend() -> None:
    rng = np.random.default_rng(2)
    ref, world = rng.normal(size=3), rng.normal(size=3)
    navs = rng.normal(size=(4, 3))
    placed = place(world, ref, navs)
    for nav, got in zip(navs, placed, strict=True):
        want = _pose(world).compose(_pose(ref).between(_pose(nav)))
        np.testing.assert_allclose(got, _array(want), atol=1e-12)
    np.testing.assert_allclose(place(world, ref, ref)[0], world, atol=1e-15)
    a = np.array([[0.0, 0.0, 3.1]])
    b = np.array([[2.0, 4.0, -3.1]])
    np.testing.assert_allclose(blend(a, b, [0.0]), a, rtol=0, atol=1e-15)
    mid = blend(a, b, [0.5])[0]
    np.testing.assert_allclose(mid[:2], [1.0, 2.0])
    assert abs(abs(mid[2]) - np.pi) < 1e-12  # through pi, not through 0


@pytest.fixture(scope="module")
def fast() -> simulation.StreetGridDrive:
    """10 min of the street grid with keyframes at 10 Hz."""
    return simulation.street_grid_drive(600.0, 3, keyframe_hz=10.0, sigma=0.3)


def _config(interval: float, **kw: object) -> OnlineConfig:
    return OnlineConfig(lag_s=20.0, default_sigma=0.3, node_interval_s=interval, **kw)  # type: ignore[arg-type]


def test_a_fifth_of_the_variables_for_the_same_trajectory(fast) -> None:
    batches = list(_batches(fast))
    every = OnlineSession(fast.stations_w, _config(0.0))
    fewer = OnlineSession(fast.stations_w, _config(0.5))
    stored_every, stored_fewer = _run(every, batches), _run(fewer, batches)
    assert set(stored_fewer) == set(stored_every) == {float(t) for t in fast.times}
    # measured 0.135 and 0.134 m (10 min, 1 % VO, 0.3 m ranges)
    assert _ate(stored_fewer, fast) <= 1.05 * _ate(stored_every, fast)
    fl_every, fl_fewer = every.fusion, fewer.fusion
    assert fl_every is not None and fl_fewer is not None
    # a variable every 0.5 s (every fifth keyframe) against one per keyframe
    gaps = np.diff([k.t for k in fl_fewer.window])
    assert np.all(gaps > 0.5 - 1e-6) and np.all(gaps < 0.6 - 1e-6)
    assert np.all(np.diff([k.t for k in fl_every.window]) < 0.1 + 1e-6)
    assert all(len(k.inner) == 4 for k in fl_fewer.window[1:]) and len(fl_fewer.tail) <= 4
    times, poses = fl_fewer.window_poses()
    assert np.all(np.diff(times) > 0) and len(times) >= 10 * 20.0
    # the current pose is the newest keyframe's, carried from the newest node
    a, b = every.summary()["current"], fewer.summary()["current"]
    assert a["t"] == b["t"] == float(fast.times[-1])
    assert np.hypot(*np.subtract(a["pose"][:2], b["pose"][:2])) < 0.05
    sx_a, sx_b = np.sqrt(np.diag(a["covariance"])), np.sqrt(np.diag(b["covariance"]))
    np.testing.assert_allclose(sx_b, sx_a, rtol=0.25)


def test_resume_with_inner_keyframes_is_exact(fast) -> None:
    batches = list(_batches(fast))[:300]
    live = OnlineSession(fast.stations_w, _config(0.5, estimate_scale=True))
    checkpoints = []
    for i, (kfs, rng) in enumerate(batches):
        live.add(kfs, rng)
        state = live.checkpoint()
        if state is not None and (not checkpoints or checkpoints[-1][1] is not state):
            checkpoints.append((i, state))
    # the newest checkpoint with batches after it to replay
    at, state = next((i, c) for i, c in reversed(checkpoints) if i < len(batches) - 1)
    fusion = state["fusion"]
    assert len(fusion["keyframes"]["kid"]) > 4 * len(fusion["nodes"])  # inner keyframes held
    resumed = OnlineSession.from_checkpoint(json.loads(json.dumps(state)), fast.stations_w)
    for kfs, rng in batches[at + 1 :]:
        resumed.add(kfs, rng)
    a, b = live.summary(), resumed.summary()
    np.testing.assert_allclose(b["current"]["pose"], a["current"]["pose"], rtol=0, atol=1e-9)
    assert b["keyframes"] == a["keyframes"] and b["ranges"] == a["ranges"]


def test_checkpoint_of_the_release_before_resumes(fast) -> None:
    """A checkpoint written before node_interval_s (a node per keyframe, listed in "window")
    resumes to the same estimates as this release's format."""
    batches = list(_batches(fast))[:200]
    live = OnlineSession(fast.stations_w, _config(0.0))
    for kfs, rng in batches:
        live.add(kfs, rng)
    state = json.loads(json.dumps(live.checkpoint()))
    fusion = state["fusion"]
    cols = fusion.pop("keyframes")
    assert fusion.pop("nodes") == cols["kid"]
    fusion["window"] = [list(row) for row in zip(*cols.values(), strict=True)]
    old = OnlineSession.from_checkpoint(state, fast.stations_w)
    new = OnlineSession.from_checkpoint(live.checkpoint(), fast.stations_w)
    for kfs, rng in batches[-5:]:
        old.add(kfs, rng)
        new.add(kfs, rng)
    np.testing.assert_array_equal(
        old.summary()["current"]["pose"], new.summary()["current"]["pose"]
    )


def test_late_keyframes_between_variables_are_used(fast) -> None:
    config = _config(0.5)
    batches = list(_batches(fast))
    in_order = _run(OnlineSession(fast.stations_w, config), batches)
    # batch 300 arrives five batches late, and every other keyframe of batch 310 after 311
    b310 = batches[310][0]
    late = (
        batches[:300]
        + batches[301:306]
        + [batches[300]]
        + batches[306:310]
        + [(b310[::2], batches[310][1]), batches[311], (b310[1::2], [])]
        + batches[312:]
    )
    session = OnlineSession(fast.stations_w, config)
    stored = _run(session, late)
    assert session.summary()["ignored"] == {"keyframes": 0, "ranges": 0}
    assert set(stored) == set(in_order)
    assert _ate(stored, fast) == pytest.approx(_ate(in_order, fast), rel=0.05)


def test_node_interval_is_checked() -> None:
    with pytest.raises(ValueError, match="node_interval_s"):
        FixedLagConfig(lag_s=5.0, node_interval_s=5.0)
    with pytest.raises(ValueError, match="node_interval_s"):
        FixedLagConfig(node_interval_s=float("nan"))
    # a FixedLagFusion with a variable per keyframe is the default of the library's smoother
    assert FixedLagFusion({}, FixedLagConfig()).config.node_interval_s == 0.0
