"""Anchor detection in N (Eq. 7-12): exactness, statistics with fixed seeds, observability."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from singlelink.factors import anchor as anchor_module
from singlelink.factors import anchor_crlb, estimate_anchor, se2
from singlelink.factors import simulation as sim
from singlelink.factors.anchor import mirror_threshold
from singlelink.factors.anchor_joint import solve_graph
from singlelink.factors.robust import Kernel

STATION = np.array([20.0, -20.0])
# the Table 1 geometry: a gentle 40 m left curve from the N origin
TABLE1 = sim.trajectory("arc", 40.0, radius_m=80.0)
# a long contact window: a square drive around the station, ranges from 4 to 20 m
SQUARE = sim.from_waypoints([(0, 0), (30, 0), (30, 30), (0, 30), (0, 5)], 1.0, 6.0)
SQUARE_STATION = np.array([15.0, 12.0])


def converged(est, truth_station, crlb):
    """The bench's definition: status ok, optimiser converged, error within
    max(2 m, 3 x the CRLB's largest std)."""
    gate = max(2.0, 3.0 * np.sqrt(np.linalg.eigvalsh(crlb).max()))
    return bool(
        est.status == "ok" and est.converged and np.linalg.norm(est.position - truth_station) < gate
    )


def exact_ranges(poses, station):
    return np.hypot(poses[:, 0] - station[0], poses[:, 1] - station[1])


@pytest.mark.parametrize("parameterization", ["polar", "cartesian"])
def test_exact_recovery_on_noise_free_data(parameterization):
    rho = exact_ranges(TABLE1, STATION)
    est = estimate_anchor(TABLE1[:, :2], rho, 1.0, parameterization=parameterization)
    assert est.status == "ok" and est.converged
    np.testing.assert_allclose(est.position, STATION, atol=1e-6)
    np.testing.assert_allclose(est.polar[0], np.linalg.norm(STATION), atol=1e-6)
    np.testing.assert_allclose(est.polar[1], np.arctan2(-20.0, 20.0), atol=1e-8)
    assert est.cost < 1e-12 and est.n_used == len(rho)
    # noise-free: the covariance is the information bound of the geometry
    np.testing.assert_allclose(est.covariance, est.crlb, rtol=1e-6)


def test_exact_recovery_joint_and_with_bias():
    rho = exact_ranges(SQUARE, SQUARE_STATION)
    rel = se2.relative_motions(SQUARE)
    sig = sim.vo_sigmas_array(rel)
    joint = estimate_anchor(SQUARE, rho, 0.1, odometry=(rel, sig))
    assert joint.mode == "joint" and joint.status == "ok"
    np.testing.assert_allclose(joint.position, SQUARE_STATION, atol=1e-6)
    np.testing.assert_allclose(joint.poses, SQUARE, atol=1e-6)
    for odometry in (None, (rel, sig)):
        biased = estimate_anchor(SQUARE, rho + 1.5, 0.1, estimate_bias=True, odometry=odometry)
        assert biased.bias_status == "estimated" and biased.status == "ok"
        np.testing.assert_allclose(biased.bias, 1.5, atol=1e-6)
        np.testing.assert_allclose(biased.position, SQUARE_STATION, atol=1e-6)
        assert 0.0 < biased.bias_std < 0.1


def test_numpy_fixed_pose_path_matches_the_gtsam_graph():
    rng = np.random.default_rng(3)
    vo, _, _ = sim.vo_drift(TABLE1, 0.01, rng)
    _, rho = sim.ranges(TABLE1, STATION, rng, sigma=1.0)
    for robust in (None, "huber"):
        est = estimate_anchor(vo, rho, 1.0, robust=robust)
        kernel = Kernel.parse(robust)
        ref = solve_graph(vo, np.arange(len(vo)), rho, np.ones(len(rho)), est.polar, kernel)
        # started at the numpy answer, the graph stays there: the same minimum and cost
        np.testing.assert_allclose(ref.station, est.position, atol=1e-6)
        np.testing.assert_allclose(ref.cost, est.cost, rtol=1e-6)
        np.testing.assert_allclose(ref.covariance, est.covariance, rtol=1e-4, atol=1e-9)
        # and from a far start the graph reaches the same point
        far = solve_graph(
            vo, np.arange(len(vo)), rho, np.ones(len(rho)), np.array([rho[0], -0.5]), kernel
        )
        np.testing.assert_allclose(far.station, est.position, atol=1e-5)


def test_seeded_monte_carlo_converges_at_least_98_percent():
    rng = np.random.default_rng(2024)
    crlb = anchor_crlb(
        TABLE1, STATION, 1.0, odometry_cov=sim.vo_sigmas_array(se2.relative_motions(TABLE1))
    )
    hits, errors, nees = 0, [], []
    for _ in range(100):
        vo, _, _ = sim.vo_drift(TABLE1, 0.01, rng)
        _, rho = sim.ranges(TABLE1, STATION, rng, sigma=1.0)
        est = estimate_anchor(vo, rho, 1.0)
        if converged(est, STATION, crlb):
            hits += 1
            err = est.position - STATION
            errors.append(err)
            nees.append(err @ np.linalg.solve(est.covariance, err))
    assert hits >= 98
    rmse = np.sqrt(np.mean(np.square(errors), axis=0))
    assert np.all(rmse <= 1.3 * np.sqrt(np.diag(crlb)))
    # an honest covariance: the mean NEES of 100 runs has a std of about 0.2 around 2
    assert 1.5 < np.mean(nees) < 2.8


def test_collinear_motion_is_not_observable_with_both_mirror_candidates():
    line = sim.trajectory("straight", 30.0)
    rho = exact_ranges(line, STATION) + np.random.default_rng(0).normal(0, 0.05, len(line))
    for kwargs in ({}, {"parameterization": "cartesian"}):
        est = estimate_anchor(line[:, :2], rho, 0.05, **kwargs)
        assert est.status == "not_observable" and not est.converged
        assert np.all(np.isnan(est.position))
        assert len(est.candidates) == 2
        found = sorted(est.candidates.tolist(), key=lambda c: c[1])
        np.testing.assert_allclose(found[0], STATION, atol=0.2)
        np.testing.assert_allclose(found[1], STATION * [1, -1], atol=0.2)


def test_station_on_the_line_of_motion_is_not_observable():
    line = sim.trajectory("straight", 10.0)
    station = np.array([40.0, 0.0])
    est = estimate_anchor(line[:, :2], exact_ranges(line, station), 0.1)
    assert est.status == "not_observable"


def test_standing_still_is_not_observable():
    rho = 5.0 + np.random.default_rng(0).normal(0, 0.1, 10)
    est = estimate_anchor(np.zeros((10, 2)), rho, 0.1)
    assert est.status == "not_observable" and "near singular" in est.message


def test_bad_options_raise():
    rho = exact_ranges(TABLE1, STATION)
    with pytest.raises(ValueError, match="robust"):
        estimate_anchor(TABLE1[:, :2], rho, 1.0, robust="tukey")
    with pytest.raises(ValueError, match="hypotheses"):
        estimate_anchor(TABLE1[:, :2], rho, 1.0, hypotheses=0)
    with pytest.raises(ValueError, match="parameterization"):
        estimate_anchor(TABLE1[:, :2], rho, 1.0, parameterization="spherical")


def test_fewer_than_three_ranges_is_insufficient_data():
    est = estimate_anchor(TABLE1[:2, :2], exact_ranges(TABLE1[:2], STATION), 1.0)
    assert est.status == "insufficient_data" and not est.converged and est.n_used == 2
    assert np.all(np.isnan(est.position))
    est = estimate_anchor(TABLE1, exact_ranges(TABLE1[[3, 9]], STATION), 1.0, keyframes=[3, 9])
    assert est.status == "insufficient_data"


@pytest.mark.parametrize("bad", [np.nan, np.inf, -1.0])
def test_bad_ranges_raise_naming_the_first_bad_index(bad):
    rho = exact_ranges(TABLE1, STATION)
    rho[[3, 7]] = bad
    with pytest.raises(ValueError, match=r"ranges\[3\]"):
        estimate_anchor(TABLE1[:, :2], rho, 1.0)


def test_bad_shapes_and_positions_raise():
    rho = exact_ranges(TABLE1, STATION)
    with pytest.raises(ValueError, match="41 entries but positions has 40"):
        estimate_anchor(TABLE1[:40, :2], rho, 1.0)
    pos = TABLE1[:, :2].copy()
    pos[5, 1] = np.nan
    with pytest.raises(ValueError, match=r"positions\[5\]"):
        estimate_anchor(pos, rho, 1.0)
    with pytest.raises(ValueError, match=r"sigma\[2\]"):
        estimate_anchor(TABLE1[:, :2], rho, np.r_[1.0, 1.0, 0.0, np.ones(38)])
    with pytest.raises(ValueError, match="one entry per range"):
        estimate_anchor(TABLE1[:, :2], rho, np.ones(3))
    with pytest.raises(ValueError, match=r"keyframes\[1\]"):
        estimate_anchor(TABLE1, rho[:3], 1.0, keyframes=[0, 41, 2])
    rel = se2.relative_motions(TABLE1)
    with pytest.raises(ValueError, match="relative motions"):
        estimate_anchor(TABLE1, rho, 1.0, odometry=(rel[:-1], np.ones((39, 3))))


def test_range_bias_recovered_within_three_sigma():
    rng = np.random.default_rng(8)
    hits = 0
    for _ in range(20):
        _, rho = sim.ranges(SQUARE, SQUARE_STATION, rng, sigma=0.1, bias=2.0)
        est = estimate_anchor(SQUARE[:, :2], rho, 0.1, estimate_bias=True)
        assert est.bias_status == "estimated" and est.status == "ok"
        hits += abs(est.bias - 2.0) < 3.0 * est.bias_std
    assert hits >= 19
    assert est.bias_std < 0.1


def test_bias_over_constant_ranges_is_reported_not_observable():
    # 10 m of a circle about a station 30 m away: every range is the same and the arc is too
    # short for a bias to be told from r (its std would be ~6 m)
    arc = sim.trajectory("arc", 10.0, radius_m=30.0)
    station = np.array([0.0, 30.0])
    rho = exact_ranges(arc, station) + 3.0 + np.random.default_rng(0).normal(0, 0.1, len(arc))
    est = estimate_anchor(arc[:, :2], rho, 0.1, estimate_bias=True)
    assert est.bias_status == "not_observable" and est.bias is None
    assert "not separable" in est.message
    # no 1e5 m answers: the bias-free fit, the range r absorbed the offset
    assert est.status == "ok"
    assert abs(est.polar[0] - 33.0) < 1.0


def test_robust_kernel_keeps_nlos_outliers_within_twice_the_clean_rmse():
    rng = np.random.default_rng(5)
    clean, dirty = [], []
    for _ in range(60):
        vo, _, _ = sim.vo_drift(TABLE1, 0.01, rng)
        seed = int(rng.integers(1 << 31))
        _, rho = sim.ranges(TABLE1, STATION, seed, sigma=1.0)
        _, rho_out = sim.ranges(TABLE1, STATION, seed, sigma=1.0, outlier_fraction=0.1)
        clean.append(estimate_anchor(vo, rho, 1.0).position - STATION)
        dirty.append(estimate_anchor(vo, rho_out, 1.0, robust="cauchy").position - STATION)
    rmse_clean = np.sqrt(np.mean(np.square(clean)))
    rmse_dirty = np.sqrt(np.nanmean(np.square(dirty)))
    assert rmse_dirty <= 2.0 * rmse_clean


def test_joint_mode_beats_fixed_poses_under_vo_drift():
    rng = np.random.default_rng(13)
    fixed, joint, nees = [], [], []
    for _ in range(15):
        vo, rel, sig = sim.vo_drift(SQUARE, 0.02, rng)
        _, rho = sim.ranges(SQUARE, SQUARE_STATION, rng, sigma=0.1)
        fixed.append(estimate_anchor(vo, rho, 0.1).position - SQUARE_STATION)
        est = estimate_anchor(vo, rho, 0.1, odometry=(rel, sig))
        err = est.position - SQUARE_STATION
        joint.append(err)
        nees.append(err @ np.linalg.solve(est.covariance, err))
    assert np.sqrt(np.mean(np.square(joint))) < 0.8 * np.sqrt(np.mean(np.square(fixed)))
    assert np.mean(nees) < 4.0


def test_joint_mode_accepts_window_positions_or_per_range_positions():
    rng = np.random.default_rng(21)
    vo, rel, sig = sim.vo_drift(SQUARE, 0.01, rng)
    idx, rho = sim.ranges(SQUARE, SQUARE_STATION, rng, sigma=0.1, coverage_radius=16.0)
    a = estimate_anchor(vo, rho, 0.1, keyframes=idx, odometry=(rel, sig))
    lo, hi = idx.min(), idx.max()
    window = (rel[lo:hi], sig[lo:hi])
    b = estimate_anchor(vo[lo : hi + 1], rho, 0.1, keyframes=idx - lo, odometry=window)
    # the session's format: one VO position per range, keyframes into the window
    c = estimate_anchor(vo[idx, :2], rho, 0.1, odometry=(*window, idx - lo))
    assert a.status == b.status == c.status == "ok"
    np.testing.assert_allclose(a.position, c.position, atol=1e-4)
    np.testing.assert_allclose(b.position, c.position, atol=1e-6)
    # the covariance is relative to the window's first (held) pose: a holds pose 0 of the
    # whole drive and so also carries the VO drift up to the window
    np.testing.assert_allclose(b.covariance, c.covariance, rtol=1e-4)
    assert np.all(np.linalg.eigvalsh(a.covariance - c.covariance) > 0.0)


def test_crlb_with_vo_noise_is_larger_than_with_known_poses():
    sig = sim.vo_sigmas_array(se2.relative_motions(SQUARE), fraction=0.02)
    known = anchor_crlb(SQUARE[:, :2], SQUARE_STATION, 0.1)
    joint = anchor_crlb(SQUARE, SQUARE_STATION, 0.1, odometry_cov=sig)
    assert np.all(np.linalg.eigvalsh(joint - known) > 0.0)
    full = np.stack([np.diag(s**2) for s in sig])
    np.testing.assert_allclose(
        anchor_crlb(SQUARE, SQUARE_STATION, 0.1, odometry_cov=full), joint, rtol=1e-10
    )


# ---------------------------------------------------------------------------------------------
# an "ok" only when the mirror image is rejected at the stated confidence

# a 40 m drive turning 6 degrees, one range per metre, the station 15 m to its right
NEAR_STRAIGHT = sim.from_segments([(40.0, np.radians(6.0) / 40.0)], 1.0)[:, :2]
NEAR_STATION = np.array([20.0, -15.0])


def reflect(points, station):
    """``station`` reflected across the principal line of ``points``."""
    mean = points.mean(axis=0)
    direction = np.linalg.svd(points - mean, full_matrices=False)[2][0]
    v = station - mean
    return mean + 2.0 * direction * (v @ direction) - v


def test_mirror_threshold_is_the_squared_normal_quantile_of_the_risk():
    assert mirror_threshold() == pytest.approx(3.090232306**2)  # risk 1e-3: 9.55
    assert mirror_threshold(0.0013498980316301) == pytest.approx(9.0)  # Phi(-3): the old 9
    for bad in (0.0, 0.5, -1e-3):
        with pytest.raises(ValueError, match="mirror_risk"):
            mirror_threshold(bad)


def test_mirror_preferred_by_less_than_the_threshold_is_not_observable():
    # ranges two thirds of the way from the station's to its mirror image's: the data prefer
    # the mirror side, by a Delta chi2 between the old fixed 9 and the derived 9.55
    mirror = reflect(NEAR_STRAIGHT, NEAR_STATION)
    rho = 0.33 * exact_ranges(NEAR_STRAIGHT, NEAR_STATION) + 0.67 * exact_ranges(
        NEAR_STRAIGHT, mirror
    )
    est = estimate_anchor(NEAR_STRAIGHT, rho, 0.3)
    assert est.status == "not_observable" and not est.converged
    assert np.all(np.isnan(est.position)) and "mirror image" in est.message
    assert len(est.candidates) == 2
    delta = 2.0 * (est.candidate_costs[1] - est.candidate_costs[0])
    assert 9.0 < delta < mirror_threshold()
    # best first: the mirror side, then the station's
    assert est.candidates[0][1] > 0.0 and est.candidates[1][1] < 0.0
    np.testing.assert_allclose(est.candidates[1], NEAR_STATION, atol=0.2)
    # the old threshold, still accepted explicitly, answered "ok" at the mirror side
    old = estimate_anchor(NEAR_STRAIGHT, rho, 0.3, ambiguity_chi2=9.0)
    assert old.status == "ok" and old.position[1] > 0.0
    # and so does a stated risk of 2e-3 (T = 8.3)
    assert estimate_anchor(NEAR_STRAIGHT, rho, 0.3, mirror_risk=2e-3).status == "ok"


def test_an_unseparated_bias_stays_in_the_covariance():
    # the constant-range arc of test_bias_over_constant_ranges_is_reported_not_observable: r
    # absorbs the 3 m bias; the answer's 99.9 % ellipse must still hold the station
    arc = sim.trajectory("arc", 10.0, radius_m=30.0)[:, :2]
    station = np.array([0.0, 30.0])
    rho = exact_ranges(arc, station) + 3.0 + np.random.default_rng(0).normal(0, 0.1, len(arc))
    est = estimate_anchor(arc, rho, 0.1, estimate_bias=True)
    free = estimate_anchor(arc, rho, 0.1)
    assert est.status == free.status == "ok" and est.bias_status == "not_observable"
    np.testing.assert_allclose(est.position, free.position)
    assert np.all(np.linalg.eigvalsh(est.covariance - free.covariance) > -1e-12)
    gate = -2.0 * np.log(1e-3)
    err = est.position - station
    assert err @ np.linalg.solve(est.covariance, err) < gate
    assert err @ np.linalg.solve(free.covariance, err) > gate  # told there is no bias


def test_an_azimuth_too_uncertain_for_an_ellipse_is_withheld(monkeypatch):
    # a station 15 m ahead of a 40 m drive turning 8 degrees, 5 m off its line: the region is
    # a curved band about the first range's position that the ellipse does not describe
    track = sim.from_segments([(40.0, np.radians(8.0) / 40.0)], 1.0)[:, :2]
    station = np.array([55.0, 5.0])
    exact = exact_ranges(track, station)
    est = estimate_anchor(track, exact, 0.3)
    assert est.status == "not_observable" and "azimuth is too uncertain" in est.message

    def misleading(runs=100):
        rng = np.random.default_rng(4)
        count = 0
        for _ in range(runs):
            a = estimate_anchor(track, exact + rng.normal(0, 0.3, len(exact)), 0.3)
            err = a.position - station
            count += a.status == "ok" and err @ np.linalg.solve(a.covariance, err) > 13.8155
        return count

    assert misleading() == 0
    monkeypatch.setattr(anchor_module, "MAX_AZIMUTH_BEND", np.inf)
    assert misleading() >= 3  # without the test: ~6 % misleading answers


def test_near_straight_drives_answer_no_misleading_ok():
    # bench.anchor_integrity's Monte Carlo, small. At the 1e-3 target rate, more than 2
    # misleading answers in 300 runs has a probability of 0.4 %; the old rule gave ~4 % of
    # the runs (about 12 here) on the headline family, through the unseparated bias
    from bench.anchor_integrity import NEAR_STRAIGHT as FAMILY
    from bench.anchor_integrity import misleading_ok_rate

    headline = misleading_ok_rate(300, seed=1)
    assert headline["runs"] == 300 and headline["misleading_ok"] <= 2
    unbiased = misleading_ok_rate(
        300, seed=1, family=replace(FAMILY, bias_share=0.0, estimate_bias=False)
    )
    assert unbiased["ok"] >= 20 and unbiased["misleading_ok"] <= 2
