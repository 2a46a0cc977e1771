"""Trajectory error metrics against ground truth: absolute trajectory error (ATE), with or
without a fitted SE(2) alignment, and KITTI-style relative drift (RPE over path segments).

All poses are planar ``(x, y, phi)`` rows, metres and radians; trajectories are (K, 3) (or
(K, 2) positions for :func:`ate`) with matching times. One implementation for the library, the
VO front end, the service's demo and the benchmarks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from singlelink.factors import se2

__all__ = ["DriftMetrics", "align_se2", "ate", "drift_metrics", "path_length"]


def path_length(xy: np.ndarray) -> float:
    """Length (m) of the polyline through (K, 2) positions."""
    return float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))


def align_se2(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Rigid 2-D (rotation + translation, no scale) least-squares alignment of est onto gt
    (Umeyama without scale), (K, 3) or (K, 2) rows."""
    est = np.asarray(est, dtype=float)
    a, b = est[:, :2], np.asarray(gt, dtype=float)[:, :2]
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    H = (a - ma).T @ (b - mb)
    U, _, Vt = np.linalg.svd(H)
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0:
        Vt[-1] *= -1
        R = Vt.T @ U.T
    t = mb - R @ ma
    out = est.copy()
    out[:, :2] = a @ R.T + t
    if est.shape[1] > 2:
        out[:, 2] = se2.wrap_angle(est[:, 2] + math.atan2(R[1, 0], R[0, 0]))
    return out


def ate(estimate: ArrayLike, truth: ArrayLike, align: bool = False) -> float:
    """Absolute trajectory error ``sqrt(mean ||p_est - p_gt||^2)``, metres, of (K, 2) or (K, 3)
    rows at the same times.

    ``align=False`` (the default for world trajectories): no rotation or translation is fitted,
    because the world frame is known (the stations' coordinates define it), and a fitted
    alignment would hide exactly the errors the single-link method must resolve. ``align=True``
    fits a rigid SE(2) alignment first (:func:`align_se2`), for trajectories in their own frame
    (VO in N).
    """
    est = np.asarray(estimate, dtype=float)
    gt = np.asarray(truth, dtype=float)
    if est.shape[0] != gt.shape[0]:
        raise ValueError(f"estimate has {est.shape[0]} rows, truth {gt.shape[0]}")
    if align:
        est = align_se2(est, gt)
    e = est[:, :2] - gt[:, :2]
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


@dataclass
class DriftMetrics:
    """Errors of one trajectory.

    ``t_rel``: mean translational error over segments of ``segment_lengths`` (percent of the
    segment length, KITTI-style); ``r_rel``: mean heading error over the same segments (deg per
    100 m); ``end_pct``: final position error over total distance (%); ``end_heading``: final
    heading error (deg); ``ate``: RMSE of positions after a rigid SE(2) alignment (m).
    """

    length: float
    t_rel: float
    r_rel: float
    end_pct: float
    end_heading: float
    ate: float


def drift_metrics(
    est: np.ndarray, gt: np.ndarray, segment_lengths: tuple[float, ...] = (100.0, 200.0, 300.0)
) -> DriftMetrics:
    """Drift of ``est`` against ``gt`` (both (K, 3), same times, both starting at the same pose)."""
    est = np.asarray(est, float)
    gt = np.asarray(gt, float)
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :2], axis=0), axis=1))])
    t_err, r_err = [], []
    for L in segment_lengths:
        if dist[-1] < L:
            continue
        step = max(1, len(gt) // 50)
        for i in range(0, len(gt), step):
            j = int(np.searchsorted(dist, dist[i] + L))
            if j >= len(gt):
                break
            dg = se2.between(gt[i], gt[j])
            de = se2.between(est[i], est[j])
            e = se2.between(dg, de)
            seg = dist[j] - dist[i]
            t_err.append(math.hypot(e[0], e[1]) / seg)
            r_err.append(abs(e[2]) / seg)
    end = se2.between(gt[-1], se2.compose(gt[0], se2.between(est[0], est[-1])))
    return DriftMetrics(
        length=float(dist[-1]),
        t_rel=100.0 * float(np.mean(t_err)) if t_err else float("nan"),
        r_rel=math.degrees(float(np.mean(r_err))) * 100.0 if r_err else float("nan"),
        end_pct=100.0 * math.hypot(end[0], end[1]) / max(dist[-1], 1e-9),
        end_heading=math.degrees(abs(end[2])),
        ate=ate(est, gt, align=True),
    )
