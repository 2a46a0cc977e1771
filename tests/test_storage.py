"""Storage on SQLite: concurrent retries, durability across a hard kill of the server process."""

from __future__ import annotations

import concurrent.futures
import os
import signal
import subprocess
import sys
import time

import httpx
import numpy as np

from singlelink.app import replay
from singlelink.app.server import free_port


def test_concurrent_retries_store_one_batch_on_sqlite(make_client) -> None:
    c = make_client()
    sid = c.post("/v1/vehicles/car/sessions", json={}).json()["session_id"]
    body = {"batch_id": "k", "keyframes": replay.keyframe_rows(np.arange(5.0), np.zeros((5, 3)))}
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        post = lambda _: c.post(f"/v1/sessions/{sid}/keyframes", json=body)  # noqa: E731
        acks = list(pool.map(post, range(8)))
    assert all(a.status_code == 202 for a in acks)
    assert sum(not a.json()["replayed"] for a in acks) == 1
    bodies = [
        {"batch_id": f"p{i}", "keyframes": replay.keyframe_rows([10.0 + i], np.zeros((1, 3)))}
        for i in range(8)
    ]
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        acks = list(pool.map(lambda b: c.post(f"/v1/sessions/{sid}/keyframes", json=b), bodies))
    assert sorted(a.json()["log_seq"] for a in acks) == list(range(2, 10))


def test_acknowledged_batches_survive_a_kill_9(tmp_path, make_client) -> None:
    port = free_port()
    env = {
        **os.environ,
        "SINGLELINK_DATA_DIR": str(tmp_path / "db"),
        "SINGLELINK_WORKER_THREADS": "0",
    }
    env.pop("DATABASE_URL", None)
    env.pop("SINGLELINK_DATABASE_URL", None)
    cmd = [
        sys.executable,
        "-m",
        "singlelink.app.cli",
        "serve",
        "--port",
        str(port),
        "--log-level",
        "warning",
    ]
    proc = subprocess.Popen(cmd, env=env)
    headers = {"Authorization": "Bearer singlelink-dev-key"}
    acked: list[str] = []
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=headers) as c:
            deadline = time.monotonic() + 60.0
            while True:
                try:
                    c.get("/healthz")
                    break
                except httpx.TransportError:
                    assert time.monotonic() < deadline, "server did not start"
                    time.sleep(0.1)
            sid = c.post("/v1/vehicles/car/sessions", json={"session_id": "s1"}).json()
            for i in range(20):
                kf = replay.keyframe_rows([float(i)], np.array([[i, 0.0, 0.0]]))
                r = c.post("/v1/sessions/s1/keyframes", json={"batch_id": f"b{i}", "keyframes": kf})
                assert r.status_code == 202
                acked.append(f"b{i}")
    finally:
        proc.send_signal(signal.SIGKILL)  # no shutdown, no checkpoint
        proc.wait(30)
    assert sid["session_id"] == "s1"
    after = make_client()
    assert after.get("/v1/sessions/s1").json()["log_seq"] == 20
    for batch_id in acked:
        assert after.get(f"/v1/sessions/s1/batches/{batch_id}").status_code == 200
    after.app.state.worker.drain()
    traj = after.get("/v1/sessions/s1/trajectory", params={"frame": "nav"}).json()
    assert traj["times"] == [float(i) for i in range(20)]


def test_sharded_worker_processes_solve_every_session(tmp_path, make_client) -> None:
    from singlelink.factors import simulation

    c = make_client()
    drive = simulation.two_station_drive(2)
    replay.put_stations(c, drive.stations_w)
    sessions = []
    for i in range(4):
        sid = c.post("/v1/vehicles/car/sessions", json={"session_id": f"d{i}"}).json()
        sessions.append(sid["session_id"])
        for b in replay.batches(drive.times, drive.vo_n, drive.range_rows, 5.0):
            assert c.post(f"/v1/sessions/{sessions[-1]}/{b.path}", json=b.body).status_code == 202
    env = {
        **os.environ,
        "SINGLELINK_DATA_DIR": str(tmp_path / "db"),
        "SINGLELINK_WORKER_POLL_S": "0.1",
    }
    env.pop("DATABASE_URL", None)
    env.pop("SINGLELINK_DATABASE_URL", None)
    cmd = [sys.executable, "-m", "singlelink.app.cli", "worker", "--processes", "2"]
    proc = subprocess.Popen(cmd, env=env)
    try:
        deadline = time.monotonic() + 120.0
        while not all(
            c.get(f"/v1/sessions/{s}").json()["estimated_seq"]
            == c.get(f"/v1/sessions/{s}").json()["log_seq"]
            for s in sessions
        ):
            assert proc.poll() is None and time.monotonic() < deadline, "workers did not finish"
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
    poses = [c.get(f"/v1/sessions/{s}/trajectory").json() for s in sessions]
    assert all(p["status"] == "resolved" for p in poses)
    assert all(p["poses"] == poses[0]["poses"] for p in poses)  # same data, same answer


def test_processes_starting_together_migrate_one_fresh_database(tmp_path) -> None:
    # each process imports first, then all migrate at the same instant (as uvicorn's worker
    # processes and `singlelink worker` do at start-up)
    url = f"sqlite:///{tmp_path / 'fresh.db'}"
    start = time.time() + 8.0
    code = (
        "import sys, time\n"
        "from singlelink.app.db import Database\n"
        "db = Database(sys.argv[1])\n"
        "time.sleep(max(0.0, float(sys.argv[2]) - time.time()))\n"
        "db.migrate()\n"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, url, str(start)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        for _ in range(6)
    ]
    outcomes = [(p.wait(120), p.stderr.read().decode() if p.stderr else "") for p in procs]
    assert [c for c, _ in outcomes] == [0] * 6, [err for _, err in outcomes]
