"""The reusable simulator: geometry exact, noise statistics honest (fixed seeds)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from singlelink.factors import se2, vo_sigmas
from singlelink.factors import simulation as sim


@pytest.mark.parametrize("kind", ["straight", "arc", "s_curve", "random_turns", "loop"])
def test_trajectories_start_at_origin_and_step_along_the_path(kind):
    poses = sim.trajectory(kind, 60.0, step_m=1.5, rng=4)
    np.testing.assert_allclose(poses[0], [0.0, 0.0, 0.0], atol=1e-12)
    steps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    # chords of arcs are a little shorter than the arc length
    assert np.all(steps <= 1.5 + 1e-9) and np.all(steps > 1.49)
    if kind in ("random_turns", "s_curve"):
        turn = np.abs(se2.relative_motions(poses)[:, 2])
        assert np.all(turn <= 0.1 * 1.5 + 1e-12)


def test_closed_forms_of_straight_arc_and_loop():
    np.testing.assert_allclose(sim.trajectory("straight", 10.0)[-1], [10.0, 0.0, 0.0])
    arc = sim.trajectory("arc", 5.0 * np.pi, step_m=0.5, radius_m=10.0)
    np.testing.assert_allclose(np.hypot(arc[:, 0], arc[:, 1] - 10.0), 10.0, atol=1e-9)
    np.testing.assert_allclose(arc[-1], [10.0, 10.0, np.pi / 2], atol=1e-9)
    loop = sim.trajectory("loop", 40.0)
    np.testing.assert_allclose(loop[-1], loop[0], atol=1e-9)


def test_waypoints_with_rounded_and_sharp_corners():
    pts = [(0.0, 0.0), (10.0, 0.0), (10.0, 10.0)]
    sharp = sim.from_waypoints(pts, step_m=2.0)
    assert sharp.shape == (11, 3)
    np.testing.assert_allclose(sharp[-1], [10.0, 10.0, np.pi / 2])
    round_ = sim.from_waypoints(pts, step_m=0.5, turn_radius_m=3.0)
    np.testing.assert_allclose(round_[-1], [10.0, 10.0, np.pi / 2], atol=1e-9)
    assert np.all(np.abs(se2.relative_motions(round_)[:, 2]) <= 0.5 / 3.0 + 1e-12)
    with pytest.raises(ValueError, match="waypoint 1"):
        sim.from_waypoints([(0.0, 0.0), (0.0, 0.0)])


def test_integrate_inverts_relative_motion_and_matches_gtsam():
    poses = sim.trajectory("random_turns", 80.0, rng=1)
    rel = se2.relative_motions(poses)
    np.testing.assert_allclose(se2.integrate(rel, poses[0]), poses, atol=1e-9)
    a, b = gtsam.Pose2(*poses[10]), gtsam.Pose2(*poses[11])
    np.testing.assert_allclose(
        rel[10], (lambda p: [p.x(), p.y(), p.theta()])(a.between(b)), atol=1e-12
    )


def test_vo_drift_is_a_random_walk_of_the_stated_sigmas():
    truth = sim.trajectory("s_curve", 1000.0, rng=0)
    vo, rel, sig = sim.vo_drift(truth, fraction=0.02, rng=7)
    np.testing.assert_allclose(vo[0], truth[0])
    np.testing.assert_allclose(se2.integrate(rel, truth[0]), vo, atol=1e-9)
    z = (rel - se2.relative_motions(truth)) / sig
    z[:, 2] = se2.wrap_angle(z[:, 2] * sig[:, 2]) / sig[:, 2]
    assert abs(z.std() - 1.0) < 0.1 and abs(z.mean()) < 0.1
    assert np.linalg.norm(vo[-1, :2] - truth[-1, :2]) > 0.0
    # the same sigmas as the factor library's VO noise
    step = gtsam.Pose2(*se2.relative_motions(truth)[3])
    np.testing.assert_allclose(
        sig[3], vo_sigmas(step, fraction=0.02, heading_rad_per_m=1e-3), rtol=1e-12
    )


def test_ranges_coverage_noise_outliers_and_bias():
    truth = sim.trajectory("straight", 400.0, step_m=0.5)
    station = (200.0, 3.0)
    idx, rho = sim.ranges(truth, station, rng=2, sigma=0.5, coverage_radius=100.0)
    true = np.hypot(truth[idx, 0] - station[0], truth[idx, 1] - station[1])
    assert np.all(true <= 100.0) and len(idx) == np.sum(np.hypot(truth[:, 0] - 200, 3.0) <= 100)
    assert abs((rho - true).std() - 0.5) < 0.05
    idx, rho = sim.ranges(truth, station, rng=2, sigma_fraction=0.01, bias=2.0)
    true = np.hypot(truth[idx, 0] - station[0], truth[idx, 1] - station[1])
    z = (rho - true - 2.0) / (0.01 * true)
    assert abs(z.mean()) < 0.1 and abs(z.std() - 1.0) < 0.1
    idx, rho = sim.ranges(truth, station, rng=3, outlier_fraction=0.1, outlier_range=(5, 20))
    err = rho - np.hypot(truth[idx, 0] - station[0], truth[idx, 1] - station[1])
    assert np.sum(err > 0) == round(0.1 * len(idx))
    assert np.all((err == 0) | ((err >= 5) & (err <= 20)))


def test_two_station_drive_is_single_link_with_a_turn_in_each_circle():
    drive = sim.two_station_drive(rng=11)
    angle, t = drive.T_NW
    np.testing.assert_allclose(se2.transform_poses(drive.truth_n, angle, t), drive.truth_w)
    for sid, xy in drive.stations_n.items():
        np.testing.assert_allclose(
            se2.transform_poses(np.array([xy]), angle, t)[0], drive.stations_w[sid]
        )
    np.testing.assert_allclose(drive.truth_n[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(se2.integrate(drive.vo_relative, drive.vo_n[0]), drive.vo_n)
    times = [row[0] for row in drive.range_rows]
    assert times == sorted(times) and len(set(times)) == len(times)
    a, b = drive.stations_n["A"], drive.stations_n["B"]
    assert np.hypot(a[0] - b[0], a[1] - b[1]) > 2 * drive.coverage_radius
    ka, ra = drive.ranges_of("A")
    kb, rb = drive.ranges_of("B")
    assert len(ka) >= 10 and len(kb) >= 10 and ka.max() < kb.min()
    # a dead zone between the circles, and a real turn inside each
    assert kb.min() - ka.max() > 5
    for k in (ka, kb):
        turn = abs(drive.truth_n[k.max(), 2] - drive.truth_n[k.min(), 2])
        assert turn > np.pi / 4
    true_a = np.hypot(*(drive.truth_n[ka, :2] - a).T)
    assert np.all(true_a <= drive.coverage_radius)
    assert np.max(np.abs(ra - true_a)) < 5 * 0.005 * drive.coverage_radius
    np.testing.assert_allclose(drive.times[ka], [row[0] for row in drive.range_rows[: len(ka)]])
