"""Integrity: faults are flagged, fault-free data pass, protection levels are what they claim."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import sparse, stats

from singlelink.factors import protection_levels, simulation, solve_session
from singlelink.factors.datasets.plaza import load_plaza, single_link_mask
from singlelink.factors.fault_detection import (
    DETECTION_POWER,
    FaultHypothesis,
    bias_parts,
    detectable_noncentrality,
    glr,
    glr_all,
    minimal_detectable,
    run_tests,
)
from singlelink.factors.fusion import odometry_sigmas
from singlelink.factors.linear_system import WhitenedSystem
from singlelink.factors.se2 import relative_motions
from singlelink.factors.simulation import bias_station, displace_station, scale_vo
from tests.factor_helpers import inside95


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
        result = _solve(simulation.two_station_drive(100 + seed))
        assert result.integrity is not None
        flagged += not result.integrity.consistent
    assert flagged <= 1  # per-test false alarm 1e-3, a handful of tests per run


def test_misidentified_station_is_flagged() -> None:
    for seed in range(5):
        drive = simulation.two_station_drive(200 + seed)
        # the radio reports B's ranges as coming from a third, known station C
        c = np.asarray(drive.stations_w["B"]) + np.array([6.0, -4.0])
        stations = {**drive.stations_w, "C": tuple(c)}
        rows = [(t, "C" if s == "B" else s, r) for t, s, r in drive.range_rows]
        result = _solve(drive, rows, stations)
        assert result.status == "resolved"
        assert result.integrity is not None and not result.integrity.consistent
        assert "flag" not in result.message or result.integrity.flags


def test_moved_station_is_flagged() -> None:
    drive = simulation.two_station_drive(300)
    moved = {**drive.stations_w, "A": tuple(np.asarray(drive.stations_w["A"]) + [3.0, 0.0])}
    result = _solve(drive, stations=moved)
    assert result.integrity is not None and not result.integrity.consistent


def test_vo_jump_inside_a_contact_window_is_flagged() -> None:
    """The VO motion that jumped is named, at the noise the user states and with the noise
    calibrated from these 49 ranges (the default): the ranges the jump spoils are gross
    outliers, which the calibration leaves out, so the range sigma stays within 2x."""
    drive = simulation.two_station_drive(400)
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


# --- the calibrated heavy-tailed model: nominal drives pass, named faults fire (issue 13) ---

HEAVY = {"sigma": 0.3, "bias": 0.3, "scale": 0.05, "outlier_fraction": 0.03}


def _grid(seed: int) -> simulation.StreetGridDrive:
    return simulation.street_grid_drive(120.0, seed, **HEAVY)  # type: ignore[arg-type]


def test_glr_statistic_is_the_chi_square_drop_of_the_refit() -> None:
    """On a linear system the GLR statistic is exactly the drop of the residual sum of squares
    when the fault's parameters are estimated with the unknowns, and f_hat their estimate."""
    rng = np.random.default_rng(5)
    a = rng.normal(size=(40, 6))
    b = rng.normal(size=40)
    x = np.linalg.lstsq(a, b, rcond=None)[0]
    b = b - a @ x  # at the solution: A^T b = 0, as after a converged solve
    n_inv = np.linalg.inv(a.T @ a)
    system = WhitenedSystem(sparse.csr_matrix(a), b, np.arange(41), lambda v: n_inv @ v)
    rows = np.array([3, 7, 8, 20, 31])
    cols = rng.normal(size=(5, 2))
    t, est, _ = glr(system, FaultHypothesis("station_position", "s", (0, 1), rows, cols))
    f = np.zeros((40, 2))
    f[rows] = cols
    full = np.linalg.lstsq(np.hstack([a, f]), b, rcond=None)[0]
    drop = b @ b - np.sum((b - np.hstack([a, f]) @ full) ** 2)
    assert t == pytest.approx(drop, rel=1e-10)
    np.testing.assert_allclose(est, full[6:], rtol=1e-9)


def test_batched_glrs_are_each_the_chi_square_drop_of_its_refit(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """glr_all, its solves split into chunks of whole hypotheses (1- and 2-dof mixed), gives
    each hypothesis the drop of the residual sum of squares of its own refit, from a point that
    is not the solution (A^T b != 0), and one untestable direction None."""
    from singlelink.factors import fault_detection

    monkeypatch.setattr(fault_detection, "SOLVE_COLUMNS", 3)
    rng = np.random.default_rng(11)
    a, b = rng.normal(size=(60, 6)), rng.normal(size=60)
    n_inv = np.linalg.inv(a.T @ a)
    system = WhitenedSystem(sparse.csr_matrix(a), b, np.arange(61), lambda v: n_inv @ v)
    hyps = [
        FaultHypothesis(
            "station_bias", str(i), (0, 1), rng.choice(60, 8, replace=False),
            rng.normal(size=(8, 1 + i % 2)),
        )
        for i in range(7)
    ]  # fmt: skip
    hyps.append(FaultHypothesis("vo_scale", "a", (0, 1), np.arange(60), a[:, :1]))
    out = glr_all(system, hyps)
    assert out[-1] is None  # a column of A: the solution already estimates it
    rss = np.sum((b - a @ np.linalg.lstsq(a, b, rcond=None)[0]) ** 2)
    for h, res in zip(hyps[:-1], out[:-1], strict=True):
        f = np.zeros((60, h.columns.shape[1]))
        f[h.rows] = h.columns
        af = np.hstack([a, f])
        drop = rss - np.sum((b - af @ np.linalg.lstsq(af, b, rcond=None)[0]) ** 2)
        assert res is not None and res[0] == pytest.approx(drop, rel=1e-9)


def _linear_system(rng: np.random.Generator, rows: int = 40, unknowns: int = 6):
    a = rng.normal(size=(rows, unknowns))
    n_inv = np.linalg.inv(a.T @ a)
    return a, WhitenedSystem(
        sparse.csr_matrix(a), np.zeros(rows), np.arange(rows + 1), lambda v: n_inv @ v
    )


def test_bias_parts_are_the_window_and_the_steps_at_each_break() -> None:
    """The whole window, then before / from each break by count in time order, parts with fewer
    than MIN_STATION_RANGES left out (exact)."""
    ranges = np.array([10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25])
    times = np.arange(16.0)[::-1]  # the rows in reverse time order
    parts = bias_parts(ranges, times, breaks=(0.25, 0.5))
    by_time = ranges[::-1]
    expected = [by_time, by_time[4:], by_time[:8], by_time[8:]]  # [:4] has 4 < 6 ranges
    assert [p.tolist() for p in parts] == [np.sort(e).tolist() for e in expected]


def test_a_bias_step_part_way_through_a_plaza_station_is_detected_and_named() -> None:
    """Signed Plaza1 at R 20 m, beacon 0's ranges 3 m long from a quarter of its contact time
    on (100 of its 126 ranges; a test of its whole window or second half sees 0.4 m of it): the
    step at the nearest break fires and names beacon 0, the estimate within 3 sigma of 3 m."""
    from singlelink.factors.datasets.plaza import with_backward_steps_signed

    d = with_backward_steps_signed(load_plaza("Plaza1"))
    rows = d.range_rows(single_link_mask(d, 20.0))
    t = np.array([r[0] for r in rows if int(r[1]) == 0])
    onset = t.min() + 0.25 * (t.max() - t.min())
    sigmas = np.tile([0.02, 0.02, 0.002], (len(d.motions), 1))
    r = solve_session(
        d.times, d.dead_reckoning(), bias_station(rows, 0, 3.0, onset), d.beacons,
        odometry_sigmas_n=sigmas, covariances=False,
    )  # fmt: skip
    assert r.integrity is not None and not r.integrity.consistent
    fired = max(r.integrity.detected, key=lambda f: f.statistic / f.threshold)
    assert (fired.kind, fired.subject) == ("station_bias", "0")
    assert abs(fired.estimate[0] - 3.0) < 3.0 * fired.sigma[0]
    assert fired.mdb < 3.0


def test_detectable_noncentrality_is_baardas_lambda() -> None:
    """lambda_0 of one dof at alpha 5 % and power 80 % is Baarda's 7.85 (= (1.96 + 0.84)^2 up
    to the far tail), and a power the central chi-square already has needs none."""
    assert detectable_noncentrality(stats.chi2.isf(0.05, 1), 1, 0.8) == pytest.approx(
        7.849, abs=1e-3
    )
    lam = detectable_noncentrality(30.0, 2)
    assert stats.ncx2.sf(30.0, 2, lam) == pytest.approx(DETECTION_POWER, abs=1e-9)
    assert detectable_noncentrality(1e-3, 1) == 0.0
    with pytest.raises(ValueError, match="power"):
        detectable_noncentrality(3.0, 1, 1.0)


@pytest.mark.parametrize("dof", [1, 2])
def test_a_fault_of_its_minimal_detectable_size_fires_the_test_at_the_stated_power(
    dof: int,
) -> None:
    """On a linear system with unit Gaussian noise, a fault of the reported MDB along its worst
    direction fires the GLR test in DETECTION_POWER of the draws; half of it far less often; a
    larger one in any direction at least as often."""
    rng = np.random.default_rng(11)
    a, system = _linear_system(rng)
    rows = np.array([2, 5, 9, 17, 23, 30, 33])
    hyp = FaultHypothesis("station_position", "s", (0, 1), rows, rng.normal(size=(len(rows), dof)))
    (test,) = run_tests(system, [hyp], false_alarm=1e-3)
    _, _, cov = glr(system, hyp)  # type: ignore[misc]
    assert test.mdb == pytest.approx(minimal_detectable(cov, test.threshold), rel=1e-12)
    worst = np.linalg.eigh(cov)[1][:, -1]
    f = np.zeros((40, dof))
    f[rows] = hyp.columns

    def fired(size: float, direction: np.ndarray, draws: int = 4000) -> float:
        noise = rng.normal(size=(draws, 40)) + size * (f @ direction)
        hits = 0
        for b in noise:
            moved = WhitenedSystem(system.a, b, system.starts, system.solve)
            hits += glr(moved, hyp)[0] > test.threshold  # type: ignore[index]
        return hits / draws

    assert fired(test.mdb, worst) == pytest.approx(DETECTION_POWER, abs=0.012)
    assert fired(0.5 * test.mdb, worst) < 0.6
    other = rng.normal(size=dof)
    assert fired(1.2 * test.mdb, other / np.linalg.norm(other)) > DETECTION_POWER


def test_nominal_heavy_tailed_drives_pass_and_their_levels_bound_the_error() -> None:
    """8 drives, a radio with a bias, a 5 % scale error and 3 % NLOS outliers, nothing about
    the noise given: no protection level (1e-5) exceeded in 1,920 poses, at most one drive with
    an alarm (measured on 1,000 drives: bench/results/integrity.md), the 95 % ellipses of the
    accuracy covariances hold 88-99 % of the poses (errors within a drive are correlated: a
    wide bound), and those of the protection levels' covariances at least as many."""
    alarms = inside = inside_world = poses = 0
    for seed in range(8):
        d = _grid(seed)
        r = solve_session(d.times, d.vo_n, d.range_rows, d.stations_w)
        assert r.status == "resolved" and r.integrity is not None
        alarms += not r.integrity.consistent
        err = r.world_poses[:, :2] - d.truth_w[:, :2]
        assert np.all(np.hypot(*err.T) <= protection_levels(r.world_covariances, 1e-5))
        assert r.accuracy_covariances is not None
        inside += inside95(err, r.accuracy_covariances)
        inside_world += inside95(err, r.world_covariances)
        poses += len(err)
    assert alarms <= 1
    assert 0.88 <= inside / poses <= 0.99
    assert inside_world >= inside


def _first_later_station(d: simulation.StreetGridDrive) -> tuple[str, float]:
    first: dict[str, float] = {}
    for t, sid, _ in d.range_rows:
        first.setdefault(sid, t)
    sid = min((s for s, t in first.items() if t >= 30.0), key=lambda s: first[s])
    return sid, first[sid]


@pytest.mark.parametrize("kind", ["station", "nlos", "vo_scale"])
def test_injected_faults_raise_an_alarm(kind: str) -> None:
    """A station's coordinates 5 m off, its ranges 3 m long (NLOS) from its first range, or
    the VO 5 % long for 100 m: alarms on at least 4 of 5 drives, and the alarmed poses include
    the faulted stretch."""
    detected = 0
    for seed in range(5):
        d = _grid(50 + seed)
        sid, onset = _first_later_station(d)
        poses, rows, stations = d.vo_n, d.range_rows, d.stations_w
        if kind == "station":
            stations = displace_station(stations, sid, (3.0, -4.0))
        elif kind == "nlos":
            rows = bias_station(rows, sid, 3.0, onset)
        else:
            onset = 40.0
            k0 = int(np.searchsorted(d.times, onset))
            poses = scale_vo(poses, 0.05, k0, k0 + 40)
        r = solve_session(d.times, poses, rows, stations, covariances=False)
        assert r.integrity is not None
        if not r.integrity.consistent:
            detected += 1
            assert r.integrity.alarms[int(np.searchsorted(d.times, onset))]
    assert detected >= 4


def test_nominal_plaza_drive_passes_and_a_moved_beacon_is_found() -> None:
    """The real Plaza2 drive at 30 m coverage: no alarm, no pose outside its protection level;
    with one beacon's coordinates 5 m off, an alarm."""
    data = load_plaza("Plaza2")
    rows = data.range_rows(single_link_mask(data, 30.0))
    sig = np.tile([0.02, 0.02, 0.002], (len(data.motions), 1))
    args = (data.times, data.dead_reckoning(), rows)
    r = solve_session(*args, data.beacons, odometry_sigmas_n=sig)
    assert r.integrity is not None and r.integrity.consistent, r.integrity.flags
    err = np.hypot(*(r.world_poses[:, :2] - data.gt_xy).T)
    assert np.all(err <= r.integrity.protection_levels)
    moved = displace_station(data.beacons, 5, (3.0, 4.0))
    faulted = solve_session(*args, moved, odometry_sigmas_n=sig, covariances=False)
    assert faulted.integrity is not None and not faulted.integrity.consistent


def test_the_report_says_what_its_noise_levels_stand_on() -> None:
    """A 40 s drive whose VO level the ranges cannot calibrate (redundancy ~1): with nothing
    stated the protection levels rest on the library's VO model, and the report says so."""
    d = simulation.two_station_drive(3)
    args = (d.times, d.vo_n, d.range_rows, d.stations_w)
    assumed = solve_session(*args)
    assert assumed.noise is not None and assumed.noise.vo_status == "not_observable"
    assert assumed.integrity is not None and assumed.integrity.noise_levels == "assumed"
    assert "not observable" in assumed.message
    sig = odometry_sigmas(relative_motions(d.vo_n))
    stated = solve_session(*args, odometry_sigmas_n=sig)
    assert stated.integrity is not None and stated.integrity.noise_levels == "stated"
    grid = simulation.street_grid_drive(300.0, 1)
    found = solve_session(grid.times, grid.vo_n, grid.range_rows, grid.stations_w)
    assert found.integrity is not None and found.integrity.noise_levels == "calibrated"
