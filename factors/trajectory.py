"""Trajectory error metrics against ground truth: absolute trajectory error (ATE), with or
without a fitted SE(2) alignment, and KITTI-style relative drift (RPE over path segments).

All poses are planar ``(x, y, phi)`` rows, metres and radians; trajectories are (K, 3) (or
(K, 2) positions for :func:`ate`) with matching times. One implementation for the library, the
VO front end, the service's demo and the benchmarks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from singlelink.factors import se2

__all__ = [
    "DriftMetrics",
    "align_se2",
    "ate",
    "ate_statistics",
    "drift_metrics",
    "match_times",
    "path_length",
]

# Estimate and truth poses further apart in time than this (s) are not matched.
ATE_MAX_DT = 0.01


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
    return float(np.sqrt(np.mean(_position_errors(est, gt) ** 2)))


def _position_errors(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(K,) distances ``||p_est - p_gt||``, metres, of matched rows."""
    return np.hypot(est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1])


def match_times(
    times: ArrayLike, truth_times: ArrayLike, max_dt: float = ATE_MAX_DT
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(estimate rows, truth rows)``: each estimate time (s) matched to the nearest
    truth time within ``max_dt`` seconds (evo's ``associate_trajectories``); unmatched estimate
    rows are left out."""
    t = np.asarray(times, dtype=float)
    rt = np.asarray(truth_times, dtype=float)
    if len(rt) == 0 or len(t) == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    order = np.argsort(rt, kind="stable")
    rs = rt[order]
    hi = np.clip(np.searchsorted(rs, t), 0, len(rs) - 1)
    lo = np.clip(hi - 1, 0, len(rs) - 1)
    near = np.where(np.abs(rs[lo] - t) <= np.abs(rs[hi] - t), lo, hi)
    ok = np.abs(rs[near] - t) <= max_dt
    return np.flatnonzero(ok), order[near[ok]]


def ate_statistics(
    times: ArrayLike,
    poses: ArrayLike,
    truth_times: ArrayLike | None,
    truth_poses: ArrayLike,
    max_dt: float = ATE_MAX_DT,
) -> dict[str, Any]:
    """Absolute trajectory error statistics without alignment (evo's APE, translation part, no
    ``--align``) over the matched poses: the same per-pose errors as :func:`ate`.

    Args:
        times: (K,) estimate times, seconds.
        poses: (K, 2|3) estimated positions/poses in the truth's frame (W), metres.
        truth_times: (M,) truth times (s), matched by :func:`match_times`; ``None`` (KITTI
            files hold no times) matches pose by pose, and then ``M`` must equal ``K``.
        truth_poses: (M, 2|3) the reference.
        max_dt: seconds.

    Returns:
        ``{"n": matched poses, "rmse", "mean", "median", "std", "min", "max", "sse"}``, metres
        (m^2 for ``sse``; the statistics are ``None`` when nothing matched).

    Raises:
        ValueError: a truth without times of another length than the estimate.
    """
    p = np.asarray(poses, dtype=float)
    ref = np.asarray(truth_poses, dtype=float)
    if truth_times is None:
        if len(ref) != len(p):
            raise ValueError(f"truth has {len(ref)} poses (no times) for {len(p)} estimated")
        est_i = ref_i = np.arange(len(p))
    else:
        est_i, ref_i = match_times(times, truth_times, max_dt)
    e = _position_errors(p[est_i], ref[ref_i]) if len(est_i) else np.zeros(0)
    e = e[np.isfinite(e)]
    names = ("rmse", "mean", "median", "std", "min", "max", "sse")
    if not len(e):
        return {"n": 0, **dict.fromkeys(names)}
    values = (
        np.sqrt(np.mean(e**2)),
        e.mean(),
        np.median(e),
        e.std(),
        e.min(),
        e.max(),
        (e**2).sum(),
    )
    return {"n": int(len(e)), **{k: float(v) for k, v in zip(names, values, strict=True)}}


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
