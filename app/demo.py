"""``singlelink demo``: serve on SQLite, replay a simulated two-station drive over HTTP as a
fleet backend would (1 s keyframe and range batches), and print what the service found."""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from singlelink.app import replay
from singlelink.app.client import Client
from singlelink.app.server import BackgroundServer
from singlelink.app.settings import DEFAULT_DEV_KEY, Settings
from singlelink.factors import simulation
from singlelink.factors.trajectory import ate


def run_demo(seed: int = 7, data_dir: str | None = None) -> int:
    drive = simulation.two_station_drive(seed)
    with tempfile.TemporaryDirectory(prefix="singlelink-demo-") as tmp:
        settings = Settings(data_dir=Path(data_dir or tmp), worker_threads=1)
        with BackgroundServer(settings) as server:
            print(f"service on {server.url} (SQLite in {settings.data_dir})")
            with Client(server.url, api_key=DEFAULT_DEV_KEY) as api:
                api.put_stations(drive.stations_w, coverage_radius=drive.coverage_radius)
                ranges = [
                    (t, s, r, sg)
                    for (t, s, r), sg in zip(drive.range_rows, drive.range_sigmas, strict=True)
                ]
                started = time.perf_counter()
                session_id, seq = replay.upload(api, "demo-car", drive.times, drive.vo_n, ranges)
                took = time.perf_counter() - started
                print(
                    f"uploaded {len(drive.times)} keyframes and {len(ranges)} ranges in "
                    f"{seq} batches ({took:.2f} s)"
                )
                try:
                    api.wait_estimated(session_id, seq, timeout_s=60.0)
                except TimeoutError:
                    print("the estimate did not catch up within 60 s")
                    return 1
                _report_anchors(api, session_id, drive)
                _report_transform(api, session_id, drive)
                _report_pose(api, session_id, drive)
    return 0


def _report_anchors(api: Client, session_id: str, drive: simulation.TwoStationDrive) -> None:
    print("\nstation anchors in N (estimate vs truth, metres; N is the VO's frame, so the")
    print("error includes the VO drift up to the contact window, which the 1-sigma does not):")
    for a in api.anchors(session_id).anchors:
        truth = drive.stations_n[a.station_id]
        if a.position_n is None or a.covariance_n is None:
            print(f"  {a.station_id}: {a.status}")
            continue
        err = math.dist(a.position_n, truth)
        sd = math.sqrt(np.trace(np.asarray(a.covariance_n)))
        print(
            f"  {a.station_id}: ({a.position_n[0]:8.3f}, {a.position_n[1]:8.3f})  truth "
            f"({truth[0]:8.3f}, {truth[1]:8.3f})  error {err:.3f} m (1-sigma {sd:.3f} m)"
        )


def _report_transform(api: Client, session_id: str, drive: simulation.TwoStationDrive) -> None:
    tf = api.transform(session_id)
    angle, translation = drive.T_NW
    print(f"\nN->W transform: {tf.status}")
    if tf.rotation is None or tf.translation is None:
        return
    dtheta = math.degrees(math.remainder(tf.rotation - angle, 2 * math.pi))
    print(
        f"  rotation {math.degrees(tf.rotation):9.3f} deg  truth "
        f"{math.degrees(angle):9.3f} deg  error {dtheta:.3f} deg"
    )
    print(
        f"  translation ({tf.translation[0]:8.3f}, {tf.translation[1]:8.3f})  truth "
        f"({translation[0]:8.3f}, {translation[1]:8.3f})  error "
        f"{math.dist(tf.translation, translation):.3f} m"
    )


def _report_pose(api: Client, session_id: str, drive: simulation.TwoStationDrive) -> None:
    pose = api.vehicle_pose("demo-car")
    truth = drive.truth_w[-1]
    print(f"\nfinal world pose at t = {pose.t:.2f} s: {pose.status}")
    if pose.pose is not None and pose.covariance is not None:
        sd = math.sqrt(pose.covariance[0][0] + pose.covariance[1][1])
        print(
            f"  ({pose.pose[0]:8.3f}, {pose.pose[1]:8.3f}, "
            f"{math.degrees(pose.pose[2]):8.3f} deg)  truth ({truth[0]:8.3f}, {truth[1]:8.3f}, "
            f"{math.degrees(truth[2]):8.3f} deg)"
        )
        print(
            f"  position error {math.dist(pose.pose[:2], truth[:2]):.3f} m "
            f"(1-sigma {sd:.3f} m); estimate age {pose.age_s:.2f} s, log entry {pose.log_seq}"
        )
    est = np.asarray(api.trajectory(session_id).poses)[:, :2]
    print(f"  world trajectory ATE over {len(est)} keyframes: {ate(est, drive.truth_w):.3f} m")
