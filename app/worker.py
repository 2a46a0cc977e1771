"""Per-session estimation off the request path.

Workers look for sessions whose log is newer than their stored estimate, take a lease on one
(a row update, so several processes sharing PostgreSQL never solve one session at once), solve
its log with :func:`app.estimation.estimate_log`, store the estimate with the log sequence it
reflects, and release the lease. A POST wakes the in-process workers; otherwise they poll.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import uuid

from app import storage
from app.db import Database
from app.estimation import EstimateOutput, estimate_log
from app.settings import Settings

log = logging.getLogger("singlelink.worker")


def solve_session_once(db: Database, session_id: str, default_sigma: float) -> EstimateOutput:
    """Solve a session's current log (no storing); what a rebuild computes."""
    with db.read() as s:
        session_log = storage.load_log(s, session_id)
    return estimate_log(session_log, default_sigma)


class Worker:
    """A pool of estimation threads over one database."""

    def __init__(self, db: Database, settings: Settings) -> None:
        self.db = db
        self.settings = settings
        self._wake = threading.Condition()
        self._pending = False
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._prefix = f"{socket.gethostname()[:24]}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.solves = 0

    def owner(self, index: int) -> str:
        return f"{self._prefix}:{index}"

    def start(self, threads: int) -> None:
        for i in range(threads):
            thread = threading.Thread(
                target=self._loop, args=(self.owner(i),), name=f"singlelink-worker-{i}", daemon=True
            )
            thread.start()
            self._threads.append(thread)

    def stop(self, timeout: float = 30.0) -> None:
        self._stop.set()
        self.notify()
        for thread in self._threads:
            thread.join(timeout)
        self._threads.clear()

    def notify(self) -> None:
        """New data arrived: wake a waiting worker."""
        with self._wake:
            self._pending = True
            self._wake.notify_all()

    def _loop(self, owner: str) -> None:
        while not self._stop.is_set():
            try:
                done = self.run_once(owner)
            except Exception:  # the database may be briefly unavailable; keep the worker alive
                log.exception("worker pass failed")
                done = 0
            if done == 0:
                with self._wake:
                    if not self._pending:
                        self._wake.wait(self.settings.worker_poll_s)
                    self._pending = False

    def run_once(self, owner: str) -> int:
        """One pass: solve every session that is dirty now and not leased elsewhere."""
        with self.db.read() as s:
            candidates = storage.dirty_sessions(s, owner, time.time(), limit=16)
        done = 0
        for session_id in candidates:
            if self._stop.is_set():
                break
            if self.solve(session_id, owner):
                done += 1
        return done

    def drain(self, max_passes: int = 100) -> int:
        """Solve in the calling thread until no session is dirty (tests, CLI). Returns solves."""
        total = 0
        for _ in range(max_passes):
            done = self.run_once(self.owner(-1))
            total += done
            if done == 0:
                break
        return total

    def solve(self, session_id: str, owner: str) -> bool:
        """Lease, solve and store one session. False when another worker holds it."""
        now = time.time()
        with self.db.write() as s:
            if not storage.claim_session(s, session_id, owner, now, self.settings.lease_s):
                return False
        try:
            with self.db.read() as s:
                session_log = storage.load_log(s, session_id)
            started = time.perf_counter()
            try:
                out = estimate_log(session_log, self.settings.default_range_sigma)
            except Exception as exc:  # a failing solve must not retry forever on the same log
                log.exception("estimate of session %s failed", session_id)
                out = _failed(str(exc))
            solve_ms = 1000.0 * (time.perf_counter() - started)
            with self.db.write() as s:
                storage.store_estimate(
                    s,
                    session_id,
                    session_log.log_seq,
                    out.status,
                    out.summary,
                    out.trajectory,
                    solve_ms,
                )
                storage.release_session(s, session_id, owner)
            self.solves += 1
            return True
        except Exception:
            with self.db.write() as s:
                storage.release_session(s, session_id, owner)
            raise


def _failed(message: str) -> EstimateOutput:
    summary = {
        "status": "no_fix",
        "message": f"estimator failed: {message}",
        "anchors": [],
        "transform": {
            "status": "no_fix",
            "rotation": None,
            "translation": None,
            "covariance": None,
            "stations": [],
        },
        "current": {"t": None, "pose": None, "covariance": None, "pose_n": None, "ambiguity": None},
    }
    return EstimateOutput("no_fix", summary, {"times": [], "world": None, "nav": []})
