"""Elastic workers on a real PostgreSQL: three `singlelink worker` processes share a fleet's
sessions; one joins and one leaves while the fleet uploads. Every acknowledged batch is
estimated, the joining worker takes sessions over, the leaving one's are taken by the others,
and no session is ever solved by two workers at once (each solve's interval, as the workers log
it, checked against every other worker's)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import httpx
import pytest

from singlelink.app.server import BackgroundServer
from singlelink.app.settings import DEFAULT_DEV_KEY, Settings

KEY = {"Authorization": f"Bearer {DEFAULT_DEV_KEY}"}
SESSIONS = 12
SOLVED = re.compile(r"solved (\S+) by (\S+) from ([0-9.]+) to ([0-9.]+)")


def _worker(env: dict[str, str], log: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "singlelink.app.cli", "worker", "--log-level", "debug"]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=log.open("w"))


def _upload(client: httpx.Client, sids: list[str], k: int) -> list[int]:
    """One fleet upload: keyframe ``k`` of every session (10 Hz); the acknowledged log seqs."""
    items = [
        {
            "session_id": sid,
            "batch_id": f"kf-{k}",
            "kind": "poses",
            "keyframes": {"t": [0.1 * k], "x": [0.2 * k], "y": [0.0], "phi": [0.0]},
        }
        for sid in sids
    ]
    r = client.post("/v1/fleet/batches", json={"items": items})
    assert r.status_code == 200, r.text
    assert r.json()["stored"] == len(sids)
    return [x["ack"]["log_seq"] for x in r.json()["results"]]


def _caught_up(client: httpx.Client, sids: list[str]) -> bool:
    heads = [client.get(f"/v1/sessions/{sid}").json() for sid in sids]
    return all(h["estimated_seq"] == h["log_seq"] for h in heads)


def _solves(logs: list[Path]) -> list[tuple[str, str, float, float]]:
    out = []
    for log in logs:
        for line in log.read_text().splitlines():
            m = SOLVED.search(line)
            if m:
                out.append((m[1], m[2], float(m[3]), float(m[4])))
    return out


def test_workers_join_and_leave_under_load(postgres_url, tmp_path) -> None:
    env = {**os.environ, "SINGLELINK_DATABASE_URL": postgres_url}
    env |= {"SINGLELINK_WORKER_POLL_S": "0.1", "SINGLELINK_WORKER_STEAL_AFTER_S": "3600"}
    settings = Settings(database_url=postgres_url, worker_threads=0)
    logs = [tmp_path / f"worker-{i}.log" for i in range(3)]
    with BackgroundServer(settings) as server, httpx.Client(base_url=server.url, headers=KEY) as c:
        sids = []
        for i in range(SESSIONS):
            r = c.post(f"/v1/vehicles/car-{i}/sessions", json={"session_id": f"s{i}"})
            sids.append(r.json()["session_id"])
        workers = [_worker(env, logs[0]), _worker(env, logs[1])]
        try:
            acked: dict[str, int] = {}
            changes: dict[str, float] = {}
            for k in range(60):  # 6 s of drive at 10 Hz, uploaded as it comes
                if k == 20:
                    workers.append(_worker(env, logs[2]))
                    changes["joined"] = time.time()
                if k == 40:
                    workers[0].send_signal(signal.SIGTERM)  # leaves: drops its heartbeat
                    changes["left"] = time.time()
                acked.update(zip(sids, _upload(c, sids, k), strict=True))
                time.sleep(0.1)
            workers[0].wait(30)
            deadline = time.monotonic() + 60.0  # bounds a failing run; speed is benched
            while not _caught_up(c, sids) and time.monotonic() < deadline:
                time.sleep(0.2)
            heads = {sid: c.get(f"/v1/sessions/{sid}").json() for sid in sids}
        finally:
            for w in workers:
                if w.poll() is None:
                    w.terminate()
                    w.wait(30)
    # nothing acknowledged is lost, and every batch is estimated
    assert all(heads[sid]["log_seq"] == acked[sid] == 60 for sid in sids)
    assert all(h["estimated_seq"] == h["log_seq"] for h in heads.values())
    solves = _solves(logs)
    owners = {w: {o for _, o, _, _ in solves if _log_of(o, solves, logs) == w} for w in range(3)}
    assert all(owners[w] for w in range(3)), "each worker solved sessions, the joining one too"
    left_owner = next(iter(owners[0]))
    after_leave = [s for s in solves if s[2] > changes["left"] + 1.0]
    assert after_leave and all(s[1] != left_owner for s in after_leave)
    # no session is ever solved by two workers at once
    by_session: dict[str, list[tuple[float, float, str]]] = defaultdict(list)
    for sid, owner, start, end in solves:
        by_session[sid].append((start, end, owner))
    for sid, spans in by_session.items():
        busy_until, busy_by = float("-inf"), ""
        for start, end, owner in sorted(spans):
            assert start >= busy_until or owner == busy_by, f"{sid}: {busy_by} and {owner} at once"
            if end > busy_until:
                busy_until, busy_by = end, owner


def _log_of(owner: str, solves: list, logs: list[Path]) -> int:
    """Which worker's log names ``owner``."""
    for i, log in enumerate(logs):
        if f"by {owner} " in log.read_text():
            return i
    pytest.fail(f"no log names {owner}")
