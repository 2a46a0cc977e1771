"""Calibration readers: KITTI calib.txt, ROS camera_info YAML, OpenCV FileStorage."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from singlelink.frontend_vo.calibration import (
    rig_from_kitti,
    rig_from_opencv,
    rig_from_ros_camera_info,
)

# KITTI odometry sequence 00's grey pair
FX, CX, CY, BASE = 718.856, 607.1928, 185.2157, 386.1448 / 718.856
P_LEFT = np.array([[FX, 0, CX, 0], [0, FX, CY, 0], [0, 0, 1, 0]])
P_RIGHT = P_LEFT.copy()
P_RIGHT[0, 3] = -FX * BASE


def _row(name: str, p: np.ndarray) -> str:
    return f"{name}: " + " ".join(f"{v:.12e}" for v in p.ravel())


def _check(rig) -> None:
    assert (rig.width, rig.height) == (1241, 376)
    assert (rig.fx, rig.fy, rig.cx, rig.cy) == pytest.approx((FX, FX, CX, CY), abs=1e-9)
    assert rig.baseline == pytest.approx(0.5372, abs=1e-4)


def test_kitti_calib_txt(tmp_path) -> None:
    path = tmp_path / "calib.txt"
    lines = [_row("P0", P_LEFT), _row("P1", P_RIGHT), _row("P2", P_LEFT), _row("P3", P_RIGHT)]
    path.write_text("\n".join([*lines, "Tr: " + " ".join(["0"] * 12)]) + "\n")
    rig = rig_from_kitti(path, 1241, 376, mount_xyz=(0.0, 0.0, 1.73))
    _check(rig)
    assert rig.mount_xyz == (0.0, 0.0, 1.73)
    with pytest.raises(ValueError, match="swapped"):
        rig_from_kitti(path, 1241, 376, cameras=("P1", "P0"))
    path.write_text(_row("P0", P_LEFT) + "\n")
    with pytest.raises(ValueError, match="P1"):
        rig_from_kitti(path, 1241, 376)


def test_ros_camera_info(tmp_path) -> None:
    def info(p: np.ndarray) -> dict:
        return {
            "image_width": 1241,
            "image_height": 376,
            "camera_name": "cam",
            "projection_matrix": {"rows": 3, "cols": 4, "data": p.ravel().tolist()},
        }

    left, right = tmp_path / "left.yaml", tmp_path / "right.yaml"
    left.write_text(yaml.safe_dump(info(P_LEFT)))
    right.write_text(yaml.safe_dump(info(P_RIGHT)))
    _check(rig_from_ros_camera_info(left, right))
    right.write_text(yaml.safe_dump({"image_width": 1241}))
    with pytest.raises(ValueError, match="camera_info"):
        rig_from_ros_camera_info(left, right)


@pytest.mark.parametrize("suffix", [".yaml", ".xml"])
def test_opencv_file_storage(tmp_path, suffix) -> None:
    path = str(tmp_path / f"stereo{suffix}")
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)
    fs.write("P1", P_LEFT)
    fs.write("P2", P_RIGHT)
    fs.write("image_width", 1241)
    fs.write("image_height", 376)
    fs.release()
    _check(rig_from_opencv(path))
    other = str(tmp_path / f"size{suffix}")
    fs = cv2.FileStorage(other, cv2.FILE_STORAGE_WRITE)
    fs.write("P1", P_LEFT)
    fs.write("P2", P_RIGHT)
    fs.write("imageSize", np.array([[1241, 376]], dtype=np.int32))
    fs.release()
    _check(rig_from_opencv(other))
    fs = cv2.FileStorage(other, cv2.FILE_STORAGE_WRITE)
    fs.write("P1", P_LEFT)
    fs.release()
    with pytest.raises(ValueError, match="P1 and P2"):
        rig_from_opencv(other)
