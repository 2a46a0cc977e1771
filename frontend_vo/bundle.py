"""Planar stereo bundle adjustment (Eq. 5 jointly over poses and points), Schur-complement LM.

Variables: body poses ``p_k = (x, y, phi)`` in N (the first ``n_fixed`` are held fixed, which
fixes the gauge) and points ``X_j`` in N (m). Each observation ``(k, j, mu)`` with
``mu = [u_L, u_R, v]`` (px) contributes the stereo reprojection residual of Eq. 1-2,
``pi_k(X_j) - mu``, weighted by ``1 / sigma^2`` and a robust kernel (Huber or Cauchy) on its
norm; ``sigma`` is the rig's ``pixel_sigma`` or the robust scale of the residuals themselves.

Treating the points as unknowns removes the bias that Eq. 5 has when the points triangulated at
time k are held fixed (noise in the "regressors" shrinks and skews the estimated motion). With
two poses (reference fixed, current free) this is the two-view maximum-likelihood motion; with
the recent keyframes it is the sliding-window refinement. Poses have 3 parameters, so the
reduced camera system is tiny and the cost is dominated by the vectorised per-observation
Jacobians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from singlelink.factors.robust import Kernel, KernelName

from .rig import StereoRig

__all__ = [
    "BundleResult",
    "planar_bundle_adjust",
    "stereo_residuals",
]


@dataclass
class BundleResult:
    """Refined ``poses`` (K, 3), ``points`` (M, 3) in N, final per-observation residual norms
    ``errors`` (n,) px, the robust residual scale (px) and the marginal covariance (3F, 3F) of
    the free poses (in their (x, y, phi) tangent, N frame increments)."""

    poses: np.ndarray
    points: np.ndarray
    errors: np.ndarray
    scale: float
    pose_cov: np.ndarray
    iterations: int


def _project_and_jacobians(
    rig: StereoRig, poses: np.ndarray, points: np.ndarray, kidx: np.ndarray, jidx: np.ndarray
):
    """Predicted [u_L, u_R, v] (n, 3), d/dpose (n, 3, 3), d/dpoint (n, 3, 3)."""
    p = poses[kidx]
    X = points[jidx]
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    dx, dy = X[:, 0] - p[:, 0], X[:, 1] - p[:, 1]
    Y = np.stack([c * dx + s * dy, -s * dx + c * dy, X[:, 2]], axis=1)
    R = rig.R_CB
    Xc = (Y - np.asarray(rig.mount_xyz)) @ R.T
    z = Xc[:, 2]
    zi = 1.0 / np.where(np.abs(z) > 1e-6, z, 1e-6)
    fx, fy, b = rig.fx, rig.fy, rig.baseline
    u_l = fx * Xc[:, 0] * zi + rig.cx
    u_r = fx * (Xc[:, 0] - b) * zi + rig.cx
    v = fy * Xc[:, 1] * zi + rig.cy
    pred = np.stack([u_l, u_r, v], axis=1)
    n = len(kidx)
    Jp = np.zeros((n, 3, 3))  # d(u)/d(Xc)
    Jp[:, 0, 0] = fx * zi
    Jp[:, 0, 2] = -fx * Xc[:, 0] * zi * zi
    Jp[:, 1, 0] = fx * zi
    Jp[:, 1, 2] = -fx * (Xc[:, 0] - b) * zi * zi
    Jp[:, 2, 1] = fy * zi
    Jp[:, 2, 2] = -fy * Xc[:, 1] * zi * zi
    JR = Jp @ R  # d(u)/d(Y)
    # dY/dX = Rz(phi)^T ; dY/d(x, y) = -Rz^T[:, :2] ; dY/dphi = [c dy - s dx, -c dx - s dy, 0]
    RzT = np.zeros((n, 3, 3))
    RzT[:, 0, 0], RzT[:, 0, 1] = c, s
    RzT[:, 1, 0], RzT[:, 1, 1] = -s, c
    RzT[:, 2, 2] = 1.0
    J_pt = JR @ RzT
    dY_dphi = np.stack([-s * dx + c * dy, -c * dx - s * dy, np.zeros(n)], axis=1)
    J_pose = np.empty((n, 3, 3))
    J_pose[:, :, 0:2] = -J_pt[:, :, 0:2]
    J_pose[:, :, 2] = np.einsum("nab,nb->na", JR, dY_dphi)
    return pred, J_pose, J_pt, z


def stereo_residuals(
    rig: StereoRig, poses: np.ndarray, points: np.ndarray, kidx, jidx, obs
) -> np.ndarray:
    """(n, 3) residuals ``pi(X) - mu`` in px for observations (kidx, jidx, obs)."""
    pred, _, _, _ = _project_and_jacobians(rig, poses, points, kidx, jidx)
    return pred - obs


def planar_bundle_adjust(
    rig: StereoRig,
    poses: np.ndarray,
    points: np.ndarray,
    kidx: np.ndarray,
    jidx: np.ndarray,
    obs: np.ndarray,
    n_fixed: int = 1,
    iterations: int = 8,
    width: float = 1.345,
    pixel_sigma: float | None = None,
    kernel: KernelName = "huber",
    adapt_sigma: bool = False,
) -> BundleResult:
    """Levenberg-Marquardt over free poses and all points (see module docstring).

    ``poses`` (K, 3); ``points`` (M, 3); observation arrays of length n. Points must be seen by
    at least one observation. ``kernel`` is ``"huber"`` or ``"cauchy"`` with ``width`` in
    sigmas of the residual norm. The residuals are weighted by ``1 / pixel_sigma`` (px,
    default the rig's); with ``adapt_sigma`` that sigma is instead the robust scale of the
    initial residuals (median norm / 1.5382, at least 0.05 px), so the kernel acts at the
    residual level the data actually has rather than at a nominal one. Returns a
    :class:`BundleResult`.
    """
    poses = np.array(poses, float)
    points = np.array(points, float)
    kidx = np.asarray(kidx, np.int64)
    jidx = np.asarray(jidx, np.int64)
    obs = np.asarray(obs, float)
    K, M = len(poses), len(points)
    F = K - n_fixed
    sigma = float(pixel_sigma if pixel_sigma is not None else rig.pixel_sigma)
    if adapt_sigma and len(obs):
        r0 = stereo_residuals(rig, poses, points, kidx, jidx, obs)
        e0 = np.sqrt(np.sum(r0 * r0, axis=1))
        e0 = e0[np.isfinite(e0)]
        if len(e0):
            sigma = max(float(np.median(e0)) / 1.5382, 0.05)
    lam = 1e-3
    free_obs = kidx >= n_fixed

    def cost_of(ps, xs):
        r = stereo_residuals(rig, ps, xs, kidx, jidx, obs)
        e = np.sqrt(np.sum(r * r, axis=1)) / sigma
        ok = np.isfinite(e)
        e = np.where(ok, e, 1e3)
        return float(Kernel(kernel, width).loss(e).sum()), e

    cost, e = cost_of(poses, points)
    S = np.zeros((3 * F, 3 * F))
    it = 0
    for it in range(1, iterations + 1):  # noqa: B007
        pred, Jpose, Jpt, _ = _project_and_jacobians(rig, poses, points, kidx, jidx)
        r = (pred - obs) / sigma
        en = np.sqrt(np.sum(r * r, axis=1))
        w = Kernel(kernel, width).weight(en)
        r = np.where(np.isfinite(r), r, 0.0)
        Jpose = Jpose / sigma
        Jpt = Jpt / sigma
        wJpt = Jpt * w[:, None, None]
        # Point blocks.
        Hll = np.zeros((M, 3, 3))
        np.add.at(Hll, jidx, np.einsum("nai,naj->nij", wJpt, Jpt))
        gl = np.zeros((M, 3))
        np.add.at(gl, jidx, np.einsum("nai,na->ni", wJpt, r))
        # Pose blocks (free poses only) and cross terms.
        fo = free_obs
        kf = kidx[fo] - n_fixed
        wJp = Jpose[fo] * w[fo, None, None]
        Hpp = np.zeros((F, 3, 3))
        np.add.at(Hpp, kf, np.einsum("nai,naj->nij", wJp, Jpose[fo]))
        gp = np.zeros((F, 3))
        np.add.at(gp, kf, np.einsum("nai,na->ni", wJp, r[fo]))
        Wc = np.einsum("nai,naj->nij", wJp, Jpt[fo])  # (n_f, 3 pose, 3 point)
        for _inner in range(5):
            diag = np.einsum("mii->mi", Hll)
            Hll_d = Hll + (lam * diag + 1e-9)[:, :, None] * np.eye(3)
            Hll_inv = np.linalg.inv(Hll_d)
            # Reduced camera system S dp = -(gp - sum W Hll^-1 gl)
            B = np.zeros((M, F, 3, 3))
            B[jidx[fo], kf] = Wc  # each (point, pose) pair observed once per keyframe
            BH = np.einsum("mkab,mbc->mkac", B, Hll_inv)
            S = _block_diag(Hpp) - np.einsum("mkac,mldc->kald", BH, B).reshape(3 * F, 3 * F)
            rhs = gp.reshape(-1) - np.einsum("mkac,mc->ka", BH, gl).reshape(-1)
            Sd = S + lam * np.diag(np.diag(S) + 1e-9)
            try:
                dp = -np.linalg.solve(Sd, rhs).reshape(F, 3) if F else np.zeros((0, 3))
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            dX = -np.einsum("mij,mj->mi", Hll_inv, gl + np.einsum("mkba,kb->ma", B, dp))
            new_poses = poses.copy()
            new_poses[n_fixed:] += dp
            new_points = points + dX
            new_cost, new_e = cost_of(new_poses, new_points)
            if new_cost < cost:
                poses, points, cost, e = new_poses, new_points, new_cost, new_e
                lam = max(lam / 5, 1e-7)
                break
            lam *= 10
        else:
            break
        if F and np.abs(dp).max() < 1e-7:
            break
    poses[:, 2] = np.arctan2(np.sin(poses[:, 2]), np.cos(poses[:, 2]))
    S = _reduced_system(rig, poses, points, kidx, jidx, obs, n_fixed, sigma, width, kernel)
    err_px = e * sigma
    good = err_px < 3 * width * sigma
    # Robust per-component sigma: the norm of a 3-D N(0, s^2 I) residual has median 1.5382 s;
    # then correct for the degrees of freedom the points and poses absorb (3 per point).
    n_res, n_par = 3 * int(good.sum()), 3 * (M + F)
    scale = float(np.median(err_px[good])) / 1.5382 if good.any() else sigma
    scale *= math.sqrt(n_res / max(n_res - n_par, 1)) if n_res > n_par else 1.0
    try:
        cov = np.linalg.inv(S) * (max(scale, 0.05) / sigma) ** 2 if F else np.zeros((0, 0))
    except np.linalg.LinAlgError:
        cov = np.full((3 * F, 3 * F), np.nan)
    return BundleResult(poses, points, err_px, scale, cov, it)


def _reduced_system(
    rig, poses, points, kidx, jidx, obs, n_fixed, sigma, width, kernel="huber"
) -> np.ndarray:
    """Undamped Schur complement (information of the free poses, points marginalised)."""
    K, M = len(poses), len(points)
    F = K - n_fixed
    if F == 0:
        return np.zeros((0, 0))
    pred, Jpose, Jpt, _ = _project_and_jacobians(rig, poses, points, kidx, jidx)
    r = (pred - obs) / sigma
    en = np.sqrt(np.sum(r * r, axis=1))
    w = Kernel(kernel, width).weight(en)
    Jpose, Jpt = Jpose / sigma, Jpt / sigma
    wJpt = Jpt * w[:, None, None]
    Hll = np.zeros((M, 3, 3))
    np.add.at(Hll, jidx, np.einsum("nai,naj->nij", wJpt, Jpt))
    fo = kidx >= n_fixed
    kf = kidx[fo] - n_fixed
    wJp = Jpose[fo] * w[fo, None, None]
    Hpp = np.zeros((F, 3, 3))
    np.add.at(Hpp, kf, np.einsum("nai,naj->nij", wJp, Jpose[fo]))
    B = np.zeros((M, F, 3, 3))
    B[jidx[fo], kf] = np.einsum("nai,naj->nij", wJp, Jpt[fo])
    Hll_inv = np.linalg.inv(Hll + 1e-9 * np.eye(3))
    BH = np.einsum("mkab,mbc->mkac", B, Hll_inv)
    return _block_diag(Hpp) - np.einsum("mkac,mldc->kald", BH, B).reshape(3 * F, 3 * F)


def _block_diag(blocks: np.ndarray) -> np.ndarray:
    F = len(blocks)
    out = np.zeros((3 * F, 3 * F))
    for k in range(F):
        out[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] = blocks[k]
    return out
