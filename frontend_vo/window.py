"""Sliding-window refinement of recent keyframe poses and points (planar bundle adjustment).

Each keyframe contributes its stereo measurements ``[u_L, u_R, v]`` (Eq. 4, isotropic noise at
the residuals' robust scale, Cauchy kernel) of the points it shares with other keyframes in the
window; poses have the three planar parameters of Eq. 3 and points three coordinates in N,
solved jointly by :func:`frontend_vo.bundle.planar_bundle_adjust` (Eq. 5 over several
keyframes). The oldest keyframe in the window is held fixed, which fixes the gauge; everything
older has left the window and is final.

(GTSAM's ``GenericStereoFactor3D`` on ``Pose3`` with a planar prior gives the same optimum but
was about 10x slower here per window and needs the planarity as a soft prior; the dedicated
3-parameter solver keeps the motion exactly planar.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from singlelink.factors.robust import KernelName

from .bundle import planar_bundle_adjust
from .rig import StereoRig

__all__ = ["SlidingWindow", "WindowConfig"]


@dataclass(frozen=True)
class WindowConfig:
    """Window size (keyframes), LM iterations and the robust kernel (width in sigmas of the
    residual norm, sigma being the robust scale of the window's residuals).

    Three keyframes: a feature tracked by chained KLT drifts like a random walk (its error
    against the ground truth grows about as the square root of its age in keyframes), so its
    observations several keyframes apart are not independent measurements of one fixed point,
    which is what the bundle adjustment assumes; a longer window gave a larger heading drift
    (bench/results/vo.md).
    """

    size: int = 3
    iterations: int = 4
    kernel: KernelName = "cauchy"
    kernel_width: float = 1.5
    max_points: int = 400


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
        alive: set[int] = set()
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
        # Initialise new points from the most recent keyframe that saw them.
        for kf in reversed(self._kfs):
            T = self._cam_to_n(kf.pose)
            Xc = self.rig.triangulate(kf.obs[:, 0], kf.obs[:, 1], kf.obs[:, 2])
            Xn = Xc @ T[:3, :3].T + T[:3, 3]
            for i, xn in zip(kf.ids, Xn, strict=True):
                i = int(i)
                if i in shared_set and i not in self.landmarks and np.isfinite(xn).all():
                    self.landmarks[i] = xn
        pids = [i for i in shared if i in self.landmarks]
        col = {i: j for j, i in enumerate(pids)}
        kidx, jidx, obs = [], [], []
        for k, kf in enumerate(self._kfs):
            for i, o in zip(kf.ids, kf.obs, strict=True):
                j = col.get(int(i))
                if j is not None:
                    kidx.append(k)
                    jidx.append(j)
                    obs.append(o)
        poses = np.array([kf.pose for kf in self._kfs])
        points = np.array([self.landmarks[i] for i in pids])
        res = planar_bundle_adjust(
            self.rig, poses, points, np.array(kidx), np.array(jidx), np.array(obs),
            n_fixed=1, iterations=self.config.iterations, width=self.config.kernel_width,
            kernel=self.config.kernel, adapt_sigma=True,
        )  # fmt: skip
        if not np.all(np.isfinite(res.poses)):
            return {kf.kf_id: kf.pose for kf in self._kfs}
        out: dict[int, np.ndarray] = {}
        for kf, p in zip(self._kfs, res.poses, strict=True):
            kf.pose = p.copy()
            out[kf.kf_id] = kf.pose
        for i, x in zip(pids, res.points, strict=True):
            self.landmarks[i] = x
        return out


def _pose3(pose: np.ndarray) -> np.ndarray:
    x, y, phi = (float(v) for v in pose)
    c, s = math.cos(phi), math.sin(phi)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = x, y
    return T
