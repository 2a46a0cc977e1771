"""Planar SE(2) motion from stereo features: 2-point RANSAC, then robust Eq. 5 refinement.

Given 3-D points ``X`` in the left-camera frame C of a reference keyframe and their stereo
observations ``mu = [u_L, u_R, v]`` (px) in the current frame, find the relative body motion
``delta = (x, y, theta)`` (m, m, rad; the current body pose in the reference body frame, i.e.
``gtsam.Pose2`` ``T_ref_cur``) minimising the stereo reprojection error of Eq. 5,
``sum_i rho(||mu_i - pi(X_i, delta)||^2 / sigma^2)`` with a Huber kernel ``rho``.

Hypotheses come from minimal 2-point samples of 3-D/3-D correspondences projected into the
ground plane (the planar motion has 3 degrees of freedom) plus an optional prior (motion model);
each is scored by stereo reprojection error (MSAC). The winner is refined by iteratively
reweighted Gauss-Newton on all points; the covariance is ``s^2 (J^T W J)^-1`` with ``s`` the
robust residual scale, in the (x, y, theta) tangent of gtsam.Pose2 (body frame of ``ref``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from singlelink.factors.robust import Kernel, KernelName

from .bundle import planar_bundle_adjust
from .rig import StereoRig

__all__ = ["PoseEstimate", "project_planar", "estimate_planar_motion", "SolverConfig"]


@dataclass(frozen=True)
class SolverConfig:
    """RANSAC / refinement settings; thresholds in px."""

    ransac_iterations: int = 100
    inlier_threshold: float = 2.0
    gn_iterations: int = 4
    ba_iterations: int = 3
    min_inliers: int = 12
    #: Robust kernel ("cauchy" or "huber") and its width in sigmas of the residual norm, sigma
    #: being the robust scale of the residuals (not the rig's nominal ``pixel_sigma``): KLT errors
    #: are heavy-tailed, 0.1-0.4 px typically with a tail to 2 px (bench/results/vo.md).
    kernel: KernelName = "cauchy"
    kernel_width: float = 1.5


@dataclass
class PoseEstimate:
    """Result of :func:`estimate_planar_motion`.

    ``delta``: (3,) current body pose in the reference body frame (x, y m; theta rad).
    ``cov``: (3, 3) covariance of ``delta`` in the Pose2 tangent (x, y, theta).
    ``inliers``: boolean mask over the input points; ``rms``: inlier RMS reprojection error, px.
    ``full``/``full_cov``: with the 6-DOF solver (:mod:`frontend_vo.motion6`), the motion
    ``(x, y, yaw, z, pitch, roll)`` and its (6, 6) covariance; ``None`` from the planar one.
    """

    delta: np.ndarray
    cov: np.ndarray
    inliers: np.ndarray
    rms: float
    residual_scale: float
    full: np.ndarray | None = None
    full_cov: np.ndarray | None = None

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def seen_in_reference(
    inliers: np.ndarray, obs_ref: np.ndarray | None, min_inliers: int
) -> np.ndarray | None:
    """Indices of the inliers that have a reference observation (``obs_ref`` rows without NaN:
    points not seen there, e.g. tracks that began after it, have none), for the two-view
    refinement; None without ``obs_ref`` or when fewer than ``min_inliers`` remain."""
    if obs_ref is None:
        return None
    sel = np.flatnonzero(inliers & np.isfinite(obs_ref).all(axis=1))
    return sel if len(sel) >= min_inliers else None


def body_from_camera(rig: StereoRig, X_c: np.ndarray) -> np.ndarray:
    """Points (n, 3) in the left-camera frame C -> the body frame B (m)."""
    T = rig.T_BC
    return X_c @ T[:3, :3].T + T[:3, 3]


def project_planar(rig: StereoRig, X_ref_c: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """pi(X, delta) of Eq. 5: points in the reference camera frame -> (n, 3) ``[u_L, u_R, v]``."""
    Xb = body_from_camera(rig, X_ref_c)
    return _project_body(rig, Xb, delta)


def _project_body(rig: StereoRig, Xb: np.ndarray, delta: np.ndarray) -> np.ndarray:
    x, y, th = delta
    c, s = math.cos(th), math.sin(th)
    dx, dy = Xb[:, 0] - x, Xb[:, 1] - y
    Yb = np.stack([c * dx + s * dy, -s * dx + c * dy, Xb[:, 2]], axis=1)
    Xc = (Yb - np.asarray(rig.mount_xyz)) @ rig.R_CB.T
    return rig.project(Xc)


def _project_many(rig: StereoRig, Xb: np.ndarray, hyps: np.ndarray) -> np.ndarray:
    """(h, n, 3) projections for (h, 3) hypotheses."""
    c = np.cos(hyps[:, 2])[:, None]
    s = np.sin(hyps[:, 2])[:, None]
    dx = Xb[None, :, 0] - hyps[:, 0:1]
    dy = Xb[None, :, 1] - hyps[:, 1:2]
    yb = np.stack(
        [c * dx + s * dy, -s * dx + c * dy, np.broadcast_to(Xb[None, :, 2], dx.shape)], -1
    )
    Xc = (yb - np.asarray(rig.mount_xyz)) @ rig.R_CB.T
    z = Xc[..., 2]
    zs = np.where(z > 1e-3, z, np.nan)
    u_l = rig.fx * Xc[..., 0] / zs + rig.cx
    u_r = rig.fx * (Xc[..., 0] - rig.baseline) / zs + rig.cx
    v = rig.fy * Xc[..., 1] / zs + rig.cy
    return np.stack([u_l, u_r, v], axis=-1)


def estimate_planar_motion(
    rig: StereoRig,
    X_ref_c: np.ndarray,
    obs: np.ndarray,
    prior: np.ndarray | None = None,
    obs_ref: np.ndarray | None = None,
    config: SolverConfig | None = None,
    rng: np.random.Generator | None = None,
) -> PoseEstimate | None:
    """Estimate the planar motion (Eq. 5); ``None`` if fewer than ``min_inliers`` support it.

    ``X_ref_c``: (n, 3) points in the reference left-camera frame (m). ``obs``: (n, 3)
    ``[u_L, u_R, v]`` in the current frame (px). ``prior``: optional (3,) motion guess.
    ``obs_ref``: optional (n, 3) observations of the points in the reference frame (NaN rows:
    points not seen there, e.g. tracks that began after it); if given,
    the final estimate is the two-view maximum-likelihood motion (points re-estimated from both
    frames, :func:`frontend_vo.bundle.planar_bundle_adjust`), which removes the bias of Eq. 5
    with fixed noisy points, and the covariance has the points marginalised.
    """
    cfg = config or SolverConfig()
    rng = rng or np.random.default_rng(0)
    X_ref_c = np.asarray(X_ref_c, float)
    obs = np.asarray(obs, float)
    n = len(obs)
    if n < max(cfg.min_inliers, 2):
        return None
    Xb = body_from_camera(rig, X_ref_c)
    # Current-frame triangulation for the 2-point hypotheses (3-D/3-D in the ground plane).
    disp = obs[:, 0] - obs[:, 1]
    good = disp > 0.1
    Yc = rig.triangulate(obs[:, 0], obs[:, 1], obs[:, 2])
    Yb = body_from_camera(rig, np.where(good[:, None], Yc, np.nan))
    hyps = [np.zeros(3)] if prior is None else [np.asarray(prior, float), np.zeros(3)]
    cand = np.nonzero(good)[0]
    if len(cand) >= 2:
        m = cfg.ransac_iterations
        i = rng.choice(cand, m)
        j = rng.choice(cand, m)
        keep = i != j
        i, j = i[keep], j[keep]
        ax = np.arctan2(Xb[j, 1] - Xb[i, 1], Xb[j, 0] - Xb[i, 0])
        ay = np.arctan2(Yb[j, 1] - Yb[i, 1], Yb[j, 0] - Yb[i, 0])
        th = ax - ay
        c, s = np.cos(th), np.sin(th)
        # X = R(th) Y + t for both points; average the two translation estimates.
        tx = 0.5 * (Xb[i, 0] + Xb[j, 0] - c * (Yb[i, 0] + Yb[j, 0]) + s * (Yb[i, 1] + Yb[j, 1]))
        ty = 0.5 * (Xb[i, 1] + Xb[j, 1] - s * (Yb[i, 0] + Yb[j, 0]) - c * (Yb[i, 1] + Yb[j, 1]))
        h = np.stack([tx, ty, np.arctan2(np.sin(th), np.cos(th))], axis=1)
        h = h[np.isfinite(h).all(axis=1)]
        hyps.extend(list(h))
    best = msac_best(
        lambda chunk: _project_many(rig, Xb, chunk), np.array(hyps), obs, cfg.inlier_threshold**2
    )
    delta, cov, w_in, scale = _refine(rig, Xb, obs, best, cfg)
    if delta is None:
        return None
    r = _residuals(rig, Xb, obs, delta)
    e = np.sqrt(np.sum(r.reshape(-1, 3) ** 2, axis=1))
    inl = np.isfinite(e) & (e < max(cfg.inlier_threshold, 3.0 * scale * math.sqrt(3.0)))
    if inl.sum() < cfg.min_inliers:
        return None
    sel = seen_in_reference(inl, obs_ref, cfg.min_inliers)
    if obs_ref is not None and sel is not None:
        m = len(sel)
        kidx = np.repeat([0, 1], m)
        jidx = np.tile(np.arange(m), 2)
        o2 = np.vstack([np.asarray(obs_ref, float)[sel], obs[sel]])
        ba = planar_bundle_adjust(
            rig, np.array([np.zeros(3), delta]), Xb[sel], kidx, jidx, o2, n_fixed=1,
            iterations=cfg.ba_iterations, width=cfg.kernel_width, kernel=cfg.kernel,
            adapt_sigma=True,
        )  # fmt: skip
        if np.all(np.isfinite(ba.poses[1])) and np.all(np.isfinite(ba.pose_cov)):
            delta, cov, scale = ba.poses[1].copy(), ba.pose_cov, ba.scale
            e_ref, e_cur = ba.errors[:m], ba.errors[m:]
            bad = (e_ref > 3.0 * cfg.inlier_threshold) | (e_cur > 3.0 * cfg.inlier_threshold)
            inl[sel[bad]] = False
            e[sel] = e_cur
    rms = float(np.sqrt(np.mean(e[inl] ** 2) / 3.0))
    return PoseEstimate(delta=delta, cov=cov, inliers=inl, rms=rms, residual_scale=scale)


def msac_best(
    project: Callable[[np.ndarray], np.ndarray], hyps: np.ndarray, obs: np.ndarray, thr2: float
) -> np.ndarray:
    """The hypothesis (row of ``hyps``) of least MSAC cost: the sum over points of the squared
    stereo reprojection error capped at ``thr2`` px^2; ``project(chunk)`` gives the (h, n, 3)
    projections of a chunk of hypotheses (scored 64 at a time to bound memory)."""
    best, best_cost = hyps[0], np.inf
    for chunk in np.array_split(hyps, max(1, len(hyps) // 64)):
        e2 = np.sum((project(chunk) - obs[None]) ** 2, axis=-1)
        cost = np.minimum(np.where(np.isfinite(e2), e2, thr2), thr2).sum(axis=1)
        k = int(np.argmin(cost))
        if cost[k] < best_cost:
            best, best_cost = chunk[k].copy(), float(cost[k])
    return best


def _residuals(rig: StereoRig, Xb: np.ndarray, obs: np.ndarray, delta: np.ndarray) -> np.ndarray:
    return (_project_body(rig, Xb, delta) - obs).ravel()


def _refine(rig: StereoRig, Xb: np.ndarray, obs: np.ndarray, x0: np.ndarray, cfg: SolverConfig):
    """IRLS Gauss-Newton with a Huber kernel on the per-point reprojection error."""
    x = x0.astype(float).copy()
    eps = np.array([1e-4, 1e-4, 1e-5])
    mask = np.ones(len(obs), bool)
    r = _residuals(rig, Xb, obs, x).reshape(-1, 3)
    # Start from the RANSAC consensus set, then let the robust kernel arbitrate.
    e0 = np.sqrt(np.sum(r**2, axis=1))
    mask = np.isfinite(e0) & (e0 < 3.0 * cfg.inlier_threshold)
    if mask.sum() < cfg.min_inliers:
        return None, None, None, 0.0
    Xs, os_ = Xb[mask], obs[mask]
    J = np.empty((3 * len(os_), 3))
    W = np.ones(3 * len(os_))
    scale = 0.5
    for _ in range(cfg.gn_iterations):
        r = _residuals(rig, Xs, os_, x)
        if not np.all(np.isfinite(r)):
            return None, None, None, 0.0
        for k in range(3):
            dx = np.zeros(3)
            dx[k] = eps[k]
            J[:, k] = (_residuals(rig, Xs, os_, x + dx) - _residuals(rig, Xs, os_, x - dx)) / (
                2 * eps[k]
            )
        e = np.sqrt(np.sum(r.reshape(-1, 3) ** 2, axis=1))
        scale = max(1.4826 * float(np.median(e)) / math.sqrt(3.0), 0.05)
        w = Kernel(cfg.kernel, cfg.kernel_width * math.sqrt(3.0)).weight(e / max(scale, 0.3))
        W = np.repeat(w, 3)
        A = J.T @ (J * W[:, None])
        b = J.T @ (W * r)
        try:
            step = -np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            return None, None, None, 0.0
        x = x + step
        if np.abs(step[:2]).max() < 1e-7 and abs(step[2]) < 1e-9:
            break
    A = J.T @ (J * W[:, None])
    try:
        cov = np.linalg.inv(A) * scale**2
    except np.linalg.LinAlgError:
        return None, None, None, 0.0
    x[2] = math.atan2(math.sin(x[2]), math.cos(x[2]))
    return x, cov, W, scale
