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
