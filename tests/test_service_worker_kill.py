"""A worker process killed with SIGKILL: the other shard's worker takes its sessions over
(real `singlelink worker --shard` processes on one SQLite file)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from singlelink.app import storage
from singlelink.app.db import Database

ROW = [{"t": 1.0, "x": 0.0, "y": 0.0, "phi": 0.0, "covariance_json": None}]


def _worker(shard: str, env: dict[str, str]) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "singlelink.app.cli", "worker", "--shard", shard]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _wait(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.1)
    return predicate()


def _live(db: Database) -> set[int]:
    with db.read() as s:  # a new transaction per look: a read sees one snapshot
        return storage.live_shards(s, 2, time.time(), 3.0)


def _estimated(db: Database, ids: list[str]) -> bool:
    with db.read() as s:
        return all(storage.log_head(s, sid).estimated_seq >= 1 for sid in ids)


def test_killed_worker_shard_is_taken_over(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'k.db'}"
    db = Database(url)
    db.migrate()
    env = {**os.environ, "SINGLELINK_DATABASE_URL": url, "SINGLELINK_WORKER_POLL_S": "0.1"}
    env["SINGLELINK_WORKER_STEAL_AFTER_S"] = "3600"  # only a dead shard is taken over
    workers = [_worker("0/2", env), _worker("1/2", env)]
    try:
        assert _wait(lambda: _live(db) == {0, 1}, 60.0)  # both processes announce themselves
        workers[1].send_signal(signal.SIGKILL)
        workers[1].wait(10)
        with db.write() as s:
            ids = [
                storage.create_session(s, "t", "car", f"k{i}", None, None, None, {})[0].session_id
                for i in range(8)
            ]
        orphans = [sid for sid in ids if storage.shard_of(sid, 2) == 1]
        assert orphans  # sessions only the killed shard would have taken
        for sid in ids:
            db.write_grouped(
                lambda s, sid=sid: storage.append_batch(s, sid, "poses", "a", "d", ROW)
            )
        # the timeout only bounds a failing run: the takeover time is measured in bench/
        assert _wait(lambda: _estimated(db, ids), 60.0), workers[0].stderr
        assert workers[0].poll() is None
    finally:
        for w in workers:
            if w.poll() is None:
                w.terminate()
                w.wait(30)
        db.dispose()
