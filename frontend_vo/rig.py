"""Rectified stereo rig model (paper Eq. 1-3) and its calibration file format.

Frames (docs/design.md, "Frames and units"):

* **C**: left camera; z forward, x right, y down. The right camera sits at ``[l, 0, 0]`` in C
  (Eq. 2); both cameras share the intrinsics ``fx, fy, cx, cy`` (the images are rectified).
* **B**: vehicle body; x forward, y left, z up; it moves in the ground plane.
* **N**: navigation frame of a VO session; origin at the first keyframe, x along its heading.

A planar pose ``xi = (x, y, phi)`` (metres, metres, radians, counter-clockwise yaw about N's z) is
the pose of B in N, exactly ``gtsam.Pose2(x, y, phi)``. The camera pose in N is
``T_NC(xi) = T_NB(xi) * T_BC`` with the fixed mounting ``T_BC``.

Relation to Eq. 3: with the camera at the body origin and no pitch, the rotation N -> C is
``R_CB @ Rz(phi)^T``, whose rows are ``[sin phi, -cos phi, 0]``, ``[0, 0, -1]`` and
``[cos phi, sin phi, 0]``. This is the paper's matrix with its angle measured clockwise from N's
y axis (``phi_paper = pi/2 - phi``); we use the counter-clockwise yaw from x that ``gtsam.Pose2``
and the rest of singlelink use.

Calibration file (YAML or JSON, same keys; units in the comments)::

    width: 1241            # px
    height: 376            # px
    fx: 718.856            # px
    fy: 718.856            # px
    cx: 607.1928           # px
    cy: 185.2157           # px
    baseline: 0.5372       # m, right camera at [baseline, 0, 0] in C
    mount:                 # left camera in the body frame B
      xyz: [0.0, 0.0, 1.65]  # m, optical centre (x forward, y left, z up)
      pitch_deg: 0.0         # deg, positive tilts the camera down
    pixel_sigma: 0.5       # px, 1-sigma feature noise used to weight Eq. 5 (optional)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

__all__ = ["StereoRig", "kitti_like_rig", "wvga_rig", "planar_to_pose3"]

# Rotation taking body-frame vectors to camera-frame vectors for a level camera (rows: C axes in B).
_R_CB_LEVEL = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class StereoRig:
    """A rectified stereo pair mounted on a ground vehicle.

    Attributes are in pixels except ``baseline`` and ``mount_xyz`` (metres) and ``pitch``
    (radians, positive = camera tilted down).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    mount_xyz: tuple[float, float, float] = (0.0, 0.0, 1.65)
    pitch: float = 0.0
    pixel_sigma: float = 0.5
    name: str = field(default="rig", compare=False)

    def __post_init__(self) -> None:
        vals = [self.fx, self.fy, self.cx, self.cy, self.baseline, self.pitch, self.pixel_sigma]
        if not all(math.isfinite(float(v)) for v in vals):
            raise ValueError("StereoRig: all parameters must be finite numbers")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(
                f"StereoRig: image size must be positive, got {self.width}x{self.height}"
            )
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError("StereoRig: focal lengths fx, fy must be positive (px)")
        if self.baseline <= 0:
            raise ValueError("StereoRig: baseline must be positive (m); right camera at +x in C")
        if self.pixel_sigma <= 0:
            raise ValueError("StereoRig: pixel_sigma must be positive (px)")
        if len(self.mount_xyz) != 3:
            raise ValueError("StereoRig: mount_xyz must have 3 entries (m)")

    # ----------------------------------------------------------------- geometry
    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix K_L = K_R (Eq. 1-2), px."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def R_CB(self) -> np.ndarray:
        """Rotation body -> camera (3x3), including the mounting pitch."""
        c, s = math.cos(self.pitch), math.sin(self.pitch)
        # Pitch down: the optical axis (row 2, C's z in B) becomes [cos p, 0, -sin p].
        r_pitch = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
        return r_pitch @ _R_CB_LEVEL

    @property
    def T_BC(self) -> np.ndarray:
        """4x4 pose of the left camera C in the body frame B (maps C coordinates to B)."""
        T = np.eye(4)
        T[:3, :3] = self.R_CB.T
        T[:3, 3] = np.asarray(self.mount_xyz, dtype=float)
        return T

    @property
    def focal_baseline(self) -> float:
        """fx * baseline (px m): depth = focal_baseline / disparity."""
        return self.fx * self.baseline

    def camera_pose_in_n(self, xi: np.ndarray) -> np.ndarray:
        """4x4 pose T_NC of the left camera for the planar body pose ``xi = (x, y, phi)`` in N."""
        return planar_to_pose3(xi) @ self.T_BC

    def project(self, X_c: np.ndarray) -> np.ndarray:
        """Stereo projection of points in C (Eq. 1-2): (n, 3) m -> (n, 3) ``[u_L, u_R, v]`` px."""
        X_c = np.asarray(X_c, dtype=float)
        z = X_c[:, 2]
        u_l = self.fx * X_c[:, 0] / z + self.cx
        u_r = self.fx * (X_c[:, 0] - self.baseline) / z + self.cx
        v = self.fy * X_c[:, 1] / z + self.cy
        return np.stack([u_l, u_r, v], axis=1)

    def triangulate(self, u_l: np.ndarray, u_r: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`project`: rectified stereo observations (px) -> points in C (m)."""
        d = np.asarray(u_l, dtype=float) - np.asarray(u_r, dtype=float)
        z = self.focal_baseline / d
        x = (np.asarray(u_l, dtype=float) - self.cx) * z / self.fx
        y = (np.asarray(v, dtype=float) - self.cy) * z / self.fy
        return np.stack([x, y, z], axis=1)

    def scaled(self, factor: float) -> StereoRig:
        """The same rig with images resized by ``factor`` (intrinsics scaled, baseline kept)."""
        return StereoRig(
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            baseline=self.baseline,
            mount_xyz=self.mount_xyz,
            pitch=self.pitch,
            pixel_sigma=self.pixel_sigma,
            name=self.name,
        )

    # ------------------------------------------------------------------ file IO
    def to_dict(self) -> dict[str, Any]:
        """The calibration as a plain dict in the documented file format."""
        return {
            "name": self.name,
            "width": int(self.width),
            "height": int(self.height),
            "fx": float(self.fx),
            "fy": float(self.fy),
            "cx": float(self.cx),
            "cy": float(self.cy),
            "baseline": float(self.baseline),
            "mount": {
                "xyz": [float(v) for v in self.mount_xyz],
                "pitch_deg": math.degrees(self.pitch),
            },
            "pixel_sigma": float(self.pixel_sigma),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StereoRig:
        """Build a rig from the documented dict format; raises ``ValueError`` on bad content."""
        if not isinstance(d, dict):
            raise ValueError("rig calibration must be a mapping")
        missing = [k for k in ("width", "height", "fx", "cx", "cy", "baseline") if k not in d]
        if missing:
            raise ValueError(f"rig calibration is missing keys: {', '.join(missing)}")
        mount = d.get("mount") or {}
        try:
            xyz = tuple(float(v) for v in mount.get("xyz", (0.0, 0.0, 1.65)))
            return cls(
                width=int(d["width"]),
                height=int(d["height"]),
                fx=float(d["fx"]),
                fy=float(d["fy"] if "fy" in d else d["fx"]),
                cx=float(d["cx"]),
                cy=float(d["cy"]),
                baseline=float(d["baseline"]),
                mount_xyz=xyz,  # type: ignore[arg-type]
                pitch=math.radians(float(mount.get("pitch_deg", 0.0))),
                pixel_sigma=float(d.get("pixel_sigma", 0.5)),
                name=str(d.get("name", "rig")),
            )
        except (TypeError, ValueError) as exc:
            raise ValueError(f"invalid rig calibration: {exc}") from exc

    @classmethod
    def load(cls, path: str | Path) -> StereoRig:
        """Load a YAML (``.yaml``/``.yml``) or JSON (``.json``) calibration file."""
        text = Path(path).read_text()
        if str(path).lower().endswith(".json"):
            data = json.loads(text)
        else:
            data = yaml.safe_load(text)
        return cls.from_dict(data)

    def save(self, path: str | Path) -> None:
        """Write the calibration; JSON if the name ends in ``.json``, YAML otherwise."""
        d = self.to_dict()
        if str(path).lower().endswith(".json"):
            Path(path).write_text(json.dumps(d, indent=2) + "\n")
        else:
            Path(path).write_text(yaml.safe_dump(d, sort_keys=False))


def planar_to_pose3(xi: np.ndarray) -> np.ndarray:
    """4x4 body pose T_NB for the planar pose ``xi = (x, y, phi)`` (m, m, rad) at z = 0."""
    x, y, phi = (float(v) for v in xi)
    c, s = math.cos(phi), math.sin(phi)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = x, y
    return T


def kitti_like_rig() -> StereoRig:
    """KITTI-like rig: 1241x376 px, f = 718.856 px, baseline 0.537 m, camera 1.65 m high."""
    return StereoRig(
        width=1241,
        height=376,
        fx=718.856,
        fy=718.856,
        cx=607.1928,
        cy=185.2157,
        baseline=0.5372,
        mount_xyz=(0.0, 0.0, 1.65),
        pitch=0.0,
        name="kitti_like",
    )


def wvga_rig() -> StereoRig:
    """752x480 px WVGA global-shutter rig: f = 450 px (80 deg FOV), baseline 0.30 m, 1.5 m high."""
    return StereoRig(
        width=752,
        height=480,
        fx=450.0,
        fy=450.0,
        cx=375.5,
        cy=239.5,
        baseline=0.30,
        mount_xyz=(0.0, 0.0, 1.5),
        pitch=0.0,
        name="wvga_752x480",
    )
