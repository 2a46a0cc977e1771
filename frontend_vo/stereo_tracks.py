"""Recorded stereo feature tracks: GTSAM's stereo VO data format, and its full bundle adjustment.

GTSAM ships real stereo feature tracks of a car in a city street (a KITTI rig, 10 Hz) in the
format its C++ ``StereoVOExample_large`` reads:

* calibration: one line ``fx fy skew cx cy baseline`` (px, px, -, px, px, m);
* measurements: one line per observation, ``camera landmark u_L u_R v X Y Z`` (the camera's
  frame index, the landmark's id, its rectified pixel coordinates, and the landmark in that
  camera's frame, m, as its stereo pair triangulates it);
* poses: one line per camera, ``camera`` then the 16 numbers of the row-major 4x4
  camera-to-world pose (optical frame: x right, y down, z forward). These are a VO solution,
  not ground truth.

:func:`load_gtsam_stereo_tracks` turns them into per-frame ``(track_id, u_L, u_R, v)`` rows for
:meth:`frontend_vo.StereoVO.track_features` (frames 0.1 s apart by index: missing indices are
dropped frames), and :func:`stereo_bundle_adjustment` computes the reference a front end is
judged against when there is no ground truth: GTSAM's Levenberg-Marquardt over every camera pose
and landmark with ``GenericStereoFactor3D`` (robust Huber kernel), gauge fixed at the first
camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from .rig import StereoRig

__all__ = [
    "StereoTracks",
    "load_gtsam_stereo_tracks",
    "planar_body_poses",
    "stereo_bundle_adjustment",
]

KITTI_SIZE = (1241, 376)  # px: the image size of KITTI's grey cameras (not in the files)


@dataclass(frozen=True)
class StereoTracks:
    """A recorded sequence of stereo feature observations.

    ``rig``: the calibration (body frame: a level camera ``mount_xyz`` above the ground).
    ``frames``: frame indices (F,), increasing; ``times``: (F,) s.
    ``rows``: per frame, (n, 4) ``(track_id, u_L, u_R, v)`` px.
    ``landmarks``: track id -> (frame index, (3,) point in that frame's left camera, m) from the
    track's first observation.
    ``poses``: frame index -> 4x4 camera-to-world pose from the file (the file's VO), or empty.
    """

    rig: StereoRig
    frames: np.ndarray
    times: np.ndarray
    rows: list[np.ndarray]
    landmarks: dict[int, tuple[int, np.ndarray]]
    poses: dict[int, np.ndarray]

    @property
    def n_observations(self) -> int:
        return int(sum(len(r) for r in self.rows))


def load_gtsam_stereo_tracks(
    calibration: str | Path,
    measurements: str | Path,
    poses: str | Path | None = None,
    *,
    frame_dt: float = 0.1,
    size: tuple[int, int] = KITTI_SIZE,
    mount_height: float = 1.65,
) -> StereoTracks:
    """Read GTSAM's stereo VO files (see the module docstring).

    Args:
        calibration: ``fx fy skew cx cy baseline``.
        measurements: ``camera landmark u_L u_R v X Y Z`` lines.
        poses: optional ``camera`` + row-major 4x4 camera-to-world lines.
        frame_dt: seconds between consecutive frame indices.
        size: (width, height) px of the images (not in the files).
        mount_height: the camera's height above the ground, m (not in the files).

    Raises:
        ValueError: a file that is not in this format (with the file and line).
    """
    cal = _numbers(calibration, 6)[0]
    if cal[2] != 0.0:
        raise ValueError(f"{calibration}: skew {cal[2]} is not supported (rectified pairs only)")
    rig = StereoRig(
        width=int(size[0]), height=int(size[1]), fx=float(cal[0]), fy=float(cal[1]),
        cx=float(cal[3]), cy=float(cal[4]), baseline=float(cal[5]),
        mount_xyz=(0.0, 0.0, float(mount_height)), name=Path(calibration).stem,
    )  # fmt: skip
    m = _numbers(measurements, 8)
    frames = np.unique(m[:, 0].astype(np.int64))
    order = np.argsort(m[:, 0], kind="stable")
    groups = np.split(m[order], np.searchsorted(m[order, 0], frames[1:]))
    rows = [g[:, 1:5].copy() for g in groups]
    _, first_seen = np.unique(m[:, 1].astype(np.int64), return_index=True)
    landmarks = {int(r[1]): (int(r[0]), r[5:8].copy()) for r in m[first_seen]}
    cams: dict[int, np.ndarray] = {}
    if poses is not None:
        for line in _numbers(poses, 17):
            cams[int(line[0])] = line[1:].reshape(4, 4)
    return StereoTracks(rig, frames, frames * float(frame_dt), rows, landmarks, cams)


def _numbers(path: str | Path, columns: int) -> np.ndarray:
    """The file's non-empty lines as an (n, columns) float array; the first ``columns`` numbers
    of each line are used (GTSAM's calibration files may carry more)."""
    out = []
    for no, line in enumerate(Path(path).read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            values = [float(p) for p in parts[:columns]]
        except ValueError as exc:
            raise ValueError(f"{path}:{no}: not a number: {exc}") from exc
        if len(values) < columns:
            raise ValueError(f"{path}:{no}: expected {columns} numbers, got {len(values)}")
        out.append(values)
    if not out:
        raise ValueError(f"{path}: no data lines")
    return np.array(out, dtype=float)


def stereo_bundle_adjustment(
    tracks: StereoTracks,
    initial: dict[int, np.ndarray] | None = None,
    pixel_sigma: float = 1.0,
    huber_k: float = 1.345,
) -> dict[int, np.ndarray]:
    """GTSAM's full stereo bundle adjustment of every observation in ``tracks``.

    Args:
        initial: frame index -> 4x4 camera-to-world initial pose; default the file's poses
            (then every frame must have one).
        pixel_sigma: observation sigma, px (u_L, u_R, v alike).
        huber_k: Huber threshold in sigmas.

    Returns:
        frame index -> optimised 4x4 camera-to-world pose, expressed relative to the first
        camera (whose pose is the identity, the gauge).
    """
    init = initial if initial is not None else tracks.poses
    missing = [int(f) for f in tracks.frames if int(f) not in init]
    if missing:
        raise ValueError(f"no initial pose for frames {missing[:5]} (of {len(missing)})")
    r = tracks.rig
    K = gtsam.Cal3_S2Stereo(r.fx, r.fy, 0.0, r.cx, r.cy, r.baseline)
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(huber_k),
        gtsam.noiseModel.Isotropic.Sigma(3, pixel_sigma),
    )
    X = gtsam.symbol_shorthand.X
    L = gtsam.symbol_shorthand.L
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    f0 = int(tracks.frames[0])
    t0_inv = np.linalg.inv(init[f0])
    for f, obs in zip(tracks.frames, tracks.rows, strict=True):
        pose = gtsam.Pose3(t0_inv @ init[int(f)])
        values.insert(X(int(f)), pose)
        for tid, ul, ur, v in obs:
            graph.add(
                gtsam.GenericStereoFactor3D(
                    gtsam.StereoPoint2(ul, ur, v), noise, X(int(f)), L(int(tid)), K
                )
            )
    for tid, (f, xyz) in tracks.landmarks.items():
        cam = t0_inv @ init[f]
        values.insert(L(tid), cam[:3, :3] @ xyz + cam[:3, 3])
    graph.add(gtsam.NonlinearEqualityPose3(X(f0), gtsam.Pose3()))  # the gauge
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    return {int(f): result.atPose3(X(int(f))).matrix() for f in tracks.frames}


def planar_body_poses(rig: StereoRig, camera_poses: np.ndarray) -> np.ndarray:
    """(K, 3) ground-plane body poses ``(x, y, yaw)`` in N (the first frame's body frame) from
    (K, 4, 4) left-camera-to-world poses: ``T_NB(k) = T_BC T_C0Ck T_BC^-1``, its yaw the ZYX
    yaw of the rotation (pitch, roll and height dropped)."""
    cams = np.asarray(camera_poses, float).reshape(-1, 4, 4)
    T_bc = rig.T_BC
    rel = np.linalg.inv(cams[0]) @ cams
    body = T_bc @ rel @ np.linalg.inv(T_bc)
    return np.stack(
        [body[:, 0, 3], body[:, 1, 3], np.arctan2(body[:, 1, 0], body[:, 0, 0])], axis=1
    )
