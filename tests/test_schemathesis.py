"""Schemathesis over the whole OpenAPI document, every check, against a live server on SQLite
and on the real PostgreSQL the tests start (schemathesis.toml holds the expected answers to
schema-valid data that a rule refuses). Bounded: a fixed seed and 25 cases per operation."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from singlelink.app.server import BackgroundServer
from singlelink.app.settings import DEFAULT_DEV_KEY, Settings

ROOT = Path(__file__).resolve().parents[1]
ST = Path(sys.executable).with_name("st")


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_whole_spec_passes_every_check(backend, tmp_path, request) -> None:
    if not ST.exists():
        pytest.fail("schemathesis (a dev dependency) is not installed")
    url = request.getfixturevalue("postgres_url") if backend == "postgresql" else None
    settings = Settings(data_dir=tmp_path / "db", database_url=url, worker_threads=1)
    with BackgroundServer(settings) as server:
        cmd = [str(ST), "--no-color", "--config-file", str(ROOT / "schemathesis.toml"), "run"]
        cmd += [f"{server.url}/openapi.json", "-H", f"Authorization: Bearer {DEFAULT_DEV_KEY}"]
        cmd += ["--checks", "all", "--max-examples", "25", "--seed", "1"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
