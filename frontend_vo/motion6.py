"""Full 6-DOF stereo motion, projected onto the ground plane for the planar fusion.

A real car pitches and rolls from frame to frame (tenths of a degree RMS, up to a degree: several
pixels of image shift at KITTI's focal length), which a level 3-DOF model reads as outliers. This
solver estimates the current body pose in the reference body frame with all six degrees of
freedom, parametrised as ``q = (x, y, yaw, z, pitch, roll)`` (m, m, rad, m, rad, rad) with
``R = Rz(yaw) Ry(pitch) Rx(roll)`` and translation ``(x, y, z)``. The planar motion the fusion
takes is ``(x, y, yaw)``, the first three, and its covariance the 3x3 block of the 6x6 one:
height, pitch and roll are estimated as nuisance and marginalised, never assumed zero.

Hypotheses come from minimal 3-point samples of 3-D/3-D correspondences (the reference keyframe's
points against the current frame's stereo triangulation, Kabsch/Umeyama without scale) plus the
motion prior; each is scored by stereo reprojection error (MSAC). The winner is refined by
iteratively reweighted Gauss-Newton on the stereo reprojection error of all points with the
robust kernel of :mod:`frontend_vo.pose_solver`; the covariance is ``s^2 (J^T W J)^-1`` with
``s`` the robust residual scale.

Frames: points ``X_ref_c`` in the reference left-camera frame C; the body frame B of the rig
(x forward, z up); observations ``[u_L, u_R, v]`` in pixels.
"""

from __future__ import annotations

import math

import numpy as np

from singlelink.factors.robust import Kernel

from .pose_solver import (
    PoseEstimate,
    SolverConfig,
    body_from_camera,
    msac_best,
    seen_in_reference,
)
from .rig import StereoRig

__all__ = [
    "estimate_motion_6dof",
    "points_in_reference",
    "project_6dof",
    "rotation_zyx",
    "two_view_refine",
    "zyx_angles",
]

_EPS = np.array([1e-4, 1e-4, 1e-5, 1e-4, 1e-5, 1e-5])  # numerical Jacobian steps of q


def rotation_zyx(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) ``Rz(yaw) Ry(pitch) Rx(roll)`` (body axes: x forward, z up)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    r = np.empty(np.shape(yaw) + (3, 3))
    r[..., 0, 0], r[..., 0, 1], r[..., 0, 2] = (
        cy * cp,
        cy * sp * sr - sy * cr,
        cy * sp * cr + sy * sr,
    )
    r[..., 1, 0], r[..., 1, 1], r[..., 1, 2] = (
        sy * cp,
        sy * sp * sr + cy * cr,
        sy * sp * cr - cy * sr,
    )
    r[..., 2, 0], r[..., 2, 1], r[..., 2, 2] = -sp, cp * sr, cp * cr
    return r


def zyx_angles(r: np.ndarray) -> np.ndarray:
    """``(..., 3)`` (yaw, pitch, roll) of rotations (..., 3, 3), inverse of :func:`rotation_zyx`
    for |pitch| < 90 deg."""
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    return np.stack([yaw, pitch, roll], axis=-1)


def _project(rig: StereoRig, xb: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(h, n, 3) stereo projections of body points ``xb`` (n, 3) of the reference frame from
    current poses ``q`` (h, 6)."""
    r = rotation_zyx(q[:, 2], q[:, 4], q[:, 5])  # (h, 3, 3) current body in reference body
    t = q[:, [0, 1, 3]]
    yb = np.einsum("hji,hnj->hni", r, xb[None] - t[:, None])  # R^T (X - t)
    xc = (yb - np.asarray(rig.mount_xyz)) @ rig.R_CB.T
    z = xc[..., 2]
    zs = np.where(z > 1e-3, z, np.nan)
    u_l = rig.fx * xc[..., 0] / zs + rig.cx
    u_r = rig.fx * (xc[..., 0] - rig.baseline) / zs + rig.cx
    v = rig.fy * xc[..., 1] / zs + rig.cy
    return np.stack([u_l, u_r, v], axis=-1)


def project_6dof(rig: StereoRig, X_ref_c: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(n, 3) ``[u_L, u_R, v]`` of points in the reference camera frame seen from the current
    body pose ``q`` (6,) = (x, y, yaw, z, pitch, roll) in the reference body frame."""
    xb = body_from_camera(rig, np.asarray(X_ref_c, float))
    return _project(rig, xb, np.asarray(q, float)[None])[0]


def points_in_reference(rig: StereoRig, q: np.ndarray, X_c: np.ndarray) -> np.ndarray:
    """(n, 3) points given in the left camera of body pose ``q`` (6,) (in the reference body
    frame) expressed in the reference left-camera frame, metres."""
    q = np.asarray(q, float)
    r = rotation_zyx(q[2], q[4], q[5])
    xb = body_from_camera(rig, np.asarray(X_c, float)) @ r.T + q[[0, 1, 3]]
    return (xb - np.asarray(rig.mount_xyz)) @ rig.R_CB.T


def _kabsch(xb: np.ndarray, yb: np.ndarray, samples: np.ndarray) -> np.ndarray:
    """Hypotheses (m, 6) from 3-point samples (m, 3) of ``X = R Y + t`` (rigid, no scale)."""
    x, y = xb[samples], yb[samples]  # (m, 3, 3): sample, point, axis
    xm, ym = x.mean(axis=1, keepdims=True), y.mean(axis=1, keepdims=True)
    h = np.einsum("mpi,mpj->mij", y - ym, x - xm)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(
        np.linalg.det(np.einsum("mij,mjk->mik", vt.transpose(0, 2, 1), u.transpose(0, 2, 1)))
    )
    fix = np.ones((len(samples), 3))
    fix[:, 2] = d
    r = np.einsum("mji,mj,mkj->mik", vt, fix, u)  # V diag(1, 1, d) U^T
    t = xm[:, 0] - np.einsum("mij,mj->mi", r, ym[:, 0])
    ang = zyx_angles(r)
    return np.column_stack([t[:, 0], t[:, 1], ang[:, 0], t[:, 2], ang[:, 1], ang[:, 2]])


def estimate_motion_6dof(
    rig: StereoRig,
    X_ref_c: np.ndarray,
    obs: np.ndarray,
    prior: np.ndarray | None = None,
    obs_ref: np.ndarray | None = None,
    config: SolverConfig | None = None,
    rng: np.random.Generator | None = None,
) -> PoseEstimate | None:
    """The current body pose in the reference body frame, 6-DOF, and its ground-plane part.

    Args:
        X_ref_c: (n, 3) points in the reference left-camera frame, metres.
        obs: (n, 3) ``[u_L, u_R, v]`` of those points in the current frame, pixels.
        prior: optional (3,) planar ``(x, y, yaw)`` or (6,) full motion guess.
        obs_ref: optional (n, 3) observations of the points in the reference frame (NaN rows:
            not seen there): then the answer is the two-view maximum likelihood
            (:func:`two_view_refine`) on the inliers seen in both frames.

    Returns:
        a :class:`PoseEstimate` whose ``delta``/``cov`` are the planar ``(x, y, yaw)`` and its
        marginal covariance, and ``full``/``full_cov`` the 6-vector ``q`` and its covariance;
        ``None`` if fewer than ``config.min_inliers`` points support a motion.
    """
    cfg = config or SolverConfig()
    rng = rng or np.random.default_rng(0)
    obs = np.asarray(obs, float)
    if len(obs) < max(cfg.min_inliers, 3):
        return None
    xb = body_from_camera(rig, np.asarray(X_ref_c, float))
    good = (obs[:, 0] - obs[:, 1]) > 0.1
    yb = body_from_camera(rig, rig.triangulate(obs[:, 0], obs[:, 1], obs[:, 2]))
    hyps = [np.zeros(6)]
    if prior is not None:
        p = np.asarray(prior, float)
        hyps.append(p if len(p) == 6 else np.array([p[0], p[1], p[2], 0.0, 0.0, 0.0]))
    cand = np.flatnonzero(good)
    if len(cand) >= 3:
        samples = np.stack([rng.choice(cand, cfg.ransac_iterations) for _ in range(3)], axis=1)
        distinct = (samples[:, 0] != samples[:, 1]) & (samples[:, 1] != samples[:, 2])
        distinct &= samples[:, 0] != samples[:, 2]
        with np.errstate(invalid="ignore"):
            h = _kabsch(xb, yb, samples[distinct])
        hyps.extend(h[np.isfinite(h).all(axis=1)])
    best = msac_best(
        lambda chunk: _project(rig, xb, chunk), np.array(hyps), obs, cfg.inlier_threshold**2
    )
    refined = _refine(rig, xb, obs, best, cfg)
    if refined is None:
        return None
    q, cov6, scale = refined
    e = np.sqrt(np.sum((_project(rig, xb, q[None])[0] - obs) ** 2, axis=1))
    inl = np.isfinite(e) & (e < max(cfg.inlier_threshold, 3.0 * scale * math.sqrt(3.0)))
    if inl.sum() < cfg.min_inliers:
        return None
    sel = seen_in_reference(inl, obs_ref, cfg.min_inliers)
    if obs_ref is not None and sel is not None:
        ml = two_view_refine(
            rig, q, np.asarray(X_ref_c, float)[sel], np.asarray(obs_ref, float)[sel], obs[sel], cfg
        )
        if ml is not None and np.all(np.isfinite(ml[1])):
            q, cov6, scale = ml
    rms = float(np.sqrt(np.mean(e[inl] ** 2) / 3.0))
    return PoseEstimate(
        delta=q[:3].copy(),
        cov=cov6[:3, :3].copy(),
        inliers=inl,
        rms=rms,
        residual_scale=scale,
        full=q,
        full_cov=cov6,
    )


def _camera_points(rig: StereoRig, pb: np.ndarray, q: np.ndarray | None) -> tuple:
    """Points (m, 3) of the reference body frame in the camera of body pose ``q`` (None: the
    reference) and d(camera point)/d(body point) (3, 3)."""
    if q is None:
        r = np.eye(3)
        yb = pb
    else:
        r = rotation_zyx(q[2], q[4], q[5])
        yb = (pb - q[[0, 1, 3]]) @ r
    xc = (yb - np.asarray(rig.mount_xyz)) @ rig.R_CB.T
    return xc, rig.R_CB @ r.T


def _stereo_jacobian(rig: StereoRig, xc: np.ndarray) -> np.ndarray:
    """(m, 3, 3) d[u_L, u_R, v]/d(camera point) of the rectified stereo projection."""
    x, y, z = xc[:, 0], xc[:, 1], xc[:, 2]
    j = np.zeros((len(xc), 3, 3))
    j[:, 0, 0] = j[:, 1, 0] = rig.fx / z
    j[:, 0, 2] = -rig.fx * x / z**2
    j[:, 1, 2] = -rig.fx * (x - rig.baseline) / z**2
    j[:, 2, 1] = rig.fy / z
    j[:, 2, 2] = -rig.fy * y / z**2
    return j


def two_view_refine(
    rig: StereoRig,
    q: np.ndarray,
    X_ref_c: np.ndarray,
    obs_ref: np.ndarray,
    obs: np.ndarray,
    config: SolverConfig | None = None,
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Two-view maximum likelihood: the motion ``q`` (6,) and the points re-estimated from
    both frames' stereo observations (robust Gauss-Newton, points eliminated by the Schur
    complement), which removes the bias of a motion fitted to fixed noisy points.

    Returns ``(q, covariance (6, 6) with the points marginalised, robust scale px)`` or None.
    """
    cfg = config or SolverConfig()
    q = np.asarray(q, float).copy()
    pb = body_from_camera(rig, np.asarray(X_ref_c, float)).copy()
    m = len(pb)
    width = cfg.kernel_width * math.sqrt(3.0)
    s_mat, scale = np.eye(6), 0.5
    for _ in range(cfg.ba_iterations):
        r0 = rig.project(_camera_points(rig, pb, None)[0]) - obs_ref  # (m, 3)
        xc1, d1 = _camera_points(rig, pb, q)
        r1 = rig.project(xc1) - obs
        if not (np.all(np.isfinite(r0)) and np.all(np.isfinite(r1))):
            return None
        xc0, d0 = _camera_points(rig, pb, None)
        jp0 = _stereo_jacobian(rig, xc0) @ d0  # (m, 3, 3) d r0 / d point
        jp1 = _stereo_jacobian(rig, xc1) @ d1
        steps = np.vstack([q + np.diag(_EPS), q - np.diag(_EPS)])
        pr = _project(rig, pb, steps)  # (12, m, 3)
        jq = ((pr[:6] - pr[6:]) / (2.0 * _EPS[:, None, None])).transpose(1, 2, 0)  # (m, 3, 6)
        e = np.sqrt(np.concatenate([np.sum(r0**2, axis=1), np.sum(r1**2, axis=1)]))
        scale = max(1.4826 * float(np.median(e)) / math.sqrt(3.0), 0.05)
        w = Kernel(cfg.kernel, width).weight(e / max(scale, 0.3))
        w0, w1 = w[:m, None, None], w[m:, None, None]
        hjj = np.einsum("mki,mkj->mij", jp0 * w0, jp0) + np.einsum("mki,mkj->mij", jp1 * w1, jp1)
        hqj = np.einsum("mki,mkj->mij", jq * w1, jp1)  # (m, 6, 3)
        hqq = np.einsum("mki,mkj->ij", jq * w1, jq)
        bj = np.einsum("mki,mk->mi", jp0 * w0, r0) + np.einsum("mki,mk->mi", jp1 * w1, r1)
        bq = np.einsum("mki,mk->i", jq * w1, r1)
        try:
            hinv = np.linalg.inv(hjj)
        except np.linalg.LinAlgError:
            return None
        t = np.einsum("mij,mjk->mik", hqj, hinv)  # (m, 6, 3)
        s_mat = hqq - np.einsum("mij,mkj->ik", t, hqj)
        g = bq - np.einsum("mij,mj->i", t, bj)
        try:
            dq = -np.linalg.solve(s_mat, g)
        except np.linalg.LinAlgError:
            return None
        dp = -np.einsum("mij,mj->mi", hinv, bj + np.einsum("mji,j->mi", hqj, dq))
        q += dq
        pb += dp
        if np.abs(dq).max() < 1e-9:
            break
    return _solution(q, s_mat, scale)


def _refine(
    rig: StereoRig, xb: np.ndarray, obs: np.ndarray, q0: np.ndarray, cfg: SolverConfig
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """IRLS Gauss-Newton from ``q0`` on the points within 3x the inlier threshold of it."""
    q = q0.astype(float).copy()
    e0 = np.sqrt(np.sum((_project(rig, xb, q[None])[0] - obs) ** 2, axis=1))
    mask = np.isfinite(e0) & (e0 < 3.0 * cfg.inlier_threshold)
    if mask.sum() < max(cfg.min_inliers, 6):
        return None
    xs, os_ = xb[mask], obs[mask]
    scale, a = 0.5, np.eye(6)
    for _ in range(cfg.gn_iterations + 2):
        steps = np.vstack([q, q + np.diag(_EPS), q - np.diag(_EPS)])
        p = _project(rig, xs, steps) - os_[None]  # (13, m, 3)
        r = p[0].ravel()
        if not np.all(np.isfinite(p)):
            return None
        jac = ((p[1:7] - p[7:13]).reshape(6, -1) / (2.0 * _EPS[:, None])).T
        e = np.sqrt(np.sum(p[0] ** 2, axis=1))
        scale = max(1.4826 * float(np.median(e)) / math.sqrt(3.0), 0.05)
        w = np.repeat(
            Kernel(cfg.kernel, cfg.kernel_width * math.sqrt(3.0)).weight(e / max(scale, 0.3)), 3
        )
        a = jac.T @ (jac * w[:, None])
        try:
            step = -np.linalg.solve(a, jac.T @ (w * r))
        except np.linalg.LinAlgError:
            return None
        q += step
        if np.abs(step).max() < 1e-9:
            break
    return _solution(q, a, scale)


def _solution(
    q: np.ndarray, information: np.ndarray, scale: float
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """``(q with its angles wrapped, covariance scale^2 information^-1, scale)``, or None when
    the information is singular."""
    try:
        cov = np.linalg.inv(information) * scale**2
    except np.linalg.LinAlgError:
        return None
    q[[2, 4, 5]] = np.arctan2(np.sin(q[[2, 4, 5]]), np.cos(q[[2, 4, 5]]))
    return q, 0.5 * (cov + cov.T), scale
