"""Closed-form trilateration: a coarse station position from ranges (the paper's ref. [13]).

Thomas and Ros write the intersection of range circles as a linear problem in the unknown
position and its squared norm; with more than three ranges this is its least-squares form, the
usual coarse initialisation of the Cartesian anchor problem (Eq. 7).
"""

from __future__ import annotations

import numpy as np


def trilaterate(
    positions: np.ndarray, ranges: np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray:
    """Station position ``(2,)`` (metres, in the frame of ``positions``) from ranges.

    Solves ``2 p_k^T x - |x|^2 = |p_k|^2 - rho_k^2`` for ``(x, |x|^2)`` by weighted linear least
    squares, ignoring the constraint between ``x`` and ``|x|^2``. Positions ``(K, 2)`` are
    centred first for conditioning. With collinear positions the system is rank deficient and the
    minimum-norm answer lies on the line (the mirror ambiguity cannot be resolved by ranges).
    """
    p = np.asarray(positions, dtype=float)[:, :2]
    rho = np.asarray(ranges, dtype=float)
    origin = p.mean(axis=0)
    q = p - origin
    a = np.column_stack([2.0 * q, -np.ones(len(q))])
    b = np.sum(q * q, axis=1) - rho * rho
    w = np.ones(len(q)) if weights is None else np.sqrt(np.asarray(weights, dtype=float))
    sol, *_ = np.linalg.lstsq(a * w[:, None], b * w, rcond=None)
    return origin + sol[:2]
