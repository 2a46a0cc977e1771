"""Eq. 17 smoother: iSAM2 batch-by-batch equals the batch LM; residuals and covariances."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from singlelink.factors import simulation, solve_session
from singlelink.factors.association import associate_ranges
from singlelink.factors.covariance import dense_covariance, solution_covariance
from singlelink.factors.fusion import (
    IncrementalFusion,
    dead_reckoning_covariances,
    fuse,
    odometry_factors,
    odometry_sigmas,
    pose_key,
)
from singlelink.factors.se2 import integrate, relative_motions
from singlelink.factors.trajectory import ate


def test_relative_motions_round_trip() -> None:
    poses = simulation.trajectory("s_curve", 40.0)
    motions = relative_motions(poses)
    np.testing.assert_allclose(integrate(motions, poses[0]), poses, atol=1e-9)


def test_dead_reckoning_covariance_matches_monte_carlo() -> None:
    truth = simulation.trajectory("arc", 30.0)
    rng = np.random.default_rng(0)
    ends = []
    for _ in range(400):
        vo, _, sig = simulation.vo_drift(truth, 0.01, rng)
        ends.append(vo[-1, :2] - truth[-1, :2])
    cov = dead_reckoning_covariances(truth, sig)[-1, :2, :2]
    emp = np.cov(np.array(ends).T)
    assert 0.75 < np.trace(emp) / np.trace(cov) < 1.3


def test_incremental_matches_batch_within_1_cm() -> None:
    drive = simulation.two_station_drive(7)
    session = solve_session(
        drive.times,
        drive.vo_n,
        drive.range_rows,
        drive.stations_w,
        sigma_fraction=0.005,
        estimate_scale=False,  # the same graph as the hand-built one below
        calibrate_noise=False,
    )
    assert session.transform is not None
    assoc = associate_ranges(drive.times, drive.vo_n, drive.range_rows)
    sig = np.maximum(0.005 * assoc.ranges, 1e-3)
    motions = relative_motions(drive.vo_n)
    msig = odometry_sigmas(motions)
    coarse = session.transform.apply_poses(drive.vo_n)
    batch = fuse(coarse, motions, msig, assoc, drive.stations_w, sig, fold=False)
    inc = IncrementalFusion(drive.stations_w)
    edges = np.linspace(0, len(drive.times), 5).astype(int)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        new = (assoc.keyframe >= lo) & (assoc.keyframe < hi)
        m_lo = lo - 1 if lo else 0
        inc.add(
            coarse[lo:hi], motions[m_lo : hi - 1], msig[m_lo : hi - 1], assoc.select(new), sig[new]
        )
    err = np.hypot(*(inc.poses()[:, :2] - batch.poses[:, :2]).T)
    assert err.max() < 0.01
    assert abs(inc.bias()["shared"] - batch.bias["shared"]) < 0.01
    assert batch.covariances is not None
    np.testing.assert_allclose(
        inc.covariances()[:, :2, :2], batch.covariances[:, :2, :2], rtol=0.1, atol=1e-5
    )
    # the batch solution equals what solve_session returns
    np.testing.assert_allclose(batch.poses, session.world_poses, atol=1e-6)


def _world_rmse(result, drive) -> float:
    return ate(result.world_poses, drive.truth_w)


def test_range_scale_error_recovered_within_three_sigma() -> None:
    # radios reading 5 % long; a scale-blind solution absorbs it into the bias and the poses
    with_scale, without = [], []
    kept = 0
    for seed in range(10):
        drive = simulation.two_station_drive(seed, scale=0.05, sigma=0.1, sigma_fraction=0.0)
        args = (drive.times, drive.vo_n, drive.range_rows, drive.stations_w)
        fitted = solve_session(*args, sigma_range=0.1, estimate_scale=True)
        plain = solve_session(*args, sigma_range=0.1, estimate_scale=False)
        auto = solve_session(*args, sigma_range=0.1)  # the default keeps a scale this clear
        assert fitted.status == plain.status == auto.status == "resolved"
        assert abs(fitted.scale - 0.05) < 3.0 * fitted.scale_sigma
        assert plain.scale == 0.0 and np.isnan(plain.scale_sigma)
        # "auto" keeps the scale where it is significant (beyond 3 sigma), else drops it
        assert auto.scale == 0.0 or auto.scale == pytest.approx(fitted.scale, abs=0.005)
        kept += auto.scale != 0.0
        with_scale.append(_world_rmse(fitted, drive))
        without.append(_world_rmse(plain, drive))
    assert np.mean(with_scale) < 0.6 * np.mean(without)
    assert kept >= 5


def test_incremental_with_scale_matches_batch() -> None:
    drive = simulation.two_station_drive(3, scale=0.05, sigma=0.1, sigma_fraction=0.0)
    session = solve_session(
        drive.times, drive.vo_n, drive.range_rows, drive.stations_w, sigma_range=0.1
    )
    assert session.transform is not None
    assoc = associate_ranges(drive.times, drive.vo_n, drive.range_rows)
    sig = np.full(len(assoc.rows), 0.1)
    motions = relative_motions(drive.vo_n)
    msig = odometry_sigmas(motions)
    coarse = session.transform.apply_poses(drive.vo_n)
    batch = fuse(coarse, motions, msig, assoc, drive.stations_w, sig, estimate_scale=True)
    inc = IncrementalFusion(drive.stations_w, estimate_scale=True)
    assert inc.scale() == 0.0  # no range yet: no scale variable
    half = len(drive.times) // 2
    first = assoc.keyframe < half
    inc.add(coarse[:half], motions[: half - 1], msig[: half - 1], assoc.select(first), sig[first])
    inc.add(coarse[half:], motions[half - 1 :], msig[half - 1 :], assoc.select(~first), sig[~first])
    assert abs(inc.scale() - batch.scale) < 1e-3
    assert np.hypot(*(inc.poses()[:, :2] - batch.poses[:, :2]).T).max() < 0.01


def test_dense_marginals_equal_gtsam_where_both_work_and_run_where_cholesky_refuses() -> None:
    """The dense inverse equals ``gtsam.Marginals``; ``solution_covariance`` falls back to it
    on an ill-conditioned chain (steps known to 1e-6 beside one of 5 m) that GTSAM's Cholesky
    rejects, and says None for a variable no factor determines."""

    def chain(sigmas: np.ndarray, prior: bool = True):
        steps = np.tile([1.0, 0.0, 0.1], (len(sigmas), 1))
        graph = odometry_factors(steps, sigmas)
        if prior:
            noise = gtsam.noiseModel.Isotropic.Sigma(3, 0.1)
            graph.add(gtsam.PriorFactorPose2(pose_key(0), gtsam.Pose2(), noise))
        values = gtsam.Values()
        pose = gtsam.Pose2()
        for k in range(len(sigmas) + 1):
            values.insert(pose_key(k), pose)
            if k < len(sigmas):
                pose = pose.compose(gtsam.Pose2(*steps[k]))
        return graph, values

    graph, values = chain(np.full((6, 3), 0.05))
    sparse = gtsam.Marginals(graph, values)
    dense, both = dense_covariance(graph, values), solution_covariance(graph, values)
    assert dense is not None and both is not None
    for k in range(7):
        np.testing.assert_allclose(
            dense([pose_key(k)]), sparse.marginalCovariance(pose_key(k)), rtol=1e-8, atol=1e-14
        )
    pair = [pose_key(2), pose_key(5)]
    np.testing.assert_allclose(dense(pair), both(pair), rtol=1e-8, atol=1e-14)
    sig = np.full((6, 3), 1e-6)
    sig[3] = [5.0, 5.0, 0.5]
    graph, values = chain(sig)
    with pytest.raises(RuntimeError):
        gtsam.Marginals(graph, values)
    ill = solution_covariance(graph, values)
    assert ill is not None
    assert np.sqrt(ill([pose_key(6)])[0, 0]) > 1.0 > np.sqrt(ill([pose_key(2)])[0, 0])
    assert solution_covariance(*chain(np.full((6, 3), 0.05), prior=False)) is None
