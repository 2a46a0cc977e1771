"""Hostile and buggy input through the service: absurd values are refused with a 422/413
problem, rows stored before the bounds existed are set aside, a log entry whose estimate fails
is quarantined; in each case the session's estimate equals the one without the bad input."""

from __future__ import annotations

import struct
import zlib

import pytest

from singlelink.app import replay, storage
from singlelink.app.estimation import SessionEstimator
from singlelink.factors import simulation

PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def drive() -> simulation.TwoStationDrive:
    return simulation.two_station_drive(5)


def _rows(drive) -> list[tuple]:
    return [(t, s, r, g) for (t, s, r), g in zip(drive.range_rows, drive.range_sigmas, strict=True)]


def _upload(client, drive, attack=None) -> str:
    """The drive in 1 s batches; ``attack(client, sid, i)`` runs after batch ``i``."""
    replay.put_stations(client, drive.stations_w)
    sid = client.post("/v1/vehicles/car/sessions", json={"session_id": "s"}).json()["session_id"]
    for i, b in enumerate(replay.batches(drive.times, drive.vo_n, _rows(drive))):
        assert client.post(f"/v1/sessions/{sid}/{b.path}", json=b.body).status_code == 202
        if attack is not None:
            attack(client, sid, i)
    client.app.state.worker.drain()
    return sid


def _estimate(client, sid: str) -> tuple[dict, dict]:
    pose = client.get("/v1/vehicles/car/pose").json()
    traj = client.get(f"/v1/sessions/{sid}/trajectory").json()
    for part in (pose, traj):
        for key in ("computed_at", "computed_at_rfc3339", "age_s", "log_seq", "latest_log_seq"):
            part.pop(key, None)
    return pose, traj


def _refused(r, status: int = 422) -> None:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)


def test_absurd_values_are_refused_and_change_nothing(make_client, drive) -> None:
    clean = make_client()
    sid = _upload(clean, drive)
    expected = _estimate(clean, sid)
    k = {"t": 1.0e-3, "x": 0.0, "y": 0.0, "phi": 0.0}
    attacks = [
        ("keyframes", {"keyframes": [{**k, "x": 1e308}]}),
        ("keyframes", {"keyframes": [{**k, "covariance": [[1e308, 0, 0], [0, 1, 0], [0, 0, 1]]}]}),
        ("keyframes", {"keyframes": [{**k, "covariance": [[1, 2, 0], [2, 1, 0], [0, 0, 1]]}]}),
        ("ranges", {"ranges": [{"t": 1.0, "station_id": "A", "range": 5.0, "sigma": 5e-324}]}),
        ("ranges", {"ranges": [{"t": 1.0, "station_id": "A", "range": 1e300}]}),
        ("keyframes", {"kind": "features", "frames": [{"t": 1e-3, "features": [[1, 2, 1, 3]]}]}),
    ]

    def attack(client, sid: str, i: int) -> None:
        if i % 7 == 3:
            path, body = attacks[(i // 7) % len(attacks)]
            _refused(client.post(f"/v1/sessions/{sid}/{path}", json={"batch_id": f"x{i}", **body}))
            station = {"x": 0.0, "y": 0.0, "range_sigma": 5e-324}
            _refused(client.put("/v1/stations/evil", json=station))

    hit = make_client(data_dir=clean.app.state.settings.data_dir.parent / "hit")
    sid = _upload(hit, drive, attack)
    assert _estimate(hit, sid) == expected
    assert hit.get("/v1/stations/evil").status_code == 404


def test_rows_stored_before_the_bounds_are_set_aside(client, drive) -> None:
    """A log written by an earlier release (or by hand) may hold absurd rows: the estimator
    sets them aside with a reason; the session is not broken and a rebuild works."""
    sid = _upload(client, drive)
    before = _estimate(client, sid)
    db = client.app.state.db
    t_end = float(drive.times[-1])
    poison = [
        ("poses", [{"t": t_end + 5.0, "x": 1e308, "y": 0.0, "phi": 0.0, "covariance_json": None}]),
        ("poses", [{"t": t_end + 1e9, "x": 1.0, "y": 0.0, "phi": 0.0, "covariance_json": None}]),
        ("ranges", [{"t": t_end - 1.0, "station_id": "A", "range_m": 3.0, "sigma": 5e-324}]),
    ]
    for i, (kind, rows) in enumerate(poison):
        db.write_grouped(
            lambda s, kind=kind, rows=rows, i=i: storage.append_batch(
                s, storage.session_key("default", sid), kind, f"p{i}", "d", rows
            )
        )
    client.app.state.worker.drain()
    est = client.get(f"/v1/sessions/{sid}").json()
    assert est["estimated_seq"] == est["log_seq"]
    summary = client.get(f"/v1/sessions/{sid}/estimate").json()
    aside = summary["set_aside"]
    assert (aside["keyframes"], aside["ranges"]) == (2, 1) and len(aside["reasons"]) == 3
    assert _estimate(client, sid) == before
    assert client.post(f"/v1/sessions/{sid}/rebuild").status_code == 202
    client.app.state.worker.drain()
    assert _estimate(client, sid) == before


def test_an_entry_whose_estimate_fails_is_quarantined(make_client, drive, monkeypatch) -> None:
    batches = list(replay.batches(drive.times, drive.vo_n, _rows(drive)))
    bad_seq = len(batches) // 2
    without = make_client()
    replay.put_stations(without, drive.stations_w)
    sid = without.post("/v1/vehicles/car/sessions", json={"session_id": "s"}).json()["session_id"]
    for i, b in enumerate(batches, start=1):  # the same log with that entry's data left out
        path, body = b.path, b.body
        if i == bad_seq:  # an entry all of whose rows are already in the log: nothing new
            path, body = batches[0].path, {**batches[0].body, "batch_id": "again"}
        assert without.post(f"/v1/sessions/{sid}/{path}", json=body).status_code == 202
    without.app.state.worker.drain()
    expected = _estimate(without, sid)

    fold = SessionEstimator.fold

    def failing(self, entry, *args, **kwargs):
        if entry.seq == bad_seq:  # an estimator bug that this one entry triggers
            raise RuntimeError("injected failure")
        return fold(self, entry, *args, **kwargs)

    monkeypatch.setattr(SessionEstimator, "fold", failing)
    hit = make_client(data_dir=without.app.state.settings.data_dir.parent / "hit")
    sid = _upload(hit, drive)
    summary = hit.get(f"/v1/sessions/{sid}/estimate").json()
    assert summary["quarantined_entries"] == [
        {"log_seq": bad_seq, "reason": "RuntimeError: injected failure"}
    ]
    assert summary["status"] == "resolved"
    assert _estimate(hit, sid) == expected
    assert hit.post(f"/v1/sessions/{sid}/rebuild").status_code == 202  # found again, the same
    hit.app.state.worker.drain()
    assert _estimate(hit, sid) == expected


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header declares ``width x height`` (a decompression bomb's first bytes)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    crc = struct.pack(">I", zlib.crc32(chunk) & 0xFFFFFFFF)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk + crc + b"\0" * 64


def test_image_bomb_is_refused_from_its_header(client, monkeypatch) -> None:
    import singlelink.app.routes.batches as routes

    decoded = []
    monkeypatch.setattr(routes, "decode_image", lambda data: decoded.append(data))
    rig = {"fx": 700, "fy": 700, "cx": 600, "cy": 180, "baseline": 0.5}
    rig |= {"width": 1241, "height": 376}
    sid = client.post("/v1/vehicles/car/sessions", json={"rig": rig}).json()["session_id"]
    bomb = _png_header(30000, 30000)
    files = [("left", ("l.png", bomb, "image/png")), ("right", ("r.png", bomb, "image/png"))]
    r = client.post(
        f"/v1/sessions/{sid}/keyframes/images", data={"batch_id": "b", "t": "1.0"}, files=files
    )
    _refused(r, 413)
    wrong = _png_header(640, 480)
    files = [("left", ("l.png", wrong, "image/png")), ("right", ("r.png", wrong, "image/png"))]
    r = client.post(
        f"/v1/sessions/{sid}/keyframes/images", data={"batch_id": "c", "t": "1.0"}, files=files
    )
    _refused(r, 422)
    assert decoded == []  # neither was decoded
    assert client.get(f"/v1/sessions/{sid}").json()["log_seq"] == 0
