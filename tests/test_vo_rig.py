"""Rig model (Eq. 1-3) and calibration files."""

import math

import numpy as np
import pytest

from singlelink.frontend_vo import StereoRig, kitti_like_rig, wvga_rig


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_calibration_round_trip(tmp_path, suffix):
    rig = StereoRig(
        640, 480, 500.0, 501.0, 320.5, 240.5, 0.25, mount_xyz=(1.0, 0.1, 1.3),
        pitch=math.radians(4.0), pixel_sigma=0.7, name="test",
    )  # fmt: skip
    path = tmp_path / f"rig{suffix}"
    rig.save(path)
    assert StereoRig.load(path) == rig


def test_presets():
    k = kitti_like_rig()
    assert (k.width, k.height, k.fx, k.baseline) == (1241, 376, 718.856, 0.5372)
    w = wvga_rig()
    assert (w.width, w.height) == (752, 480)


def test_bad_calibration_raises(tmp_path):
    with pytest.raises(ValueError, match="missing keys"):
        StereoRig.from_dict({"width": 10, "height": 10, "fx": 1.0})
    with pytest.raises(ValueError, match="baseline"):
        StereoRig(100, 100, 100.0, 100.0, 50.0, 50.0, -0.1)
    with pytest.raises(ValueError, match="finite"):
        StereoRig(100, 100, float("nan"), 100.0, 50.0, 50.0, 0.1)
    p = tmp_path / "bad.yaml"
    p.write_text("width: 100\nheight: x\nfx: 1\ncx: 1\ncy: 1\nbaseline: 1\n")
    with pytest.raises(ValueError, match="invalid rig"):
        StereoRig.load(p)


def test_project_triangulate_inverse():
    rig = kitti_like_rig()
    rng = np.random.default_rng(0)
    X = np.stack([rng.uniform(-5, 5, 50), rng.uniform(-2, 2, 50), rng.uniform(3, 60, 50)], 1)
    uvr = rig.project(X)
    np.testing.assert_allclose(uvr[:, 0] - uvr[:, 1], rig.focal_baseline / X[:, 2])
    np.testing.assert_allclose(rig.triangulate(uvr[:, 0], uvr[:, 1], uvr[:, 2]), X, atol=1e-9)


def test_eq3_rotation_convention():
    """R_(N->C) for a level camera at the body origin is Eq. 3 with phi_paper = pi/2 - phi."""
    rig = StereoRig(100, 100, 100.0, 100.0, 50.0, 50.0, 0.1, mount_xyz=(0.0, 0.0, 0.0))
    for phi in (0.0, 0.4, -2.0):
        R_nc = rig.camera_pose_in_n(np.array([0.0, 0.0, phi]))[:3, :3]
        p = math.pi / 2 - phi
        eq3 = np.array([[math.cos(p), -math.sin(p), 0], [0, 0, -1], [math.sin(p), math.cos(p), 0]])
        np.testing.assert_allclose(R_nc.T, eq3, atol=1e-12)


def test_pitch_tilts_optical_axis_down():
    rig = StereoRig(100, 100, 100.0, 100.0, 50.0, 50.0, 0.1, pitch=math.radians(10))
    z_axis_in_body = rig.T_BC[:3, 2]
    np.testing.assert_allclose(
        z_axis_in_body, [math.cos(math.radians(10)), 0, -math.sin(math.radians(10))], atol=1e-12
    )
