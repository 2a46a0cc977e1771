"""The fold of a range at a station passed through: passes, moved stations, and protection levels
that hold where the route crosses a station."""

from __future__ import annotations

import numpy as np
import pytest

from singlelink.factors import fusion, protection_levels, simulation, solve_session
from singlelink.factors.range_fold import fold_stations, fold_z, passes

HEAVY = {"sigma": 0.3, "bias": 0.3, "scale": 0.05, "outlier_fraction": 0.03}
# street-grid drives (bench.integrity's family) whose route crosses a station and whose
# linearised protection levels (1e-5) it exceeded: 6, 16 and 26 poses (bench/results/integrity.md)
THROUGH_A_STATION = (67, 363, 609)


def test_passes_split_at_another_station_and_at_a_gap() -> None:
    ids = ["a", "a", "a", "b", "b", "a", "a", "a"]
    kf = [0, 1, 2, 3, 4, 5, 6, 40]
    got = [p.tolist() for p in passes(ids, kf, max_gap=20)]
    assert got == [[0, 1, 2], [3, 4], [5, 6], [7]]


def _straight_pass(offset: float, half_length: float = 20.0, step: float = 2.5) -> np.ndarray:
    x = np.arange(-half_length, half_length + 1e-9, step)
    return np.column_stack([x, np.full_like(x, offset)])


def test_a_pass_within_reach_of_the_fold_has_its_station_on_the_path() -> None:
    """Estimated 1.5 m beside a station the ranges (0.3 m) cannot tell from 0 m: the covariance
    is linearised with the station on the path (the pass gives no across-track information)."""
    pos = _straight_pass(1.5)
    m = len(pos)
    st = np.zeros((m, 2))
    moved = fold_stations(pos, st, np.full(m, 0.3), np.ones(m), ["s"] * m, np.arange(m))
    np.testing.assert_allclose(moved, np.tile([0.0, 1.5], (m, 1)), atol=1e-12)


def test_a_resolved_pass_moves_its_station_by_the_likelihood_ratio_bound() -> None:
    """30 m beside the station: ``c_low² = ĉ² - 2 z ĉ σ_c`` with ``σ_c`` from the station's own
    ranges along the normal; the move is ``ĉ - c_low`` towards the path."""
    pos = _straight_pass(30.0)
    m = len(pos)
    sig = np.full(m, 0.3)
    moved = fold_stations(pos, np.zeros((m, 2)), sig, np.ones(m), ["s"] * m, np.arange(m))
    r = np.hypot(*pos.T)
    sigma_c = 1.0 / np.sqrt(np.sum((30.0 / r) ** 2 / sig**2))
    c_low = np.sqrt(30.0**2 - 2.0 * fold_z() * 30.0 * sigma_c)
    np.testing.assert_allclose(moved[:, 1], 30.0 - c_low, rtol=1e-12)
    np.testing.assert_allclose(moved[:, 0], 0.0, atol=1e-12)
    assert 0.0 < 30.0 - c_low < 0.5


def test_outliers_weigh_as_the_kernel_weighs_them_and_an_empty_pass_is_left_alone() -> None:
    pos = _straight_pass(30.0)
    m = len(pos)
    sig = np.full(m, 0.3)
    ids, kf = ["s"] * m, np.arange(m)
    full = fold_stations(pos, np.zeros((m, 2)), sig, np.ones(m), ids, kf)
    half = fold_stations(pos, np.zeros((m, 2)), sig, np.full(m, 0.5), ids, kf)
    none = fold_stations(pos, np.zeros((m, 2)), sig, np.zeros(m), ids, kf)
    assert half[0, 1] > full[0, 1] > 0.0
    np.testing.assert_array_equal(none, np.zeros((m, 2)))


def _grid(seed: int) -> simulation.StreetGridDrive:
    return simulation.street_grid_drive(120.0, seed, **HEAVY)  # type: ignore[arg-type]


def _max_ratio(d: simulation.StreetGridDrive) -> float:
    r = solve_session(d.times, d.vo_n, d.range_rows, d.stations_w)
    assert r.status == "resolved"
    err = np.hypot(*(r.world_poses[:, :2] - d.truth_w[:, :2]).T)
    return float(np.max(err / protection_levels(r.world_covariances, 1e-5)))


@pytest.mark.parametrize("seed", THROUGH_A_STATION)
def test_protection_levels_hold_where_the_route_crosses_a_station(
    seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the fold, every pose's error is within its 1e-5 level; linearised at the estimate
    (the station where it is), the same drive exceeds it."""
    d = _grid(seed)
    assert _max_ratio(d) < 0.8
    monkeypatch.setattr(fusion, "_fold_stations", lambda *args: None)
    assert _max_ratio(d) > 1.0


def test_accuracy_covariances_are_the_ones_at_the_estimate(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the fold moves a station, ``world_covariances`` (protection levels) are wider than
    ``accuracy_covariances`` (95 % ellipses) across the pass, and the latter are exactly those of
    the same solution linearised at the estimate; where it moves none, the two are one array."""
    d = _grid(THROUGH_A_STATION[0])
    folded = solve_session(d.times, d.vo_n, d.range_rows, d.stations_w)
    acc, world = folded.accuracy_covariances, folded.world_covariances
    assert acc is not None and acc.shape == world.shape
    widest = np.argmax(
        np.trace(world[:, :2, :2], axis1=1, axis2=2) / np.trace(acc[:, :2, :2], axis1=1, axis2=2)
    )
    assert np.trace(world[widest, :2, :2]) > 2.0 * np.trace(acc[widest, :2, :2])
    monkeypatch.setattr(fusion, "_fold_stations", lambda *args: None)
    plain = solve_session(d.times, d.vo_n, d.range_rows, d.stations_w)
    np.testing.assert_allclose(plain.world_poses, folded.world_poses, atol=1e-9)
    np.testing.assert_allclose(acc, plain.world_covariances, rtol=1e-9, atol=1e-12)
    assert plain.accuracy_covariances is plain.world_covariances


def test_accuracy_covariances_can_be_left_out() -> None:
    """``accuracy_covariances=False`` (what the service's whole solves ask) skips the second
    marginal solve and leaves every other output as it was."""
    d = _grid(THROUGH_A_STATION[0])
    full = solve_session(d.times, d.vo_n, d.range_rows, d.stations_w)
    lean = solve_session(d.times, d.vo_n, d.range_rows, d.stations_w, accuracy_covariances=False)
    assert lean.accuracy_covariances is None and full.accuracy_covariances is not None
    np.testing.assert_array_equal(lean.world_poses, full.world_poses)
    np.testing.assert_array_equal(lean.world_covariances, full.world_covariances)
