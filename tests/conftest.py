"""Shared fixtures. Service tests: an app on a temporary SQLite file, with workers that the test
drives itself (``drain``) so results never depend on timing."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest


def pytest_configure(config: pytest.Config) -> None:
    # fastapi.testclient warns about its own httpx use; not ours to fix
    config.addinivalue_line("filterwarnings", "ignore:Using `httpx`")


DEV_HEADERS = {"Authorization": "Bearer singlelink-dev-key"}
#: ``solve_session`` arguments that give what the service's batch solver computes for a session
#: with default options (range sigma 1 m as the starting level, scale not estimated, noise
#: levels calibrated)
AS_SERVED = {"sigma_range": 1.0, "estimate_scale": False, "calibrate_noise": True}


@pytest.fixture
def make_client(tmp_path: Path) -> Iterator[Callable[..., object]]:
    """``make_client(**settings)`` -> a started TestClient (dev key sent by default) on
    ``tmp_path/db`` unless ``data_dir``/``database_url`` is given; workers are off unless
    ``worker_threads`` is given. Clients are closed at teardown."""
    from fastapi.testclient import TestClient

    from singlelink.app.main import create_app
    from singlelink.app.settings import Settings

    opened: list[TestClient] = []

    def _make(headers: dict[str, str] | None = None, **overrides: object) -> TestClient:
        fields: dict[str, object] = {"data_dir": tmp_path / "db", "worker_threads": 0}
        fields.update(overrides)
        client = TestClient(create_app(Settings(**fields)), headers=headers or DEV_HEADERS)
        client.__enter__()
        opened.append(client)
        return client

    yield _make
    for client in reversed(opened):
        client.__exit__(None, None, None)


@pytest.fixture
def client(make_client: Callable[..., object]) -> object:
    return make_client()


# ---------------------------------------------------------------- a throwaway PostgreSQL server


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[str]:
    """A PostgreSQL cluster initdb'd in a temp dir on a free loopback port, for this test run
    (:class:`tests.pg_cluster.PgCluster`); yields its base URL
    (``postgresql://postgres@127.0.0.1:PORT``). Skips when the server binaries are missing or it
    cannot start, unless SINGLELINK_REQUIRE_POSTGRES=1 (CI), when it fails."""
    import os

    from tests.pg_cluster import PgCluster

    def unavailable(exc: RuntimeError) -> None:
        if os.environ.get("SINGLELINK_REQUIRE_POSTGRES") == "1":
            pytest.fail(f"{exc} and SINGLELINK_REQUIRE_POSTGRES=1")
        pytest.skip(str(exc))

    try:
        cluster = PgCluster()
    except RuntimeError as exc:
        unavailable(exc)
    try:
        cluster.start()
    except RuntimeError as exc:
        cluster.remove()
        unavailable(exc)
    try:
        yield cluster.url
    finally:
        cluster.remove()


@pytest.fixture
def postgres_url(postgres_server: str) -> str:
    """A fresh, empty database on the throwaway server, for one test."""
    import uuid

    import psycopg

    name = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(f"{postgres_server}/postgres", autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"{postgres_server}/{name}"
