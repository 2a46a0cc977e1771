"""Noise levels and the range scale estimated from the data: the variance components' exact
leverages, recovery of a range sigma given 4x too high or too low, the prior that holds a short
drive near what it was given, and the range scale kept only when the data show one."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from singlelink.factors import protection_levels, simulation, solve_session
from singlelink.factors.fusion import odometry_factors, pose_key, vo_groups
from singlelink.factors.linear_system import FactorRows, whitened_system
from singlelink.factors.noise_calibration import (
    RANGES,
    VO_HEADING,
    VO_TRANSLATION,
    Calibration,
    VarianceComponent,
    resolved,
    restricted_log_likelihood,
    variance_components,
)
from singlelink.factors.robust import huber_consistency


@pytest.fixture(scope="module")
def grid():
    """10 min of street-grid driving, range sigma 0.5 m (seeded)."""
    return simulation.street_grid_drive(600.0, 5, sigma=0.5)


def _chain(n: int = 12, odometry_variance: float = 1.0):
    rng = np.random.default_rng(0)
    steps = np.tile([1.0, 0.0, 0.05], (n, 1)) + rng.normal(0, 0.02, (n, 3))
    graph = odometry_factors(steps, np.full((n, 3), 0.05 * np.sqrt(odometry_variance)))
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 0.3)
    for k in range(0, n + 1, 3):  # pose fixes on every third pose
        fix = gtsam.Pose2(*rng.normal([k, 0.0, 0.05 * k], 0.3))
        graph.add(gtsam.PriorFactorPose2(pose_key(k), fix, noise))
    values = gtsam.Values()
    pose = gtsam.Pose2()
    for k in range(n + 1):
        values.insert(pose_key(k), pose)
        pose = pose.compose(gtsam.Pose2(1.0, 0.0, 0.05))
    return graph, gtsam.LevenbergMarquardtOptimizer(graph, values).optimize(), n


def test_leverages_are_the_dense_trace_and_redundancies_add_up() -> None:
    graph, values, n = _chain()
    fixes = list(range(n, graph.size()))
    comps = variance_components(graph, values, {"odometry": range(n), "fixes": fixes})
    assert comps is not None
    a, b = graph.linearize(values).jacobian()
    info_inv = np.linalg.inv(a.T @ a)
    rows = 3 * n
    lev_fixes = np.trace(a[rows:] @ info_inv @ a[rows:].T)
    assert comps["fixes"].redundancy == pytest.approx(len(fixes) * 3 - lev_fixes, rel=1e-9)
    total = comps["odometry"].redundancy + comps["fixes"].redundancy
    assert total == pytest.approx(a.shape[0] - a.shape[1], rel=1e-9)  # rows - unknowns
    assert comps["fixes"].omega == pytest.approx(float(b[rows:] @ b[rows:]), rel=1e-9)


def _linear_graph(odometry_sigma: float, fix_sigma: float):
    """A chain of 2-D points: between factors and point fixes, linear in the unknowns."""
    rng = np.random.default_rng(3)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    odo = gtsam.noiseModel.Isotropic.Sigma(2, odometry_sigma)
    fix = gtsam.noiseModel.Isotropic.Sigma(2, fix_sigma)
    for k in range(10):
        values.insert(k, np.zeros(2))
        graph.add(gtsam.PriorFactorPoint2(k, np.array([k, 0.0]) + rng.normal(0, 0.5, 2), fix))
        if k:
            step = np.array([1.0, 0.0]) + rng.normal(0, 0.1, 2)
            graph.add(gtsam.BetweenFactorPoint2(k - 1, k, step, odo))
    return graph, gtsam.GaussNewtonOptimizer(graph, values).optimize()


def test_a_linearisation_solved_again_at_new_levels_is_the_new_solution() -> None:
    """``resolved``, what the calibration iterates on between solves of the graph, is exact
    for a linear graph: the system at the new sigmas and the residuals at its solution."""
    graph, values = _linear_graph(0.1, 0.5)
    system = whitened_system(graph, values)
    assert system is not None
    fixes = [i for i in range(graph.size()) if graph.at(i).size() == 1]
    scale = np.full(len(system.b), 1.0 / 3.0)  # the between sigmas 3x looser: 0.3 m
    scale[system.rows(fixes)] = 2.0  # the fixes' 2x tighter: 0.25 m
    moved = resolved(system, scale)
    graph2, values2 = _linear_graph(0.3, 0.25)
    ref = whitened_system(graph2, values2)
    assert moved is not None and ref is not None
    np.testing.assert_allclose(moved.a.toarray(), ref.a.toarray(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(moved.b, ref.b, rtol=1e-9, atol=1e-9)
    assert moved.logdet == pytest.approx(ref.logdet, rel=1e-12)


def test_huber_consistency() -> None:
    z = np.random.default_rng(1).normal(size=2_000_000)
    w = np.minimum(1.0, 1.345 / np.abs(z))
    assert huber_consistency(1.345) == pytest.approx(float(np.mean(w * z**2)), abs=2e-3)


@pytest.mark.parametrize("given", [0.125, 2.0])
def test_range_sigma_given_4x_off_is_recovered(grid, given: float) -> None:
    res = solve_session(grid.times, grid.vo_n, grid.range_rows, grid.stations_w, sigma_range=given)
    assert res.status == "resolved" and res.noise is not None
    assert res.noise.range_status == "calibrated" and res.noise.converged
    assert res.noise.range_sigma == pytest.approx(0.5, rel=0.15)  # truth 0.5 m
    assert res.noise.range_sigma_scale_sigma < 0.1 * res.noise.range_sigma_scale
    stated = solve_session(
        grid.times, grid.vo_n, grid.range_rows, grid.stations_w, sigma_range=given,
        calibrate_noise=False,
    )  # fmt: skip
    assert stated.noise is None


def test_a_short_drive_stays_near_the_level_it_was_given() -> None:
    """45 ranges against a prior worth 30: a level given 2x too high moves part of the way."""
    d = simulation.two_station_drive(3)
    res = solve_session(d.times, d.vo_n, d.range_rows, d.stations_w, sigma_range=0.0,
                        sigma_fraction=0.01)  # fmt: skip  # twice the simulated 0.5 %
    assert res.noise is not None
    assert 0.5 < res.noise.range_sigma_scale < 1.0


def test_scale_is_kept_only_where_the_data_show_one() -> None:
    scaled = simulation.street_grid_drive(600.0, 6, sigma=0.3, scale=0.05)
    res = solve_session(scaled.times, scaled.vo_n, scaled.range_rows, scaled.stations_w)
    assert res.scale == pytest.approx(0.05, abs=0.01) and np.isfinite(res.scale_sigma)
    plain = simulation.two_station_drive(4)
    res = solve_session(plain.times, plain.vo_n, plain.range_rows, plain.stations_w)
    assert res.scale == 0.0 and np.isnan(res.scale_sigma)  # solved again without it


def _consistent_chain(
    n: int,
    odometry_variance: float,
    drawn: tuple[float, float, float] = (0.05, 0.05, 0.05),
    seed: int = 3,
):
    """A straight chain whose odometry states sigma 0.05 (m, m, rad), its variance times
    ``odometry_variance``, and is drawn with sigmas ``drawn``; pose fixes (sigma 0.3, every
    third pose) drawn at their stated noise; solved by LM."""
    rng = np.random.default_rng(seed)
    steps = np.tile([1.0, 0.0, 0.0], (n, 1)) + rng.normal(0.0, 1.0, (n, 3)) * drawn
    graph = odometry_factors(steps, np.full((n, 3), 0.05 * np.sqrt(odometry_variance)))
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 0.3)
    values = gtsam.Values()
    for k in range(n + 1):
        values.insert(pose_key(k), gtsam.Pose2(k, 0.0, 0.0))
        if k % 3 == 0:
            fix = gtsam.Pose2(*(np.array([k, 0.0, 0.0]) + rng.normal(0, 0.3, 3)))
            graph.add(gtsam.PriorFactorPose2(pose_key(k), fix, noise))
    return graph, gtsam.LevenbergMarquardtOptimizer(graph, values).optimize(), n


def test_restricted_likelihood_peaks_where_the_variance_factor_is_one() -> None:
    """Without a prior, the maximum of the restricted log-likelihood over the odometry's level
    is where its VCE factor is 1 (VCE is REML's fixed-point iteration)."""
    scores, factors = [], []
    levels = np.exp(np.linspace(np.log(0.1), np.log(10.0), 81))  # odometry variance x
    for level in levels:
        graph, values, n = _consistent_chain(150, level)
        system = whitened_system(graph, values)
        assert system is not None
        odometry, fixes = range(n), range(n, graph.size())
        rows = {"odometry": 3 * n, "fixes": 3 * len(fixes)}
        scores.append(restricted_log_likelihood(
            system, graph.error(values), rows, {"odometry": level, "fixes": 1.0},
            {"odometry": 0.0, "fixes": 0.0},
        ))  # fmt: skip
        comps = variance_components(system, None, {"odometry": odometry, "fixes": fixes})
        assert comps is not None
        factors.append(comps["odometry"].omega / comps["odometry"].redundancy)
    best = int(np.argmax(scores))
    assert 0 < best < len(levels) - 1  # an interior maximum
    assert factors[best] == pytest.approx(1.0, abs=0.1)
    assert np.all(np.diff(factors) < 0.0)  # looser odometry: a smaller factor


def test_vo_ten_times_worse_than_the_model_is_found_with_nothing_given() -> None:
    """The VO drifts 10x the library's model and nothing is stated: the calibration starts again
    from looser levels, finds ~10x and the protection levels (1e-5) bound every pose."""
    d = simulation.street_grid_drive(300.0, 7, sigma=0.3, vo_fraction=0.1, heading_sigma_per_m=1e-2)
    res = solve_session(d.times, d.vo_n, d.range_rows, d.stations_w)
    assert res.status == "resolved" and res.noise is not None
    assert res.noise.vo_status == "calibrated" and 6.0 < res.noise.vo_sigma_scale < 15.0
    err = np.hypot(*(res.world_poses[:, :2] - d.truth_w[:, :2]).T)
    assert np.all(err <= protection_levels(res.world_covariances, 1e-5))


def test_factor_rows_are_the_given_rows_of_each_factor() -> None:
    graph, values, n = _chain()
    system = whitened_system(graph, values)
    assert system is not None
    np.testing.assert_array_equal(system.rows(FactorRows([0, 2], (2,))), [2, 8])
    np.testing.assert_array_equal(system.rows(FactorRows([1], (0, 1))), [3, 4])
    np.testing.assert_array_equal(system.rows([1]), [3, 4, 5])
    with pytest.raises(ValueError, match="beyond"):
        system.rows(FactorRows([0], (3,)))


def test_vo_translation_and_heading_are_calibrated_apart() -> None:
    """Odometry 3x noisier in translation than stated, heading as stated: the two groups'
    factors are ~9 and ~1 (one group would put ~6 on both), and their redundancies with the
    fixes' add up to the problem's."""
    graph, values, n = _consistent_chain(300, 1.0, drawn=(0.15, 0.15, 0.05), seed=11)
    groups = {**vo_groups(n), "fixes": range(n, graph.size())}
    comps = variance_components(graph, values, groups)
    assert comps is not None
    translation, heading = comps[VO_TRANSLATION], comps[VO_HEADING]
    assert translation.factor == pytest.approx(9.0, rel=0.25)
    assert heading.factor == pytest.approx(1.0, rel=0.3)
    a, _ = graph.linearize(values).jacobian()
    total = sum(c.redundancy for c in comps.values())
    assert total == pytest.approx(a.shape[0] - a.shape[1], rel=1e-9)


def test_each_vo_component_moves_only_where_the_data_see_it() -> None:
    """From a VO start 10x looser, the calibrated translation follows its residuals (no prior
    here) while a heading component below MIN_REDUNDANCY keeps its level; the range factor is
    held by its prior (PRIOR_DOF, 30)."""
    calibration = Calibration(vo_factor=100.0, vo_prior_dof=0.0)
    seen = VarianceComponent(0.5, 0.05, 400.0, 200.0, "calibrated")
    unseen = VarianceComponent(1.0, float("nan"), 3.0, 12.0, "not_observable")
    settled = calibration.update({RANGES: seen, VO_TRANSLATION: seen, VO_HEADING: unseen}, 0.05)
    assert not settled
    assert calibration.factor(VO_TRANSLATION) == pytest.approx(50.0)  # 100 x 200 / 400
    assert calibration.factor(VO_HEADING) == 100.0
    assert calibration.factor(RANGES) == pytest.approx(0.5 ** (400.0 / 430.0))
