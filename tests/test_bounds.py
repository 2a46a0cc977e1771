"""Physical bounds (factors.bounds) and the online estimator's screening: one absurd row is set
aside with its reason and the estimate is the one without it."""

from __future__ import annotations

import numpy as np
import pytest

from singlelink.factors import OnlineSession, bounds, simulation

GOOD_COV = [[1e-4, 0.0, 0.0], [0.0, 1e-4, 0.0], [0.0, 0.0, 1e-6]]


@pytest.mark.parametrize(
    ("cov", "why"),
    [
        (GOOD_COV, None),
        ([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "symmetric"),
        ([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "eigenvalues"),  # indefinite
        ([[1e308, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "at most"),
        ([[5e-324, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "eigenvalues"),
        ([[1.0, 0.0], [0.0, 1.0]], "3x3"),
        ("not a matrix", "3x3"),
    ],
)
def test_covariance_problem(cov, why) -> None:
    got = bounds.covariance_problem(cov)
    assert (got is None) if why is None else (why in got)


def test_row_problems_at_the_limits() -> None:
    assert bounds.keyframe_problem(0.0, bounds.MAX_COORDINATE_M, 0.0, 0.0) is None
    assert "x and y" in bounds.keyframe_problem(0.0, 1e308, 0.0, 0.0)
    assert "phi" in bounds.keyframe_problem(0.0, 0.0, 0.0, float("nan"))
    assert "t must" in bounds.keyframe_problem(float("inf"), 0.0, 0.0, 0.0)
    assert bounds.range_problem(1.0, 0.0) is None and bounds.range_problem(1.0, 5.0, 0.001) is None
    assert "sigma" in bounds.range_problem(1.0, 5.0, 5e-324)
    assert "range" in bounds.range_problem(1.0, -1.0)
    assert "range_sigma" in bounds.station_problem((0.0, 0.0), 5e-324)
    assert "coordinates" in bounds.station_problem((1e308, 0.0))


def _batches(drive: simulation.TwoStationDrive) -> list[tuple[list, list]]:
    """The drive as 1 s batches of keyframe and range rows."""
    out = []
    for lo in np.arange(0.0, drive.times[-1] + 1.0, 1.0):
        sel = np.flatnonzero((drive.times >= lo) & (drive.times < lo + 1.0))
        kfs = [(float(drive.times[i]), *map(float, drive.vo_n[i]), None) for i in sel]
        rows = [
            (t, s, r, g)
            for (t, s, r), g in zip(drive.range_rows, drive.range_sigmas, strict=True)
            if lo <= t < lo + 1.0
        ]
        out.append((kfs, rows))
    return out


def _run(drive, batches, stations) -> OnlineSession:
    session = OnlineSession(stations)
    for kfs, rows in batches:
        session.add(kfs, rows)
    return session


def test_poison_rows_are_set_aside_and_change_nothing() -> None:
    drive = simulation.two_station_drive(3)
    clean = _run(drive, _batches(drive), drive.stations_w)
    poisoned = _batches(drive)
    t_end = float(drive.times[-1])
    k = len(poisoned) // 3
    poisoned[k][0].append((float(poisoned[k][0][0][0]) + 0.013, 1e308, 0.0, 0.0, None))
    bad_cov = [[1e308, 0, 0], [0, 1, 0], [0, 0, 1]]  # on a good pose: the VO model is used
    poisoned[k + 1][0][0] = (*poisoned[k + 1][0][0][:4], bad_cov)
    poisoned[k + 2][0].append((t_end + 1e9, 0.0, 0.0, 0.0, None))  # a time jump
    poisoned[k + 3][1].append((float(poisoned[k + 3][0][0][0]), "A", 5.0, 5e-324))
    poisoned[k + 4][1].append((float(poisoned[k + 4][0][0][0]), "A", float("nan"), None))
    stations = {**drive.stations_w, "Z": (1e308, 0.0)}
    hit = _run(drive, poisoned, stations)
    a, b = clean.summary(), hit.summary()
    assert a["status"] == b["status"] == "resolved"
    np.testing.assert_array_equal(b["current"]["pose"], a["current"]["pose"])
    aside = b["set_aside"]
    assert (aside["keyframes"], aside["covariances"], aside["ranges"]) == (2, 1, 2)
    assert "Z" in aside["stations"] and len(aside["reasons"]) == 5
    nothing = {"keyframes": 0, "covariances": 0, "ranges": 0, "stations": {}, "reasons": []}
    assert a["set_aside"] == nothing
    rows_a = {t: w for t, w, _, _ in clean.drain_rows()}
    rows_b = {t: w for t, w, _, _ in hit.drain_rows()}
    assert rows_a.keys() == rows_b.keys()
