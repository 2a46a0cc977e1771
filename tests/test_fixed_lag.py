"""FixedLagFusion and OnlineSession: bounded state, the batch answer where the window holds
everything, exact resume from a checkpoint, late data inside the window used, older counted."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from singlelink.factors import (
    FixedLagConfig,
    FixedLagFusion,
    OnlineConfig,
    OnlineSession,
    simulation,
    solve_session,
)
from singlelink.factors.batching import online_batches
from singlelink.factors.fusion import odometry_sigmas
from singlelink.factors.online import feed
from singlelink.factors.se2 import integrate
from singlelink.factors.trajectory import ate


@pytest.fixture(scope="module")
def grid() -> simulation.StreetGridDrive:
    return simulation.street_grid_drive(600.0, 3)


def _batches(drive, batch_s: float = 1.0):
    """1 s batches of keyframes (t, x, y, phi, None) and ranges (t, sid, r, None)."""
    return online_batches(drive.times, drive.vo_n, drive.range_rows, batch_s)


def _run(session: OnlineSession, batches) -> dict[float, np.ndarray]:
    stored: dict[float, np.ndarray] = {}
    for kfs, rng in batches:
        session.add(kfs, rng)
        for t, world, _nav, _cov in session.drain_rows():
            if world is not None:
                stored[t] = world
    return stored


def _ate(stored: dict[float, np.ndarray], drive) -> float:
    idx = [int(np.flatnonzero(drive.times == t)[0]) for t in stored]
    return ate(np.array(list(stored.values())), drive.truth_w[idx])


def test_window_longer_than_the_drive_is_the_batch_solution() -> None:
    """Nothing marginalised: the online smoother ends at the batch optimum of the same graph."""
    d = simulation.two_station_drive(4)
    rows = [(t, s, r, sg) for (t, s, r), sg in zip(d.range_rows, d.range_sigmas, strict=True)]
    batch = solve_session(d.times, d.vo_n, rows, d.stations_w, covariances=False)
    fl = FixedLagFusion(d.stations_w, FixedLagConfig(lag_s=1e3, extra_iterations=3))
    fl.start(d.times[:1], d.vo_n[:1], batch.world_poses[:1])
    fl.add(d.times[1:], d.vo_n[1:], None, rows)
    for _ in range(3):
        fl.smoother.update(None, None, 2)
    times, poses = fl.window_poses()
    assert len(times) == len(d.times)
    np.testing.assert_allclose(poses[:, :2], batch.world_poses[:, :2], atol=0.02)


def test_state_is_bounded_and_accuracy_holds_on_a_long_drive(grid) -> None:
    session = OnlineSession(grid.stations_w, OnlineConfig(lag_s=20.0, default_sigma=0.3))
    stored = _run(session, _batches(grid))
    fl = session.fusion
    assert session.status == "resolved" and fl is not None
    # the window holds lag + hop seconds of keyframes at 2 Hz, whatever the drive's length
    assert len(fl.window) <= (20.0 + 10.0) * 2 + 2
    assert all(k.t >= grid.times[-1] - 31.0 for k in fl.window)
    assert len(fl.ranges) <= len(fl.window)
    assert len(session.times) == 0 and session.rows == []  # unresolved arrays released
    assert len(stored) == len(grid.times)  # every keyframe has a stored world pose
    # 0.29 m measured (0.27 m the whole-drive batch from the truth): 10 min, 1 % VO, 0.3 m
    assert _ate(stored, grid) < 0.45
    summary = session.summary()
    assert summary["ignored"] == {"keyframes": 0, "ranges": 0}
    assert summary["keyframes"] == len(grid.times)
    assert summary["ranges"] == len(grid.range_rows)


def test_resume_from_checkpoint_is_exact(grid) -> None:
    """A session resumed from its JSON checkpoint and fed the batches after it gives the very
    estimates of the session that never stopped."""
    config = OnlineConfig(lag_s=20.0, default_sigma=0.3, estimate_scale=True)
    batches = list(_batches(grid))
    live = OnlineSession(grid.stations_w, config)
    checkpoints: list[tuple[int, dict]] = []
    for i, (kfs, rng) in enumerate(batches[:400]):
        live.add(kfs, rng)
        state = live.checkpoint()
        if state is not None and (not checkpoints or checkpoints[-1][1] is not state):
            checkpoints.append((i, state))
    at, state = checkpoints[-1]
    assert at < 399  # the checkpoint is older than the last batch: the rest is refolded
    resumed = OnlineSession.from_checkpoint(json.loads(json.dumps(state)), grid.stations_w)
    for kfs, rng in batches[at + 1 : 400]:
        resumed.add(kfs, rng)
    a, b = live.summary(), resumed.summary()
    np.testing.assert_allclose(b["current"]["pose"], a["current"]["pose"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        b["current"]["covariance"], a["current"]["covariance"], rtol=1e-9, atol=1e-12
    )
    assert b["scale"] == pytest.approx(a["scale"], abs=1e-12)
    assert b["keyframes"] == a["keyframes"] and b["ranges"] == a["ranges"]
    for x, y in zip(a["anchors"], b["anchors"], strict=True):
        assert (x["station_id"], x["status"], x["ranges"]) == (
            y["station_id"],
            y["status"],
            y["ranges"],
        )
        if x["position_n"] is not None:
            np.testing.assert_array_equal(y["position_n"], x["position_n"])
    # the resumed session reports its window's rows (the store refreshes them)
    rows = resumed.drain_rows()
    assert len(rows) >= len(resumed.fusion.window) - 1


def test_kept_anchor_entries_follow_every_range_and_new_station(grid) -> None:
    """Once resolved the summary's anchor entries are kept and updated in place: after every
    batch they equal the entries rebuilt from the counts (new stations in id order), and the
    summary is standard JSON (no NaN) that a copy cannot change."""
    session = OnlineSession(grid.stations_w, OnlineConfig(lag_s=20.0, default_sigma=0.3))
    new_station_batches = 0
    for kfs, rng in _batches(grid):
        heard = set(session.range_counts)
        session.add(kfs, rng)
        if session.fusion is None:
            continue
        new_station_batches += bool({r[1] for r in rng} - heard)
        summary = session.summary()
        session._anchors = None  # what a session without the kept entries gives
        assert summary["anchors"] == session.summary()["anchors"]
        assert sum(a["ranges"] for a in summary["anchors"]) == summary["ranges"]
    assert new_station_batches >= 3  # the drive hears stations after it is resolved
    summary = session.summary()
    json.dumps(summary, allow_nan=False)
    summary["anchors"][0]["ranges"] = -1
    assert session.summary()["anchors"][0]["ranges"] >= 0


def test_the_current_pose_says_how_long_it_has_been_dead_reckoned(grid) -> None:
    """``current.since_range_s`` is the time from the newest range to the newest keyframe,
    exactly, through a checkpoint too; ``coverage`` turns to dead_reckoning after 2 s."""
    batches = list(_batches(grid))
    session = OnlineSession(grid.stations_w, OnlineConfig(lag_s=20.0, default_sigma=0.3))
    cut = len(batches) - 10
    for i, (kfs, rng) in enumerate(batches):
        session.add(kfs, rng if i < cut else [])  # the last 10 s without ranges
    last_range = max(r[0] for r in grid.range_rows if r[0] < cut)
    current = session.summary()["current"]
    assert current["t"] == pytest.approx(grid.times[-1])
    assert current["last_range_t"] == pytest.approx(last_range)
    assert current["since_range_s"] == pytest.approx(grid.times[-1] - last_range)
    assert current["coverage"] == "dead_reckoning" and current["since_range_s"] > 2.0
    # the protection level is the covariance's (and grows over the dead-reckoned stretch)
    lam = np.linalg.eigvalsh(np.asarray(current["covariance"])[:2, :2]).max()
    assert current["protection_level"] == pytest.approx(np.sqrt(stats.chi2.ppf(1 - 1e-7, 2) * lam))
    covered = OnlineSession(grid.stations_w, OnlineConfig(lag_s=20.0, default_sigma=0.3))
    for kfs, rng in batches:
        covered.add(kfs, rng)
    assert covered.summary()["current"]["protection_level"] < current["protection_level"]
    resumed = OnlineSession.from_checkpoint(
        json.loads(json.dumps(session.checkpoint())), grid.stations_w
    )
    assert resumed.last_range_t == pytest.approx(last_range)


def test_checkpoint_of_another_version_is_refused(grid) -> None:
    with pytest.raises(ValueError, match="version"):
        OnlineSession.from_checkpoint({"version": 99}, grid.stations_w)


def test_late_keyframes_inside_the_window_are_used_older_ones_counted(grid) -> None:
    # the noise levels as given: the rebuild a late keyframe causes is what is tested here
    config = OnlineConfig(lag_s=20.0, default_sigma=0.3, calibrate_noise=False)
    batches = list(_batches(grid))
    in_order = _run(OnlineSession(grid.stations_w, config), batches)
    late = batches[:300] + batches[301:306] + [batches[300]] + batches[306:]
    session = OnlineSession(grid.stations_w, config)
    stored = _run(session, late)
    assert session.summary()["ignored"] == {"keyframes": 0, "ranges": 0}
    assert set(stored) == set(in_order)
    assert _ate(stored, grid) == pytest.approx(_ate(in_order, grid), rel=0.05)
    # a batch older than the window: not used, counted, said
    too_late = batches[:300] + batches[301:400] + [batches[300]]
    session = OnlineSession(grid.stations_w, config)
    _run(session, too_late)
    summary = session.summary()
    assert summary["ignored"]["keyframes"] == len(batches[300][0]) > 0
    assert summary["ignored"]["ranges"] == len(batches[300][1])
    assert "older than the window" in summary["message"]


def test_feed_helper_and_bad_config(grid) -> None:
    with pytest.raises(ValueError, match="lag_s"):
        FixedLagConfig(lag_s=0.0)
    session = OnlineSession(grid.stations_w, OnlineConfig(default_sigma=0.3))
    k = grid.times < 120.0
    feed(session, grid.times[k], grid.vo_n[k], [r for r in grid.range_rows if r[0] < 120.0])
    assert session.summary()["keyframes"] == int(k.sum())


def test_whole_drive_solve_starts_from_the_chain() -> None:
    """Long drive: the chained start reaches the optimum that the truth start reaches."""
    d = simulation.street_grid_drive(900.0, 5)
    rows = [(t, s, r, 0.3) for t, s, r in d.range_rows]
    chained = solve_session(
        d.times, d.vo_n, rows, d.stations_w, covariances=False, initialization="chained"
    )
    truth = solve_session(
        d.times, d.vo_n, rows, d.stations_w, covariances=False, initial_poses_w=d.truth_w
    )
    assert ate(chained.world_poses, d.truth_w) <= 1.2 * ate(truth.world_poses, d.truth_w)
    with pytest.raises(ValueError, match="initialization"):
        solve_session(d.times, d.vo_n, rows, d.stations_w, initialization="nope")  # type: ignore[arg-type]


def test_a_station_is_tried_again_when_its_contact_window_closes() -> None:
    """The paper's two-station drive in 5 s batches: station B is first tried on part of its
    window (not enough to place it with the range bias free), and its window ends before its
    ranges double; its closing (no range for CONTACT_GAP_S) brings the whole window in."""
    drive = simulation.two_station_drive(2)
    session = OnlineSession(drive.stations_w, config=OnlineConfig())
    seen_b = []
    for keyframes, ranges in online_batches(drive.times, drive.vo_n, drive.range_rows, 5.0):
        session.add(keyframes, ranges)
        if session.result is not None and "B" in session.result.anchors:
            seen_b.append(session.result.anchors["B"].status)
    assert seen_b and seen_b[0] != "ok"  # B's partial window: not placed
    assert session.status == "resolved"


def _excess_after_a_station_crossing(optimizer: str, threshold: float, monkeypatch) -> float:
    """The largest cost above the optimum over the reads 228-237 s of a drive whose route
    passes 0.7 m from station s_05_07 at 223 s, the heavy-tailed radio."""
    from dataclasses import replace

    base = OnlineConfig.fixed_lag
    monkeypatch.setattr(
        OnlineConfig,
        "fixed_lag",
        lambda self: replace(base(self), optimizer=optimizer, relinearize_threshold=threshold),
    )
    heavy = {"sigma": 0.3, "bias": 0.3, "scale": 0.05, "outlier_fraction": 0.03}
    d = simulation.street_grid_drive(300.0, 20041, **heavy)  # type: ignore[arg-type]
    session = OnlineSession(d.stations_w, OnlineConfig(default_sigma=0.5))
    worst = 0.0
    for kfs, rng in _batches(d):
        session.add(kfs, rng)
        if kfs and kfs[-1][0] > 237.0:
            return worst
        if kfs and kfs[-1][0] >= 228.0:
            assert session.fusion is not None
            worst = max(worst, session.fusion.optimality_gap())
    return worst


def test_the_smoother_stays_at_the_optimum_after_crossing_a_station(monkeypatch) -> None:
    """Dogleg steps (the default) keep the window within 1 of the optimum's cost where the
    route crosses a station; undamped Gauss-Newton steps at a 0.1 relinearisation threshold
    (the previous default) overshoot there, up to 19 above it (bench/results/online_solver.md)."""
    assert _excess_after_a_station_crossing("dogleg", 0.01, monkeypatch) < 1.0
    assert _excess_after_a_station_crossing("gauss_newton", 0.1, monkeypatch) > 5.0


def test_bad_optimizer_options_are_refused() -> None:
    with pytest.raises(ValueError, match="optimizer"):
        FixedLagConfig(optimizer="newton")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="relinearize_threshold"):
        FixedLagConfig(relinearize_threshold=0.0)
    with pytest.raises(ValueError, match="factorization"):
        FixedLagConfig(factorization="lu")  # type: ignore[arg-type]


def test_vo_translation_and_heading_scales_are_applied_apart() -> None:
    """The calibrated VO levels reach the smoother per component; without a heading level
    the translation's scales the whole motion, as before the two were estimated apart."""
    np.testing.assert_array_equal(FixedLagConfig(vo_sigma_scale=4.0).vo_scales, [4.0, 4.0, 4.0])
    split = FixedLagConfig(vo_sigma_scale=4.0, vo_heading_scale=1.5)
    np.testing.assert_array_equal(split.vo_scales, [4.0, 4.0, 1.5])
    with pytest.raises(ValueError, match="vo_heading_scale"):
        FixedLagConfig(vo_heading_scale=0.0)


def _parked_start(config: FixedLagConfig) -> tuple[np.ndarray, np.ndarray]:
    """A fixed-lag pass started from its weak prior on a vehicle parked for 10 s (VO at its
    standstill floors, 1 mm and 0.1 mrad per keyframe) that then drives 10 s past a station,
    noise-free: (the window's last pose (3,), its true pose (3,))."""
    n = 200
    motions = np.tile([7e-4, 0.0, 1e-4], (n, 1))
    motions[100:, 0] = 0.5
    poses = integrate(motions)
    times = np.arange(n + 1) * 0.1
    sig = np.vstack([np.full((1, 3), np.nan), odometry_sigmas(motions)])
    world = poses + [5.0, 5.0, 0.0]
    rows = [(times[i], 0, float(np.hypot(*(world[i, :2] - [20.0, 0.0]))), 0.5)
            for i in range(0, n + 1, 10)]  # fmt: skip
    fl = FixedLagFusion({0: [20.0, 0.0]}, config)
    fl.start(times[:150], poses[:150], world[:150], sig[:150], rows[:15])
    fl.add(times[150:], poses[150:], sig[150:], rows[15:])
    return fl.window_poses()[1][-1], world[-1]


def test_a_parked_start_is_smoothed() -> None:
    """Cholesky squares the condition number: the weak start prior (10 m, 1 rad) with VO at its
    floors (information 1e8 times the prior's) is an "indeterminate" system to iSAM2's Cholesky;
    QR (the default) solves it, at the truth (noise-free data), with our range factors and
    with GTSAM's native ones (whose pinned stations make another elimination order)."""
    with pytest.raises(RuntimeError, match="ndetermin"):
        _parked_start(FixedLagConfig(factorization="cholesky", native_ranges=False))
    for native in (True, False):
        last, truth = _parked_start(FixedLagConfig(native_ranges=native))
        np.testing.assert_allclose(last, truth, atol=1e-6)
