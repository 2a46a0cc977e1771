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


@pytest.fixture
def make_client(tmp_path: Path) -> Iterator[Callable[..., object]]:
    """``make_client(**settings)`` -> a started TestClient (dev key sent by default) on
    ``tmp_path/db`` unless ``data_dir``/``database_url`` is given; workers are off unless
    ``worker_threads`` is given. Clients are closed at teardown."""
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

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


def _pg_bin(name: str) -> str | None:
    import glob
    import shutil

    found = shutil.which(name)
    if found:
        return found
    candidates = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    return candidates[-1] if candidates else None


def _unprivileged_user() -> str | None:
    """PostgreSQL refuses to run as root: when root, run it as ``postgres`` (or ``nobody``)."""
    import os
    import pwd

    if os.geteuid() != 0:
        return None
    for user in ("postgres", "nobody"):
        try:
            pwd.getpwnam(user)
            return user
        except KeyError:
            continue
    raise RuntimeError("running as root and no unprivileged user to run PostgreSQL as")


@pytest.fixture(scope="session")
def postgres_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A PostgreSQL cluster initdb'd in a temp dir on a free loopback port, for this test run;
    yields its base URL (``postgresql://postgres@127.0.0.1:PORT``). Skips when the server
    binaries are missing, unless SINGLELINK_REQUIRE_POSTGRES=1 (CI), when it fails."""
    import os
    import shutil
    import subprocess
    import tempfile

    from app.server import free_port

    initdb, pg_ctl = _pg_bin("initdb"), _pg_bin("pg_ctl")
    if initdb is None or pg_ctl is None:
        reason = "PostgreSQL server binaries (initdb, pg_ctl) not found"
        if os.environ.get("SINGLELINK_REQUIRE_POSTGRES") == "1":
            pytest.fail(reason + " and SINGLELINK_REQUIRE_POSTGRES=1")
        pytest.skip(reason)
    user = _unprivileged_user()
    root = Path(tempfile.mkdtemp(prefix="singlelink-pg-"))
    data, sock = root / "data", root / "sock"
    sock.mkdir()
    if user is not None:
        import pwd

        pw = pwd.getpwnam(user)
        for p in (root, sock):
            os.chown(p, pw.pw_uid, pw.pw_gid)
    prefix = ["runuser", "-u", user, "--"] if user is not None else []
    port = free_port()
    log = root / "server.log"

    def run(*cmd: str) -> None:
        subprocess.run([*prefix, *cmd], check=True, capture_output=True, cwd=root)

    try:
        run(initdb, "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync")
        opts = f"-p {port} -k {sock} -c listen_addresses=127.0.0.1 -c fsync=off"
        run(pg_ctl, "-D", str(data), "-o", opts, "-l", str(log), "-w", "-t", "60", "start")
    except subprocess.CalledProcessError as exc:
        detail = (exc.stderr or b"").decode(errors="replace")[-2000:]
        shutil.rmtree(root, ignore_errors=True)
        if os.environ.get("SINGLELINK_REQUIRE_POSTGRES") == "1":
            pytest.fail(f"could not start PostgreSQL: {detail}")
        pytest.skip(f"could not start PostgreSQL: {detail}")
    try:
        yield f"postgresql://postgres@127.0.0.1:{port}"
    finally:
        subprocess.run([*prefix, pg_ctl, "-D", str(data), "-m", "immediate", "stop"], cwd=root)
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture
def postgres_url(postgres_server: str) -> str:
    """A fresh, empty database on the throwaway server, for one test."""
    import uuid

    import psycopg

    name = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(f"{postgres_server}/postgres", autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"{postgres_server}/{name}"
