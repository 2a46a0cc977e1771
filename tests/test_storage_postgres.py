"""The same service on a real PostgreSQL server (a throwaway cluster, see conftest)."""

from __future__ import annotations

import concurrent.futures

import numpy as np
import pytest
from sqlalchemy import inspect

from singlelink.app import replay, storage
from singlelink.app.db import Database
from singlelink.app.settings import Settings, resolve_database_url
from singlelink.factors import simulation, solve_session
from tests.conftest import AS_SERVED


def _pg_client(make_client, url: str):
    return make_client(database_url=url)


def test_drive_through_the_api_on_postgres(make_client, postgres_url) -> None:
    drive = simulation.two_station_drive(4)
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
    direct = solve_session(drive.times, drive.vo_n, rows, drive.stations_w, **AS_SERVED)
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


def _varchar_length_only(change) -> bool:
    ops = change if isinstance(change, list) else [change]
    return all(
        op[0] == "modify_type"
        and {type(op[5]).__name__, type(op[6]).__name__} <= {"VARCHAR", "String"}
        for op in ops
    )


def _migrated(backend: str, tmp_path, request) -> Database:
    """A database of ``backend`` (a file, or the throwaway cluster) at the newest migration."""
    if backend == "sqlite":
        url = f"sqlite:///{tmp_path / 'm.db'}"
    else:
        url = resolve_database_url(Settings(database_url=request.getfixturevalue("postgres_url")))
    db = Database(url)
    db.migrate()
    return db


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
# the survey job's expression index (migration 0007) cannot be reflected, so not compared
@pytest.mark.filterwarnings("ignore:.*expression-based index")
def test_migrations_build_the_model_schema(backend, tmp_path, request) -> None:
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from singlelink.app.models import Base

    db = _migrated(backend, tmp_path, request)
    db.migrate()  # idempotent
    with db.engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
        tables = set(inspect(conn).get_table_names())
    if backend == "sqlite":  # SQLite ignores VARCHAR lengths; migration 0003 widens them on PG
        diff = [d for d in diff if not _varchar_length_only(d)]
    assert diff == []
    assert {"stations", "sessions", "batches", "keyframes", "ranges", "estimates"} <= tables
    db.dispose()


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_the_survey_job_finds_its_sessions_by_index(backend, tmp_path, request) -> None:
    """The survey job's query is answered from the partial index of the sessions waiting for
    it, not by reading every session of the fleet (table scans ruled out on PostgreSQL, whose
    planner would scan a table this small), and returns the waiting ones, quietest first."""
    from sqlalchemy import text

    db = _migrated(backend, tmp_path, request)
    query = storage._UNSURVEYED.params(before=100.0, limit=8)
    compiled = storage._UNSURVEYED.compile(db.engine)
    params = compiled.construct_params({"before": 100.0, "limit": 8})
    if compiled.positiontup is not None:  # SQLite's "?" parameters
        params = tuple(params[k] for k in compiled.positiontup)
    explain = "EXPLAIN " if backend == "postgresql" else "EXPLAIN QUERY PLAN "
    with db.engine.connect() as conn:
        rows = [
            {"session_id": f"t/s{i}", "client_id": f"s{i}", "tenant": "t", "vehicle_id": "v",
             "created_at": 10.0 - i, "log_seq": 3, "surveyed_seq": 3 if i == 0 else i}
            for i in range(4)
        ]  # fmt: skip
        conn.execute(storage._SESSIONS.insert(), rows)
        if backend == "postgresql":
            conn.execute(text("SET enable_seqscan = off"))
        plan = "\n".join(str(r[-1]) for r in conn.exec_driver_sql(explain + str(compiled), params))
        found = [r.session_id for r in conn.execute(query)]
    assert "ix_sessions_unsurveyed" in plan, plan
    assert found == ["t/s2", "t/s1"]  # s0 is surveyed up to its log, s3 has nothing new
    db.dispose()


def test_racing_first_creates_and_long_ids_on_postgres(make_client, postgres_url) -> None:
    c = _pg_client(make_client, postgres_url)
    long_id = "s" * 128  # the API's limit; the first schema's columns held 64
    with concurrent.futures.ThreadPoolExecutor(16) as pool:
        creates = list(
            pool.map(
                lambda i: (
                    c.post(f"/v1/vehicles/v{i % 3}/sessions", json={"session_id": "race"})
                    if i % 2
                    else c.put(f"/v1/stations/{long_id}", json={"x": float(i), "y": 0.0})
                ),
                range(50),
            )
        )
    assert not [r.status_code for r in creates if r.status_code >= 500]
    sessions = [r for i, r in enumerate(creates) if i % 2]
    assert all(r.status_code in (200, 201, 409) for r in sessions)
    assert sum(r.status_code == 201 for r in sessions) == 1
    assert all(r.status_code == 200 for i, r in enumerate(creates) if i % 2 == 0)
    assert c.get(f"/v1/stations/{long_id}").status_code == 200
    r = c.post("/v1/vehicles/car/sessions", json={"session_id": long_id})
    assert r.status_code == 201 and r.json()["session_id"] == long_id


def test_database_gone_is_503_with_retry_after(make_client, postgres_url) -> None:
    import psycopg

    c = _pg_client(make_client, postgres_url)
    assert c.put("/v1/stations/A", json={"x": 0.0, "y": 0.0}).status_code == 200
    base, name = postgres_url.rsplit("/", 1)
    with psycopg.connect(f"{base}/postgres", autocommit=True) as conn:
        conn.execute(f'DROP DATABASE "{name}" WITH (FORCE)')
    r = c.get("/v1/stations/A")
    assert r.status_code == 503 and r.headers["retry-after"].isdigit()
    assert r.headers["content-type"].startswith("application/problem+json")
