"""Closed-form trilateration: a coarse station position from ranges (the paper's ref. [13]).

Thomas and Ros intersect three range spheres in closed form; in the plane that is the linear
system obtained by differencing the squared-range equations of three positions. With more
ranges the same equations (in the unknown position and its squared norm) are solved by least
squares. Either is the coarse initialisation of the Cartesian anchor problem (Eq. 7).
"""

from __future__ import annotations

from typing import Literal

import numpy as np


def trilaterate(
    positions: np.ndarray,
    ranges: np.ndarray,
    weights: np.ndarray | None = None,
    method: Literal["least_squares", "three_point"] = "least_squares",
) -> np.ndarray:
    """Station position ``(2,)`` (metres, in the frame of ``positions``) from ranges.

    Args:
        positions: ``(M, 2)`` metres; ``ranges``: ``(M,)`` metres.
        weights: per-equation weights for ``least_squares`` (e.g. ``1 / (rho sigma)^2``).
        method: ``least_squares`` solves ``2 p_k^T x - |x|^2 = |p_k|^2 - rho_k^2`` for
            ``(x, |x|^2)`` over all ranges (positions centred for conditioning);
            ``three_point`` is the closed form of Thomas and Ros on the first, middle and last
            position only, the coarse estimate the paper's Cartesian baseline starts from.

    With collinear positions the system is rank deficient: the minimum-norm answer lies on the
    line (ranges cannot tell the station from its mirror image).
    """
    p = np.asarray(positions, dtype=float)[:, :2]
    rho = np.asarray(ranges, dtype=float)
    if method == "three_point":
        i = np.array([0, len(p) // 2, len(p) - 1])
        q, r = p[i], rho[i]
        a = 2.0 * (q[1:] - q[0])
        b = np.sum(q[1:] ** 2, axis=1) - np.sum(q[0] ** 2) - r[1:] ** 2 + r[0] ** 2
        sol, *_ = np.linalg.lstsq(a, b, rcond=None)
        return sol
    if method != "least_squares":
        raise ValueError(f"method must be 'least_squares' or 'three_point', got {method!r}")
    origin = p.mean(axis=0)
    q = p - origin
    a = np.column_stack([2.0 * q, -np.ones(len(q))])
    b = np.sum(q * q, axis=1) - rho * rho
    w = np.ones(len(q)) if weights is None else np.sqrt(np.asarray(weights, dtype=float))
    sol, *_ = np.linalg.lstsq(a * w[:, None], b * w, rcond=None)
    return origin + sol[:2]
