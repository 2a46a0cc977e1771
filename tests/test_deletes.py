"""DELETE of stations, sessions and vehicles (tenant-scoped, 204/404), and the retention
policy: a deleted session's rows are gone from every table, its station evidence included (the
stations it measured are estimated again without it), and a deleted station's evidence and
fleet estimate go with it."""

from __future__ import annotations

import time

import numpy as np
import pytest
from sqlalchemy import text

from singlelink.app import replay
from singlelink.factors import simulation

TABLES = (
    "sessions",
    "batches",
    "keyframes",
    "frames",
    "ranges",
    "estimates",
    "trajectory_rows",
    "checkpoints",
    "station_evidence",
)
UNSURVEYED = "U"  # put without coordinates: the sessions' ranges to it become evidence


@pytest.fixture(scope="module")
def drive() -> simulation.TwoStationDrive:
    return simulation.two_station_drive(6)


def _rows(client, key: str) -> dict[str, int]:
    with client.app.state.db.read() as s:
        return {
            t: int(
                s.execute(
                    text(f"SELECT COUNT(*) FROM {t} WHERE session_id = :k"), {"k": key}
                ).scalar()
            )  # noqa: E501
            for t in TABLES
        }


def _upload(client, drive, vehicle: str, sid: str) -> None:
    replay.put_stations(client, drive.stations_w)
    assert client.put(f"/v1/stations/{UNSURVEYED}", json={}).status_code == 200
    # ranges to the unsurveyed station, 15 m off the drive's middle, every other keyframe
    where = drive.truth_w[len(drive.truth_w) // 2, :2] + np.array([15.0, 0.0])
    heard = [
        (float(t), UNSURVEYED, float(np.hypot(*(p[:2] - where))))
        for t, p in zip(drive.times[::2], drive.truth_w[::2], strict=True)
    ]
    client.post(f"/v1/vehicles/{vehicle}/sessions", json={"session_id": sid})
    for b in replay.batches(drive.times, drive.vo_n, [*drive.range_rows, *heard]):
        assert client.post(f"/v1/sessions/{sid}/{b.path}", json=b.body).status_code == 202


def _estimate(client) -> None:
    """Estimate the sessions, then take their station evidence (the fleet's survey job)."""
    client.app.state.worker.drain()
    client.app.state.worker.survey_once(quiet_s=0.0)


def _survey_rows(client, station_id: str) -> dict[str, int]:
    with client.app.state.db.read() as s:
        return {
            t: int(
                s.execute(
                    text(f"SELECT COUNT(*) FROM {t} WHERE station_id = :s"), {"s": station_id}
                ).scalar()
            )
            for t in ("station_evidence", "station_estimates")
        }


def test_delete_a_station(client, drive) -> None:
    _upload(client, drive, "car", "s1")
    _estimate(client)
    before = client.get("/v1/sessions/s1/estimate")
    assert before.json()["status"] == "resolved"
    station = next(iter(drive.stations_w))
    r = client.delete(f"/v1/stations/{station}")
    assert r.status_code == 204 and r.content == b""
    assert client.get(f"/v1/stations/{station}").status_code == 404
    assert client.delete(f"/v1/stations/{station}").status_code == 404
    assert station not in [s["station_id"] for s in client.get("/v1/stations").json()["stations"]]
    # later ranges to it: refused as for a station that never existed
    t = float(drive.times[-1]) + 1.0
    for sid in (station, "never"):
        body = {"batch_id": f"late-{sid}", "ranges": [{"t": t, "station_id": sid, "range": 5.0}]}
        r = client.post("/v1/sessions/s1/ranges", json=body)
        assert r.status_code == 422
        assert r.json()["detail"] == f"ranges[0].station_id {sid!r} is not a known station"
    # the stored estimate is as it was (the same tag), and later keyframes still estimate
    after = client.get(
        "/v1/sessions/s1/estimate", headers={"If-None-Match": before.headers["etag"]}
    )
    assert after.status_code == 304
    kf = [{"t": t, "x": 80.0, "y": 0.0, "phi": 0.0}]
    client.post("/v1/sessions/s1/keyframes", json={"batch_id": "late-kf", "keyframes": kf})
    client.app.state.worker.drain()
    est = client.get("/v1/sessions/s1/estimate").json()
    assert est["log_seq"] == est["latest_log_seq"] and est["quarantined_count"] == 0
    # the sessions' evidence about a station and the fleet's estimate of it go with it
    assert _survey_rows(client, UNSURVEYED) == {"station_evidence": 1, "station_estimates": 1}
    assert client.delete(f"/v1/stations/{UNSURVEYED}").status_code == 204
    assert _survey_rows(client, UNSURVEYED) == {"station_evidence": 0, "station_estimates": 0}


def test_delete_a_session(client, drive) -> None:
    _upload(client, drive, "car", "old")
    _estimate(client)
    measured = client.get(f"/v1/stations/{UNSURVEYED}").json()["fleet"]
    assert measured["sessions"] == 1 and measured["version"] == 1
    client.post("/v1/vehicles/car/sessions", json={"session_id": "new"})
    key = "default/old"  # the internal key: tenant/client id
    counts = _rows(client, key)
    assert all(counts[t] > 0 for t in TABLES if t != "frames"), counts
    assert client.get("/v1/vehicles/car/pose").json()["session_id"] == "new"
    assert client.delete("/v1/sessions/new").status_code == 204
    assert client.get("/v1/vehicles/car/pose").json()["session_id"] == "old"
    assert client.delete("/v1/sessions/old").status_code == 204
    assert _rows(client, key) == dict.fromkeys(TABLES, 0)
    # the stations it measured are estimated again, without it
    assert client.app.state.worker.survey_once(quiet_s=0.0).stations == counts["station_evidence"]
    measured = client.get(f"/v1/stations/{UNSURVEYED}").json()["fleet"]
    assert measured["sessions"] == 0 and measured["version"] == 2
    assert client.get("/v1/sessions/old").status_code == 404
    assert client.delete("/v1/sessions/old").status_code == 404
    assert client.get("/v1/vehicles/car/pose").status_code == 404
    assert client.get("/v1/vehicles/car").json()["sessions"] == 0
    assert client.get("/v1/poses").json()["poses"] == []
    # the id is free again: a new session of that id starts from nothing
    client.post("/v1/vehicles/car/sessions", json={"session_id": "old"})
    assert client.get("/v1/sessions/old").json()["log_seq"] == 0
    client.app.state.worker.drain()
    assert client.get("/v1/sessions/old/estimate").json()["keyframes"] == 0


def test_delete_a_vehicle(client, drive) -> None:
    _upload(client, drive, "car", "a")
    client.post("/v1/vehicles/car/sessions", json={"session_id": "b"})
    client.post("/v1/vehicles/bus/sessions", json={"session_id": "c"})
    _estimate(client)
    assert _rows(client, "default/a")["station_evidence"] >= 1  # at least the unsurveyed one
    assert client.delete("/v1/vehicles/car").status_code == 204
    for key in ("default/a", "default/b"):
        assert _rows(client, key) == dict.fromkeys(TABLES, 0)
    assert client.get("/v1/vehicles/car").status_code == 404
    assert client.get("/v1/sessions/a").status_code == 404
    assert client.delete("/v1/vehicles/car").status_code == 404
    assert [v["vehicle_id"] for v in client.get("/v1/vehicles").json()["vehicles"]] == ["bus"]
    assert client.get("/v1/sessions/c").status_code == 200


def test_deletes_are_tenant_scoped(make_client) -> None:
    keys = {"key-a": "tenant-a", "key-b": "tenant-b"}
    a = make_client(headers={"X-API-Key": "key-a"}, api_keys=keys)
    b = {"X-API-Key": "key-b"}
    a.put("/v1/stations/S", json={"x": 0, "y": 0})
    a.post("/v1/vehicles/car/sessions", json={"session_id": "s"})
    for path in ("/v1/stations/S", "/v1/sessions/s", "/v1/vehicles/car"):
        assert a.delete(path, headers=b).status_code == 404
        assert a.get(path).status_code == 200
    assert a.delete("/v1/sessions/s", headers={"X-API-Key": "nope"}).status_code == 401


def _age(client, key: str, days: float) -> None:
    with client.app.state.db.write() as s:
        old = time.time() - days * 86400.0
        s.execute(
            text("UPDATE sessions SET last_batch_at = :t, created_at = :t WHERE session_id = :k"),
            {"t": old, "k": key},
        )


def test_retention_deletes_old_sessions_in_chunks(make_client, drive) -> None:
    client = make_client(retention_days=2.0, retention_chunk_rows=7)
    _upload(client, drive, "car", "old")
    _upload(client, drive, "car", "recent")
    client.post("/v1/vehicles/bus/sessions", json={"session_id": "empty"})  # no batch at all
    _estimate(client)
    assert _rows(client, "default/old")["station_evidence"] >= 1  # at least the unsurveyed one
    _age(client, "default/old", 2.5)
    _age(client, "default/recent", 1.5)
    _age(client, "default/empty", 3.0)
    statements: list[str] = []
    from sqlalchemy import event

    def count(conn, cursor, statement, *args) -> None:
        if statement.lstrip().upper().startswith("DELETE"):
            statements.append(statement)

    event.listen(client.app.state.db.derived_engine, "before_cursor_execute", count)
    try:
        assert client.app.state.worker.apply_retention() == 2
    finally:
        event.remove(client.app.state.db.derived_engine, "before_cursor_execute", count)
    assert len(statements) > 40  # hundreds of rows, at most 7 (and ties) per statement
    assert _rows(client, "default/old") == dict.fromkeys(TABLES, 0)
    assert _rows(client, "default/empty")["sessions"] == 0
    assert client.get("/v1/sessions/recent").status_code == 200
    assert client.get("/v1/vehicles/car/pose").json()["session_id"] == "recent"
    assert client.app.state.worker.apply_retention() == 0


def test_retention_runs_in_the_workers(make_client) -> None:
    off = make_client()
    off.post("/v1/vehicles/car/sessions", json={"session_id": "s"})
    _age(off, "default/s", 100.0)
    assert off.app.state.worker.apply_retention() == 0  # unset: keep forever
    on = make_client(worker_threads=1, retention_days=30, retention_every_s=0.05)
    deadline = time.monotonic() + 10.0
    while on.get("/v1/sessions/s").status_code == 200 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert on.get("/v1/sessions/s").status_code == 404
