"""Integrity: faults are flagged, fault-free data pass, protection levels are what they claim."""

from __future__ import annotations

import numpy as np
from scipy import stats

from factors import protection_levels, simulate, solve_session


def _solve(drive, rows=None, stations=None):
    return solve_session(
        drive.times,
        drive.vo_n,
        drive.range_rows if rows is None else rows,
        drive.stations_w if stations is None else stations,
        sigma_range=0.0,
        sigma_fraction=0.005,
    )


def test_fault_free_runs_are_consistent() -> None:
    flagged = 0
    for seed in range(10):
        result = _solve(simulate.two_station_drive(100 + seed))
        assert result.integrity is not None
        flagged += not result.integrity.consistent
    assert flagged <= 1  # per-test false alarm 1e-3, a handful of tests per run


def test_misidentified_station_is_flagged() -> None:
    for seed in range(5):
        drive = simulate.two_station_drive(200 + seed)
        # the radio reports B's ranges as coming from a third, known station C
        c = np.asarray(drive.stations_w["B"]) + np.array([6.0, -4.0])
        stations = {**drive.stations_w, "C": tuple(c)}
        rows = [(t, "C" if s == "B" else s, r) for t, s, r in drive.range_rows]
        result = _solve(drive, rows, stations)
        assert result.status == "resolved"
        assert result.integrity is not None and not result.integrity.consistent
        assert "flag" not in result.message or result.integrity.flags


def test_moved_station_is_flagged() -> None:
    drive = simulate.two_station_drive(300)
    moved = {**drive.stations_w, "A": tuple(np.asarray(drive.stations_w["A"]) + [3.0, 0.0])}
    result = _solve(drive, stations=moved)
    assert result.integrity is not None and not result.integrity.consistent


def test_vo_jump_inside_a_contact_window_is_flagged() -> None:
    """The VO motion that jumped is named, at the noise the user states and with the noise
    calibrated from these 49 ranges (the default): the ranges the jump spoils are gross
    outliers, which the calibration leaves out, so the range sigma stays within 2x."""
    drive = simulate.two_station_drive(400)
    k = int(drive.range_keyframes[10])  # inside station A's window
    vo = drive.vo_n.copy()
    vo[k + 1 :, 1] += 1.5  # VO loses 1.5 m sideways in one step
    args = (drive.times, vo, drive.range_rows, drive.stations_w)
    stated = solve_session(*args, sigma_range=0.0, sigma_fraction=0.005, calibrate_noise=False)
    assert stated.integrity is not None and not stated.integrity.consistent
    assert k in stated.integrity.vo_flagged
    calibrated = solve_session(*args, sigma_range=0.0, sigma_fraction=0.005)
    assert calibrated.integrity is not None and not calibrated.integrity.consistent
    assert k in calibrated.integrity.vo_flagged
    assert calibrated.integrity.alarms[k] and calibrated.integrity.alarms[k + 1]
    assert calibrated.noise is not None and calibrated.noise.range_sigma_scale < 2.0


def test_protection_level_formula() -> None:
    cov = np.array([np.diag([4.0, 1.0]), np.diag([0.25, 0.25])])
    pl = protection_levels(cov, 1e-7)
    k = np.sqrt(stats.chi2.isf(1e-7, 2))
    np.testing.assert_allclose(pl, [2.0 * k, 0.5 * k])
