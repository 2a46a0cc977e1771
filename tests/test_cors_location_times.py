"""CORS from SINGLELINK_CORS_ORIGINS, Location on every 202, and the two clocks of the API
documented on every time field (with computed_at also as RFC 3339)."""

from __future__ import annotations

from datetime import UTC, datetime

import cv2
import numpy as np

from singlelink.app.settings import Settings

OPS = "https://ops.example.com"
EXPOSED = {"etag", "location", "x-log-seq", "link"}


def test_no_cors_headers_unless_configured(client) -> None:
    r = client.get("/v1/stations", headers={"Origin": OPS})
    assert r.status_code == 200
    assert not any(k.startswith("access-control-") for k in r.headers)
    pre = client.options(
        "/v1/stations", headers={"Origin": OPS, "Access-Control-Request-Method": "GET"}
    )
    assert "access-control-allow-origin" not in pre.headers


def test_cors_for_the_configured_origins(make_client, monkeypatch) -> None:
    monkeypatch.setenv("SINGLELINK_CORS_ORIGINS", f" {OPS}, http://localhost:5173 ,")
    origins = Settings().cors_origins
    assert origins == [OPS, "http://localhost:5173"]
    c = make_client(cors_origins=origins)
    pre = c.options(
        "/v1/poses",
        headers={
            "Origin": OPS,
            "Access-Control-Request-Method": "GET",
            "Access-Control-Request-Headers": "x-api-key, if-none-match",
        },
    )
    assert pre.status_code == 200 and pre.headers["access-control-allow-origin"] == OPS
    assert "GET" in pre.headers["access-control-allow-methods"]
    assert {"x-api-key", "if-none-match"} <= set(
        pre.headers["access-control-allow-headers"].lower().replace(" ", "").split(",")
    )
    c.post("/v1/vehicles/car/sessions", json={"session_id": "s1"})
    r = c.get("/v1/vehicles/car/pose", headers={"Origin": OPS})
    assert r.headers["access-control-allow-origin"] == OPS
    exposed = {h.strip().lower() for h in r.headers["access-control-expose-headers"].split(",")}
    assert EXPOSED <= exposed
    # a 401 is readable by the page too, and other origins get no CORS headers
    denied = c.get("/v1/poses", headers={"Origin": OPS, "Authorization": "Bearer wrong"})
    assert denied.status_code == 401 and denied.headers["access-control-allow-origin"] == OPS
    other = c.get("/v1/poses", headers={"Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in other.headers


def _png(value: int) -> bytes:
    ok, buf = cv2.imencode(".png", np.full((8, 8), value, np.uint8))
    assert ok
    return buf.tobytes()


def test_location_on_every_202(client) -> None:
    client.put("/v1/stations/A", json={"x": 0, "y": 0})
    rig = {"fx": 700, "fy": 700, "cx": 4, "cy": 4, "baseline": 0.5, "width": 8, "height": 8}
    client.post("/v1/vehicles/car/sessions", json={"session_id": "s1", "rig": rig})
    posts = [
        (
            "keyframes",
            {"json": {"batch_id": "k1", "keyframes": [{"t": 0, "x": 0, "y": 0, "phi": 0}]}},
        ),
        (
            "keyframes",
            {
                "json": {
                    "batch_id": "f1",
                    "kind": "features",
                    "frames": [{"t": 1, "features": [[1, 3, 2, 4]]}],
                }
            },
        ),  # noqa: E501
        (
            "ranges",
            {"json": {"batch_id": "r1", "ranges": [{"t": 0, "station_id": "A", "range": 5}]}},
        ),  # noqa: E501
        (
            "keyframes/images",
            {
                "data": {"batch_id": "i1", "t": ["2.0"]},
                "files": [
                    ("left", ("l.png", _png(9), "image/png")),
                    ("right", ("r.png", _png(8), "image/png")),
                ],  # noqa: E501
            },
        ),
    ]
    for path, kwargs in posts:
        for _ in range(2):  # the first time and a replay
            r = client.post(f"/v1/sessions/s1/{path}", **kwargs)
            assert r.status_code == 202, r.text
            batch_id = r.json()["batch_id"]
            assert r.headers["location"] == f"/v1/sessions/s1/batches/{batch_id}"
            status = client.get(r.headers["location"])
            assert status.status_code == 200 and status.json()["log_seq"] == r.json()["log_seq"]
    r = client.post("/v1/sessions/s1/rebuild")
    assert r.status_code == 202 and r.headers["location"] == "/v1/sessions/s1"
    assert client.get(r.headers["location"]).json()["session_id"] == "s1"
    spec = client.get("/openapi.json").json()
    for path, item in spec["paths"].items():
        for method, op in item.items():
            if "202" in op["responses"]:
                assert "Location" in op["responses"]["202"]["headers"], (method, path)


def test_computed_at_rfc3339(client) -> None:
    client.post("/v1/vehicles/car/sessions", json={"session_id": "s1"})
    assert client.get("/v1/vehicles/car/pose").json()["computed_at_rfc3339"] is None
    client.post(
        "/v1/sessions/s1/keyframes",
        json={"batch_id": "k", "keyframes": [{"t": 0, "x": 0, "y": 0, "phi": 0}]},
    )
    client.app.state.worker.drain()
    for path in ("/v1/vehicles/car/pose", "/v1/sessions/s1/estimate", "/v1/sessions/s1/anchors"):
        body = client.get(path).json()
        at = datetime.fromtimestamp(body["computed_at"], UTC)
        assert body["computed_at_rfc3339"] == at.strftime("%Y-%m-%dT%H:%M:%S.%fZ"), path
        parsed = datetime.fromisoformat(body["computed_at_rfc3339"].replace("Z", "+00:00"))
        assert abs(parsed.timestamp() - body["computed_at"]) < 1e-6


VEHICLE = "seconds on the vehicle's own clock"
SERVICE = "Unix epoch seconds (UTC) on the service's clock"


def test_every_time_field_names_its_clock(client) -> None:
    spec = client.get("/openapi.json").json()
    checked = 0
    for name, schema in spec["components"]["schemas"].items():
        for field, prop in schema.get("properties", {}).items():
            if field in ("t", "times", "t_start", "t_end", "last_range_t"):
                assert VEHICLE in prop["description"], (name, field)
            elif field.endswith("_at"):
                assert SERVICE in prop["description"], (name, field)
            elif field.endswith("_rfc3339"):
                assert "RFC 3339 UTC" in prop["description"], (name, field)
            else:
                continue
            checked += 1
    assert checked >= 20
