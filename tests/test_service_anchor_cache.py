"""The worker's anchor memo (factors.session.AnchorCache) changes nothing but the work done."""

from __future__ import annotations

import json

import numpy as np

from singlelink.factors import simulation, solve_session
from singlelink.factors.jsonsafe import jsonable as clean
from singlelink.factors.session import AnchorCache


def _solve(drive, upto_s: float, cache: AnchorCache | None, joint: bool = False, rows=None):
    """solve_session on the drive up to ``upto_s``; ``rows`` replaces its range rows."""
    k = drive.times <= upto_s
    if rows is None:
        rows = [r for r in drive.range_rows if r[0] <= upto_s]
    return solve_session(
        drive.times[k],
        drive.vo_n[k],
        rows,
        drive.stations_w,
        sigma_fraction=0.005,
        covariances=False,
        joint_anchors=joint,
        anchor_cache=cache,
    )


def test_cached_solves_of_a_growing_session_equal_solves_from_scratch() -> None:
    drive = simulation.two_station_drive(3, step_m=0.5)
    for joint in (False, True):
        cache = AnchorCache()
        statuses = set()
        for upto in np.arange(8.0, drive.times[-1] + 4.0, 4.0):
            cached = _solve(drive, float(upto), cache, joint)
            fresh = _solve(drive, float(upto), None, joint)
            statuses.add(cached.status)
            # bit-identical, NaNs included (json of the cleaned dicts compares exactly)
            assert json.dumps(clean(cached.to_dict())) == json.dumps(clean(fresh.to_dict()))
        assert cache.hits > 0 and cache.misses > 0  # station A's closed window was reused
        assert {"ambiguous", "resolved"} <= statuses


def test_a_changed_contact_window_is_searched_again() -> None:
    drive = simulation.two_station_drive(3, step_m=0.5)
    cache = AnchorCache()
    _solve(drive, 20.0, cache)
    misses = cache.misses
    rows = [(t, s, r + 0.01) for t, s, r in drive.range_rows if t <= 20.0]
    moved = _solve(drive, 20.0, cache, rows=rows)
    fresh = _solve(drive, 20.0, None, rows=rows)
    assert cache.misses > misses
    assert json.dumps(clean(moved.to_dict())) == json.dumps(clean(fresh.to_dict()))


def test_every_window_tried_is_kept_for_the_next_solve() -> None:
    """Station A heard for 0.5 s, then 6 s later for the rest of its pass: its first contact
    window cannot place it, so a solve tries that window and then the first two; a second
    solve of the same data finds both in the memo."""
    drive = simulation.two_station_drive(3, step_m=0.5)
    rows = [r for r in drive.range_rows if not (r[1] == "A" and 2.3 < r[0] < 8.3)]
    cache = AnchorCache()
    first = _solve(drive, drive.times[-1], cache, rows=rows)
    assert first.anchors["A"].status == "ok" and first.anchors["A"].t_first == rows[0][0]
    assert first.anchors["A"].n_ranges == sum(1 for r in rows if r[1] == "A")
    misses = cache.misses
    assert misses == 3  # A: its first window, then both; B: one window
    again = _solve(drive, drive.times[-1], cache, rows=rows)
    assert cache.misses == misses and cache.hits == misses
    assert json.dumps(clean(again.to_dict())) == json.dumps(clean(first.to_dict()))
