"""Cramér-Rao bounds of the anchor problem (Eq. 7-8), with the poses known or tied by VO.

The bound is the inverse Fisher information of the Gaussian model evaluated at a station
position and a set of poses: the true ones for a simulation's bound, the estimated ones for the
bound "of that geometry" an estimator reports.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import sparse
from scipy.sparse import linalg as sparse_linalg


def range_directions(positions: np.ndarray, station: np.ndarray) -> np.ndarray:
    """Unit vectors ``(M, 2)`` from ``positions`` ``(M, 2)`` to ``station`` (along +x if equal)."""
    d = np.asarray(station, dtype=float)[None, :] - np.asarray(positions, dtype=float)[:, :2]
    n = np.hypot(d[:, 0], d[:, 1])
    safe = n > 1e-12
    u = np.zeros_like(d)
    u[safe] = d[safe] / n[safe, None]
    u[~safe] = (1.0, 0.0)
    return u


def anchor_information(
    positions: np.ndarray,
    station: np.ndarray,
    sigma: np.ndarray | float,
    *,
    bias: bool = False,
    bias_prior_sigma: float | None = None,
) -> np.ndarray:
    """Fisher information of ``(x, y[, b])`` from ranges at known ``positions`` ``(M, 2)``.

    ``sigma``: range std, metres, scalar or ``(M,)``. Returns ``(2, 2)`` or ``(3, 3)``.
    """
    u = range_directions(positions, station)
    w = np.broadcast_to(1.0 / np.asarray(sigma, dtype=float) ** 2, (len(u),))
    j = np.column_stack([u, np.ones(len(u))]) if bias else u
    info = (j * w[:, None]).T @ j
    if bias and bias_prior_sigma is not None:
        info[2, 2] += 1.0 / bias_prior_sigma**2
    return info


def _odometry_jacobians(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians ``(K-1, 3, 3)`` of ``between(p_k, p_k+1)`` w.r.t. the global ``(x, y, phi)``
    of ``p_k`` and ``p_k+1``."""
    a, b = poses[:-1], poses[1:]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    n = len(a)
    ja = np.zeros((n, 3, 3))
    jb = np.zeros((n, 3, 3))
    ja[:, 0, 0], ja[:, 0, 1], ja[:, 0, 2] = -c, -s, -s * dx + c * dy
    ja[:, 1, 0], ja[:, 1, 1], ja[:, 1, 2] = s, -c, -c * dx - s * dy
    ja[:, 2, 2] = -1.0
    jb[:, 0, 0], jb[:, 0, 1] = c, s
    jb[:, 1, 0], jb[:, 1, 1] = -s, c
    jb[:, 2, 2] = 1.0
    return ja, jb


def _odometry_whitening(odometry_cov: np.ndarray) -> np.ndarray:
    """Whitening matrices ``W`` (K-1, 3, 3) with ``W^T W = cov^-1``, from sigmas ``(K-1, 3)``
    or covariances ``(K-1, 3, 3)``."""
    cov = np.asarray(odometry_cov, dtype=float)
    if cov.ndim == 2:
        w = np.zeros((len(cov), 3, 3))
        w[:, [0, 1, 2], [0, 1, 2]] = 1.0 / cov
        return w
    return np.linalg.inv(np.linalg.cholesky(cov))


def joint_information(
    poses: np.ndarray,
    keyframes: np.ndarray,
    station: np.ndarray,
    sigma: np.ndarray | float,
    odometry_cov: np.ndarray,
    *,
    bias: bool = False,
    bias_prior_sigma: float | None = None,
) -> sparse.csc_matrix:
    """Fisher information of ``(x, y[, b], pose_1, ..., pose_K-1)``; pose 0 is held (it fixes N).

    Args:
        poses: ``(K, 3)`` keyframe poses in N (x, y m; phi rad).
        keyframes: ``(M,)`` index of the pose each range was taken at.
        station: ``(2,)`` metres in N.
        sigma: range std, metres, scalar or ``(M,)``.
        odometry_cov: ``(K-1, 3)`` sigmas or ``(K-1, 3, 3)`` covariances of the body-frame VO
            motions ``between(pose_k, pose_k+1)``.
    """
    poses = np.asarray(poses, dtype=float)
    k = len(poses)
    kf = np.asarray(keyframes, dtype=int)
    m = len(kf)
    ns = 3 if bias else 2
    dim = ns + 3 * (k - 1)
    # The whitened Jacobian of all measurements, sparse (a contact window can hold thousands of
    # poses): M range rows, then 3 rows per VO motion.
    u = range_directions(poses[kf, :2], station)
    w = np.broadcast_to(1.0 / np.asarray(sigma, dtype=float), (m,))
    rows_i, cols_i, vals = [], [], []

    def put(r: np.ndarray, c: np.ndarray, v: np.ndarray) -> None:
        rows_i.append(np.asarray(r).ravel())
        cols_i.append(np.asarray(c).ravel())
        vals.append(np.asarray(v, dtype=float).ravel())

    rows = np.arange(m)
    put(rows, np.zeros(m, int), u[:, 0] * w)
    put(rows, np.ones(m, int), u[:, 1] * w)
    if bias:
        put(rows, np.full(m, 2), w)
    moving = kf > 0
    col = ns + 3 * (kf[moving] - 1)
    put(rows[moving], col, -u[moving, 0] * w[moving])
    put(rows[moving], col + 1, -u[moving, 1] * w[moving])
    ja, jb = _odometry_jacobians(poses)
    white = _odometry_whitening(odometry_cov)
    ja, jb = white @ ja, white @ jb
    i = np.arange(k - 1)
    r3 = m + 3 * i[:, None, None] + np.arange(3)[None, :, None]  # (K-1, 3, 1) row of each entry
    c3 = np.arange(3)[None, None, :]
    put(
        np.broadcast_to(r3, jb.shape), np.broadcast_to(ns + 3 * i[:, None, None] + c3, jb.shape), jb
    )
    later = i > 0
    put(
        np.broadcast_to(r3[later], ja[later].shape),
        np.broadcast_to(ns + 3 * (i[later, None, None] - 1) + c3, ja[later].shape),
        ja[later],
    )
    jac = sparse.csc_matrix(
        (np.concatenate(vals), (np.concatenate(rows_i), np.concatenate(cols_i))),
        shape=(m + 3 * (k - 1), dim),
    )
    info = (jac.T @ jac).tocsc()
    if bias and bias_prior_sigma is not None:
        info[2, 2] += 1.0 / bias_prior_sigma**2
    return info


def anchor_crlb(
    positions: np.ndarray,
    station: np.ndarray,
    sigma: np.ndarray | float,
    *,
    keyframes: np.ndarray | None = None,
    odometry_cov: np.ndarray | None = None,
    bias: bool = False,
    bias_prior_sigma: float | None = None,
) -> np.ndarray:
    """Cramér-Rao bound ``(2, 2)`` (m²) of the station position in N.

    Args:
        positions: ``(K, 2)`` positions, or ``(K, 3)`` poses (needed with ``odometry_cov``), N.
        station: ``(2,)`` the station, metres in N, where the bound is evaluated.
        sigma: range std, metres, scalar or ``(M,)``.
        keyframes: ``(M,)`` pose index of each range (default: one range per pose).
        odometry_cov: ``None`` treats the positions as known (the fixed-pose problem, Eq. 8);
            ``(K-1, 3)`` sigmas or ``(K-1, 3, 3)`` covariances of the VO motions make the poses
            unknowns tied by odometry (the joint problem), pose 0 held.
        bias: include an unknown additive range bias (marginalised out of the bound).

    Returns ``inf`` entries where the information is singular (not observable).
    """
    p = np.asarray(positions, dtype=float)
    kf = np.arange(len(p)) if keyframes is None else np.asarray(keyframes, dtype=int)
    if odometry_cov is None:
        info = anchor_information(
            p[kf, :2], station, sigma, bias=bias, bias_prior_sigma=bias_prior_sigma
        )
    else:
        if p.shape[1] != 3:
            raise ValueError("anchor_crlb: odometry_cov needs poses (K, 3)")
        info = joint_information(
            p, kf, station, sigma, odometry_cov, bias=bias, bias_prior_sigma=bias_prior_sigma
        )
    return marginal_covariance(info, 2)


def marginal_covariance(info: np.ndarray | sparse.spmatrix, n: int) -> np.ndarray:
    """The leading ``(n, n)`` block of ``info^-1`` (dense or sparse); ``inf`` if singular."""
    try:
        if sparse.issparse(info):
            with warnings.catch_warnings():
                warnings.simplefilter("error", sparse_linalg.MatrixRankWarning)
                cov = sparse_linalg.splu(sparse.csc_matrix(info)).solve(np.eye(info.shape[0], n))[
                    :n
                ]
        else:
            cov = np.linalg.inv(info)[:n, :n]
    except (np.linalg.LinAlgError, RuntimeError, sparse_linalg.MatrixRankWarning):
        return np.full((n, n), np.inf)
    if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) <= 0.0):
        return np.full((n, n), np.inf)
    return 0.5 * (cov + cov.T)
