"""The fleet surveys its stations, through the API: an unsurveyed station becomes usable after
one resolved session (the next session takes it as known), a survey 5 m off is flagged and the
fleet's position used, bad station bodies are refused, deletes take the evidence and estimates
with them, and the survey job is idempotent."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import text

from singlelink.app import replay, storage
from singlelink.app.estimation import stations_of
from singlelink.factors import simulation

STATION = "s_02_03"  # turned at and driven past from two sides in the first drive
CHI2_95 = 5.99  # chi-square, 2 degrees of freedom, 95 %


@pytest.fixture(scope="module")
def first() -> simulation.StreetGridDrive:
    return simulation.street_grid_drive(600.0, 1, sigma=0.3)


def _put_stations(client, drive, body: dict) -> None:
    """Every station exactly, except STATION, which is put with ``body``."""
    for sid, (x, y) in drive.stations_w.items():
        put = body if sid == STATION else {"x": float(x), "y": float(y)}
        r = client.put(f"/v1/stations/{sid}", json=put)
        assert r.status_code == 200, r.text


def _replay(client, vehicle: str, session_id: str, drive) -> None:
    """One session of the whole drive in 10 s batches, estimated."""
    r = client.post(f"/v1/vehicles/{vehicle}/sessions", json={"session_id": session_id})
    assert r.status_code == 201
    for b in replay.batches(drive.times, drive.vo_n, drive.range_rows, 10.0):
        r = client.post(f"/v1/sessions/{session_id}/{b.path}", json=b.body)
        assert r.status_code == 202, r.text  # ranges to STATION too, whatever its survey
    client.app.state.worker.drain()
    assert client.get(f"/v1/sessions/{session_id}/estimate").json()["status"] == "resolved"


def _d2(fleet: dict, truth) -> float:
    """Squared Mahalanobis distance of the truth from the fleet's own position."""
    err = np.array([fleet["fleet_x"], fleet["fleet_y"]]) - np.asarray(truth, dtype=float)
    return float(err @ np.linalg.solve(np.array(fleet["fleet_covariance"]), err))


def _tenant_map(client) -> tuple[dict, dict]:
    """The default tenant's station records and fleet estimates, as the worker reads them."""
    with client.app.state.db.read() as s:
        return storage.tenant_stations(s, "default"), storage.tenant_station_estimates(s, "default")


def _versions(client) -> dict[str, int | None]:
    stations = client.get("/v1/stations", params={"limit": 100}).json()["stations"]
    return {s["station_id"]: (s["fleet"] or {}).get("version") for s in stations}


def _rows(client, table: str, **where: str) -> int:
    cond = " AND ".join(f"{k} = :{k}" for k in where)
    with client.app.state.db.read() as s:
        return int(s.execute(text(f"SELECT COUNT(*) FROM {table} WHERE {cond}"), where).scalar())


def test_an_unsurveyed_station_becomes_usable_after_one_resolved_session(client, first) -> None:
    _put_stations(client, first, {})
    got = client.get(f"/v1/stations/{STATION}").json()
    assert (got["x"], got["y"], got["surveyed"], got["fleet"], got["used_as"]) == (
        None,
        None,
        False,
        None,
        None,
    )
    _replay(client, "car-1", "one", first)
    heard = sum(r[1] == STATION for r in first.range_rows)
    est = client.get("/v1/sessions/one/estimate").json()
    assert est["ignored"]["ranges"] == heard  # not known to the session: not used
    worker = client.app.state.worker
    assert worker.survey_once().sessions == 0  # its last batch is not 30 s old yet
    done = worker.survey_once(quiet_s=0.0)
    heard_by_first = {r[1] for r in first.range_rows}
    assert (done.sessions, done.with_evidence, done.stations) == (1, 1, len(heard_by_first))

    got = client.get(f"/v1/stations/{STATION}").json()
    fleet = got["fleet"]
    assert fleet["calibrated"]
    assert fleet["status"] == "ok" and fleet["source"] == "fleet" and not fleet["flagged"]
    assert fleet["version"] == 1 and fleet["sessions"] == 1 and fleet["ranges"] == heard
    assert _d2(fleet, first.stations_w[STATION]) < CHI2_95
    assert np.sqrt(np.linalg.eigvalsh(np.array(fleet["covariance"]))[-1]) <= 0.5
    assert got["used_as"] == {"x": fleet["x"], "y": fleet["y"], "source": "fleet"}
    assert not got["surveyed"] and got["x"] is None
    # an exact survey is used as stated; the fleet measures its radio, and calibrates it once
    # the data halve the priors' sigmas (2 m offset, 10 % scale)
    radios = {}
    for other in sorted(heard_by_first - {STATION}):
        exact = client.get(f"/v1/stations/{other}").json()
        assert exact["used_as"] == {"x": exact["x"], "y": exact["y"], "source": "survey"}
        radio = exact["fleet"]
        assert radio["source"] == "survey" and (radio["x"], radio["y"]) == (exact["x"], exact["y"])
        if radio["offset"] is not None:
            radios[other] = radio
            determined = radio["offset_sigma"] <= 1.0 and radio["scale_sigma"] <= 0.05
            assert radio["calibrated"] == determined
            # the drive's radios are unbiased
            assert abs(radio["offset"]) < 3.5 * radio["offset_sigma"]
    assert len(radios) >= 15 and any(r["calibrated"] for r in radios.values())
    # sessions correct the calibrated ones' ranges (offset and scale; nothing added to an
    # exact survey's sigma), and only those
    _, _, models = stations_of(*_tenant_map(client))
    calibrated = {sid for sid, r in radios.items() if r["calibrated"]}
    assert set(models) == calibrated | {STATION}
    for sid in calibrated:
        assert (models[sid].offset, models[sid].scale, models[sid].extra_sigma) == (
            pytest.approx(radios[sid]["offset"]),
            pytest.approx(radios[sid]["scale"]),
            0.0,
        )
    assert client.get("/v1/stations/s_08_08").json()["fleet"] is None  # never heard

    # the next vehicle's session passes it too, and takes it as known: its ranges are used
    later = simulation.street_grid_drive(600.0, 6, sigma=0.3)
    _replay(client, "car-2", "two", later)
    est = client.get("/v1/sessions/two/estimate").json()
    assert est["ignored"]["ranges"] == 0 and est["rejected"] == 0
    anchors = client.get("/v1/sessions/two/anchors").json()["anchors"]
    mine = [a for a in anchors if a["station_id"] == STATION]
    assert len(mine) == 1 and mine[0]["ranges"] == sum(r[1] == STATION for r in later.range_rows)
    # ... corrected by the station's radio as the fleet calibrated it (offset, scale, and the
    # estimate's uncertainty on the sigma)
    model = worker._cache["default/two"].online.range_models[STATION]
    assert (model.offset, model.scale) == pytest.approx((fleet["offset"], fleet["scale"]))
    assert model.extra_sigma >= fleet["offset_sigma"] > 0

    # the job again: the second session measures the stations it used, from its poses
    # without each; then nothing
    done = worker.survey_once(quiet_s=0.0)
    heard_by_later = {r[1] for r in later.range_rows}
    assert (done.sessions, done.with_evidence) == (1, 1)
    assert (
        done.stations
        == len(heard_by_later)
        == _rows(client, "station_evidence", session_id="default/two")
    )
    both = client.get(f"/v1/stations/{STATION}").json()["fleet"]
    assert both["version"] == 2 and both["sessions"] == 2 and both["status"] == "ok"
    assert _d2(both, first.stations_w[STATION]) < CHI2_95
    versions = _versions(client)
    done = worker.survey_once(quiet_s=0.0)
    assert (done.sessions, done.with_evidence, done.stations) == (0, 0, 0)
    assert _versions(client) == versions

    # the first session goes on: surveyed again, it still measures the station it located
    # (from its poses without it: the station's estimate does not confirm itself)
    t, pose = float(first.times[-1]) + 0.5, first.vo_n[-1]
    kf = {"t": t, "x": float(pose[0]), "y": float(pose[1]), "phi": float(pose[2])}
    r = client.post("/v1/sessions/one/keyframes", json={"batch_id": "more", "keyframes": [kf]})
    assert r.status_code == 202
    worker.drain()
    done = worker.survey_once(quiet_s=0.0)
    assert (done.sessions, done.with_evidence, done.stations) == (1, 1, len(heard_by_first))
    again = client.get(f"/v1/stations/{STATION}").json()
    assert again["fleet"]["version"] == 3 and again["fleet"]["status"] == "ok"
    assert again["fleet"]["ranges"] == both["ranges"] and again["used_as"] is not None


def test_a_station_surveyed_5_m_off_is_flagged(client, first) -> None:
    truth = np.asarray(first.stations_w[STATION], dtype=float)
    off = truth + np.array([3.0, 4.0])
    _put_stations(client, first, {"x": off[0], "y": off[1], "covariance": [[1.0, 0.0], [0.0, 1.0]]})
    got = client.get(f"/v1/stations/{STATION}").json()
    assert got["surveyed"] and got["covariance"] == [[1.0, 0.0], [0.0, 1.0]]
    assert got["used_as"] is None  # a rough survey waits for the fleet's data
    _replay(client, "car-1", "one", first)
    client.app.state.worker.survey_once(quiet_s=0.0)

    got = client.get(f"/v1/stations/{STATION}").json()
    fleet = got["fleet"]
    assert fleet["status"] == "ok" and fleet["flagged"] and fleet["source"] == "fleet"
    assert fleet["survey_distance"] == pytest.approx(5.0, abs=1.0)
    assert fleet["survey_d2"] > 13.8  # beyond the bound at a false-alarm rate of 1e-3
    assert _d2(fleet, truth) < CHI2_95
    assert (fleet["x"], fleet["y"]) == (fleet["fleet_x"], fleet["fleet_y"])
    assert got["used_as"] == {"x": fleet["fleet_x"], "y": fleet["fleet_y"], "source": "fleet"}
    assert (got["x"], got["y"]) == (off[0], off[1])  # the survey as stated

    # a corrected rough survey is checked against the same evidence and fused with it
    near = truth + np.array([0.3, -0.2])
    r = client.put(
        f"/v1/stations/{STATION}",
        json={"x": near[0], "y": near[1], "covariance": [[0.25, 0.0], [0.0, 0.25]]},
    )
    assert r.json()["fleet"]["version"] == 1  # not estimated in the request
    done = client.app.state.worker.survey_once(quiet_s=0.0)
    assert (done.sessions, done.stations) == (0, 1)
    fleet = client.get(f"/v1/stations/{STATION}").json()["fleet"]
    assert fleet["version"] == 2 and not fleet["flagged"] and fleet["source"] == "fleet+survey"
    # an exact survey is used as stated
    client.put(f"/v1/stations/{STATION}", json={"x": near[0], "y": near[1]})
    got = client.get(f"/v1/stations/{STATION}").json()
    assert got["used_as"] == {"x": near[0], "y": near[1], "source": "survey"}


@pytest.mark.parametrize(
    ("body", "says"),
    [
        ({"x": 1.0}, "x and y must be given together"),
        ({"y": 1.0}, "x and y must be given together"),
        ({"x": 1.0, "y": None}, "x and y must be given together"),
        ({"covariance": [[1.0, 0.0], [0.0, 1.0]]}, "a covariance needs the coordinates"),
        ({"x": 0.0, "y": 0.0, "covariance": [[1.0, 2.0], [2.0, 1.0]]}, "positive definite"),
        ({"x": 0.0, "y": 0.0, "covariance": [[1.0, 0.5], [0.4, 1.0]]}, "symmetric"),
        ({"x": 0.0, "y": 0.0, "covariance": [[0.0, 0.0], [0.0, 0.0]]}, "positive definite"),
        ({"x": 0.0, "y": 0.0, "covariance": [[1.0, 0.0]]}, "at least 2 items"),
        ({"x": 0.0, "y": 0.0, "covariance": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]}, "at most 2"),
    ],
)
def test_bad_station_bodies_are_422(client, body: dict, says: str) -> None:
    r = client.put("/v1/stations/A", json=body)
    assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem")
    problem = r.json()
    assert says in problem["detail"] and problem["errors"]
    assert client.get("/v1/stations/A").status_code == 404  # nothing stored


def test_a_non_finite_covariance_is_422(client) -> None:
    body = '{"x": 0, "y": 0, "covariance": [[NaN, 0], [0, 1]]}'
    r = client.put("/v1/stations/A", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422


def test_ranges_to_an_unsurveyed_station_are_stored(client) -> None:
    assert client.put("/v1/stations/U", json={"x": None, "y": None}).status_code == 200
    client.post("/v1/vehicles/car/sessions", json={"session_id": "s"})
    body = {"batch_id": "r1", "ranges": [{"t": 1.0, "station_id": "U", "range": 12.5}]}
    r = client.post("/v1/sessions/s/ranges", json=body)
    assert r.status_code == 202 and r.json()["new"] == 1
    assert _rows(client, "ranges", session_id="default/s", station_id="U") == 1


def test_deletes_take_the_evidence_and_the_estimates(client, first) -> None:
    _put_stations(client, first, {})
    _replay(client, "car-1", "one", first)
    worker = client.app.state.worker
    worker.survey_once(quiet_s=0.0)
    heard = len({r[1] for r in first.range_rows})
    assert _rows(client, "station_evidence", session_id="default/one") == heard
    assert client.get(f"/v1/stations/{STATION}").json()["used_as"] is not None

    # the session goes, with its evidence: the station is estimated again, without it
    assert client.delete("/v1/sessions/one").status_code == 204
    assert _rows(client, "station_evidence", session_id="default/one") == 0
    done = worker.survey_once(quiet_s=0.0)
    assert (done.sessions, done.stations) == (0, heard)
    got = client.get(f"/v1/stations/{STATION}").json()
    assert got["fleet"]["status"] == "insufficient_data" and got["fleet"]["version"] == 2
    assert got["fleet"]["sessions"] == 0 and got["used_as"] is None

    # the station goes, with the fleet's estimate of it; put again, it starts from nothing
    _replay(client, "car-1", "again", first)
    worker.survey_once(quiet_s=0.0)
    assert _rows(client, "station_evidence", station_id=STATION) == 1
    assert client.delete(f"/v1/stations/{STATION}").status_code == 204
    assert _rows(client, "station_evidence", station_id=STATION) == 0
    assert _rows(client, "station_estimates", station_id=STATION) == 0
    client.put(f"/v1/stations/{STATION}", json={})
    assert client.get(f"/v1/stations/{STATION}").json()["fleet"] is None
    assert worker.survey_once(quiet_s=0.0).stations == 0
