"""Per-session estimation off the request path.

Workers look for sessions whose log is newer than their stored estimate, take a lease on one
(a row update, so several processes sharing PostgreSQL never solve one session at once), solve
its log with :func:`app.estimation.estimate_log`, store the estimate with the log sequence it
reflects, and release the lease. A POST wakes the in-process workers; otherwise they poll.

Worker processes share the sessions elastically (``singlelink worker``, ``--processes N``, on
one machine or many against one PostgreSQL): each beats, and takes the sessions whose
rendezvous hash picks it among the live workers (:func:`app.storage.home_owner`), so that a
session's estimator state stays in one process's memory while the membership holds; a worker
that joins takes about 1/N of the sessions, one that stops or dies leaves its sessions to the
others (at once, or once silent for ``worker_dead_after_s``), and any session left waiting
longer than ``worker_steal_after_s`` is taken by any. The session lease makes sure that no two
workers ever solve one session at once, also while they disagree about the membership. A fixed
shard (``--shard i/n``) is still possible.

The fleet's station map (:mod:`app.station_map`) is kept by a periodic job of the workers
(:mod:`app.survey_job`, every ``survey_every_s``), never in a request.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import replace
from typing import Any

import numpy as np

from singlelink.app import storage
from singlelink.app.db import Database
from singlelink.app.estimation import (
    Entry,
    EstimateOutput,
    SessionEstimator,
    entries_of,
    estimate_log,
    failed_output,
    fold_entries,
    stations_of,
)
from singlelink.app.metrics import Metrics
from singlelink.app.settings import Settings
from singlelink.app.survey_job import SurveyJob
from singlelink.factors import RangeModel

log = logging.getLogger("singlelink.worker")
StationMap = tuple[dict[str, tuple[float, float]], dict[str, float], dict[str, RangeModel]]
PASS_SESSIONS = 64  # sessions leased per pass
STORE_EVERY_S = 0.2  # store the estimates solved so far at least this often within a pass


def solve_session_once(db: Database, session_id: str, default_sigma: float) -> EstimateOutput:
    """Rebuild a session's estimate from its whole log (no storing)."""
    with db.read() as s:
        session_log = storage.load_log(s, session_id)
    return estimate_log(session_log, default_sigma)


class Worker:
    """A pool of estimation threads over one database."""

    def __init__(
        self,
        db: Database,
        settings: Settings,
        shard: tuple[int, int] | None = None,
        metrics: Metrics | None = None,
        elastic: bool = False,
    ) -> None:
        if shard is not None and not 0 <= shard[0] < shard[1]:
            raise ValueError(f"shard must be (i, n) with 0 <= i < n, got {shard}")
        if elastic and shard is not None:
            raise ValueError("a worker is elastic or has a fixed shard, not both")
        self.db = db
        self.settings = settings
        self.metrics = metrics
        self._estimated_before: dict[str, int] = {}  # session -> estimated_seq when read
        self.shard = shard if shard is not None and shard[1] > 1 else None
        self._wake = threading.Condition()
        self._pending = False
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._prefix = f"{socket.gethostname()[:24]}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.elastic = elastic
        self.solves = 0
        # session id -> its estimator, so that a pass folds only the new log entries
        self._cache: OrderedDict[str, SessionEstimator] = OrderedDict()
        self._cache_lock = threading.Lock()
        self._held: dict[str, str] = {}  # leased session -> the thread's owner id
        # tenant -> (station table version, its map)
        self._station_maps: dict[str, tuple[tuple[Any, ...], StationMap]] = {}
        self.survey = SurveyJob(
            db, settings, self.shard, metrics, self._stop, self._prefix if elastic else None
        )
        self.survey_once = self.survey.once  # one bounded pass of the fleet's station survey

    def owner(self, index: int) -> str:
        return f"{self._prefix}:{index}"

    def start(self, threads: int) -> None:
        self.beat()
        for i in range(threads):
            thread = threading.Thread(
                target=self._loop, args=(self.owner(i),), name=f"singlelink-worker-{i}", daemon=True
            )
            thread.start()
            self._threads.append(thread)
        beater = threading.Thread(target=self._beat_loop, name="singlelink-heartbeat", daemon=True)
        beater.start()
        self._threads.append(beater)
        if self.settings.retention_days is not None:
            keeper = threading.Thread(
                target=self._retention_loop, name="singlelink-retention", daemon=True
            )
            keeper.start()
            self._threads.append(keeper)
        surveyor = threading.Thread(
            target=self.survey.run, name="singlelink-station-survey", daemon=True
        )
        surveyor.start()
        self._threads.append(surveyor)

    def stop(self, timeout: float = 30.0) -> None:
        self._stop.set()
        self.notify()
        for thread in self._threads:
            thread.join(timeout)
        self._threads.clear()
        try:
            with self.db.write(durable=False) as s:
                storage.end_beats(s, self._prefix)
        except Exception:  # the database may be gone at shutdown; the beat then goes stale
            log.warning("could not drop the worker's heartbeat at stop", exc_info=True)

    def beat(self) -> None:
        """Record that this process is alive and renew the leases its threads hold."""
        with self._cache_lock:
            held = sorted(self._held.items())
        with self.db.write(durable=False) as s:
            storage.beat(s, self._prefix, self.shard, time.time(), self.settings.lease_s, held)

    def _beat_loop(self) -> None:
        while not self._stop.wait(self.settings.worker_heartbeat_s):
            try:
                self.beat()
            except Exception:  # keep beating: a missed beat only shortens the leases' margin
                log.exception("worker heartbeat failed")

    def _retention_loop(self) -> None:
        while not self._stop.wait(self.settings.retention_every_s):
            try:
                self.apply_retention()
            except Exception:  # try again at the next round
                log.exception("retention pass failed")

    def apply_retention(self, now: float | None = None, max_sessions: int = 100) -> int:
        """Delete up to ``max_sessions`` sessions whose last batch is older than
        ``retention_days`` (none when unset), each in chunks of ``retention_chunk_rows`` rows
        (one short transaction each, so uploads never wait long for the write lock), under the
        session's lease (no solver works on it meanwhile). Returns the sessions deleted."""
        days = self.settings.retention_days
        if days is None:
            return 0
        now = time.time() if now is None else now
        owner = f"{self._prefix}:retention"
        with self.db.read() as s:
            expired = storage.expired_sessions(s, now - days * 86400.0, time.time(), max_sessions)
        deleted = 0
        for session_id in expired:
            if self._stop.is_set():
                break
            with self.db.write(durable=False) as s:
                if not storage.claim_session(s, session_id, owner, time.time(), 3600.0):
                    continue
            while True:
                with self.db.write(durable=False) as s:
                    if storage.purge_chunk(s, session_id, self.settings.retention_chunk_rows) == 0:
                        break
            self.forget(session_id)
            deleted += 1
        if deleted:
            log.info("retention: deleted %d sessions older than %g days", deleted, days)
        return deleted

    def forget(self, session_id: str) -> None:
        """Drop a deleted session's estimator state."""
        with self._cache_lock:
            self._cache.pop(session_id, None)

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
        """One pass: lease every session that is dirty now and not leased elsewhere, solve them,
        and store the estimates. Leases and estimates are written a group at a time (one
        write transaction each), because on SQLite every write waits for the one lock."""
        now = time.time()
        with self.db.read() as s:
            owners = None
            if self.elastic:
                live = storage.live_owners(s, now, self.settings.worker_dead_after_s)
                owners = sorted({*live, self._prefix})
            candidates = storage.dirty_sessions(
                s,
                owner,
                now,
                limit=PASS_SESSIONS,
                shard=self.shard,
                steal_after_s=self.settings.worker_steal_after_s,
                dead_after_s=self.settings.worker_dead_after_s,
                owners=owners,
            )
        if not candidates:
            return 0
        busy_from = time.perf_counter()
        try:
            return self._pass(owner, now, candidates)
        finally:
            if self.metrics is not None:
                self.metrics.busy.inc(time.perf_counter() - busy_from)

    def _pass(self, owner: str, now: float, candidates: list[str]) -> int:
        with self.db.write(durable=False) as s:  # session rows locked in id order, as uploads
            won = {
                sid
                for sid in sorted(candidates)
                if storage.claim_session(s, sid, owner, now, self.settings.lease_s)
            }
        claimed = [sid for sid in candidates if sid in won]  # solved oldest waiting first
        with self._cache_lock:
            self._held.update((sid, owner) for sid in claimed)
        done: list[tuple[str, EstimateOutput, int]] = []
        maps: dict[str, StationMap] = {}  # tenant -> its station map, checked once per pass
        flushed_at = time.monotonic()
        solved = 0
        try:
            for i, session_id in enumerate(claimed):
                if self._stop.is_set():
                    break
                out, session_log = self._estimate(session_id, maps)
                done.append((session_id, out, session_log.log_seq))
                solved = i + 1
                if time.monotonic() - flushed_at > STORE_EVERY_S and i + 1 < len(claimed):
                    self._store(done, owner)
                    done, flushed_at = [], time.monotonic()
        finally:
            # the last estimates and the leases of sessions not solved (stop, error): one
            # transaction, so one wait for the write lock
            self._store(done, owner, unsolved=claimed[solved:])
        return len(claimed)

    def _store(
        self,
        done: list[tuple[str, EstimateOutput, int]],
        owner: str,
        unsolved: list[str] | None = None,
    ) -> None:
        """Store estimates (summary, changed trajectory rows, new checkpoint) and release their
        leases (and those of ``unsolved`` sessions), in one transaction."""
        if not done and not unsolved:
            return
        # JSON text first: the write lock (every upload waits for it on SQLite) is held only
        # for the statements
        texts = {sid: (out, seq, _texts(out)) for sid, out, seq in done}
        with self.db.write(durable=False) as s:
            stamped = []
            # session rows locked in id order, as uploads lock them (PostgreSQL: no deadlock)
            for session_id in sorted({*texts, *(unsolved or [])}):
                if session_id in texts:
                    out, log_seq, (summary, rows, ckpt) = texts[session_id]
                    if self._store_one(s, session_id, out, log_seq, summary, rows, ckpt):
                        stamped.append(session_id)
                storage.release_session(s, session_id, owner)
            storage.stamp_events(s, stamped)  # last: the event counter's lock until the commit
        with self._cache_lock:
            for session_id in [d[0] for d in done] + list(unsolved or []):
                self._held.pop(session_id, None)
            before = {d[0]: self._estimated_before.pop(d[0], 0) for d in done}
        self.solves += len(done)
        if self.metrics is not None and stamped:
            self._observe_lag(stamped, before, {sid: seq for sid, _, seq in done})

    @staticmethod
    def _store_one(
        s: Any,
        session_id: str,
        out: EstimateOutput,
        log_seq: int,
        summary: str,
        rows: list[dict[str, Any]],
        ckpt: tuple[int, str] | None,
    ) -> bool:
        """One session's estimate, its changed rows, checkpoint and carried noise levels;
        False when a newer estimate is already stored."""
        if not storage.store_estimate(s, session_id, log_seq, out.status, summary, out.solve_ms):
            return False
        storage.store_rows(s, session_id, log_seq, rows, out.reset)
        if ckpt is not None:
            storage.store_checkpoint(s, session_id, *ckpt)
        if out.calibrated_levels is not None:
            storage.carry_noise_levels(s, session_id, out.calibrated_levels)
        return True

    def _observe_lag(
        self, stamped: list[str], before: dict[str, int], upto: dict[str, int]
    ) -> None:
        """Observe, for each batch that a just stored estimate is the first to include, the
        seconds from the batch being stored to now."""
        assert self.metrics is not None
        now = time.time()
        with self.db.read() as s:
            for sid in stamped:
                for received_at in storage.batches_received(s, sid, before[sid], upto[sid]):
                    self.metrics.lag.observe(max(0.0, now - received_at))

    def drain(self, max_passes: int = 100) -> int:
        """Solve in the calling thread until no session is dirty (tests, CLI). Returns solves."""
        total = 0
        for _ in range(max_passes):
            done = self.run_once(self.owner(-1))
            total += done
            if done == 0:
                break
        return total

    def _estimate(
        self, session_id: str, maps: dict[str, StationMap]
    ) -> tuple[EstimateOutput, storage.SessionLog]:
        """Fold the session's new log entries into its cached estimator, else into one resumed
        from the stored checkpoint, else into a fresh one (the whole log). ``maps``: the pass's
        station maps by tenant (filled here on a tenant's first session)."""
        with self._cache_lock:
            estimator = self._cache.pop(session_id, None)
        with self.db.read() as s:
            head = storage.log_head(s, session_id)
            if head.tenant not in maps:
                maps[head.tenant] = self._stations(s, head.tenant)
            stations, sigmas, models = maps[head.tenant]
            if estimator is not None and estimator.applied_seq > head.estimated_seq:
                estimator = None  # the stored estimate was reset (rebuild) or not stored
            checkpoint = None
            if estimator is None and head.estimated_seq > 0:
                checkpoint = storage.get_checkpoint(s, session_id)
            after = estimator.applied_seq if estimator is not None else 0
            if checkpoint is not None and checkpoint[0] <= head.estimated_seq:
                after = checkpoint[0]
            else:
                checkpoint = None
            session_log = storage.load_log(s, session_id, after_seq=after, with_stations=False)
        with self._cache_lock:
            self._estimated_before[session_id] = head.estimated_seq
        started, wall = time.perf_counter(), time.time()
        if checkpoint is not None:
            estimator = self._resume(session_log, checkpoint, maps[head.tenant])
            if estimator is None:  # unusable checkpoint: the whole log
                with self.db.read() as s:
                    session_log = storage.load_log(s, session_id, with_stations=False)
        try:

            def entries_upto(seq: int) -> list[Entry]:
                with self.db.read() as s:
                    upto = storage.load_log(s, session_id, upto_seq=seq, with_stations=False)
                    return entries_of(upto)

            def fresh() -> SessionEstimator:
                return SessionEstimator(
                    session_log.options,
                    self.settings.default_range_sigma,
                    session_log.rig,
                    session_log.noise_levels,
                )

            entries = entries_of(session_log)
            estimator = fold_entries(
                estimator or fresh(),
                entries,
                stations,
                sigmas,
                entries_upto,
                fresh,
                range_models=models,
            )
            estimator.applied_seq = session_log.log_seq
            out = estimator.output()
        except Exception as exc:  # a failing solve must not retry forever on the same log
            log.exception("estimate of session %s failed", session_id)
            out, estimator = failed_output(str(exc)), None
        out = replace(out, solve_ms=1000.0 * (time.perf_counter() - started))
        log.debug("solved %s by %s from %.6f to %.6f", session_id, self._prefix, wall, time.time())
        if estimator is not None:
            with self._cache_lock:
                self._cache[session_id] = estimator
                while len(self._cache) > self.settings.estimator_cache:
                    self._cache.popitem(last=False)
        return out, session_log

    def _stations(self, s: Any, tenant: str) -> StationMap:
        """The tenant's station coordinates and sigmas (:func:`stations_of`: the exact
        surveys and the stations the fleet located), read again only when the station table
        or the fleet's estimates changed: the same objects pass after pass, so an estimator
        does not re-copy the map (O(stations)) for every session. The check itself aggregates
        the tenant's station and estimate rows (O(stations) in SQL): a pass makes it once per
        tenant."""
        version = storage.station_version(s, tenant)
        with self._cache_lock:
            cached = self._station_maps.get(tenant)
        if cached is not None and cached[0] == version:
            return cached[1]
        maps = stations_of(
            storage.tenant_stations(s, tenant),
            storage.tenant_station_estimates(s, tenant),
            self.settings.default_range_sigma,
        )
        if cached is not None and cached[1] == maps:
            maps = cached[1]  # a new estimate that changes no coordinates: the same objects
        with self._cache_lock:
            self._station_maps[tenant] = (version, maps)
        return maps

    def _resume(
        self,
        session_log: storage.SessionLog,
        checkpoint: tuple[int, str],
        station_map: StationMap,
    ) -> SessionEstimator | None:
        """An estimator from the stored checkpoint, or None (logged) when it cannot be read (a
        checkpoint of another version, or damaged): then the session is refolded from its log."""
        try:
            return SessionEstimator.from_checkpoint(
                session_log.options,
                self.settings.default_range_sigma,
                checkpoint[0],
                json.loads(checkpoint[1]),
                *station_map,
            )
        except Exception:
            log.warning(
                "checkpoint of session %s (log entry %d) not usable; re-estimating from the log",
                session_log.session_id,
                checkpoint[0],
                exc_info=True,
            )
            return None


def _texts(out: EstimateOutput) -> tuple[str, list[dict[str, Any]], tuple[int, str] | None]:
    """The summary's JSON, the rows as table rows and the checkpoint's JSON."""
    rows = [
        {
            "t": t,
            "x": None if w is None else float(w[0]),
            "y": None if w is None else float(w[1]),
            "phi": None if w is None else float(w[2]),
            "nav_x": float(n[0]),
            "nav_y": float(n[1]),
            "nav_phi": float(n[2]),
            "covariance_json": None if c is None else json.dumps(np.asarray(c).tolist()),
        }
        for t, w, n, c in out.rows
    ]
    ckpt = None
    if out.checkpoint is not None:
        ckpt = (out.checkpoint[0], json.dumps(out.checkpoint[1]))
    return json.dumps(out.summary), rows, ckpt
