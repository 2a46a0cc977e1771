"""StereoVO end to end: feature rows, rendered images, bad input and lost tracks."""

import math

import numpy as np
import pytest

from singlelink.factors import se2
from singlelink.frontend_vo import StereoVO, TrackStatus, kitti_like_rig, wvga_rig

RIG = kitti_like_rig()


def _world(rng):
    n = 2000
    walls = np.stack(
        [rng.uniform(-10, 120, n), rng.choice([-7.0, 7.0], n) + rng.normal(0, 0.3, n),
         rng.uniform(0, 6, n)], axis=1,
    )  # fmt: skip
    ground = np.stack([rng.uniform(-10, 120, n), rng.uniform(-7, 7, n), np.zeros(n)], axis=1)
    return np.vstack([walls, ground])


def _rows(rig, P, pose, rng=None, noise=0.0):
    T = np.linalg.inv(rig.camera_pose_in_n(pose))
    Xc = P @ T[:3, :3].T + T[:3, 3]
    front = Xc[:, 2] > 3.0
    uvr = rig.project(np.where(front[:, None], Xc, 1.0))
    ok = front & (Xc[:, 2] < 60) & (uvr[:, 0] > 0) & (uvr[:, 0] < rig.width)
    ok &= (uvr[:, 2] > 0) & (uvr[:, 2] < rig.height) & (uvr[:, 1] > 0)
    if noise:
        uvr = uvr + rng.normal(0, noise, uvr.shape)
    ids = np.nonzero(ok)[0]
    return np.column_stack([ids, uvr[ok]])


def _poses(n):
    return [np.array([1.0 * k, 0.3 * math.sin(0.05 * k), 0.004 * k]) for k in range(n)]


def test_track_features_noise_free_is_exact():
    P = _world(np.random.default_rng(0))
    vo = StereoVO(RIG)
    poses = _poses(40)
    for k, p in enumerate(poses):
        res = vo.track_features(_rows(RIG, P, p), 0.1 * k)
        assert res.ok, res.reason
    assert vo.keyframes[0].pose_n.tolist() == [0.0, 0.0, 0.0]
    assert len(vo.keyframes) > 5
    for kf in vo.keyframes:
        np.testing.assert_allclose(kf.pose_n, poses[kf.frame_index], atol=1e-7)
    for a, b in zip(vo.keyframes[:-1], vo.keyframes[1:], strict=True):
        rel = se2.between(poses[a.frame_index], poses[b.frame_index])
        np.testing.assert_allclose(b.relative, rel, atol=1e-7)
        assert b.relative_cov.shape == (3, 3)
        assert np.all(np.linalg.eigvalsh(b.relative_cov) > 0)


def test_track_features_noisy_drift_and_covariance():
    rng = np.random.default_rng(7)
    P = _world(rng)
    vo = StereoVO(RIG)
    poses = _poses(60)
    for k, p in enumerate(poses):
        vo.track_features(_rows(RIG, P, p, rng, 0.3), 0.1 * k)
    last = vo.keyframes[-1]
    err = last.pose_n - poses[last.frame_index]
    dist = float(np.sum(np.linalg.norm(np.diff([p[:2] for p in poses], axis=0), axis=1)))
    assert math.hypot(err[0], err[1]) / dist < 0.005  # < 0.5 % (measured about 0.05 %)
    assert abs(err[2]) < math.radians(0.3)


def test_track_features_rejects_garbage():
    vo = StereoVO(RIG)
    with pytest.raises(ValueError, match=r"shape \(n, 4\)"):
        vo.track_features(np.zeros((5, 3)), 0.0)
    with pytest.raises(ValueError, match="NaN"):
        vo.track_features(np.array([[1, 10.0, 5.0, float("nan")]]), 0.1)
    with pytest.raises(ValueError, match="integers"):
        vo.track_features(np.array([[1.5, 10.0, 5.0, 3.0]]), 0.2)
    with pytest.raises(ValueError, match="unique"):
        vo.track_features(np.array([[1, 10.0, 5.0, 3.0], [1, 11.0, 5.0, 3.0]]), 0.3)
    with pytest.raises(ValueError, match="numeric"):
        vo.track_features([["a", "b", "c", "d"]], 0.4)
    res = vo.track_features(np.array([[1, 10.0, 5.0, 3.0]]), 0.5)
    assert res.status is TrackStatus.LOST and "too few" in res.reason
    with pytest.raises(ValueError, match="increase"):
        vo.track_features(np.array([[1, 10.0, 5.0, 3.0]]), 0.5)


def test_track_rejects_malformed_images():
    rig = wvga_rig()
    vo = StereoVO(rig)
    img = np.zeros((rig.height, rig.width), np.uint8)
    with pytest.raises(ValueError, match="differ in size"):
        vo.track(img, img[:-1], 0.0)
    with pytest.raises(ValueError, match="does not match the rig"):
        vo.track(img[:100, :100], img[:100, :100], 0.0)
    with pytest.raises(ValueError, match="dtype"):
        vo.track(img.astype(np.int8), img, 0.0)
    with pytest.raises(ValueError, match="shape"):
        vo.track(np.zeros((rig.height, rig.width, 2), np.uint8), img, 0.0)
    with pytest.raises(ValueError, match="NaN"):
        bad = np.full((rig.height, rig.width), np.nan, np.float32)
        vo.track(bad, bad, 0.0)
    with pytest.raises(ValueError, match="numpy array"):
        vo.track("left.png", img, 0.0)


def test_blank_and_corrupt_frames_report_lost():
    rig = wvga_rig()
    vo = StereoVO(rig)
    blank = np.full((rig.height, rig.width), 128, np.uint8)
    res = vo.track(blank, blank, 0.0)
    assert res.status is TrackStatus.LOST and "blank" in res.reason and res.pose_n is None
    rng = np.random.default_rng(0)
    noise_l = rng.integers(0, 256, (rig.height, rig.width), dtype=np.uint8)
    noise_r = rng.integers(0, 256, (rig.height, rig.width), dtype=np.uint8)
    res = vo.track(noise_l, noise_r, 0.1)
    assert res.status is TrackStatus.LOST and "too few" in res.reason
    assert vo.keyframes == []


def test_weak_geometry_is_rejected_not_reported_as_motion():
    """Only a few far points (58-66 m): the motion is too uncertain, so no pose is invented."""
    rng = np.random.default_rng(0)
    P = np.stack([rng.uniform(58, 66, 60), rng.uniform(-3, 3, 60), rng.uniform(0.5, 3, 60)], 1)
    vo = StereoVO(RIG)
    statuses = []
    for k in range(4):
        T = np.linalg.inv(RIG.camera_pose_in_n(np.array([0.5 * k, 0.0, 0.0])))
        uvr = RIG.project(P @ T[:3, :3].T + T[:3, 3]) + rng.normal(0, 0.3, (len(P), 3))
        res = vo.track_features(np.column_stack([np.arange(len(P)), uvr]), 0.1 * k)
        statuses.append(res.status)
        if k:
            assert res.pose_n is None and "too uncertain" in res.reason
    assert statuses == [
        TrackStatus.INITIALISED,
        TrackStatus.SKIPPED,
        TrackStatus.SKIPPED,
        TrackStatus.LOST,
    ]
    assert len(vo.keyframes) == 1
