"""What a request meets before its body is read: 401 without a valid key (also for a malformed
body), 415 for a body of the wrong media type, the development key from loopback only."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from singlelink.app.main import create_app
from singlelink.app.settings import DEFAULT_DEV_KEY, Settings

DEV = {"Authorization": f"Bearer {DEFAULT_DEV_KEY}"}


def _problem(r, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    return r.json()


@pytest.fixture
def anonymous(make_client):
    return make_client(headers={"Accept": "application/json"})


def test_no_key_is_401_before_the_body_is_parsed(anonymous) -> None:
    for body in ("{not json", '{"x": "nope"}'):
        r = anonymous.put(
            "/v1/stations/A", content=body, headers={"Content-Type": "application/json"}
        )
        assert "API key" in _problem(r, 401)["detail"]
    r = anonymous.put("/v1/stations/A", content="{", headers={**DEV, "X-Other": "1"})
    assert r.status_code in (400, 422)  # with the key, the body's error is reported


def test_wrong_media_type_is_415(client) -> None:
    r = client.put(
        "/v1/stations/A", content='{"x": 0, "y": 0}', headers={"Content-Type": "text/plain"}
    )
    assert "application/json" in _problem(r, 415)["detail"]
    sid = client.post("/v1/vehicles/car/sessions", json={}).json()["session_id"]
    r = client.post(f"/v1/sessions/{sid}/keyframes/images", json={"batch_id": "b"})
    assert "multipart/form-data" in _problem(r, 415)["detail"]
    ok = client.put(
        "/v1/stations/A",
        content='{"x": 0, "y": 0}',
        headers={"Content-Type": "application/json; charset=utf-8"},
    )
    assert ok.status_code == 200
    assert client.post(f"/v1/sessions/{sid}/rebuild").status_code == 202  # no body at all


def _network_client(tmp_path, **settings) -> TestClient:
    app = create_app(Settings(data_dir=tmp_path / "db", worker_threads=0, **settings))
    return TestClient(app, headers=DEV, client=("203.0.113.7", 40000))


def test_dev_key_only_from_loopback_unless_configured(tmp_path, client) -> None:
    assert client.get("/v1/stations").status_code == 200  # the in-process (loopback) client
    with _network_client(tmp_path) as remote:
        assert "loopback" in _problem(remote.get("/v1/stations"), 401)["detail"]
    with _network_client(tmp_path, api_keys={DEFAULT_DEV_KEY: "default"}) as configured:
        assert configured.get("/v1/stations").status_code == 200
