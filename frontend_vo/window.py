"""Sliding-window refinement of recent keyframe poses and points with GTSAM stereo factors.

Each keyframe contributes ``gtsam.GenericStereoFactor3D`` measurements ``[u_L, u_R, v]`` (Eq. 4,
isotropic ``pixel_sigma``, Huber kernel) of the points it shares with other keyframes in the
window. Keyframe variables are body poses (``gtsam.Pose3`` with the camera mounting as
``body_P_sensor``) held to the ground plane by a prior that is tight on height, roll and pitch
and free in x, y and yaw, so the window solves the planar problem of Eq. 5 jointly over poses
and points (a small bundle adjustment). The oldest keyframe in the window is held fixed, which
fixes the gauge; everything older has left the window and is final.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np

from .rig import StereoRig

__all__ = ["SlidingWindow", "WindowConfig"]

X = gtsam.symbol_shorthand.X
L = gtsam.symbol_shorthand.L


@dataclass(frozen=True)
class WindowConfig:
    """Window size (keyframes), LM iterations and the robust kernel width (in sigmas)."""

    size: int = 6
    iterations: int = 6
    huber: float = 1.345
    max_points: int = 600


@dataclass
class _Kf:
    kf_id: int
    pose: np.ndarray
    ids: np.ndarray
    obs: np.ndarray


@dataclass
class SlidingWindow:
    """Keeps the last ``config.size`` keyframes of one session and refines them on demand."""

    rig: StereoRig
    config: WindowConfig = field(default_factory=WindowConfig)

    def __post_init__(self) -> None:
        r = self.rig
        self._K = gtsam.Cal3_S2Stereo(r.fx, r.fy, 0.0, r.cx, r.cy, r.baseline)
        self._body_P_cam = gtsam.Pose3(self.rig.T_BC)
        base = gtsam.noiseModel.Isotropic.Sigma(3, r.pixel_sigma)
        self._noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(self.config.huber), base
        )
        self._planar = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-4, 1e-4, 1e3, 1e3, 1e3, 1e-4]))
        self._fixed = gtsam.noiseModel.Constrained.All(6)
        self._kfs: list[_Kf] = []
        self.landmarks: dict[int, np.ndarray] = {}

    def reset(self) -> None:
        """Forget everything (a new session)."""
        self._kfs.clear()
        self.landmarks.clear()

    def add(self, kf_id: int, pose: np.ndarray, ids: np.ndarray, obs: np.ndarray) -> None:
        """Add a keyframe: body pose (x, y, phi) in N, track ids (m,), observations (m, 3) px."""
        self._kfs.append(_Kf(kf_id, np.asarray(pose, float).copy(), np.asarray(ids), obs.copy()))
        if len(self._kfs) > self.config.size:
            self._kfs.pop(0)
        alive = set()
        for kf in self._kfs:
            alive.update(int(i) for i in kf.ids)
        self.landmarks = {k: v for k, v in self.landmarks.items() if k in alive}

    def _cam_to_n(self, pose: np.ndarray) -> np.ndarray:
        return _pose3(pose) @ self.rig.T_BC

    def optimise(self) -> dict[int, np.ndarray]:
        """Run LM over the window; returns refined body poses {kf_id: (x, y, phi)}.

        Refined points are left in :attr:`landmarks` (N frame, metres).
        """
        if len(self._kfs) < 2:
            return {kf.kf_id: kf.pose for kf in self._kfs}
        count: dict[int, int] = {}
        for kf in self._kfs:
            for i in kf.ids:
                count[int(i)] = count.get(int(i), 0) + 1
        shared = [i for i, c in count.items() if c >= 2]
        if len(shared) < 10:
            return {kf.kf_id: kf.pose for kf in self._kfs}
        if len(shared) > self.config.max_points:
            shared = sorted(shared, key=lambda i: -count[i])[: self.config.max_points]
        shared_set = set(shared)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for n, kf in enumerate(self._kfs):
            p = gtsam.Pose3(_pose3(kf.pose))
            values.insert(X(kf.kf_id), p)
            noise = self._fixed if n == 0 else self._planar
            graph.add(gtsam.PriorFactorPose3(X(kf.kf_id), p, noise))
        # Initialise new points from the most recent keyframe that saw them.
        for kf in reversed(self._kfs):
            T = self._cam_to_n(kf.pose)
            Xc = self.rig.triangulate(kf.obs[:, 0], kf.obs[:, 1], kf.obs[:, 2])
            Xn = Xc @ T[:3, :3].T + T[:3, 3]
            for i, xn in zip(kf.ids, Xn, strict=True):
                i = int(i)
                if i in shared_set and i not in self.landmarks and np.isfinite(xn).all():
                    self.landmarks[i] = xn
        for i in shared:
            if i in self.landmarks:
                values.insert(L(i), gtsam.Point3(self.landmarks[i]))
        for kf in self._kfs:
            for i, o in zip(kf.ids, kf.obs, strict=True):
                i = int(i)
                if i in shared_set and i in self.landmarks:
                    graph.add(
                        gtsam.GenericStereoFactor3D(
                            gtsam.StereoPoint2(o[0], o[1], o[2]), self._noise, X(kf.kf_id),
                            L(i), self._K, self._body_P_cam,
                        )
                    )  # fmt: skip
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.config.iterations)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        except RuntimeError:
            return {kf.kf_id: kf.pose for kf in self._kfs}
        out: dict[int, np.ndarray] = {}
        for kf in self._kfs:
            p = result.atPose3(X(kf.kf_id))
            t = p.translation()
            kf.pose = np.array([t[0], t[1], p.rotation().yaw()])
            out[kf.kf_id] = kf.pose
        for i in shared:
            if i in self.landmarks:
                self.landmarks[i] = np.asarray(result.atPoint3(L(i)), float)
        return out


def _pose3(pose: np.ndarray) -> np.ndarray:
    x, y, phi = (float(v) for v in pose)
    c, s = math.cos(phi), math.sin(phi)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = x, y
    return T
