"""6-DOF stereo motion (frontend_vo.motion6): a pitching, rolling, bouncing camera's motion is
recovered, and its ground-plane part is what the planar front end needs on such a drive."""

from __future__ import annotations

import math

import numpy as np
import pytest

from singlelink.factors.trajectory import drift_metrics
from singlelink.frontend_vo import StereoVO, TrackStatus, wvga_rig
from singlelink.frontend_vo.motion6 import (
    estimate_motion_6dof,
    project_6dof,
    rotation_zyx,
    zyx_angles,
)
from singlelink.frontend_vo.pose_solver import estimate_planar_motion
from singlelink.frontend_vo.render import attitude_pose, body_attitudes
from singlelink.frontend_vo.rig import kitti_like_rig
from singlelink.frontend_vo.vo import VOConfig

DEG = math.radians(1.0)


def _scene_points(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) points in a camera frame (x right, y down, z forward), 5-50 m ahead."""
    return np.column_stack(
        [rng.uniform(-15, 15, n), rng.uniform(-3.0, 1.5, n), rng.uniform(5.0, 50.0, n)]
    )


def test_angles_and_the_attitude_of_the_renderer_agree() -> None:
    ang = np.array([0.3, -0.2, 0.1])
    np.testing.assert_allclose(zyx_angles(rotation_zyx(*ang)), ang, atol=1e-12)
    # the renderer's sprung body is the solver's motion with zero yaw and translation
    np.testing.assert_allclose(
        attitude_pose([0.0, 0.01, -0.02])[:3, :3], rotation_zyx(0, 0.01, -0.02)
    )
    a = body_attitudes(2000, (0.01, 0.17 * DEG, 0.2 * DEG), np.random.default_rng(0))
    step_rms = np.sqrt(np.mean(np.diff(a, axis=0) ** 2, axis=0))
    np.testing.assert_allclose(step_rms, [0.01, 0.17 * DEG, 0.2 * DEG], rtol=0.1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pitch_roll_and_height_are_recovered(seed: int) -> None:
    rig = kitti_like_rig()
    rng = np.random.default_rng(seed)
    x = _scene_points(rng, 200)
    q = np.array([1.0, 0.05, 1.0 * DEG, 0.02, 0.6 * DEG, -1.0 * DEG])
    obs = project_6dof(rig, x, q) + rng.normal(0.0, 0.3, (200, 3))
    obs[:20] += rng.normal(0.0, 20.0, (20, 3))  # outliers
    est = estimate_motion_6dof(rig, x, obs, rng=np.random.default_rng(seed))
    assert est is not None and est.full is not None and est.full_cov is not None
    assert est.inliers[20:].all() and est.n_inliers <= 185
    err = est.full - q
    sig = np.sqrt(np.diag(est.full_cov))
    assert np.all(np.abs(err) < 4.0 * sig + 1e-9)  # consistent with its own covariance
    assert np.hypot(err[0], err[1]) < 0.01 and abs(err[2]) < 0.02 * DEG
    np.testing.assert_array_equal(est.delta, est.full[:3])
    np.testing.assert_array_equal(est.cov, est.full_cov[:3, :3])  # marginal of (x, y, yaw)
    # the level camera reads the same data with centimetres of error
    level = estimate_planar_motion(rig, x, obs, rng=np.random.default_rng(seed))
    assert level is None or np.hypot(*(level.delta[:2] - q[:2])) > 3 * np.hypot(err[0], err[1])


def test_too_few_points_is_none() -> None:
    rig = kitti_like_rig()
    x = _scene_points(np.random.default_rng(0), 10)
    assert estimate_motion_6dof(rig, x, project_6dof(rig, x, np.zeros(6))) is None


pytest.importorskip("skimage")

from singlelink.frontend_vo.render import (  # noqa: E402
    SequenceSpec,
    build_street_scene,
    path_curved,
    render_sequence,
)

RIG = wvga_rig().scaled(0.5)  # 376x240: keeps rendering cheap in CI


@pytest.fixture(scope="module")
def pitching():
    """40 m of a curved street with the body pitching, rolling and bouncing twice as much as
    the measured car (0.17 / 0.20 deg RMS frame to frame)."""
    path = path_curved(length=40.0)
    scene = build_street_scene(path, seed=2)
    rms = (0.01, 0.34 * DEG, 0.40 * DEG)
    spec = SequenceSpec(step=0.5, dt=0.1, noise_sigma=1.0, seed=1, motion_rms=rms)
    return list(render_sequence(scene, RIG, path, spec))


def test_a_pitching_drive_keeps_one_session(pitching) -> None:
    assert np.degrees(np.abs(np.diff([f.attitude[1] for f in pitching]))).max() > 0.5
    vo = StereoVO(RIG, VOConfig(motion="6dof"))
    for f in pitching:
        res = vo.track(f.left, f.right, f.t)
        assert res.status not in (TrackStatus.LOST, TrackStatus.SKIPPED), res.reason
    assert vo.session == 0
    gt = {f.t: f.pose for f in pitching}
    est = np.array([kf.pose_n for kf in vo.keyframes])
    ref = np.array([gt[kf.t] for kf in vo.keyframes])  # the path starts at N's origin
    m = drift_metrics(est, ref, segment_lengths=(20.0,))
    assert m.end_pct < 2.0 and m.ate < 0.3
