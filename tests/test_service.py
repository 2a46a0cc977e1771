"""The service's estimates: equal to factors.solve_session on the same data, independent of
arrival order and retries, durable across a restart, rebuildable from the log exactly."""

from __future__ import annotations

import time

import numpy as np
import pytest

from singlelink.app import replay
from singlelink.factors import protection_levels, simulation, solve_session
from tests.conftest import AS_SERVED


@pytest.fixture(scope="module")
def drive() -> simulation.TwoStationDrive:
    return simulation.two_station_drive(11)


def _rows(drive: simulation.TwoStationDrive) -> list[tuple]:
    return [
        (t, s, r, sg) for (t, s, r), sg in zip(drive.range_rows, drive.range_sigmas, strict=True)
    ]


def _upload(client, drive, vehicle: str = "car", order=None, solver=None) -> tuple[str, int]:
    replay.put_stations(client, drive.stations_w)
    body = {"options": {"solver": solver}} if solver else {}
    r = client.post(f"/v1/vehicles/{vehicle}/sessions", json=body)
    sid = r.json()["session_id"]
    all_batches = list(replay.batches(drive.times, drive.vo_n, _rows(drive)))
    if order is not None:
        all_batches = [all_batches[i] for i in order]
    seq = 0
    for b in all_batches:
        ack = client.post(f"/v1/sessions/{sid}/{b.path}", json=b.body)
        assert ack.status_code == 202, ack.text
        seq = max(seq, ack.json()["log_seq"])
    return sid, seq


def _estimate(client, sid: str) -> dict:
    out = {
        "anchors": client.get(f"/v1/sessions/{sid}/anchors").json(),
        "transform": client.get(f"/v1/sessions/{sid}/transform").json(),
        "world": client.get(f"/v1/sessions/{sid}/trajectory").json(),
        "nav": client.get(f"/v1/sessions/{sid}/trajectory", params={"frame": "nav"}).json(),
    }
    for part in out.values():  # timing fields differ between runs; the numbers must not
        for key in ("computed_at", "computed_at_rfc3339", "age_s", "session_id"):
            part.pop(key, None)
    return out


def test_batch_solver_equals_solve_session(client, drive) -> None:
    sid, seq = _upload(client, drive, solver="batch")
    assert client.app.state.worker.drain() == 1
    world = client.get(f"/v1/sessions/{sid}/trajectory").json()
    assert world["log_seq"] == seq and world["status"] == "resolved"
    rows = _rows(drive)
    direct = solve_session(drive.times, drive.vo_n, rows, drive.stations_w, **AS_SERVED)
    np.testing.assert_allclose(world["poses"], direct.world_poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(world["covariances"], direct.world_covariances, atol=1e-12)
    tf = client.get(f"/v1/sessions/{sid}/transform").json()
    assert tf["rotation"] == pytest.approx(direct.transform.theta, abs=1e-12)
    np.testing.assert_allclose(
        world["protection_levels"], protection_levels(direct.world_covariances), rtol=1e-12
    )
    pose = client.get("/v1/vehicles/car/pose").json()
    np.testing.assert_allclose(pose["pose"], direct.world_poses[-1], atol=1e-9)
    assert pose["status"] == "resolved" and np.linalg.eigvalsh(pose["covariance"]).min() > 0
    assert direct.integrity is not None and pose["alarm"] is bool(direct.integrity.alarms[-1])
    est = client.get(f"/v1/sessions/{sid}/estimate").json()
    assert est["status"] == "resolved" and est["keyframes"] == len(drive.times)
    assert est["residuals"]["n_ranges"] == len(drive.range_rows) and est["solve_ms"] > 0


def test_incremental_solver_tracks_the_batch_solution(client, drive) -> None:
    rows = _rows(drive)
    direct = solve_session(drive.times, drive.vo_n, rows, drive.stations_w, **AS_SERVED)
    sid, seq = _upload(client, drive)
    # fold the log as it arrives: one worker pass per uploaded batch
    assert client.app.state.worker.drain() == 1
    world = client.get(f"/v1/sessions/{sid}/trajectory").json()
    assert world["status"] == "resolved" and world["covariances"] is None
    # fixed-lag smoothing (30 s of this 37 s drive) vs batch LM on the same graph: poses that
    # left the window were final before the last ranges came in (measured: 1.1 cm at most)
    np.testing.assert_allclose(world["poses"], direct.world_poses, atol=0.02)
    pose = client.get("/v1/vehicles/car/pose").json()
    assert pose["status"] == "resolved" and pose["log_seq"] == seq
    assert pose["alarm"] is False  # the ranges' innovation tests (factors.range_monitor) pass
    np.testing.assert_allclose(pose["pose"], direct.world_poses[-1], atol=0.01)
    np.testing.assert_allclose(pose["covariance"], direct.world_covariances[-1], rtol=0.2)
    # and against the truth: the paper's Fig. 10 regime (0.1-0.3 m RMSE), seed fixed
    err = np.hypot(*(np.asarray(world["poses"])[:, :2] - drive.truth_w[:, :2]).T)
    assert np.sqrt(np.mean(err**2)) < 0.5
    assert "fixed-lag" in client.get(f"/v1/sessions/{sid}/estimate").json()["message"]


def test_incremental_estimate_is_the_same_however_the_worker_batches_it(make_client, drive):
    """Solving after every batch, or once at the end, or rebuilding: the same numbers."""
    live = make_client()
    sid, _ = _upload(live, drive)
    all_batches = list(replay.batches(drive.times, drive.vo_n, _rows(drive)))
    stepwise = make_client(data_dir=live.app.state.settings.data_dir.parent / "stepwise")
    replay.put_stations(stepwise, drive.stations_w)
    sid2 = stepwise.post("/v1/vehicles/car/sessions", json={}).json()["session_id"]
    for b in all_batches:
        stepwise.post(f"/v1/sessions/{sid2}/{b.path}", json=b.body)
        stepwise.app.state.worker.drain()
    live.app.state.worker.drain()
    a, b = _estimate(live, sid), _estimate(stepwise, sid2)
    assert a["world"]["poses"] == b["world"]["poses"]
    live.post(f"/v1/sessions/{sid}/rebuild")
    live.app.state.worker.drain()
    assert _estimate(live, sid) == a


@pytest.mark.parametrize("solver", ["batch", "incremental"])
def test_out_of_order_and_retried_batches(make_client, tmp_path, drive, solver) -> None:
    """Shuffled arrival, retries and re-sent keyframes: the batch solver gives the in-order
    estimate exactly; the incremental one folds late data inside its window in another order,
    so equal within 2 cm (data older than the window: the next test)."""
    a = make_client()
    sid_a, _ = _upload(a, drive, "in-order", solver=solver)
    a.app.state.worker.drain()
    n = len(list(replay.batches(drive.times, drive.vo_n, _rows(drive))))
    if solver == "batch":
        shuffled = np.random.default_rng(5).permutation(n)
    else:  # late by up to 8 batches (4 s): inside the fixed-lag window, folded in
        delay = np.arange(n) + np.random.default_rng(5).uniform(0.0, 8.0, n)
        shuffled = np.argsort(delay, kind="stable")
    b = make_client(data_dir=tmp_path / "other")
    sid_b, _ = _upload(b, drive, "shuffled", order=shuffled, solver=solver)
    # retries of already stored batches, and a re-send of old keyframes under a new batch id
    for blk in list(replay.batches(drive.times, drive.vo_n, _rows(drive)))[:5]:
        again = b.post(f"/v1/sessions/{sid_b}/{blk.path}", json=blk.body).json()
        assert again["replayed"] is True
    resend = replay.keyframe_rows(drive.times[:10], drive.vo_n[:10])
    ack = b.post(
        f"/v1/sessions/{sid_b}/keyframes", json={"batch_id": "resend", "keyframes": resend}
    )
    assert ack.json()["duplicates"] == 10 and ack.json()["new"] == 0
    b.app.state.worker.drain()
    ea, eb = _estimate(a, sid_a), _estimate(b, sid_b)
    assert eb["world"]["times"] == ea["world"]["times"]
    if solver == "batch":
        assert eb["world"]["poses"] == ea["world"]["poses"]
        assert eb["anchors"]["anchors"] == ea["anchors"]["anchors"]
        assert eb["transform"]["rotation"] == ea["transform"]["rotation"]
    else:
        # poses leave the window (and become final) at other moments: within 2 cm
        np.testing.assert_allclose(eb["world"]["poses"], ea["world"]["poses"], atol=0.02)
    assert eb["world"]["status"] == "resolved"


def test_partial_log_is_ambiguous_with_one_station(client, drive) -> None:
    replay.put_stations(client, drive.stations_w)
    sid = client.post("/v1/vehicles/car/sessions", json={}).json()["session_id"]
    t_first_b = min(t for t, s, _ in drive.range_rows if s == "B")
    k = drive.times < t_first_b
    rows = [r for r in _rows(drive) if r[0] < t_first_b]
    for blk in replay.batches(drive.times[k], drive.vo_n[k], rows):
        assert client.post(f"/v1/sessions/{sid}/{blk.path}", json=blk.body).status_code == 202
    client.app.state.worker.drain()
    pose = client.get("/v1/vehicles/car/pose").json()
    assert pose["status"] == "ambiguous" and pose["pose"] is None
    amb = pose["ambiguity"]
    assert amb["station_id"] == "A" and amb["center_w"] == pytest.approx(drive.stations_w["A"])
    truth_radius = np.hypot(*(drive.truth_w[k][-1, :2] - np.asarray(drive.stations_w["A"])))
    assert amb["radius"] == pytest.approx(truth_radius, abs=1.0)
    assert client.get(f"/v1/sessions/{sid}/transform").json()["status"] == "ambiguous"
    assert client.get(f"/v1/sessions/{sid}/trajectory").json()["poses"] == []


def test_station_put_after_a_pass_is_used_by_the_next(client, drive) -> None:
    """The worker keeps each tenant's station map between passes; a put must reach it."""
    client.put("/v1/stations/A", json=dict(zip("xy", drive.stations_w["A"], strict=True)))
    sid = client.post("/v1/vehicles/car/sessions", json={}).json()["session_id"]
    t_first_b = min(t for t, s, _ in drive.range_rows if s == "B")
    batches = list(replay.batches(drive.times, drive.vo_n, _rows(drive)))
    early = [b for b in batches if b.t_last < t_first_b]
    for b in early:
        assert client.post(f"/v1/sessions/{sid}/{b.path}", json=b.body).status_code == 202
    assert client.app.state.worker.drain() == 1
    assert client.get("/v1/vehicles/car/pose").json()["status"] == "ambiguous"
    client.put("/v1/stations/B", json=dict(zip("xy", drive.stations_w["B"], strict=True)))
    for b in batches[len(early) :]:
        assert client.post(f"/v1/sessions/{sid}/{b.path}", json=b.body).status_code == 202
    assert client.app.state.worker.drain() == 1
    pose = client.get("/v1/vehicles/car/pose").json()
    assert pose["status"] == "resolved"
    assert np.hypot(*(np.asarray(pose["pose"][:2]) - drive.truth_w[-1, :2])) < 1.0


def test_restart_on_the_same_sqlite_file_and_rebuild(make_client, tmp_path, drive) -> None:
    first = make_client()
    sid, seq = _upload(first, drive)
    first.app.state.worker.drain()
    before = _estimate(first, sid)
    tum = first.get(f"/v1/sessions/{sid}/trajectory", params={"format": "tum"}).text
    first.__exit__(None, None, None)  # the process goes away; only the file remains

    second = make_client()
    assert _estimate(second, sid) == before  # served from storage, no solve needed
    assert second.app.state.worker.drain() == 0
    r = second.post(f"/v1/sessions/{sid}/rebuild")
    assert r.status_code == 202 and r.json()["estimated_seq"] == 0
    assert second.get(f"/v1/sessions/{sid}/anchors").json()["log_seq"] == 0
    assert second.app.state.worker.drain() == 1
    assert _estimate(second, sid) == before  # rebuilt from the log exactly
    assert second.get(f"/v1/sessions/{sid}/trajectory", params={"format": "tum"}).text == tum
    # an acknowledged retry after the restart is still recognised
    first_batch = next(iter(replay.batches(drive.times, drive.vo_n, _rows(drive))))
    again = second.post(f"/v1/sessions/{sid}/{first_batch.path}", json=first_batch.body).json()
    assert again["replayed"] and again["status"] == "applied" and again["log_seq"] == 1


def test_worker_threads_catch_up_without_help(make_client, drive) -> None:
    c = make_client(worker_threads=2, worker_poll_s=0.05)
    sid, seq = _upload(c, drive)
    deadline = time.monotonic() + 120.0
    while c.get(f"/v1/sessions/{sid}").json()["estimated_seq"] < seq:
        assert time.monotonic() < deadline, "workers did not apply the log"
        time.sleep(0.05)
    pose = c.get("/v1/vehicles/car/pose").json()
    assert pose["status"] == "resolved" and pose["log_seq"] == seq
    ack = c.get(f"/v1/sessions/{sid}/batches/bk0").json()
    assert ack["status"] == "applied"


def test_estimator_failure_is_quarantined_not_retried_forever(client, monkeypatch) -> None:
    from singlelink.app.estimation import SessionEstimator

    def boom(*_a, **_k):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(SessionEstimator, "fold", boom)
    sid = client.post("/v1/vehicles/car/sessions", json={}).json()["session_id"]
    kf = replay.keyframe_rows(np.arange(3.0), np.zeros((3, 3)))
    client.post(f"/v1/sessions/{sid}/keyframes", json={"batch_id": "k", "keyframes": kf})
    assert client.app.state.worker.drain() == 1
    pose = client.get("/v1/vehicles/car/pose").json()
    assert pose["status"] == "no_fix" and pose["log_seq"] == 1
    assert client.app.state.worker.drain() == 0
    summary = client.get(f"/v1/sessions/{sid}/estimate").json()
    assert summary["status"] == "no_fix" and "no usable log entries" in summary["message"]
    assert summary["quarantined_entries"] == [
        {"log_seq": 1, "reason": "RuntimeError: solver exploded"}
    ]


def test_cli_openapi_check_and_rebuild(make_client, tmp_path, drive, monkeypatch, capsys) -> None:
    from singlelink.app import cli
    from singlelink.app.settings import get_settings

    assert cli.main(["openapi", "--check"]) == 0
    stale = tmp_path / "stale.json"
    stale.write_text("{}")
    assert cli.main(["openapi", "--check", "--output", str(stale)]) == 1
    c = make_client()
    sid, _ = _upload(c, drive)
    c.app.state.worker.drain()
    monkeypatch.setenv("SINGLELINK_DATA_DIR", str(c.app.state.settings.data_dir))
    monkeypatch.delenv("DATABASE_URL", raising=False)
    get_settings.cache_clear()
    try:
        capsys.readouterr()
        assert cli.main(["rebuild", sid]) == 0
    finally:
        get_settings.cache_clear()
    assert "matches" in capsys.readouterr().out
