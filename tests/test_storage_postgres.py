"""The same service on a real PostgreSQL server (a throwaway cluster, see conftest)."""

from __future__ import annotations

import concurrent.futures

import numpy as np
import pytest
from sqlalchemy import inspect

from app import replay, storage
from app.db import Database
from app.settings import Settings, resolve_database_url
from factors import simulate, solve_session


def _pg_client(make_client, url: str):
    return make_client(database_url=url)


def test_drive_through_the_api_on_postgres(make_client, postgres_url) -> None:
    drive = simulate.two_station_drive(4)
    rows = [(t, s, r, g) for (t, s, r), g in zip(drive.range_rows, drive.range_sigmas, strict=True)]
    c = _pg_client(make_client, postgres_url)
    assert c.app.state.db.engine.dialect.name == "postgresql"
    replay.put_stations(c, drive.stations_w)
    batch = {"options": {"solver": "batch"}}
    sid, seq = replay.upload(c, "car", drive.times, drive.vo_n, rows, session_body=batch)
    first = next(iter(replay.batches(drive.times, drive.vo_n, rows)))
    assert c.post(f"/v1/sessions/{sid}/{first.path}", json=first.body).json()["replayed"]
    changed = {**first.body, "keyframes": first.body["keyframes"][:1]}
    assert c.post(f"/v1/sessions/{sid}/keyframes", json=changed).status_code == 409
    assert c.app.state.worker.drain() == 1
    world = c.get(f"/v1/sessions/{sid}/trajectory").json()
    direct = solve_session(drive.times, drive.vo_n, rows, drive.stations_w, sigma_range=1.0)
    np.testing.assert_allclose(world["poses"], direct.world_poses, atol=1e-9)
    assert world["log_seq"] == seq
    c.__exit__(None, None, None)
    again = _pg_client(make_client, postgres_url)  # a restart, or another node
    assert again.get(f"/v1/sessions/{sid}/trajectory").json()["poses"] == world["poses"]


def test_concurrent_retries_store_one_batch_on_postgres(make_client, postgres_url) -> None:
    c = _pg_client(make_client, postgres_url)
    sid = c.post("/v1/vehicles/car/sessions", json={}).json()["session_id"]
    body = {"batch_id": "k", "keyframes": replay.keyframe_rows(np.arange(5.0), np.zeros((5, 3)))}
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        post = lambda _: c.post(f"/v1/sessions/{sid}/keyframes", json=body)  # noqa: E731
        acks = list(pool.map(post, range(8)))
    assert all(a.status_code == 202 for a in acks)
    assert sum(not a.json()["replayed"] for a in acks) == 1
    assert {a.json()["log_seq"] for a in acks} == {1}
    # distinct batches racing on one session get distinct, gapless sequence numbers
    bodies = [
        {"batch_id": f"p{i}", "keyframes": replay.keyframe_rows([10.0 + i], np.zeros((1, 3)))}
        for i in range(8)
    ]
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        acks = list(pool.map(lambda b: c.post(f"/v1/sessions/{sid}/keyframes", json=b), bodies))
    assert sorted(a.json()["log_seq"] for a in acks) == list(range(2, 10))


def test_one_solver_per_session_across_processes(postgres_url) -> None:
    db = Database(resolve_database_url(Settings(database_url=postgres_url)))
    db.migrate()
    with db.write() as s:
        session, _ = storage.create_session(s, "t", "car", None, None, None, None, {})
        sid = session.session_id
    with db.write() as s:
        assert storage.claim_session(s, sid, "node-a", 1000.0, 60.0)
    with db.write() as s:
        assert not storage.claim_session(s, sid, "node-b", 1010.0, 60.0)
        assert storage.claim_session(s, sid, "node-a", 1010.0, 60.0)  # renewal
    with db.write() as s:
        assert storage.claim_session(s, sid, "node-b", 1071.0, 60.0)  # lease ran out
    db.dispose()


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_migrations_build_the_model_schema(backend, tmp_path, request) -> None:
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from app.models import Base

    if backend == "sqlite":
        url = f"sqlite:///{tmp_path / 'm.db'}"
    else:
        url = resolve_database_url(Settings(database_url=request.getfixturevalue("postgres_url")))
    db = Database(url)
    db.migrate()
    db.migrate()  # idempotent
    with db.engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
        tables = set(inspect(conn).get_table_names())
    assert diff == []
    assert {"stations", "sessions", "batches", "keyframes", "ranges", "estimates"} <= tables
    db.dispose()
