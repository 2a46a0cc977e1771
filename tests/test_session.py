"""solve_session end to end on the paper's two-station drive."""

from __future__ import annotations

import json

import numpy as np
import pytest

from singlelink.factors import simulation, solve_session
from singlelink.factors.session import anchor_windows


def _solve(drive: simulation.TwoStationDrive, **kw):
    return solve_session(
        drive.times,
        drive.vo_n,
        drive.range_rows,
        drive.stations_w,
        sigma_range=0.0,
        sigma_fraction=0.005,
        **kw,
    )


def test_small_fig10_run_meets_0_3_m() -> None:
    errors = []
    for seed in range(12):
        drive = simulation.two_station_drive(seed)
        result = _solve(drive)
        assert result.status == "resolved"
        errors.append(np.hypot(*(result.world_poses[:, :2] - drive.truth_w[:, :2]).T))
    rmse_over_time = np.sqrt(np.mean(np.array(errors) ** 2, axis=0))
    assert rmse_over_time.max() < 0.3


def test_one_station_is_ambiguous() -> None:
    drive = simulation.two_station_drive(1)
    rows = [r for r in drive.range_rows if r[1] == "A"]
    result = solve_session(drive.times, drive.vo_n, rows, drive.stations_w, sigma_range=0.05)
    assert result.status == "ambiguous"
    assert result.ambiguity is not None and result.ambiguity.station_id == "A"
    assert np.all(np.isnan(result.world_poses))
    # the truth lies on the reported circles
    radii = result.ambiguity.radii(drive.vo_n[:, :2])
    true = np.hypot(*(drive.truth_w[:, :2] - np.asarray(drive.stations_w["A"])).T)
    assert np.max(np.abs(radii - true)[:40]) < 0.5


def test_no_ranges_is_no_fix() -> None:
    drive = simulation.two_station_drive(2)
    result = solve_session(drive.times, drive.vo_n, [], drive.stations_w)
    assert result.status == "no_fix"


def test_ranges_outside_keyframes_are_rejected_with_reason() -> None:
    drive = simulation.two_station_drive(4)
    rows = [(-5.0, "A", 10.0), *drive.range_rows, (drive.times[-1] + 9.0, "B", 3.0)]
    rows.append((drive.times[3], "nobody", 4.0))
    result = _solve(drive.__class__(**{**drive.__dict__, "range_rows": rows}))
    reasons = dict(result.rejected)
    assert "before the first keyframe" in reasons[0]
    assert "after the last keyframe" in reasons[len(rows) - 2]
    assert "unknown station" in reasons[len(rows) - 1]
    assert result.status == "resolved"


def test_bad_rows_name_the_index() -> None:
    drive = simulation.two_station_drive(5)
    rows = list(drive.range_rows)
    rows[7] = (rows[7][0], "A", float("nan"))
    with pytest.raises(ValueError, match="row 7"):
        solve_session(drive.times, drive.vo_n, rows, drive.stations_w)
    times = drive.times.copy()
    times[9] = times[8]
    with pytest.raises(ValueError, match="time 9"):
        solve_session(times, drive.vo_n, drive.range_rows, drive.stations_w)


def test_result_serialises_to_json() -> None:
    drive = simulation.two_station_drive(6)
    d = _solve(drive).to_dict()
    text = json.dumps(d)
    back = json.loads(text)
    assert back["status"] == "resolved"
    assert np.asarray(back["world_poses"]).shape == (len(drive.times), 3)
    assert np.asarray(back["world_covariances"]).shape == (len(drive.times), 3, 3)
    assert set(back["anchors"]) == {"A", "B"}


def test_anchor_windows_grow_one_contact_at_a_time() -> None:
    """A station's ranges, unsorted, with gaps of 6-8 s (> CONTACT_GAP_S) after t = 2, 9, 16
    and 22: its first window, the first two, the first three, then everything."""
    times = np.array([9.0, 0.0, 1.0, 2.0, 8.0, 15.0, 16.0, 22.0, 30.0])
    got = [w.tolist() for w in anchor_windows(times)]
    assert got == [[1, 2, 3], [0, 1, 2, 3, 4], [0, 1, 2, 3, 4, 5, 6], list(range(9))]
    assert [w.tolist() for w in anchor_windows(times[1:4])] == [[0, 1, 2]]  # one window
    assert [w.tolist() for w in anchor_windows(times, windows=1)] == [[1, 2, 3], list(range(9))]
