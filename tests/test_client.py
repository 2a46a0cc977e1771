"""The typed client against the real app: every call returns the service's models, errors raise
ApiError with the problem document, and a replayed drive reads back what the API stores."""

from __future__ import annotations

import numpy as np
import pytest

from singlelink.app import replay
from singlelink.app.client import ApiError, Client
from singlelink.app.schemas import PoseOut, TrajectoryOut
from singlelink.factors import simulation


@pytest.fixture
def api(client) -> Client:
    return Client(http=client)


def test_a_replayed_drive_reads_back_through_the_client(api: Client) -> None:
    drive = simulation.two_station_drive(5)
    api.put_stations(drive.stations_w, coverage_radius=drive.coverage_radius)
    assert {s.station_id for s in api.stations()} == set(drive.stations_w)
    assert api.station("A").x == pytest.approx(drive.stations_w["A"][0])
    session_id, seq = replay.upload(api, "car-7", drive.times, drive.vo_n, drive.range_rows)
    assert api.session(session_id).log_seq == seq
    assert api.http.app.state.worker.drain() == 1  # type: ignore[attr-defined]
    assert api.wait_estimated(session_id, seq, timeout_s=1.0).estimated_seq == seq
    pose = api.vehicle_pose("car-7")
    assert isinstance(pose, PoseOut) and pose.status == "resolved" and pose.log_seq == seq
    traj = api.trajectory(session_id)
    assert isinstance(traj, TrajectoryOut) and len(traj.poses) == len(drive.times)
    raw = api.http.get(f"/v1/sessions/{session_id}/trajectory").json()
    np.testing.assert_array_equal(traj.poses, raw["poses"])
    assert api.transform(session_id).status == "resolved"
    assert {a.station_id for a in api.anchors(session_id).anchors} == {"A", "B"}
    assert api.estimate(session_id).status == "resolved"
    assert [v.vehicle_id for v in api.vehicles()] == ["car-7"]
    assert [s.session_id for s in api.sessions("car-7")] == [session_id]


def test_batches_are_typed_and_retries_are_applied_once(api: Client) -> None:
    api.put_station("A", 3.0, 0.0)
    session_id = api.create_session("car-1").session_id
    rows = [{"t": float(t), "x": float(t), "y": 0.0, "phi": 0.0} for t in range(5)]
    first = api.post_keyframes(session_id, "kf-1", rows)
    again = api.post_keyframes(session_id, "kf-1", rows)
    assert (first.log_seq, first.items, first.replayed) == (1, 5, False)
    assert (again.log_seq, again.replayed) == (1, True)
    ranges = api.post_ranges(session_id, "rg-1", [{"t": 1.0, "station_id": "A", "range": 3.0}])
    assert ranges.kind == "ranges" and ranges.log_seq == 2
    assert api.batch(session_id, "kf-1").log_seq == 1


def test_unsurveyed_and_rough_stations_through_the_client(api: Client) -> None:
    unsurveyed = api.put_station("U")
    assert not unsurveyed.surveyed and unsurveyed.x is None and unsurveyed.used_as is None
    rough = api.put_station("R", 10.0, 5.0, covariance=[[0.25, 0.0], [0.0, 0.25]])
    assert rough.surveyed and rough.covariance == [[0.25, 0.0], [0.0, 0.25]]
    assert rough.used_as is None  # a rough survey waits for the fleet to confirm it
    with pytest.raises(ApiError) as err:
        api.put_station("X", 1.0)  # x without y
    assert err.value.status == 422


def test_errors_raise_with_the_problem(api: Client) -> None:
    with pytest.raises(ApiError) as missing:
        api.vehicle_pose("nobody")
    assert missing.value.status == 404 and missing.value.problem["status"] == 404
    session_id = api.create_session("car-2").session_id
    with pytest.raises(ApiError) as bad:
        api.post_keyframes(session_id, "kf", [{"t": "soon", "x": 0, "y": 0, "phi": 0}])
    assert bad.value.status == 422 and "keyframes" in str(bad.value.problem)


def test_wait_estimated_times_out_with_a_clear_message(api: Client) -> None:
    session_id = api.create_session("car-3").session_id
    rows = [{"t": 0.0, "x": 0.0, "y": 0.0, "phi": 0.0}]
    seq = api.post_keyframes(session_id, "kf", rows).log_seq
    with pytest.raises(TimeoutError, match="not 1"):
        api.wait_estimated(session_id, seq, timeout_s=0.1)  # workers are off in this app


def test_fleet_poses_and_the_event_stream(api: Client) -> None:
    drive = simulation.two_station_drive(6)
    api.put_stations(drive.stations_w)
    ids = []
    for vehicle in ("car-a", "car-b"):
        ids.append(replay.upload(api, vehicle, drive.times, drive.vo_n, drive.range_rows))
    assert api.http.app.state.worker.drain() == 2  # type: ignore[attr-defined]
    fleet = {p.vehicle_id: p for p in api.poses()}
    assert set(fleet) == {"car-a", "car-b"}
    assert fleet["car-a"] == api.vehicle_pose("car-a").model_copy(
        update={"age_s": fleet["car-a"].age_s}
    )
    assert [p.vehicle_id for p in api.poses(["car-b"])] == ["car-b"]
    events = list(api.pose_events(since=0, timeout_s=0))  # the catch-up only
    assert sorted(p.vehicle_id for _, p in events) == ["car-a", "car-b"]
    assert {(p.session_id, p.log_seq) for _, p in events} == set(ids)
    only_b = list(api.pose_events("car-b", since=0, timeout_s=0))
    assert [p.vehicle_id for _, p in only_b] == ["car-b"]
    assert only_b[0][0] in {i for i, _ in events}
