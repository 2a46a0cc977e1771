"""A solved session as it would be without one station's ranges: a linear downdate of its
fusion, local to where the station was heard.

Removing rows ``A_j`` (the station's whitened range rows) from the whitened system ``A dx = b``
of a solution moves it by ``dx = -Y (I - H)^-1 b_j`` and grows its covariance by
``Y (I - H)^-1 Y^T`` (Woodbury), with ``Y = N^-1 A_j^T`` and ``H = A_j Y``. ``Y`` has a column
per range, so over every station of a drive the exact downdate costs O(keyframes x ranges):
quadratic in the drive. The station's ranges move the trajectory mostly where it was heard; the
ranges to the other stations pin it beyond. So the downdate is solved on a window: the poses
within ``margin`` keyframes of the station's ranges (passes further apart than twice that are
separate windows), with the poses outside the window and the radio's bias and scale held at
the solution. That is O(window x station's ranges) per station, linear in the drive. A window
that covers the whole session is the exact downdate, the bias and scale included.

Holding the rest fixed makes the covariance growth a lower bound (the poses outside could give
a little); ``margin`` trades that against cost: on street-grid drives of 30 and 60 min, 300
keyframes move the evidence by at most 1.6 cm and its sigma by 0.7 mm from the exact downdate,
at a cost per keyframe that stays 0.09-0.12 ms from 10 min to 2 h
(``bench/results/survey_cost.md``).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable

import numpy as np
from scipy import sparse

from singlelink.factors.fusion import pose_key
from singlelink.factors.linear_system import Solver, WhitenedSystem, spd_factor
from singlelink.factors.se2 import expmap_compose
from singlelink.factors.session import SessionResult

#: keyframes either side of a station's ranges whose poses the downdate moves
DOWNDATE_MARGIN = 300
# a leverage within this of 1: the station's ranges alone determine part of the solution
_ALONE = 1e-6


class StationDowndate:
    """Downdates of one solved session, one station at a time (module docstring).

    Args:
        result: a :func:`factors.solve_session` result with its ``system`` and
            ``association`` (else :meth:`without` returns None for every station).
        margin: keyframes either side of a station's ranges in its window.
    """

    def __init__(self, result: SessionResult, margin: int = DOWNDATE_MARGIN) -> None:
        if margin < 1:
            raise ValueError(f"margin must be at least 1 keyframe, got {margin}")
        self.result, self.margin = result, int(margin)
        assoc, system = result.association, result.system
        self._used = set() if assoc is None else set(assoc.station_ids)
        self._system: WhitenedSystem | None = None
        if assoc is None or system is None or not system.columns:
            return
        self._system = system
        self._k = len(result.world_poses)
        self._pose_cols = np.array([system.columns[pose_key(k)] for k in range(self._k)])
        self._keyframe = assoc.keyframe
        self._rows_of: dict[Hashable, list[int]] = {}
        for i, sid in enumerate(assoc.station_ids):
            self._rows_of.setdefault(sid, []).append(i)
        self._a: sparse.csc_matrix | None = None  # column-sliceable copy, made when needed

    def used(self, station_id: Hashable) -> bool:
        """Whether the session's fusion used the station's ranges (its poses lean on it)."""
        return station_id in self._used

    def without(
        self, station_id: Hashable, keyframes: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The session's (K, 3) world poses without ``station_id``'s ranges, and the (n, 2, 2)
        m² that adds to the world position covariance at ``keyframes`` (n,). None when the
        session did not use the station (see :meth:`used`), has no system, or the station
        alone fixes part of the trajectory: fewer than two other stations are left (two fix
        N -> W; the held poses outside a window would hide that), or a leverage of 1."""
        system = self._system
        used = self._rows_of.get(station_id) if system is not None else None
        if system is None or not used or len(self._rows_of) - 1 < 2:
            return None
        kf = np.asarray(keyframes, dtype=int)
        range_rows = np.asarray(used)
        poses = self.result.world_poses.copy()
        grow = np.zeros((len(kf), 2, 2))
        for lo, hi in self._windows(np.concatenate([self._keyframe[range_rows], kf])):
            inside = (self._keyframe[range_rows] >= lo) & (self._keyframe[range_rows] <= hi)
            if not inside.any():  # keyframes asked about where the station was not used
                continue
            rows = system.rows(self._k - 1 + range_rows[inside])
            local = self._window_system(lo, hi)
            if local is None:
                return None
            solve, cols, rows_of = local
            moved = _downdate(solve, rows_of(rows), system.b[rows])
            if moved is None:
                return None
            delta, y, inv = moved
            steps = delta[cols[lo : hi + 1, None] + np.arange(3)]
            poses[lo : hi + 1] = expmap_compose(self.result.world_poses[lo : hi + 1], steps)
            here = (kf >= lo) & (kf <= hi)
            yk = y[cols[kf[here]][:, None] + np.arange(2)]  # (n, 2, m): the positions' rows
            grow[here] = np.einsum("nim,mk,njk->nij", yk, inv, yk)
        c, s = np.cos(self.result.world_poses[kf, 2]), np.sin(self.result.world_poses[kf, 2])
        rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], 1)  # (n, 2, 2) body -> W
        return poses, rot @ grow @ np.transpose(rot, (0, 2, 1))

    def _windows(self, keyframes: np.ndarray) -> list[tuple[int, int]]:
        """Inclusive keyframe windows ``margin`` around ``keyframes``, merged where they meet."""
        ks = np.unique(keyframes)
        breaks = np.flatnonzero(np.diff(ks) > 2 * self.margin)
        firsts = ks[np.concatenate([[0], breaks + 1])]
        lasts = ks[np.concatenate([breaks, [len(ks) - 1]])]
        return [
            (max(int(a) - self.margin, 0), min(int(b) + self.margin, self._k - 1))
            for a, b in zip(firsts, lasts, strict=True)
        ]

    def _window_system(
        self, lo: int, hi: int
    ) -> tuple[Solver, np.ndarray, Callable[[np.ndarray], sparse.csr_matrix]] | None:
        """``(solve, first column of each keyframe's pose (K,), the rows of given row numbers)``
        of the system restricted to the window's poses (the rest held), or of the whole system
        when the window is the session; None when the window's system is singular."""
        system = self._system
        assert system is not None
        if lo == 0 and hi == self._k - 1:  # the exact downdate, bias and scale free
            return system.solve, self._pose_cols, lambda rows: system.a[rows]
        if self._a is None:
            self._a = system.a.tocsc()
        first = self._pose_cols[lo : hi + 1]
        cols = (first[:, None] + np.arange(3)).reshape(-1)
        sub = self._a[:, cols].tocoo()
        kept = np.unique(sub.row)
        a = sparse.csr_matrix(
            (sub.data, (np.searchsorted(kept, sub.row), sub.col)), shape=(len(kept), len(cols))
        )
        factor = spd_factor(sparse.csc_matrix(a.T @ a))
        if factor is None:
            return None
        local = np.full(self._k, -1)
        local[lo : hi + 1] = 3 * np.arange(hi - lo + 1)
        return factor[0], local, lambda rows: a[np.searchsorted(kept, rows)]


def _downdate(
    solve: Solver, a_j: sparse.csr_matrix, b_j: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(dx, Y, (I - H)^-1)`` of removing rows ``a_j`` (m, unknowns), ``b_j`` (m,) (module
    docstring); None when ``I - H`` is singular."""
    y = np.atleast_2d(solve(a_j.T.toarray()))  # (unknowns, m)
    h = a_j @ y
    h = 0.5 * (h + h.T)
    if np.linalg.eigvalsh(h)[-1] > 1.0 - _ALONE:  # the rows alone determine a direction
        return None
    try:
        inv = np.linalg.inv(np.eye(a_j.shape[0]) - h)
    except np.linalg.LinAlgError:
        return None
    return -y @ (inv @ b_j), y, inv
