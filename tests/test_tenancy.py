"""Session ids are scoped by tenant (migration 0004): two tenants use the same id without
seeing each other, and sessions created before the migration keep their id and data."""

from __future__ import annotations

import pytest
from alembic import command
from sqlalchemy import text

from singlelink.app import storage
from singlelink.app.db import Database, alembic_config
from singlelink.app.settings import Settings, resolve_database_url

KEYS = {"key-a": "fleet-a", "key-b": "fleet-b", "key-c": "fleet-c"}


def _auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def test_two_tenants_use_the_same_session_id(make_client) -> None:
    c = make_client(api_keys=KEYS, headers=_auth("key-a"))
    a, b, other = _auth("key-a"), _auth("key-b"), _auth("key-c")
    body = {"session_id": "drive-1"}
    ra = c.post("/v1/vehicles/car-a/sessions", json=body, headers=a)
    rb = c.post("/v1/vehicles/car-b/sessions", json=body, headers=b)
    assert (ra.status_code, rb.status_code) == (201, 201)  # not 409: nothing learnt
    assert ra.json()["session_id"] == rb.json()["session_id"] == "drive-1"
    assert rb.headers["Location"] == "/v1/sessions/drive-1"
    assert c.post("/v1/vehicles/car-a/sessions", json=body, headers=a).status_code == 200
    clash = {"session_id": "drive-1", "options": {"robust": False}}
    assert c.post("/v1/vehicles/car-a/sessions", json=clash, headers=a).status_code == 409
    kf = {"batch_id": "b1", "keyframes": [{"t": 0.0, "x": 0.0, "y": 0.0, "phi": 0.0}]}
    assert c.post("/v1/sessions/drive-1/keyframes", json=kf, headers=a).status_code == 202
    got_a = c.get("/v1/sessions/drive-1", headers=a).json()
    got_b = c.get("/v1/sessions/drive-1", headers=b).json()
    assert (got_a["vehicle_id"], got_a["log_seq"]) == ("car-a", 1)
    assert (got_b["vehicle_id"], got_b["log_seq"]) == ("car-b", 0)
    assert c.get("/v1/sessions/drive-1/batches/b1", headers=b).status_code == 404
    for path in ("", "/estimate", "/trajectory"):
        assert c.get(f"/v1/sessions/drive-1{path}", headers=other).status_code == 404
    assert c.get("/v1/sessions/drive-1/estimate", headers=a).json()["session_id"] == "drive-1"
    pose = c.get("/v1/vehicles/car-b/pose", headers=b).json()
    assert pose["session_id"] == "drive-1"
    listed = c.get("/v1/vehicles/car-a/sessions", headers=a).json()["sessions"]
    assert [s["session_id"] for s in listed] == ["drive-1"]
    with c.app.state.db.read() as s:
        keys = {storage.get_session(s, t, "drive-1").session_id for t in ("fleet-a", "fleet-b")}
    assert keys == {"fleet-a/drive-1", "fleet-b/drive-1"}


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_sessions_from_before_the_migration_keep_their_ids(
    backend, tmp_path, request, make_client
) -> None:
    if backend == "sqlite":
        url = f"sqlite:///{tmp_path / 'old.db'}"
    else:
        url = resolve_database_url(Settings(database_url=request.getfixturevalue("postgres_url")))
    old = Database(url)
    with old.engine.begin() as conn:  # a database of the release before, with one session
        config = alembic_config(url)
        config.attributes["connection"] = conn
        command.upgrade(config, "0003")
        conn.execute(text("INSERT INTO vehicles VALUES ('default', 'car', 1.0)"))
        conn.execute(
            text(
                "INSERT INTO sessions (session_id, tenant, vehicle_id, created_at, options_json, "
                "log_seq, estimated_seq) VALUES ('old-1', 'default', 'car', 1.0, '{}', 0, 0)"
            )
        )
    old.dispose()
    c = make_client(database_url=url)  # migrates to head at start-up
    kf = {"batch_id": "b1", "keyframes": [{"t": 0.0, "x": 0.0, "y": 0.0, "phi": 0.0}]}
    assert c.post("/v1/sessions/old-1/keyframes", json=kf).status_code == 202
    got = c.get("/v1/sessions/old-1").json()
    assert (got["session_id"], got["vehicle_id"], got["log_seq"]) == ("old-1", "car", 1)
    with c.app.state.db.read() as s:
        assert storage.get_session(s, "default", "old-1").session_id == "old-1"  # kept
    again = c.post("/v1/vehicles/car/sessions", json={"session_id": "old-1"})
    assert again.status_code == 200  # the same session, found by its client id
    # the id is now free for another tenant
    other = make_client(database_url=url, api_keys=KEYS, headers=_auth("key-b"))
    assert other.post("/v1/vehicles/v/sessions", json={"session_id": "old-1"}).status_code == 201
