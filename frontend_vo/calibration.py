"""Stereo calibration readers for the formats users have, into a :class:`StereoRig`.

Every format gives the rectified projection matrices of the two cameras, ``P = K [I | t]``
with the right camera's ``t_x = -baseline`` (so ``P_right[0, 3] = -fx * baseline``):

* KITTI odometry ``calib.txt``: lines ``P0: 12 numbers`` (left grey camera) and ``P1: ...``
  (right); the image size is not in the file and is passed in.
* ROS ``sensor_msgs/CameraInfo`` YAML, one file per camera (``camera_info_manager``'s format:
  ``image_width``, ``image_height``, ``projection_matrix: {rows: 3, cols: 4, data: [...]}``).
* OpenCV ``FileStorage`` YAML or XML as ``cv2.stereoRectify`` users write it: ``P1``, ``P2``
  matrices and the size as ``image_width``/``image_height``, ``width``/``height`` or
  ``imageSize``.

None of them knows where the camera sits on the vehicle: ``mount_xyz`` (m, in the body frame)
and ``pitch`` (rad, positive down) default to :class:`StereoRig`'s and can be given.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .rig import StereoRig

__all__ = ["rig_from_kitti", "rig_from_ros_camera_info", "rig_from_opencv"]


def _rig(
    p_left: np.ndarray,
    p_right: np.ndarray,
    size: tuple[int, int],
    source: str,
    **mount: Any,
) -> StereoRig:
    """A rig from two rectified 3x4 projection matrices and ``(width, height)`` px."""
    pl, pr = np.asarray(p_left, float).reshape(3, 4), np.asarray(p_right, float).reshape(3, 4)
    if not (np.all(np.isfinite(pl)) and np.all(np.isfinite(pr))):
        raise ValueError(f"{source}: projection matrices must be finite")
    if not np.allclose(pl[:, :3], pr[:, :3], rtol=1e-6, atol=1e-6):
        raise ValueError(f"{source}: the two cameras' intrinsics differ: the pair is not rectified")
    if pl[0, 0] <= 0.0:
        raise ValueError(f"{source}: fx must be positive, got {pl[0, 0]}")
    baseline = (pl[0, 3] - pr[0, 3]) / pl[0, 0]
    if baseline <= 0.0:
        raise ValueError(
            f"{source}: the right camera's projection gives a baseline of {baseline:g} m "
            "(expected P_right[0, 3] = -fx * baseline < 0: are left and right swapped?)"
        )
    return StereoRig(
        width=int(size[0]),
        height=int(size[1]),
        fx=float(pl[0, 0]),
        fy=float(pl[1, 1]),
        cx=float(pl[0, 2]),
        cy=float(pl[1, 2]),
        baseline=float(baseline),
        name=source,
        **mount,
    )


def rig_from_kitti(
    path: str | Path, width: int, height: int, cameras: tuple[str, str] = ("P0", "P1"), **mount: Any
) -> StereoRig:
    """A rig from KITTI's ``calib.txt``; ``cameras``: the left and right rows (``P2``/``P3``
    for the colour pair); ``width``/``height``: the sequence's image size, px."""
    rows: dict[str, np.ndarray] = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        key, sep, rest = line.partition(":")
        if not sep:
            continue
        try:
            rows[key.strip()] = np.array(rest.split(), dtype=float)
        except ValueError as exc:
            raise ValueError(f"{path}:{n}: not a row of numbers: {exc}") from exc
    for key in cameras:
        if key not in rows or rows[key].size != 12:
            raise ValueError(f"{path}: needs a row {key}: with 12 numbers")
    return _rig(rows[cameras[0]], rows[cameras[1]], (width, height), Path(path).name, **mount)


def rig_from_ros_camera_info(left: str | Path, right: str | Path, **mount: Any) -> StereoRig:
    """A rig from the left and right cameras' ROS ``camera_info`` YAML files."""
    infos = []
    for path in (left, right):
        data = yaml.safe_load(Path(path).read_text())
        try:
            p = data["projection_matrix"]["data"]
            infos.append(
                (np.array(p, float), (int(data["image_width"]), int(data["image_height"])))
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"{path}: not a camera_info file (needs image_width, image_height and "
                f"projection_matrix.data): {exc!r}"
            ) from exc
    (pl, size), (pr, size_r) = infos
    if size != size_r:
        raise ValueError(f"the two cameras' image sizes differ: {size} and {size_r}")
    return _rig(pl, pr, size, Path(left).stem, **mount)


def rig_from_opencv(path: str | Path, **mount: Any) -> StereoRig:
    """A rig from an OpenCV ``FileStorage`` file (YAML or XML) with ``P1``, ``P2`` and the
    image size."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise ValueError(f"{path}: not an OpenCV FileStorage file")
    try:
        mats = [fs.getNode(k).mat() for k in ("P1", "P2")]
        if any(m is None for m in mats):
            raise ValueError(f"{path}: needs the rectified projection matrices P1 and P2")
        size = _opencv_size(fs)
        if size is None:
            raise ValueError(
                f"{path}: needs the image size (image_width/image_height, width/height or "
                "imageSize)"
            )
    finally:
        fs.release()
    return _rig(mats[0], mats[1], size, Path(path).stem, **mount)


def _opencv_size(fs: Any) -> tuple[int, int] | None:
    for w, h in (("image_width", "image_height"), ("width", "height")):
        if not fs.getNode(w).empty() and not fs.getNode(h).empty():
            return int(fs.getNode(w).real()), int(fs.getNode(h).real())
    node = fs.getNode("imageSize")
    if not node.empty():
        vals = node.mat() if node.isMap() else [node.at(i).real() for i in range(node.size())]
        flat = np.asarray(vals, float).ravel()
        if flat.size == 2:
            return int(flat[0]), int(flat[1])
    return None
