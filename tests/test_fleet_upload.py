"""POST /v1/fleet/batches: many sessions' columnar batches in one request, each item stored or
refused on its own, each idempotent by its session and batch id; the estimates equal those of
the same data uploaded per session."""

from __future__ import annotations

import numpy as np
import pytest

from singlelink.app import replay
from singlelink.factors import simulation


def _columns(batch: replay.Batch) -> tuple[str, dict]:
    """A per-session batch body as a fleet item's kind and columns."""
    if batch.path == "ranges":
        rows = batch.body["ranges"]
        cols = {k: [r[k] for r in rows] for k in ("t", "station_id", "range")}
        cols["sigma"] = [r.get("sigma") for r in rows]
        return "ranges", cols
    rows = batch.body["keyframes"]
    return "poses", {k: [r[k] for r in rows] for k in ("t", "x", "y", "phi")}


def _item(session_id: str, batch: replay.Batch) -> dict:
    kind, cols = _columns(batch)
    field = "ranges" if kind == "ranges" else "keyframes"
    return {"session_id": session_id, "batch_id": batch.body["batch_id"], "kind": kind, field: cols}


def _drive_batches(drive: simulation.TwoStationDrive) -> list[replay.Batch]:
    rows = [(t, s, r, g) for (t, s, r), g in zip(drive.range_rows, drive.range_sigmas, strict=True)]
    return list(replay.batches(drive.times, drive.vo_n, rows, 1.0))


@pytest.fixture(scope="module")
def drive() -> simulation.TwoStationDrive:
    return simulation.two_station_drive(21)


def _session(client, vehicle: str) -> str:
    r = client.post(f"/v1/vehicles/{vehicle}/sessions", json={})
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def test_fleet_upload_equals_per_session_uploads(client, drive) -> None:
    replay.put_stations(client, drive.stations_w)
    per, fleet = _session(client, "a"), _session(client, "b")
    batches = _drive_batches(drive)
    for b in batches:
        assert client.post(f"/v1/sessions/{per}/{b.path}", json=b.body).status_code == 202
    # the fleet backend's aggregate: one request per second of drive, both kinds in it
    by_window: dict[str, list[dict]] = {}
    for b in batches:
        by_window.setdefault(b.body["batch_id"][2:], []).append(_item(fleet, b))
    for items in by_window.values():
        r = client.post("/v1/fleet/batches", json={"items": items})
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["stored"] == len(items) and out["refused"] == 0
        assert [x["index"] for x in out["results"]] == list(range(len(items)))
        assert all(
            x["ack"]["status"] == "accepted" and x["problem"] is None for x in out["results"]
        )
    client.app.state.worker.drain()
    a = client.get(f"/v1/sessions/{per}/trajectory").json()
    b = client.get(f"/v1/sessions/{fleet}/trajectory").json()
    assert a["status"] == b["status"] == "resolved"
    np.testing.assert_array_equal(np.array(a["poses"], float), np.array(b["poses"], float))


def test_one_bad_item_never_fails_the_others(client, drive) -> None:
    replay.put_stations(client, drive.stations_w)
    sid = _session(client, "c")
    every = _drive_batches(drive)
    batches = every[:4]
    good = [_item(sid, b) for b in batches]
    with_ranges = next(b for b in every if b.path == "ranges")
    nan_item = _item(sid, batches[0]) | {"batch_id": "bad-nan"}
    nan_item["keyframes"] = dict(
        nan_item["keyframes"], x=[float("nan")] * len(nan_item["keyframes"]["x"])
    )
    short = _item(sid, batches[0]) | {"batch_id": "bad-short"}
    short["keyframes"] = dict(short["keyframes"], y=short["keyframes"]["y"][:-1])
    station = _item(sid, with_ranges) | {"batch_id": "bad-station"}
    station["ranges"] = dict(
        station["ranges"], station_id=["nowhere"] * len(station["ranges"]["t"])
    )
    items = [
        good[0],
        {
            "session_id": "no-such-session",
            **{k: v for k, v in good[1].items() if k != "session_id"},
        },
        nan_item,
        "not an object",
        short,
        station,
        good[1],
        good[2],
    ]
    r = client.post(
        "/v1/fleet/batches", content=_json(items), headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 200, r.text
    res = r.json()["results"]
    assert [x["status"] for x in res] == [202, 404, 422, 422, 422, 422, 202, 202]
    assert res[2]["problem"]["errors"][0]["loc"][:5] == ["body", "items", 2, "poses", "keyframes"]
    assert "y has" in res[4]["problem"]["detail"]
    assert res[5]["problem"]["errors"][0]["loc"] == ["body", "items", 5, "ranges", "station_id", 0]
    # a retry of the whole upload: the stored items are acknowledged again, applied once
    again = client.post(
        "/v1/fleet/batches", content=_json(items), headers={"Content-Type": "application/json"}
    )
    res2 = again.json()["results"]
    assert [x["status"] for x in res2] == [202, 404, 422, 422, 422, 422, 202, 202]
    assert all(res2[i]["ack"]["replayed"] for i in (0, 6, 7))
    assert [res2[i]["ack"]["log_seq"] for i in (0, 6, 7)] == [
        res[i]["ack"]["log_seq"] for i in (0, 6, 7)
    ]
    # the same batch id with another body: 409 for that item only
    changed = dict(
        good[2],
        keyframes=dict(good[2]["keyframes"], x=[v + 1.0 for v in good[2]["keyframes"]["x"]]),
    )
    r3 = client.post("/v1/fleet/batches", json={"items": [changed, good[3]]}).json()["results"]
    assert [x["status"] for x in r3] == [409, 202]
    head = client.get(f"/v1/sessions/{sid}").json()
    assert head["log_seq"] == 4  # good[0..3], each once


def test_the_request_itself_is_checked(client, make_client) -> None:
    assert (
        client.post(
            "/v1/fleet/batches", content=b"{", headers={"Content-Type": "application/json"}
        ).status_code
        == 400
    )
    assert client.post("/v1/fleet/batches", json={"items": []}).status_code == 422
    assert client.post("/v1/fleet/batches", json=[1, 2]).status_code == 422
    small = make_client(max_fleet_items=2)
    r = small.post("/v1/fleet/batches", json={"items": [{}, {}, {}]})
    assert r.status_code == 413 and r.headers["content-type"].startswith("application/problem+json")


def _json(items: list) -> bytes:
    import json

    return json.dumps({"items": items}).encode()


def test_items_of_one_session_in_one_upload_are_ordered(client, drive) -> None:
    """Several items of a session in one upload take consecutive log entries in their order;
    the same batch twice in one upload is stored once (the second a replay of the first), the
    same id with another body is a 409, and rows already stored by an earlier item count as
    duplicates, as with batches uploaded one after the other."""
    replay.put_stations(client, drive.stations_w)
    sid = _session(client, "d")
    batches = _drive_batches(drive)
    kf, rg = (next(b for b in batches if b.path == p) for p in ("keyframes", "ranges"))
    first, second = _item(sid, kf), _item(sid, rg)
    other = dict(first, keyframes=dict(first["keyframes"], x=[0.0] * len(first["keyframes"]["x"])))
    overlap = dict(first, batch_id="overlap")  # the same keyframes under another id
    out = client.post(
        "/v1/fleet/batches", json={"items": [first, second, first, other, overlap]}
    ).json()["results"]
    assert [r["status"] for r in out] == [202, 202, 202, 409, 202]
    acks = [r["ack"] for r in out]
    assert [acks[i]["log_seq"] for i in (0, 1, 2, 4)] == [1, 2, 1, 3]
    assert acks[2]["replayed"] and not acks[0]["replayed"]
    n = len(first["keyframes"]["t"])
    assert (acks[4]["new"], acks[4]["duplicates"]) == (0, n)
    assert client.get(f"/v1/sessions/{sid}").json()["log_seq"] == 3
