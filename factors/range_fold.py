"""The fold of a range at a station the vehicle passes through, for covariances that hold there.

A range ``r = |p - s|`` is linear in the vehicle's offset across the line of sight only to first
order. When the route passes *through* a station (a station at an intersection the vehicle
drives straight across), the across-track offset ``c`` of the pass reaches the ranges only
through ``c²``: ``+c`` and ``-c`` fit alike and near ``c = 0`` the ranges barely change. The
linearised covariance at an estimate ``ĉ`` credits the station with a sensitivity ``ĉ / r`` that
the data do not support: on simulated street grids the estimate lands 1.4-2.6 m across the road
from a truth on the station's line with a covariance of 0.3 m there (5-6 sigma).

With ``σ_c`` the across-pass sigma the station's own ranges give at ``ĉ``, the ranges determine
``u = c²`` to ``σ_u = 2 ĉ σ_c``, and the likelihood-ratio bound on the inner side at ``z`` sigma
is ``c_low² = ĉ² - 2 z ĉ σ_c`` (zero once the fold is within reach). The covariance is then
linearised as if the pass were at ``c_low``: the station is moved along the pass's normal by
``ĉ - c_low`` for its ranges in that pass. A well-resolved pass (``ĉ ≫ z σ_c``) is nearly
unchanged; a pass through the station gives no across-track information, which is what the
data say. Only covariances use the moved stations; the estimate is the solution's.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

# The bound's level: the library's integrity risk (1e-7), one-sided along the pass's normal.
FOLD_RISK = 1e-7
MAX_PASS_GAP = 20  # keyframes without a range of the station that end a pass


def fold_z(risk: float = FOLD_RISK) -> float:
    """The likelihood-ratio bound's sigma multiple at ``risk`` (1 dof, two-sided)."""
    return float(np.sqrt(stats.chi2.isf(risk, 1)))


def passes(
    station_ids: Sequence[Hashable], keyframes: ArrayLike, max_gap: int = MAX_PASS_GAP
) -> list[np.ndarray]:
    """Index arrays (into the rows) of each pass: the ranges of one station with no other
    station's range between them and at most ``max_gap`` keyframes between consecutive ones.
    Rows must be in time order."""
    kf = np.asarray(keyframes, dtype=int).reshape(-1)
    out: list[np.ndarray] = []
    start = 0
    for i in range(1, len(kf) + 1):
        if i == len(kf) or station_ids[i] != station_ids[start] or kf[i] - kf[i - 1] > max_gap:
            out.append(np.arange(start, i))
            start = i
    return out


def _closest_on_path(points: np.ndarray, station: np.ndarray) -> np.ndarray:
    """The point (2,) of the polyline through ``points`` (N, 2) closest to ``station``."""
    if len(points) == 1:
        return points[0]
    a, b = points[:-1], points[1:]
    d = b - a
    length2 = np.einsum("ij,ij->i", d, d)
    t = np.clip(np.einsum("ij,ij->i", station - a, d) / np.maximum(length2, 1e-12), 0.0, 1.0)
    q = a + t[:, None] * d
    return q[np.argmin(np.hypot(*(q - station).T))]


def _pass_normal(points: np.ndarray, station: np.ndarray) -> tuple[np.ndarray, float]:
    """``(n (2,), ĉ)``: the unit vector from the station to the pass's closest point and the
    distance, metres; across the path's direction when the pass is exactly through it."""
    q = _closest_on_path(points, station)
    v = q - station
    c = float(np.hypot(*v))
    if c > 1e-9:
        return v / c, c
    step = points[-1] - points[0]
    norm = float(np.hypot(*step))
    return (np.array([-step[1], step[0]]) / norm if norm > 0 else np.array([1.0, 0.0])), 0.0


def fold_stations(
    positions_w: ArrayLike,
    stations_xy: ArrayLike,
    sigmas: ArrayLike,
    weights: ArrayLike,
    station_ids: Sequence[Hashable],
    keyframes: ArrayLike,
    z: float | None = None,
) -> np.ndarray:
    """Where to linearise each range's station for a covariance that holds at the fold.

    Args:
        positions_w: (M, 2) the antenna's estimated position at each range, metres in W.
        stations_xy: (M, 2) the station of each range, metres in W.
        sigmas: (M,) range sigmas, metres.
        weights: (M,) the robust kernel's weights at the solution (1 for an inlier).
        station_ids, keyframes: (M,) each range's station and keyframe.
        z: the bound's sigma multiple (default :func:`fold_z` at ``FOLD_RISK``).

    Returns:
        (M, 2) station positions, metres in W: each pass's station moved by ``ĉ - c_low`` along
        the pass's normal (module docstring), the others unchanged.
    """
    pos = np.asarray(positions_w, dtype=float).reshape(-1, 2)
    st = np.asarray(stations_xy, dtype=float).reshape(-1, 2).copy()
    info = np.asarray(weights, dtype=float) / np.asarray(sigmas, dtype=float) ** 2
    zz = fold_z() if z is None else z
    order = np.argsort(np.asarray(keyframes, dtype=int).reshape(-1), kind="stable")
    ids = [station_ids[i] for i in order]
    for sorted_idx in passes(ids, np.asarray(keyframes, dtype=int)[order]):
        idx = order[sorted_idx]
        s = st[idx[0]]
        n, c = _pass_normal(pos[idx], s)
        los = pos[idx] - s
        r = np.maximum(np.hypot(*los.T), 1e-9)
        i_n = float(np.sum(info[idx] * ((los @ n) / r) ** 2))
        if i_n <= 0.0:
            continue
        c_low = np.sqrt(max(c * c - 2.0 * zz * c / np.sqrt(i_n), 0.0))
        st[idx] = s + (c - c_low) * n
    return st
