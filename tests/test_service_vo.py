"""Keyframes from the built-in front end: stereo feature observations and rectified image pairs
uploaded through the API, tracked by ``frontend_vo`` in the worker."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from singlelink.app import replay
from singlelink.factors import simulation, solve_session
from singlelink.frontend_vo import StereoVO, kitti_like_rig, wvga_rig
from tests.conftest import AS_SERVED

RIG = kitti_like_rig()


def _rig_json(rig) -> dict:
    return {
        "fx": rig.fx, "fy": rig.fy, "cx": rig.cx, "cy": rig.cy, "baseline": rig.baseline,
        "width": rig.width, "height": rig.height, "camera_height": rig.mount_xyz[2],
        "pitch": rig.pitch,
    }  # fmt: skip


def _world(truth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Points on walls and ground around the path (N frame, metres)."""
    pts = []
    for x, y, phi in truth[::2]:
        d = rng.uniform(5.0, 40.0, 60)
        lateral = rng.uniform(-12.0, 12.0, 60)
        c, s = np.cos(phi), np.sin(phi)
        pts.append(
            np.column_stack(
                [x + c * d - s * lateral, y + s * d + c * lateral, rng.uniform(0, 5, 60)]
            )
        )
    return np.vstack(pts)


def _rows(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    T = np.linalg.inv(RIG.camera_pose_in_n(pose))
    xc = points @ T[:3, :3].T + T[:3, 3]
    front = xc[:, 2] > 3.0
    uvr = RIG.project(np.where(front[:, None], xc, 1.0))
    ok = front & (xc[:, 2] < 60) & (uvr[:, 0] > 0) & (uvr[:, 0] < RIG.width) & (uvr[:, 1] > 0)
    ok &= (uvr[:, 2] > 0) & (uvr[:, 2] < RIG.height)
    ids = np.nonzero(ok)[0]
    return np.column_stack([ids, uvr[ok]])


@pytest.fixture(scope="module")
def feature_drive():
    drive = simulation.two_station_drive(2)
    points = _world(drive.truth_n, np.random.default_rng(3))
    frames = [_rows(points, p) for p in drive.truth_n]
    return drive, frames


def test_feature_keyframes_through_the_api(client, feature_drive) -> None:
    drive, frames = feature_drive
    replay.put_stations(client, drive.stations_w)
    body = {"rig": _rig_json(RIG), "options": {"solver": "batch"}}
    sid = client.post("/v1/vehicles/car/sessions", json=body).json()["session_id"]
    rows = [(t, s, r, g) for (t, s, r), g in zip(drive.range_rows, drive.range_sigmas, strict=True)]
    # one batch of frames per 2 s, ranges in their own batches, the frame batches out of order
    chunks = [range(i, min(i + 4, len(frames))) for i in range(0, len(frames), 4)]
    order = list(range(len(chunks)))
    order[3], order[4] = order[4], order[3]
    for n, c in enumerate(order):
        batch = {
            "batch_id": f"f{c}",
            "kind": "features",
            "frames": [
                {"t": float(drive.times[k]), "features": frames[k].tolist()} for k in chunks[c]
            ],
        }
        assert client.post(f"/v1/sessions/{sid}/keyframes", json=batch).status_code == 202
        if n % 5 == 0:
            client.app.state.worker.drain()  # fold part of the log before the late frames arrive
    ranges = {"batch_id": "r", "ranges": replay.range_rows(rows)}
    assert client.post(f"/v1/sessions/{sid}/ranges", json=ranges).status_code == 202
    client.app.state.worker.drain()
    est = client.get(f"/v1/sessions/{sid}/estimate").json()
    assert est["status"] == "resolved", est["message"]
    nav = client.get(f"/v1/sessions/{sid}/trajectory", params={"frame": "nav"}).json()
    assert 5 < len(nav["times"]) <= len(frames)

    # the same as running the front end and solve_session by hand
    vo = StereoVO(RIG)
    for k, f in enumerate(frames):
        vo.track_features(f, float(drive.times[k]))
    kfs = [kf for kf in vo.keyframes if kf.session == 0]
    times = np.array([kf.t for kf in kfs])
    poses = np.array([kf.pose_n for kf in kfs])
    sig = np.array([np.sqrt(np.diag(kf.relative_cov)) for kf in kfs[1:]])
    direct = solve_session(times, poses, rows, drive.stations_w, odometry_sigmas_n=sig, **AS_SERVED)
    world = client.get(f"/v1/sessions/{sid}/trajectory").json()
    np.testing.assert_allclose(world["times"], times)
    np.testing.assert_allclose(world["poses"], direct.world_poses, atol=1e-9)
    # noise-free features: the world trajectory is the truth, to the ranging noise
    truth = {float(t): p for t, p in zip(drive.times, drive.truth_w, strict=True)}
    err = [
        np.hypot(*(np.asarray(p[:2]) - truth[t][:2]))
        for t, p in zip(times, world["poses"], strict=True)
    ]
    assert np.sqrt(np.mean(np.square(err))) < 0.3


def test_malformed_feature_rows_are_422(client) -> None:
    sid = client.post("/v1/vehicles/car/sessions", json={"rig": _rig_json(RIG)}).json()
    frames = [{"t": 0.0, "features": [[1.5, 300.0, 290.0, 200.0]]}]
    batch = {"batch_id": "f", "kind": "features", "frames": frames}
    r = client.post(f"/v1/sessions/{sid['session_id']}/keyframes", json=batch)
    assert r.status_code == 422 and "track_id" in r.json()["detail"]


def test_image_keyframes_through_the_api(client) -> None:
    from singlelink.frontend_vo.render import (
        SequenceSpec,
        build_street_scene,
        path_straight,
        render_sequence,
    )

    rig = wvga_rig().scaled(0.5)
    path = path_straight(length=8.0)
    scene = build_street_scene(path, seed=2)
    frames = list(render_sequence(scene, rig, path, SequenceSpec(step=0.5, dt=0.1, seed=1)))
    sid = client.post("/v1/vehicles/cam/sessions", json={"rig": _rig_json(rig)}).json()
    sid = sid["session_id"]

    def png(a: np.ndarray) -> bytes:
        return cv2.imencode(".png", a)[1].tobytes()

    for i in range(0, len(frames), 4):
        chunk = frames[i : i + 4]
        files = [("left", (f"l{f.index}.png", png(f.left), "image/png")) for f in chunk]
        files += [("right", (f"r{f.index}.png", png(f.right), "image/png")) for f in chunk]
        data = {"batch_id": f"img{i}", "t": [repr(f.t) for f in chunk]}
        r = client.post(f"/v1/sessions/{sid}/keyframes/images", data=data, files=files)
        assert r.status_code == 202, r.text
    wrong = [("left", ("l.png", png(frames[0].left[:100]), "image/png"))]
    wrong += [("right", ("r.png", png(frames[0].right), "image/png"))]
    r = client.post(
        f"/v1/sessions/{sid}/keyframes/images", data={"batch_id": "w", "t": ["99"]}, files=wrong
    )
    assert r.status_code == 422 and "rig" in r.json()["detail"]
    client.app.state.worker.drain()
    est = client.get(f"/v1/sessions/{sid}/estimate").json()
    assert est["status"] == "no_fix" and est["keyframes"] >= 2  # VO only: no station heard
    nav = client.get(f"/v1/sessions/{sid}/trajectory", params={"frame": "nav"}).json()
    truth = {f.t: f.pose for f in frames}
    err = [
        np.hypot(*(np.asarray(p[:2]) - truth[t][:2]))
        for t, p in zip(nav["times"], nav["poses"], strict=True)
    ]
    assert max(err) < 0.2  # metres over an 8 m drive


def test_a_three_frame_loss_stays_one_navigation_frame(client, feature_drive) -> None:
    """Three frames without features, and none of the old tracks after them: the front end
    loses track (1.5 s at 2 Hz is longer than it bridges) and links the new VO session to the
    old one; the service keeps one N, every keyframe after the gap has a world pose, and the
    motion across the gap carries its inflated covariance."""
    drive, frames = feature_drive
    gap = range(30, 33)
    fed = [
        np.empty((0, 4)) if k in gap else f + np.array([1e5, 0, 0, 0]) * (k > gap[-1])
        for k, f in enumerate(frames)
    ]
    replay.put_stations(client, drive.stations_w)
    body = {"rig": _rig_json(RIG), "options": {"solver": "batch"}}
    sid = client.post("/v1/vehicles/gap/sessions", json=body).json()["session_id"]
    batch = {
        "batch_id": "f",
        "kind": "features",
        "frames": [
            {"t": float(t), "features": f.tolist()} for t, f in zip(drive.times, fed, strict=True)
        ],
    }
    assert client.post(f"/v1/sessions/{sid}/keyframes", json=batch).status_code == 202
    rows = [(t, s, r, g) for (t, s, r), g in zip(drive.range_rows, drive.range_sigmas, strict=True)]
    ranges = {"batch_id": "r", "ranges": replay.range_rows(rows)}
    assert client.post(f"/v1/sessions/{sid}/ranges", json=ranges).status_code == 202
    client.app.state.worker.drain()
    est = client.get(f"/v1/sessions/{sid}/estimate").json()
    assert est["status"] == "resolved", est["message"]
    assert est["front_end"]["linked_sessions"] == 1
    assert est["front_end"]["keyframes_after_lost_track"] == 0
    world = client.get(f"/v1/sessions/{sid}/trajectory").json()
    times = np.array(world["times"])
    assert times[-1] >= drive.times[-5]  # keyframes up to the end of the drive are in N
    truth = {float(t): p for t, p in zip(drive.times, drive.truth_w, strict=True)}
    err = np.array(
        [
            np.hypot(*(np.asarray(p[:2]) - truth[t][:2]))
            for t, p in zip(times, world["poses"], strict=True)
        ]
    )
    after = times > drive.times[gap[-1]]
    assert after.sum() >= 10
    assert np.sqrt(np.mean(err[after] ** 2)) < 0.5  # the ranges after the gap place it
