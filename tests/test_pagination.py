"""Keyset pages on every list: ?limit= (default 100, at most 1000) and ?cursor=, next_cursor
and Link rel=next; a walk sees each item exactly once, also while items are added."""

from __future__ import annotations

import numpy as np
import pytest

from singlelink.app.cursors import decode_cursor, encode_cursor
from singlelink.app.errors import ProblemError


def _walk(client, path: str, field: str, key: str, limit: int, during=None) -> list[str]:
    """Every item's ``key`` over the pages, following the Link header; ``during(i)`` runs
    before page ``i`` is read."""
    seen: list[str] = []
    url = f"{path}?limit={limit}"
    page = 0
    while url is not None:
        if during is not None:
            during(page)
        r = client.get(url)
        assert r.status_code == 200, r.text
        body = r.json()
        assert len(body[field]) <= limit
        seen += [item[key] for item in body[field]]
        link = r.headers.get("link")
        if body["next_cursor"] is None:
            assert link is None
            url = None
        else:
            assert len(body[field]) == limit
            assert link.endswith('>; rel="next"') and f"cursor={body['next_cursor']}" in link
            url = link[1 : link.index(">")]
        page += 1
    return seen


@pytest.fixture
def fleet(make_client):
    client = make_client(sqlite_synchronous="NORMAL")
    ids = [f"car-{i:04d}" for i in np.random.default_rng(7).permutation(1000)]
    for vid in ids:
        assert client.post(f"/v1/vehicles/{vid}/sessions", json={}).status_code == 201
    return client, sorted(ids)


def test_walk_1000_vehicles_37_at_a_time(fleet) -> None:
    client, ids = fleet
    seen = _walk(client, "/v1/vehicles", "vehicles", "vehicle_id", 37)
    assert seen == ids  # each once, in id order: 28 pages (27 of 37, one of 1)
    assert _walk(client, "/v1/poses", "poses", "vehicle_id", 37) == ids
    first = client.get("/v1/vehicles").json()
    assert len(first["vehicles"]) == 100 and first["vehicles"][0]["sessions"] == 1
    assert len(client.get("/v1/vehicles?limit=1000").json()["vehicles"]) == 1000


def test_walk_while_vehicles_are_added(fleet) -> None:
    client, ids = fleet
    added: list[tuple[int, str]] = []

    def add(page: int) -> None:
        if page in (5, 13):  # ids before and after the cursor, and at the very end
            for vid in (f"car-{page:04d}a", f"car-0999z{page}", f"aaa-{page}", f"zzz-{page}"):
                assert client.post(f"/v1/vehicles/{vid}/sessions", json={}).status_code == 201
                added.append((page, vid))

    seen = _walk(client, "/v1/vehicles", "vehicles", "vehicle_id", 37, during=add)
    assert len(seen) == len(set(seen))
    # every vehicle that existed throughout, once; of those added, the ones ahead of the cursor
    reached = {5: ids[5 * 37 - 1], 13: ids[13 * 37 - 1]}  # last id read before each insert
    ahead = sorted(vid for page, vid in added if vid > reached[page])
    assert ahead == ["car-0999z13", "car-0999z5", "zzz-13", "zzz-5"]
    assert seen == sorted(ids + ahead)


def test_sessions_and_stations_are_paged(client) -> None:
    made = [client.post("/v1/vehicles/car/sessions", json={}).json() for _ in range(9)]
    order = [
        s["session_id"] for s in sorted(made, key=lambda s: (s["created_at"], s["session_id"]))
    ]
    assert _walk(client, "/v1/vehicles/car/sessions", "sessions", "session_id", 4) == order
    for i in range(11):
        client.put(f"/v1/stations/S{i:02d}", json={"x": i, "y": 0})
    stations = _walk(client, "/v1/stations", "stations", "station_id", 5)
    assert stations == [f"S{i:02d}" for i in range(11)]
    assert client.get("/v1/stations?limit=1&offset=5").json()["stations"][0]["station_id"] == "S00"


@pytest.mark.parametrize(
    "query",
    ["limit=0", "limit=1001", "limit=x", "cursor=", "cursor=%21%21", "cursor=bm90LWpzb24"],
)
def test_bad_limits_and_cursors_are_422(client, query) -> None:
    r = client.get(f"/v1/vehicles?{query}")
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["errors"][0]["loc"][:2] == ["query", query.split("=")[0]]


def test_a_cursor_of_another_list_is_422(client) -> None:
    for i in range(3):
        client.put(f"/v1/stations/S{i}", json={"x": i, "y": 0})
    cursor = client.get("/v1/stations?limit=1").json()["next_cursor"]
    r = client.get(f"/v1/vehicles?cursor={cursor}")
    assert r.status_code == 422 and "cursor" in r.json()["detail"]
    client.post("/v1/vehicles/car/sessions", json={})
    assert client.get(f"/v1/vehicles/car/sessions?cursor={cursor}").status_code == 422


def test_cursor_round_trip() -> None:
    c = encode_cursor("sessions", [1712345678.123456, "drive-1"])
    assert "=" not in c and decode_cursor("sessions", c, (float, str)) == [
        1712345678.123456,
        "drive-1",
    ]
    assert decode_cursor("vehicles", None, (str,)) is None
    for bad in (c, encode_cursor("vehicles", [3]), encode_cursor("vehicles", ["a", "b"])):
        with pytest.raises(ProblemError) as err:
            decode_cursor("vehicles", bad, (str,))
        assert err.value.status == 422
