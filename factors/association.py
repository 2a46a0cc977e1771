"""Associate time-stamped ranges with VO keyframes.

Ranges and keyframes are sampled by different clocks. A range within ``tolerance`` seconds of a
keyframe is attached to it. Otherwise it is attached to the nearest keyframe with a *lever arm*:
the vehicle's position at the range time, linearly interpolated between the two bracketing
keyframes in N and expressed in the nearest keyframe's body frame. A ``SingleRangeFactor`` with
that ``antenna_offset`` then models the range exactly to first order in the inter-keyframe motion,
without adding variables.

Ranges before the first keyframe or after the last (beyond ``tolerance``), or inside a keyframe
gap longer than ``max_gap`` seconds, are *rejected*: they are returned with the reason, never
silently dropped and never extrapolated.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass, field
from math import isfinite

import numpy as np
from numpy.typing import ArrayLike

from singlelink.factors.se2 import between, compose


@dataclass(frozen=True)
class RangeRow:
    """One measured range: ``t`` seconds, ``station_id``, ``range_m`` metres, optional ``sigma``
    metres (NaN when not given)."""

    t: float
    station_id: Hashable
    range_m: float
    sigma: float = float("nan")


@dataclass(frozen=True)
class RangeAssociation:
    """Accepted ranges attached to keyframes, and the rejected ones with reasons.

    Attributes:
        rows: the accepted ranges, in input order.
        row_index: (M,) their indices in the input.
        keyframe: (M,) index of the keyframe each is attached to.
        offset_body: (M, 2) the position at the range time in that keyframe's body frame, metres
            (zero when snapped to the keyframe).
        rejected: ``(input index, reason)`` for each rejected range.
    """

    rows: tuple[RangeRow, ...]
    row_index: np.ndarray
    keyframe: np.ndarray
    offset_body: np.ndarray
    rejected: tuple[tuple[int, str], ...] = field(default_factory=tuple)

    @property
    def ranges(self) -> np.ndarray:
        """(M,) measured ranges, metres."""
        return np.array([r.range_m for r in self.rows], dtype=float)

    @property
    def station_ids(self) -> list[Hashable]:
        return [r.station_id for r in self.rows]

    @property
    def sigmas(self) -> np.ndarray:
        """(M,) per-row sigmas, metres (NaN where not given)."""
        return np.array([r.sigma for r in self.rows], dtype=float)

    @property
    def times(self) -> np.ndarray:
        return np.array([r.t for r in self.rows], dtype=float)

    def positions(self, poses: ArrayLike, index: ArrayLike | None = None) -> np.ndarray:
        """(M, 2) positions of the vehicle at the range times, from keyframe poses (K, 3)
        ``(x, y, phi)`` in any frame (the lever arm is applied in each keyframe's body frame);
        only those of the ranges ``index`` (n,) when given."""
        i = slice(None) if index is None else np.asarray(index, dtype=int)
        p = np.asarray(poses, dtype=float)[self.keyframe[i]]
        lever = np.column_stack([self.offset_body[i], np.zeros(len(p))])
        return compose(p, lever)[:, :2]

    def select(self, mask: ArrayLike) -> RangeAssociation:
        """The subset of accepted ranges where ``mask`` (M,) is true (rejections kept)."""
        m = np.asarray(mask, dtype=bool)
        return RangeAssociation(
            tuple(r for r, keep in zip(self.rows, m, strict=True) if keep),
            self.row_index[m],
            self.keyframe[m],
            self.offset_body[m],
            self.rejected,
        )


def parse_range_rows(rows: Iterable[Sequence[object] | RangeRow]) -> list[RangeRow]:
    """Validate ``(t, station_id, range_m[, sigma])`` rows.

    Raises:
        ValueError: naming the first bad row: wrong length, non-finite time, NaN/infinite/negative
            range, or a sigma that is not finite and positive.
    """
    out: list[RangeRow] = []
    for i, row in enumerate(rows):
        if isinstance(row, RangeRow):
            out.append(row)
            continue
        items = tuple(row)
        if len(items) not in (3, 4):
            raise ValueError(
                f"range row {i}: expected (t, station_id, range[, sigma]), got {row!r}"
            )
        try:
            t, rng = float(items[0]), float(items[2])  # type: ignore[arg-type]
            sig = float(items[3]) if len(items) == 4 and items[3] is not None else float("nan")  # type: ignore[arg-type]
        except (TypeError, ValueError) as exc:
            raise ValueError(f"range row {i}: not numbers: {row!r}") from exc
        if not isfinite(t):
            raise ValueError(f"range row {i}: time must be finite, got {t}")
        if not isfinite(rng) or rng < 0.0:
            raise ValueError(f"range row {i}: range must be finite and non-negative, got {rng}")
        if len(items) == 4 and items[3] is not None and not (isfinite(sig) and sig > 0.0):
            raise ValueError(f"range row {i}: sigma must be finite and positive, got {sig}")
        key = items[1]
        if not isinstance(key, Hashable) or key is None:
            raise ValueError(f"range row {i}: station_id must be hashable and not None")
        out.append(RangeRow(t, key, rng, sig))
    return out


def validate_keyframes(times: ArrayLike, poses: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Check keyframe times (K,) strictly increasing and finite, poses (K, 3) finite.

    Raises:
        ValueError: naming the first bad index.
    """
    t = np.asarray(times, dtype=float).reshape(-1)
    p = np.asarray(poses, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"poses must be (K, 3) (x, y, phi), got shape {p.shape}")
    if len(t) != len(p):
        raise ValueError(f"times ({len(t)}) and poses ({len(p)}) differ in length")
    if len(t) == 0:
        raise ValueError("no keyframes")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise ValueError(f"keyframe time {bad[0]} is not finite")
    bad = np.flatnonzero(~np.all(np.isfinite(p), axis=1))
    if bad.size:
        raise ValueError(f"keyframe pose {bad[0]} is not finite")
    bad = np.flatnonzero(np.diff(t) <= 0.0)
    if bad.size:
        raise ValueError(f"keyframe time {bad[0] + 1} does not increase ({t[bad[0] + 1]})")
    return t, p


def associate_ranges(
    times: ArrayLike,
    poses: ArrayLike,
    rows: Iterable[Sequence[object] | RangeRow],
    *,
    tolerance: float = 0.02,
    max_gap: float = 2.0,
) -> RangeAssociation:
    """Attach each range to a keyframe by time.

    Args:
        times: (K,) keyframe times, seconds, strictly increasing.
        poses: (K, 3) keyframe poses ``(x, y, phi)`` in N (metres, radians), used to interpolate.
        rows: ``(t, station_id, range_m[, sigma])`` rows, any order.
        tolerance: seconds; a range this close to a keyframe is snapped to it, and a range up to
            this far outside ``[times[0], times[-1]]`` is snapped to the end keyframe.
        max_gap: seconds; a range between keyframes further apart than this is rejected.

    Returns:
        :class:`RangeAssociation`; the rejected rows carry the reason.

    Raises:
        ValueError: bad keyframes or rows (:func:`validate_keyframes`, :func:`parse_range_rows`).
    """
    t, p = validate_keyframes(times, poses)
    parsed = parse_range_rows(rows)
    accepted: list[RangeRow] = []
    index: list[int] = []
    kf: list[int] = []
    offsets: list[tuple[float, float]] = []
    rejected: list[tuple[int, str]] = []
    for i, row in enumerate(parsed):
        if row.t < t[0] - tolerance:
            rejected.append((i, f"before the first keyframe by {t[0] - row.t:.3f} s"))
            continue
        if row.t > t[-1] + tolerance:
            rejected.append((i, f"after the last keyframe by {row.t - t[-1]:.3f} s"))
            continue
        j = int(np.searchsorted(t, row.t))  # t[j-1] < row.t <= t[j]
        lo, hi = max(j - 1, 0), min(j, len(t) - 1)
        k = lo if abs(row.t - t[lo]) <= abs(t[hi] - row.t) else hi
        if abs(row.t - t[k]) <= tolerance or lo == hi:
            offset = (0.0, 0.0)
        elif t[hi] - t[lo] > max_gap:
            rejected.append((i, f"in a keyframe gap of {t[hi] - t[lo]:.3f} s > max_gap"))
            continue
        else:
            s = (row.t - t[lo]) / (t[hi] - t[lo])
            xy = (1.0 - s) * p[lo, :2] + s * p[hi, :2]
            ox, oy, _ = between(p[k], (*xy, p[k, 2]))
            offset = (float(ox), float(oy))
        accepted.append(row)
        index.append(i)
        kf.append(k)
        offsets.append(offset)
    return RangeAssociation(
        tuple(accepted),
        np.array(index, dtype=int),
        np.array(kf, dtype=int),
        np.array(offsets, dtype=float).reshape(-1, 2),
        tuple(rejected),
    )
