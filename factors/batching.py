"""A drive's keyframes and ranges as the time-ordered batches an :class:`OnlineSession` takes,
as a vehicle uploads them (benches and tests replay drives with it)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike


def online_batches(
    times: ArrayLike, poses_n: ArrayLike, ranges: Sequence[Sequence[Any]], batch_s: float = 1.0
) -> Iterator[tuple[list[tuple[Any, ...]], list[tuple[Any, ...]]]]:
    """``(keyframes, ranges)`` per window ``[lo, lo + batch_s)`` from t = 0 s to the last
    keyframe: keyframes ``(t, x, y, phi, None)`` from times (K,) s and poses (K, 3) in N,
    ranges ``(t, station_id, range_m, None)`` from ``(t, station_id, range_m)`` rows, by time
    (the arguments of :meth:`OnlineSession.add`; every window, empty ones too)."""
    t = np.asarray(times, dtype=float)
    p = np.asarray(poses_n, dtype=float).reshape(-1, 3)
    rows = sorted(tuple(r) for r in ranges)
    j = 0
    for lo in np.arange(0.0, t[-1] + batch_s, batch_s):
        sel = np.flatnonzero((t >= lo) & (t < lo + batch_s))
        out = []
        while j < len(rows) and rows[j][0] < lo + batch_s:
            out.append((*rows[j][:3], None))
            j += 1
        yield [(float(t[i]), *map(float, p[i]), None) for i in sel], out
