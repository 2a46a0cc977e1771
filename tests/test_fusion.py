"""Eq. 17 smoother: iSAM2 batch-by-batch equals the batch LM; residuals and covariances."""

from __future__ import annotations

import numpy as np

from factors import simulate, solve_session
from factors.association import associate_ranges
from factors.fusion import (
    IncrementalFusion,
    compose_motions,
    dead_reckoning_covariances,
    fuse,
    odometry_sigmas,
    relative_motions,
)


def test_relative_motions_round_trip() -> None:
    poses = simulate.trajectory("s_curve", 40.0)
    motions = relative_motions(poses)
    np.testing.assert_allclose(compose_motions(poses[0], motions), poses, atol=1e-9)


def test_dead_reckoning_covariance_matches_monte_carlo() -> None:
    truth = simulate.trajectory("arc", 30.0)
    rng = np.random.default_rng(0)
    ends = []
    for _ in range(400):
        vo, _, sig = simulate.vo_drift(truth, 0.01, rng)
        ends.append(vo[-1, :2] - truth[-1, :2])
    cov = dead_reckoning_covariances(truth, sig)[-1, :2, :2]
    emp = np.cov(np.array(ends).T)
    assert 0.75 < np.trace(emp) / np.trace(cov) < 1.3


def test_incremental_matches_batch_within_1_cm() -> None:
    drive = simulate.two_station_drive(7)
    session = solve_session(
        drive.times, drive.vo_n, drive.range_rows, drive.stations_w, sigma_fraction=0.005
    )
    assert session.transform is not None
    assoc = associate_ranges(drive.times, drive.vo_n, drive.range_rows)
    sig = np.maximum(0.005 * assoc.ranges, 1e-3)
    motions = relative_motions(drive.vo_n)
    msig = odometry_sigmas(motions)
    coarse = session.transform.apply_poses(drive.vo_n)
    batch = fuse(coarse, motions, msig, assoc, drive.stations_w, sig)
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
