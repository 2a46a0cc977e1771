"""GET /v1/poses: every vehicle's current pose in one page read, equal to each vehicle's
GET /v1/vehicles/{vehicle_id}/pose; filtered by vehicle_id, paged by cursor."""

from __future__ import annotations

import pytest
from sqlalchemy import event

from singlelink.app import replay
from singlelink.factors import simulation


@pytest.fixture(scope="module")
def drive() -> simulation.TwoStationDrive:
    return simulation.two_station_drive(3)


def _fleet(client, drive, vehicles: list[str]) -> None:
    replay.put_stations(client, drive.stations_w)
    for i, v in enumerate(vehicles):  # the first whole (resolved), the others in part
        n = len(drive.times) if i == 0 else 40
        rows = [r for r in drive.range_rows if r[0] <= drive.times[n - 1]]
        replay.upload(client, v, drive.times[:n], drive.vo_n[:n], rows)


def _without_age(pose: dict) -> dict:
    return {k: v for k, v in pose.items() if k != "age_s"}


def test_fleet_poses_equal_the_vehicle_poses(client, drive) -> None:
    _fleet(client, drive, ["car-a", "car-b", "car-c"])
    client.post("/v1/vehicles/car-d/sessions", json={"session_id": "d-1"})  # no estimate yet
    client.app.state.worker.drain()
    client.post("/v1/vehicles/car-d/sessions", json={"session_id": "d-2"})  # newest: no data
    body = client.get("/v1/poses").json()
    assert [p["vehicle_id"] for p in body["poses"]] == ["car-a", "car-b", "car-c", "car-d"]
    assert body["next_cursor"] is None
    for pose in body["poses"]:
        one = client.get(f"/v1/vehicles/{pose['vehicle_id']}/pose").json()
        assert _without_age(pose) == _without_age(one)
    a = body["poses"][0]
    assert a["status"] == "resolved" and a["log_seq"] == a["latest_log_seq"] > 0
    assert len(a["covariance"]) == 3 and a["age_s"] >= 0.0
    assert body["poses"][1]["status"] == "ambiguous" and body["poses"][1]["pose"] is None
    d = body["poses"][3]
    assert (d["session_id"], d["log_seq"], d["computed_at"], d["pose"]) == ("d-2", 0, None, None)


def test_vehicles_without_a_session_and_other_tenants_are_left_out(make_client, drive) -> None:
    keys = {"key-a": "tenant-a", "key-b": "tenant-b"}
    a = make_client(headers={"X-API-Key": "key-a"}, api_keys=keys)
    a.post("/v1/vehicles/car-1/sessions", json={"session_id": "s1"})
    with a.app.state.db.write() as s:  # a vehicle whose sessions are gone
        from singlelink.app import models as m

        s.add(m.Vehicle(tenant="tenant-a", vehicle_id="car-0", created_at=1.0))
    assert [p["vehicle_id"] for p in a.get("/v1/poses").json()["poses"]] == ["car-1"]
    assert a.get("/v1/poses", headers={"X-API-Key": "key-b"}).json() == {
        "poses": [],
        "next_cursor": None,
    }


def test_filter_and_pages(client) -> None:
    for i in range(7):
        client.post(f"/v1/vehicles/v{i}/sessions", json={})
    r = client.get("/v1/poses", params={"vehicle_id": ["v5", "v1", "v3", "nope"], "limit": 2})
    assert [p["vehicle_id"] for p in r.json()["poses"]] == ["v1", "v3"]
    cursor = r.json()["next_cursor"]
    assert r.headers["link"] == (
        f"</v1/poses?vehicle_id=v5&vehicle_id=v1&vehicle_id=v3&vehicle_id=nope&limit=2"
        f'&cursor={cursor}>; rel="next"'
    )
    nxt = client.get(r.headers["link"][1 : r.headers["link"].index(">")]).json()
    assert [p["vehicle_id"] for p in nxt["poses"]] == ["v5"] and nxt["next_cursor"] is None
    whole = []
    cursor = None
    while True:
        page = client.get(
            "/v1/poses", params={"limit": 3, **({"cursor": cursor} if cursor else {})}
        )
        whole += [p["vehicle_id"] for p in page.json()["poses"]]
        cursor = page.json()["next_cursor"]
        if cursor is None:
            assert "link" not in page.headers
            break
    assert whole == [f"v{i}" for i in range(7)]


def test_one_query_per_page(client) -> None:
    """The page's poses come from one SELECT, however many vehicles it holds."""
    for i in range(50):
        client.post(f"/v1/vehicles/v{i:02d}/sessions", json={})
        client.post(f"/v1/vehicles/v{i:02d}/sessions", json={})
    engine = client.app.state.db.engine
    statements: list[str] = []

    def count(conn, cursor, statement, *args) -> None:
        if statement.lstrip().upper().startswith("SELECT"):
            statements.append(statement)

    event.listen(engine, "before_cursor_execute", count)
    try:
        body = client.get("/v1/poses", params={"limit": 40}).json()
    finally:
        event.remove(engine, "before_cursor_execute", count)
    assert len(body["poses"]) == 40 and len(statements) == 1
