"""The service on a long drive: per-row trajectory store, checkpoints a restarted worker
resumes from exactly, trajectory pages and streamed TUM."""

from __future__ import annotations

import numpy as np
import pytest

from singlelink.app import replay, storage
from singlelink.app.estimation import SessionEstimator
from singlelink.factors import simulation


@pytest.fixture(scope="module")
def grid() -> simulation.StreetGridDrive:
    return simulation.street_grid_drive(240.0, 8)


def _start(client, grid) -> tuple[str, list]:
    replay.put_stations(client, grid.stations_w, range_sigma=0.3)
    body = {"session_id": "long", "options": {"lag_s": 20.0}}
    assert client.post("/v1/vehicles/car/sessions", json=body).status_code == 201
    return "long", list(replay.batches(grid.times, grid.vo_n, grid.range_rows))


def _post(client, sid: str, batches) -> None:
    for b in batches:
        assert client.post(f"/v1/sessions/{sid}/{b.path}", json=b.body).status_code == 202


def _drive(client, sid: str, batches, restart_at: int | None = None) -> None:
    """Upload 20 batches at a time, one worker pass each; at ``restart_at`` forget the
    estimators (a worker restart or a cache eviction)."""
    worker = client.app.state.worker
    for i in range(0, len(batches), 20):
        if restart_at is not None and i == restart_at:
            worker._cache.clear()

        _post(client, sid, batches[i : i + 20])
        assert worker.drain() == 1


def test_restarted_worker_resumes_from_its_checkpoint_exactly(make_client, grid, monkeypatch):
    live = make_client()
    sid, batches = _start(live, grid)
    _drive(live, sid, batches)
    restarted = make_client(data_dir=live.app.state.settings.data_dir.parent / "restart")
    _start(restarted, grid)
    resumed_from: list[int] = []
    original = SessionEstimator.from_checkpoint.__func__  # type: ignore[attr-defined]

    def spy(cls, options, default_sigma, seq, *args, **kwargs):
        resumed_from.append(seq)
        return original(cls, options, default_sigma, seq, *args, **kwargs)

    monkeypatch.setattr(SessionEstimator, "from_checkpoint", classmethod(spy))
    _drive(restarted, sid, batches, restart_at=20 * (len(batches) // 40))
    assert len(resumed_from) == 1 and 0 < resumed_from[0] <= len(batches)
    a = live.get("/v1/vehicles/car/pose").json()
    b = restarted.get("/v1/vehicles/car/pose").json()
    assert a["status"] == b["status"] == "resolved" and a["log_seq"] == b["log_seq"]
    np.testing.assert_allclose(b["pose"], a["pose"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(b["covariance"], a["covariance"], rtol=1e-9, atol=1e-12)
    ta = live.get(f"/v1/sessions/{sid}/trajectory").json()
    tb = restarted.get(f"/v1/sessions/{sid}/trajectory").json()
    assert ta["times"] == tb["times"] and len(ta["times"]) == len(grid.times)
    np.testing.assert_allclose(tb["poses"], ta["poses"], rtol=0, atol=1e-9)
    err = np.hypot(*(np.asarray(ta["poses"])[:, :2] - grid.truth_w[:, :2]).T)
    assert np.sqrt(np.mean(err**2)) < 0.5
    with live.app.state.db.read() as s:
        checkpoint = storage.get_checkpoint(s, storage.session_key("default", sid))
    assert checkpoint is not None and checkpoint[0] <= a["log_seq"]


def test_trajectory_pages_windows_and_streamed_tum(client, grid) -> None:
    sid, batches = _start(client, grid)
    _drive(client, sid, batches)
    url = f"/v1/sessions/{sid}/trajectory"
    whole = client.get(url).json()
    assert whole["next_cursor"] is None and len(whole["times"]) == len(grid.times)
    pages, cursor = [], None
    while True:
        params = {"limit": 97} | ({"cursor": cursor} if cursor else {})
        page = client.get(url, params=params).json()
        pages.append(page)
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert len(pages) == -(-len(grid.times) // 97)
    assert [t for p in pages for t in p["times"]] == whole["times"]
    assert [q for p in pages for q in p["poses"]] == whole["poses"]
    part = client.get(url, params={"since": 60.0, "until": 90.0}).json()
    assert part["times"] == [t for t in whole["times"] if 60.0 <= t <= 90.0]
    tum = client.get(url, params={"format": "tum", "since": 60.0}).text.splitlines()
    assert len(tum) == sum(1 for t in whole["times"] if t >= 60.0)
    t0, x0, y0 = (float(v) for v in tum[0].split()[:3])
    i = whole["times"].index(t0)
    assert (x0, y0) == pytest.approx(whole["poses"][i][:2], abs=1e-6)
    # rows written after the estimate at the last log entry but one: only the recent ones
    changed = client.get(url, params={"changed_after_seq": whole["log_seq"] - 1}).json()
    assert 0 < len(changed["times"]) < len(whole["times"]) / 4
    assert changed["times"][-1] == whole["times"][-1]
    r = client.get(url, params={"cursor": "not-a-cursor"})
    assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem")
    assert client.get(url, params={"limit": 0}).status_code == 422


def test_rebuild_starts_over_from_the_log(client, grid) -> None:
    sid, batches = _start(client, grid)
    _drive(client, sid, batches[:200])
    before = client.get(f"/v1/sessions/{sid}/trajectory").json()
    assert client.post(f"/v1/sessions/{sid}/rebuild").status_code == 202
    with client.app.state.db.read() as s:
        assert storage.get_checkpoint(s, storage.session_key("default", sid)) is None
        assert storage.trajectory_page(s, storage.session_key("default", sid)) == []
    client.app.state.worker.drain()
    after = client.get(f"/v1/sessions/{sid}/trajectory").json()
    assert after["times"] == before["times"]
    np.testing.assert_allclose(after["poses"], before["poses"], atol=0.02)


def test_unusable_checkpoint_falls_back_to_the_whole_log(make_client, grid) -> None:
    live = make_client()
    sid, batches = _start(live, grid)
    _drive(live, sid, batches[:200])
    other = make_client(data_dir=live.app.state.settings.data_dir.parent / "damaged")
    _start(other, grid)
    _drive(other, sid, batches[:180])
    other.app.state.worker._cache.clear()
    with other.app.state.db.write() as s:  # a checkpoint this version cannot read
        assert storage.get_checkpoint(s, storage.session_key("default", sid)) is not None
        storage.store_checkpoint(s, storage.session_key("default", sid), 1, '{"format": 99}')
    _post(other, sid, batches[180:200])
    assert other.app.state.worker.drain() == 1
    a = live.get("/v1/vehicles/car/pose").json()
    b = other.get("/v1/vehicles/car/pose").json()
    assert b["status"] == "resolved" and b["log_seq"] == a["log_seq"]
    np.testing.assert_allclose(b["pose"], a["pose"], rtol=0, atol=1e-9)
