"""Conditional GETs: a weak ETag from the estimate's identity on the pose, the fleet poses,
the estimate, anchors, transform and trajectory; If-None-Match -> 304 without a body."""

from __future__ import annotations

import pytest

from singlelink.app import replay
from singlelink.factors import simulation

PATHS = [
    "/v1/vehicles/car/pose",
    "/v1/poses",
    "/v1/sessions/s1/estimate",
    "/v1/sessions/s1/anchors",
    "/v1/sessions/s1/transform",
    "/v1/sessions/s1/trajectory",
    "/v1/sessions/s1/trajectory?frame=nav&format=tum",
]


@pytest.fixture
def drive_client(client):
    drive = simulation.two_station_drive(4)
    replay.put_stations(client, drive.stations_w)
    client.post("/v1/vehicles/car/sessions", json={"session_id": "s1"})
    batches = list(replay.batches(drive.times, drive.vo_n, drive.range_rows))
    for b in batches[:20]:
        assert client.post(f"/v1/sessions/s1/{b.path}", json=b.body).status_code == 202
    return client, batches


def _tags(client) -> dict[str, tuple[str, str | None]]:
    out = {}
    for path in PATHS:
        r = client.get(path)
        assert r.status_code == 200, (path, r.text)
        out[path] = (r.headers["etag"], r.headers.get("x-log-seq"))
    return out


def test_304_until_the_estimate_or_the_log_changes(drive_client) -> None:
    client, batches = drive_client
    before = _tags(client)  # no estimate yet
    assert all(tag.startswith('W/"') and tag.endswith('"') for tag, _ in before.values())
    assert {seq for path, (_, seq) in before.items() if path != "/v1/poses"} == {"0"}
    assert before["/v1/poses"][1] is None
    client.app.state.worker.drain()
    estimated = _tags(client)
    for path in PATHS:
        assert estimated[path][0] != before[path][0], path
        r = client.get(path, headers={"If-None-Match": estimated[path][0]})
        assert r.status_code == 304 and r.content == b"", path
        assert r.headers["etag"] == estimated[path][0], path
        assert r.headers.get("x-log-seq") == estimated[path][1], path
    assert estimated["/v1/vehicles/car/pose"][1] == str(
        client.get("/v1/sessions/s1").json()["estimated_seq"]
    )
    # a new batch: the answers carry latest_log_seq, so they change before the estimate does
    b = batches[20]
    client.post(f"/v1/sessions/s1/{b.path}", json=b.body)
    for path in PATHS:
        r = client.get(path, headers={"If-None-Match": estimated[path][0]})
        assert r.status_code == 200 and r.headers["etag"] != estimated[path][0], path


def test_if_none_match_forms(drive_client) -> None:
    client, _ = drive_client
    client.app.state.worker.drain()
    tag = client.get("/v1/vehicles/car/pose").headers["etag"]
    strong = tag[2:]
    for header in (tag, strong, f'W/"other", {tag}', "*"):
        r = client.get("/v1/vehicles/car/pose", headers={"If-None-Match": header})
        assert r.status_code == 304, header
    for header in ('W/"other"', "", tag[:-2] + '"'):
        r = client.get("/v1/vehicles/car/pose", headers={"If-None-Match": header})
        assert r.status_code == 200 and r.json()["vehicle_id"] == "car", header


def test_the_tag_follows_the_vehicles_newest_session(drive_client) -> None:
    client, _ = drive_client
    client.app.state.worker.drain()
    tag = client.get("/v1/vehicles/car/pose").headers["etag"]
    fleet = client.get("/v1/poses").headers["etag"]
    client.post("/v1/vehicles/car/sessions", json={"session_id": "s2"})
    r = client.get("/v1/vehicles/car/pose", headers={"If-None-Match": tag})
    assert r.status_code == 200 and r.json()["session_id"] == "s2"
    assert client.get("/v1/poses", headers={"If-None-Match": fleet}).status_code == 200
    client.post("/v1/vehicles/bus/sessions", json={})  # another vehicle: another page
    assert client.get("/v1/poses").headers["etag"] != fleet
