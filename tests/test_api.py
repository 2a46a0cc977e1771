"""Every route through HTTP: happy paths, each error class, idempotent retries, auth."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

PROBLEM = "application/problem+json"


def _problem(r, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert body["status"] == status and body["type"].startswith("urn:singlelink:problem:")
    assert body["title"] and body["detail"]
    return body


def _kf(times, x0: float = 0.0) -> list[dict]:
    return [{"t": float(t), "x": x0 + float(t), "y": 0.0, "phi": 0.0} for t in times]


def _session(client, vehicle: str = "car-1", **body) -> str:
    r = client.post(f"/v1/vehicles/{vehicle}/sessions", json=body)
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def _post_json(client, path: str, text: str):
    return client.post(path, content=text, headers={"content-type": "application/json"})


# ---------------------------------------------------------------- health, auth, tenancy


def test_health(client) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}


def test_missing_or_unknown_key_is_401_problem(make_client) -> None:
    c = make_client(headers={"X-Other": "1"})
    _problem(c.get("/v1/stations"), 401)
    _problem(c.get("/v1/stations", headers={"Authorization": "Bearer nope"}), 401)
    assert c.get("/v1/stations", headers={"X-API-Key": "singlelink-dev-key"}).status_code == 200


def test_auth_can_be_disabled(make_client) -> None:
    c = make_client(headers={"X-Other": "1"}, auth_required=False)
    assert c.put("/v1/stations/A", json={"x": 0, "y": 0}).status_code == 200


def test_other_tenant_data_is_404(make_client) -> None:
    keys = {"key-a": "tenant-a", "key-b": "tenant-b"}
    a = make_client(headers={"X-API-Key": "key-a"}, api_keys=keys)
    b = {"X-API-Key": "key-b"}
    a.put("/v1/stations/S1", json={"x": 1, "y": 2})
    sid = _session(a)
    _problem(a.get("/v1/stations/S1", headers=b), 404)
    assert a.get("/v1/stations", headers=b).json() == {"stations": [], "next_cursor": None}
    _problem(a.get(f"/v1/sessions/{sid}", headers=b), 404)
    _problem(a.get("/v1/vehicles/car-1/pose", headers=b), 404)
    body = {"batch_id": "x", "keyframes": _kf([0, 1])}
    _problem(a.post(f"/v1/sessions/{sid}/keyframes", json=body, headers=b), 404)


# ---------------------------------------------------------------- stations


def test_station_put_get_list(client) -> None:
    r = client.put("/v1/stations/A", json={"x": 1.5, "y": -2, "coverage_radius": 10})
    assert r.status_code == 200
    assert r.json()["station_id"] == "A" and r.json()["coverage_radius"] == 10
    client.put("/v1/stations/A", json={"x": 3, "y": 4, "range_sigma": 0.2})
    got = client.get("/v1/stations/A").json()
    assert (got["x"], got["y"], got["range_sigma"], got["coverage_radius"]) == (3, 4, 0.2, None)
    client.put("/v1/stations/B", json={"x": 0, "y": 0})
    assert [s["station_id"] for s in client.get("/v1/stations").json()["stations"]] == ["A", "B"]


@pytest.mark.parametrize(
    "text",
    [
        '{"x": NaN, "y": 0}',
        '{"x": Infinity, "y": 0}',
        '{"x": 0}',
        '{"x": "east", "y": 0}',
        '{"x": 0, "y": 0, "coverage_radius": -1}',
        '{"x": 0, "y": 0, "range_sigma": 0}',
        '{"x": 0, "y": 0, "colour": "red"}',
        '{"x": 0, "y": ',
        "[1, 2]",
    ],
)
def test_station_malformed_is_422(client, text: str) -> None:
    body = _problem(
        client.put("/v1/stations/A", content=text, headers={"content-type": "application/json"}),
        422,
    )
    assert body["errors"]


def test_station_bad_id_and_unknown(client) -> None:
    _problem(client.put("/v1/stations/bad%20id", json={"x": 0, "y": 0}), 422)
    _problem(client.get("/v1/stations/nope"), 404)
    _problem(client.delete("/v1/stations/A"), 404)  # DELETE exists: A does not
    patch = client.patch("/v1/stations/A", json={})
    _problem(patch, 405)
    assert patch.headers["allow"] == "DELETE, GET, PUT"  # every method of the path
    assert client.post("/healthz").headers["allow"] == "GET"
    _problem(client.get("/v1/no-such-route"), 404)


# ---------------------------------------------------------------- vehicles and sessions


def test_sessions_and_vehicles(client) -> None:
    r = client.post("/v1/vehicles/car-1/sessions", json={"t_start": 0, "t_end": 100})
    assert r.status_code == 201 and r.headers["location"].startswith("/v1/sessions/")
    s1 = r.json()
    assert (s1["vehicle_id"], s1["log_seq"], s1["estimated_seq"]) == ("car-1", 0, 0)
    s2 = _session(client, session_id="drive-2", options={"robust": False})
    assert s2 == "drive-2"
    again = client.post(
        "/v1/vehicles/car-1/sessions", json={"session_id": "drive-2", "options": {"robust": False}}
    )
    assert again.status_code == 200 and again.json()["session_id"] == "drive-2"
    _problem(client.post("/v1/vehicles/car-1/sessions", json={"session_id": "drive-2"}), 409)
    listed = client.get("/v1/vehicles/car-1/sessions").json()["sessions"]
    assert [s["session_id"] for s in listed] == [s1["session_id"], "drive-2"]
    assert client.get("/v1/sessions/drive-2").json()["options"] == {
        "estimate_bias": True,
        "estimate_scale": False,
        "robust": False,
        "calibrate_noise": True,
        "solver": "incremental",
        "lag_s": 30.0,
        "node_interval_s": 0.5,
    }
    bad = {"session_id": "drive-3", "options": {"lag_s": 1.0, "node_interval_s": 1.0}}
    _problem(client.post("/v1/vehicles/car-1/sessions", json=bad), 422)
    assert client.get("/v1/vehicles/car-1").json()["sessions"] == 2
    assert [v["vehicle_id"] for v in client.get("/v1/vehicles").json()["vehicles"]] == ["car-1"]
    _problem(client.get("/v1/vehicles/car-9"), 404)
    _problem(client.get("/v1/vehicles/car-9/sessions"), 404)
    _problem(client.get("/v1/vehicles/car-9/pose"), 404)
    _problem(client.get("/v1/sessions/nope"), 404)
    _problem(client.post("/v1/vehicles/car-1/sessions", json={"t_start": 5, "t_end": 1}), 422)
    _problem(client.post("/v1/vehicles/car-1/sessions", json={"rig": {"fx": -1}}), 422)


# ---------------------------------------------------------------- batches


def test_keyframe_batch_ack_retry_and_conflict(client) -> None:
    sid = _session(client)
    body = {"batch_id": "k1", "keyframes": _kf([0, 1, 2])}
    first = client.post(f"/v1/sessions/{sid}/keyframes", json=body)
    assert first.status_code == 202
    ack = first.json()
    assert ack | {"received_at": 0} == {
        "session_id": sid, "batch_id": "k1", "kind": "poses", "status": "accepted",
        "log_seq": 1, "received_at": 0, "items": 3, "new": 3, "duplicates": 0, "replayed": False,
    }  # fmt: skip
    retry = client.post(f"/v1/sessions/{sid}/keyframes", json=body)
    assert retry.status_code == 202
    assert retry.json() == ack | {"replayed": True}
    changed = {"batch_id": "k1", "keyframes": _kf([0, 1, 2], x0=0.5)}
    _problem(client.post(f"/v1/sessions/{sid}/keyframes", json=changed), 409)
    # a batch id is unique per session across kinds
    client.put("/v1/stations/A", json={"x": 0, "y": 0})
    _problem(
        client.post(
            f"/v1/sessions/{sid}/ranges",
            json={"batch_id": "k1", "ranges": [{"t": 0, "station_id": "A", "range": 1}]},
        ),
        409,
    )
    assert client.get(f"/v1/sessions/{sid}").json()["log_seq"] == 1
    got = client.get(f"/v1/sessions/{sid}/batches/k1").json()
    assert got == ack | {"replayed": True}
    client.app.state.worker.drain()
    assert client.get(f"/v1/sessions/{sid}/batches/k1").json()["status"] == "applied"
    assert client.post(f"/v1/sessions/{sid}/keyframes", json=body).json()["status"] == "applied"
    _problem(client.get(f"/v1/sessions/{sid}/batches/zz"), 404)


def test_duplicates_are_counted_not_stored(client) -> None:
    sid = _session(client)
    client.post(
        f"/v1/sessions/{sid}/keyframes", json={"batch_id": "a", "keyframes": _kf([0, 1, 2])}
    )
    r = client.post(
        f"/v1/sessions/{sid}/keyframes", json={"batch_id": "b", "keyframes": _kf([2, 3, 3, 4])}
    )
    assert (r.json()["items"], r.json()["new"], r.json()["duplicates"]) == (4, 2, 2)
    client.put("/v1/stations/A", json={"x": 0, "y": 0})
    rows = [{"t": 1, "station_id": "A", "range": 5}, {"t": 1, "station_id": "A", "range": 5}]
    r = client.post(f"/v1/sessions/{sid}/ranges", json={"batch_id": "r", "ranges": rows})
    assert (r.json()["new"], r.json()["duplicates"]) == (1, 1)  # an identical repeat
    # the same key with other values: which one is meant is unknowable, nothing is stored
    rows = [{"t": 2, "station_id": "A", "range": 5}, {"t": 2, "station_id": "A", "range": 6}]
    r = _problem(
        client.post(f"/v1/sessions/{sid}/ranges", json={"batch_id": "r2", "ranges": rows}), 422
    )
    assert r["errors"][0]["loc"] == ["body", "ranges", 1]
    kfs = _kf([5, 5])
    kfs[1]["x"] += 1.0
    bad = {"batch_id": "k2", "keyframes": kfs}
    _problem(client.post(f"/v1/sessions/{sid}/keyframes", json=bad), 422)
    assert client.get(f"/v1/sessions/{sid}").json()["log_seq"] == 3
    client.app.state.worker.drain()
    traj = client.get(f"/v1/sessions/{sid}/trajectory", params={"frame": "nav"}).json()
    assert traj["times"] == [0, 1, 2, 3, 4]


@pytest.mark.parametrize(
    ("row", "where"),
    [
        ('{"t": 1, "station_id": "A", "range": -0.5}', "range"),
        ('{"t": 1, "station_id": "A", "range": NaN}', "range"),
        ('{"t": 1, "station_id": "A", "range": Infinity}', "range"),
        ('{"t": NaN, "station_id": "A", "range": 1}', "t"),
        ('{"t": 1, "station_id": "A", "range": 1, "sigma": -1}', "sigma"),
        ('{"t": 1, "station_id": "nope", "range": 1}', "station_id"),
        ('{"t": 1000, "station_id": "A", "range": 1}', "t"),
        ('{"t": -1, "station_id": "A", "range": 1}', "t"),
        ('{"t": 1, "range": 1}', "station_id"),
    ],
)
def test_malformed_range_is_422_and_stores_nothing(client, row: str, where: str) -> None:
    client.put("/v1/stations/A", json={"x": 0, "y": 0})
    sid = _session(client, t_start=0, t_end=100)
    r = _post_json(
        client, f"/v1/sessions/{sid}/ranges", '{"batch_id": "r1", "ranges": [' + row + "]}"
    )
    body = _problem(r, 422)
    assert body["errors"][0]["loc"][-1] == where
    assert client.get(f"/v1/sessions/{sid}").json()["log_seq"] == 0
    _problem(client.get(f"/v1/sessions/{sid}/batches/r1"), 404)


@pytest.mark.parametrize(
    "text",
    [
        '{"batch_id": "k", "keyframes": [{"t": 1, "x": NaN, "y": 0, "phi": 0}]}',
        '{"batch_id": "k", "keyframes": [{"t": 1, "x": 0, "y": 0, "phi": -Infinity}]}',
        '{"batch_id": "k", "keyframes": [{"t": 500, "x": 0, "y": 0, "phi": 0}]}',
        '{"batch_id": "k", "keyframes": []}',
        '{"batch_id": "k", "kind": "lidar", "keyframes": []}',
        '{"keyframes": [{"t": 1, "x": 0, "y": 0, "phi": 0}]}',
        '{"batch_id": "k", "keyframes": [{"t": 1, "x": 0, "y": 0, "phi": 0, "covariance": [[1]]}]}',
        '{"batch_id": "k k", "keyframes": [{"t": 1, "x": 0, "y": 0, "phi": 0}]}',
        '{"batch_id": "k", "kind": "features", "frames": [{"t": 1, "features": [[1, 2, 3]]}]}',
    ],
)
def test_malformed_keyframes_are_422(client, text: str) -> None:
    sid = _session(client, t_start=0, t_end=100)
    _problem(_post_json(client, f"/v1/sessions/{sid}/keyframes", text), 422)
    assert client.get(f"/v1/sessions/{sid}").json()["log_seq"] == 0


def test_unknown_session_batches_are_404(client) -> None:
    _problem(
        client.post("/v1/sessions/nope/keyframes", json={"batch_id": "k", "keyframes": _kf([0])}),
        404,
    )
    _problem(
        client.post(
            "/v1/sessions/nope/ranges",
            json={"batch_id": "r", "ranges": [{"t": 0, "station_id": "A", "range": 1}]},
        ),
        404,
    )
    for what in ("anchors", "transform", "trajectory", "estimate"):
        _problem(client.get(f"/v1/sessions/nope/{what}"), 404)
    _problem(client.post("/v1/sessions/nope/rebuild"), 404)


def test_too_large_is_413(make_client) -> None:
    c = make_client(max_batch_items=5, max_body_bytes=20_000, max_features_per_frame=3)
    sid = _session(c)
    _problem(
        c.post(f"/v1/sessions/{sid}/keyframes", json={"batch_id": "k", "keyframes": _kf(range(6))}),
        413,
    )
    assert (
        c.post(
            f"/v1/sessions/{sid}/keyframes", json={"batch_id": "k", "keyframes": _kf(range(5))}
        ).status_code
        == 202
    )
    big = {"batch_id": "big", "keyframes": _kf(range(2)), "pad": "x" * 30_000}
    _problem(c.post(f"/v1/sessions/{sid}/keyframes", json=big), 413)

    def chunks():  # no Content-Length: the limit applies while streaming
        yield b'{"batch_id": "s", "keyframes": ['
        for _ in range(2000):
            yield b'{"t": 1, "x": 0, "y": 0, "phi": 0},'
        yield b"]}"

    _problem(
        c.post(
            f"/v1/sessions/{sid}/keyframes",
            content=chunks(),
            headers={"content-type": "application/json"},
        ),
        413,
    )
    feats = {
        "batch_id": "f",
        "kind": "features",
        "frames": [{"t": 9, "features": [[1, 2, 1, 3]] * 4}],
    }
    _problem(c.post(f"/v1/sessions/{sid}/keyframes", json=feats), 413)
    assert c.get(f"/v1/sessions/{sid}").json()["log_seq"] == 1


def test_feature_keyframes_are_stored(client) -> None:
    frames = [{"t": 0.0, "features": [[1, 300.0, 290.0, 200.0], [2, 310.0, 300.5, 180.0]]}]
    body = {"batch_id": "f1", "kind": "features", "frames": frames}
    rigless = _session(client, "car-0")  # no rig, nothing would ever track them: refused
    _problem(client.post(f"/v1/sessions/{rigless}/keyframes", json=body), 422)
    assert client.get(f"/v1/sessions/{rigless}").json()["log_seq"] == 0
    sid = _session(client, rig=RIG)
    r = client.post(f"/v1/sessions/{sid}/keyframes", json=body)
    assert r.status_code == 202 and r.json()["kind"] == "features" and r.json()["new"] == 1
    # one keyframe per time, whatever its form
    r = client.post(
        f"/v1/sessions/{sid}/keyframes", json={"batch_id": "p1", "keyframes": _kf([0.0])}
    )
    assert r.json()["duplicates"] == 1


def _png(value: int) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.full((8, 8), value, np.uint8))
    assert ok
    return buf.tobytes()


RIG = {"fx": 700, "fy": 700, "cx": 4, "cy": 4, "baseline": 0.5, "width": 8, "height": 8}


def test_image_keyframes_multipart(make_client) -> None:
    c = make_client(max_image_bytes=200)
    sid = _session(c, rig=RIG)
    files = [
        ("left", ("l0.png", _png(10), "image/png")),
        ("right", ("r0.png", _png(20), "image/png")),
    ]
    files += [
        ("left", ("l1.png", _png(11), "image/png")),
        ("right", ("r1.png", _png(21), "image/png")),
    ]
    data = {"batch_id": "img1", "t": ["0.0", "0.1"]}
    r = c.post(f"/v1/sessions/{sid}/keyframes/images", data=data, files=files)
    assert r.status_code == 202, r.text
    assert (r.json()["kind"], r.json()["new"]) == ("images", 2)
    again = c.post(f"/v1/sessions/{sid}/keyframes/images", data=data, files=files)
    assert again.json()["replayed"] is True
    other = files[:2] + [("left", ("l1.png", _png(12), "image/png")), files[3]]
    _problem(c.post(f"/v1/sessions/{sid}/keyframes/images", data=data, files=other), 409)
    bad = [("left", ("l.txt", b"not an image", "text/plain")), ("right", files[1][1])]
    _problem(
        c.post(
            f"/v1/sessions/{sid}/keyframes/images", data={"batch_id": "i2", "t": ["1"]}, files=bad
        ),
        422,
    )
    _problem(
        c.post(
            f"/v1/sessions/{sid}/keyframes/images",
            data={"batch_id": "i3", "t": ["1", "2"]},
            files=files[:2],
        ),
        422,
    )
    _problem(
        c.post(
            f"/v1/sessions/{sid}/keyframes/images",
            data={"batch_id": "i4", "t": ["nan"]},
            files=files[:2],
        ),
        422,
    )
    huge = [("left", ("l.png", _png(1) + b"\0" * 300, "image/png")), files[1]]
    _problem(
        c.post(
            f"/v1/sessions/{sid}/keyframes/images", data={"batch_id": "i5", "t": ["1"]}, files=huge
        ),
        413,
    )
    no_rig = _session(c)
    _problem(c.post(f"/v1/sessions/{no_rig}/keyframes/images", data=data, files=files), 422)
    _problem(c.post("/v1/sessions/nope/keyframes/images", data=data, files=files), 404)


# ---------------------------------------------------------------- estimates


def test_estimates_before_any_data(client) -> None:
    sid = _session(client)
    pose = client.get("/v1/vehicles/car-1/pose").json()
    assert (pose["status"], pose["log_seq"], pose["pose"], pose["age_s"]) == (
        "no_fix",
        0,
        None,
        None,
    )
    assert client.get(f"/v1/sessions/{sid}/anchors").json()["anchors"] == []
    assert client.get(f"/v1/sessions/{sid}/transform").json()["status"] == "no_fix"
    est = client.get(f"/v1/sessions/{sid}/estimate").json()
    assert (est["status"], est["message"], est["solve_ms"]) == ("no_fix", "no estimate yet", None)
    traj = client.get(f"/v1/sessions/{sid}/trajectory").json()
    assert (traj["status"], traj["times"], traj["poses"]) == ("no_fix", [], [])
    assert client.get(f"/v1/sessions/{sid}/trajectory", params={"format": "tum"}).text == ""
    _problem(client.get(f"/v1/sessions/{sid}/trajectory", params={"frame": "moon"}), 422)
    _problem(client.get(f"/v1/sessions/{sid}/trajectory", params={"format": "csv"}), 422)


def test_nav_trajectory_tum_text(client) -> None:
    sid = _session(client)
    kf = [
        {"t": 1.0, "x": 0.0, "y": 0.0, "phi": 0.0},
        {"t": 2.0, "x": 1.0, "y": 2.0, "phi": np.pi / 2},
    ]
    client.post(f"/v1/sessions/{sid}/keyframes", json={"batch_id": "k", "keyframes": kf})
    client.app.state.worker.drain()
    r = client.get(f"/v1/sessions/{sid}/trajectory", params={"frame": "nav", "format": "tum"})
    assert r.headers["content-type"].startswith("text/plain")
    rows = np.loadtxt(io.StringIO(r.text))
    assert rows.shape == (2, 8)
    np.testing.assert_allclose(rows[1], [2, 1, 2, 0, 0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-8)
    pose = client.get("/v1/vehicles/car-1/pose").json()
    assert pose["status"] == "no_fix" and pose["pose_n"] == [1.0, 2.0, np.pi / 2]
    assert pose["log_seq"] == 1 and pose["age_s"] >= 0


def test_openapi_file_is_what_the_app_serves(client) -> None:
    served = client.get("/openapi.json").json()
    stored = json.loads((Path(__file__).parents[1] / "openapi" / "openapi.json").read_text())
    assert served == stored, "openapi/openapi.json is stale: run `singlelink openapi`"
    ops = {op["operationId"] for path in served["paths"].values() for op in path.values()}
    assert {
        "put_station",
        "post_keyframes",
        "post_ranges",
        "get_vehicle_pose",
        "get_trajectory",
    } <= ops
    assert all(op.get("tags") for path in served["paths"].values() for op in path.values())
