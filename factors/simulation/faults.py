"""Named faults injected into a drive's inputs, to test the integrity monitor with
(:mod:`factors.fault_detection` names the same three).

Each function returns new inputs and leaves its arguments unchanged.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from singlelink.factors.se2 import integrate, relative_motions


def displace_station(
    stations_w: Mapping[Any, ArrayLike], station_id: Hashable, offset_w: ArrayLike
) -> dict[Any, np.ndarray]:
    """The station table with ``station_id``'s coordinates moved by ``offset_w`` (2,) metres in
    W (a survey error, a moved station): what the solver is told, not where it is."""
    out = {k: np.asarray(v, dtype=float) for k, v in stations_w.items()}
    out[station_id] = out[station_id] + np.asarray(offset_w, dtype=float)
    return out


def bias_station(
    rows: Sequence[Sequence[Any]], station_id: Hashable, bias_m: float, from_t: float
) -> list[tuple[Any, ...]]:
    """Range rows ``(t, station_id, range_m, ...)`` with ``bias_m`` metres added to
    ``station_id``'s ranges at ``t >= from_t`` seconds (an NLOS bias step)."""
    return [
        (r[0], r[1], float(r[2]) + bias_m, *r[3:])
        if r[1] == station_id and float(r[0]) >= from_t
        else tuple(r)
        for r in rows
    ]


def scale_vo(poses_n: ArrayLike, scale: float, first: int, last: int) -> np.ndarray:
    """VO poses (K, 3) in N whose body-frame translations ``first .. last - 1`` (motions
    ``k -> k+1``) read ``(1 + scale)`` times what they did: a VO scale fault over a stretch."""
    p = np.asarray(poses_n, dtype=float)
    motions = relative_motions(p)
    motions[first:last, :2] *= 1.0 + scale
    return integrate(motions, p[0])
