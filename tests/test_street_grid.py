"""The street-grid long-drive simulator: route on the streets, single link, dead zones, seeds."""

from __future__ import annotations

import numpy as np
import pytest

from singlelink.factors import se2
from singlelink.factors import simulation as sim
from singlelink.factors.simulation import drives


def _distances_w(drive: sim.StreetGridDrive) -> tuple[list[str], np.ndarray]:
    """Station ids and the dense ``(K, S)`` true distances in W (short drives only)."""
    ids = list(drive.stations_w)
    st = np.array([drive.stations_w[s] for s in ids])
    pos = drive.truth_w[:, :2]
    return ids, np.hypot(pos[:, None, 0] - st[None, :, 0], pos[:, None, 1] - st[None, :, 1])


def _links(drive: sim.StreetGridDrive, ids: list[str]) -> np.ndarray:
    """``(K,)`` column of the station ranged at each keyframe, -1 for none."""
    col = {s: i for i, s in enumerate(ids)}
    link = np.full(len(drive.times), -1)
    link[drive.range_keyframes] = [col[row[1]] for row in drive.range_rows]
    return link


def test_keyframe_count_times_and_spacing():
    drive = sim.street_grid_drive(300.0, 1, speed_mps=4.0, keyframe_hz=2.0)
    assert len(drive.times) == 600 and drive.truth_n.shape == drive.truth_w.shape == (600, 3)
    np.testing.assert_allclose(drive.times, np.arange(600) / 2.0)
    steps = np.hypot(*np.diff(drive.truth_w[:, :2], axis=0).T)
    # 2 m of arc length per keyframe; chords of the 8 m turns are a little shorter
    assert np.all(steps <= 2.0 + 1e-9) and np.all(steps > 0.99 * 2.0)
    assert drive.vo_n.shape == (600, 3) and drive.vo_relative.shape == (599, 3)
    assert drive.vo_sigmas.shape == (599, 3)
    assert drive.meta["step_m"] == 2.0


def test_an_hour_drive_has_the_right_keyframe_count():
    drive = sim.street_grid_drive(3600.0, 5)
    assert len(drive.times) == 7200 and drive.times[-1] == pytest.approx(3599.5)
    assert len(drive.range_rows) == len(drive.range_keyframes) == len(drive.range_sigmas)


@pytest.mark.parametrize("blocks", [1, 3, 8])
def test_truth_stays_on_the_streets_inside_the_grid(blocks):
    block, radius = 100.0, 8.0
    drive = sim.street_grid_drive(600.0, 2, blocks=blocks, block_m=block, turn_radius_m=radius)
    x, y = drive.truth_w[:, 0], drive.truth_w[:, 1]
    size = blocks * block
    assert np.all((x >= -1e-9) & (x <= size + 1e-9) & (y >= -1e-9) & (y <= size + 1e-9))
    off_x = np.abs(x - block * np.round(x / block))
    off_y = np.abs(y - block * np.round(y / block))
    # a rounded corner leaves the street lines by at most r (1 - 1/sqrt 2)
    assert np.all(np.minimum(off_x, off_y) <= radius * (1.0 - np.sqrt(0.5)) + 1e-6)
    # it turns, on arcs: the heading changes, and never jumps (no U-turns)
    turn = np.abs(se2.relative_motions(drive.truth_w)[:, 2])
    assert np.all(turn <= drive.meta["step_m"] / radius + 1e-9) and turn.sum() > np.pi


def test_start_is_mid_street_and_frames_are_consistent():
    drive = sim.street_grid_drive(200.0, 7)
    angle, t = drive.T_NW
    np.testing.assert_array_equal(se2.transform_poses(drive.truth_n, angle, t), drive.truth_w)
    np.testing.assert_allclose(drive.truth_n[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(drive.vo_n[0], drive.truth_n[0])
    np.testing.assert_allclose(se2.integrate(drive.vo_relative, drive.vo_n[0]), drive.vo_n)
    # the start: halfway along a block, heading along the street
    start = drive.truth_w[0]
    assert sorted(np.mod(start[:2], 100.0).round(9).tolist()) == [0.0, 50.0]
    assert abs(np.sin(2.0 * start[2])) < 1e-12
    # a station at every intersection, named by column and row, in W and N
    assert len(drive.stations_w) == 81 and drive.stations_w["s_03_05"] == (300.0, 500.0)
    for sid, xy in drive.stations_n.items():
        np.testing.assert_allclose(
            se2.transform_poses(np.array([xy]), angle, t)[0], drive.stations_w[sid], atol=1e-9
        )


@pytest.mark.parametrize("coverage", [30.0, 70.0, 120.0])
def test_ranges_follow_the_single_link_rule_within_coverage(coverage, monkeypatch):
    # small chunks, so the link is carried across chunk boundaries many times
    monkeypatch.setattr(drives, "_GRID_CHUNK", 41)
    drive = sim.street_grid_drive(600.0, 3, coverage_radius=coverage, blocks=4)
    ids, dist = _distances_w(drive)
    link = _links(drive, ids)
    k = drive.range_keyframes
    assert np.all(np.diff(k) > 0)
    assert np.all(dist[k, link[k]] <= coverage + 1e-9)
    # no range only when no station is in coverage
    assert np.all((link >= 0) == np.any(dist <= coverage, axis=1))
    # the station changes only when the previous one has left coverage; a new link is the
    # nearest station in coverage
    for i in range(1, len(link)):
        prev, cur = link[i - 1], link[i]
        if prev >= 0 and dist[i, prev] <= coverage:
            assert cur == prev
        elif cur >= 0:
            assert dist[i, cur] == pytest.approx(dist[i][dist[i] <= coverage].min())
    # exactly the protocol of single_link over all stations
    np.testing.assert_array_equal(link, sim.single_link(dist, coverage))
    times = [row[0] for row in drive.range_rows]
    np.testing.assert_array_equal(times, drive.times[k])
    np.testing.assert_array_equal(drive.range_sigmas, 0.3)


def test_dead_zones_between_intersections():
    drive = sim.street_grid_drive(600.0, 4)
    ranged = np.zeros(len(drive.times), dtype=bool)
    ranged[drive.range_keyframes] = True
    assert 0.4 < ranged.mean() < 0.8
    # runs of keyframes with no range: ~40 m between the 30 m circles of a 100 m block
    edges = np.flatnonzero(np.diff(np.concatenate([[1], ranged.astype(int), [1]])))
    gaps = (edges[1::2] - edges[::2]) * drive.meta["step_m"]
    assert len(gaps) > 10 and np.median(gaps) == pytest.approx(40.0, abs=5.0)
    # one station per contact window (a circle holds one intersection), the next window is
    # another intersection (no U-turns), and the small grid is revisited
    window = np.cumsum(np.diff(np.concatenate([[0], ranged.astype(int)])) == 1)[ranged]
    sid = np.array([row[1] for row in drive.range_rows])
    per_window = [set(sid[window == w]) for w in np.unique(window)]
    assert all(len(s) == 1 for s in per_window)
    order = [s.pop() for s in per_window]
    assert all(a != b for a, b in zip(order[:-1], order[1:], strict=True))
    assert len(set(order)) < len(order)


def test_noise_free_ranges_are_scaled_and_biased_distances():
    drive = sim.street_grid_drive(300.0, 6, sigma=0.0, bias=0.7, scale=0.01)
    ids, dist = _distances_w(drive)
    link = _links(drive, ids)
    k = drive.range_keyframes
    rho = np.array([row[2] for row in drive.range_rows])
    np.testing.assert_allclose(rho, 1.01 * dist[k, link[k]] + 0.7, rtol=1e-12, atol=1e-9)
    for sid in {row[1] for row in drive.range_rows}:
        kf, r = drive.ranges_of(sid)
        sx, sy = drive.stations_n[sid]
        d = np.hypot(drive.truth_n[kf, 0] - sx, drive.truth_n[kf, 1] - sy)
        np.testing.assert_array_equal(r, 1.01 * d + 0.7)


def test_noise_and_outliers():
    drive = sim.street_grid_drive(600.0, 8, sigma=0.3, outlier_fraction=0.1)
    ids, dist = _distances_w(drive)
    link = _links(drive, ids)
    k = drive.range_keyframes
    err = np.array([row[2] for row in drive.range_rows]) - dist[k, link[k]]
    outlier = err > 3.0
    assert abs(outlier.mean() - 0.1) < 0.02
    assert abs(err[~outlier].std() - 0.3) < 0.03 and abs(err[~outlier].mean()) < 0.03


def test_same_seed_same_drive_other_seed_other_drive():
    a, b = sim.street_grid_drive(240.0, 9), sim.street_grid_drive(240.0, 9)
    c = sim.street_grid_drive(240.0, 10)
    for name in ("times", "truth_n", "truth_w", "vo_n", "vo_relative", "range_keyframes"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.range_rows == b.range_rows and a.stations_w == b.stations_w
    np.testing.assert_array_equal(a.T_NW[1], b.T_NW[1])
    assert not np.array_equal(a.truth_w, c.truth_w)


def test_vo_drift_grows_with_distance():
    errors = np.array(
        [
            np.hypot(*(d.vo_n[:, :2] - d.truth_n[:, :2]).T)
            for d in (sim.street_grid_drive(400.0, seed, vo_fraction=0.02) for seed in range(12))
        ]
    )
    mean = errors.mean(axis=0)
    quarters = [mean[i * 200 : (i + 1) * 200].mean() for i in range(4)]
    assert quarters[0] < quarters[1] < quarters[2] < quarters[3]
    assert mean[-1] > 3.0 * mean[100]


def test_bad_arguments():
    with pytest.raises(ValueError):
        sim.street_grid_drive(0.4)
    with pytest.raises(ValueError):
        sim.street_grid_drive(60.0, blocks=0)
    with pytest.raises(ValueError):
        sim.street_grid_drive(60.0, turn_radius_m=60.0)


def test_a_drive_that_hears_no_station_has_no_ranges():
    """1 s from mid-street (50 m from every corner): the dead zone, not an error."""
    drive = sim.street_grid_drive(1.0, 0)
    assert len(drive.times) == 2 and len(drive.range_rows) == 0
    assert len(drive.stations_w) == 81
