"""The fleet's station survey, a periodic job of the workers, never in a request.

A resolved session quiet for ``survey_quiet_s`` is solved once more as a whole, with world
covariances, and its ranges to every station it heard become ``station_evidence``
(:func:`app.estimation.session_evidence`); each station whose evidence or survey changed is
then estimated from the evidence of its newest ``MAX_EVIDENCE_SESSIONS`` sessions
(``station_estimates``: position and radio, or for an exact survey its radio,
:func:`factors.survey_station`). Sessions take the stations it locates as known, and correct
the ranges of every station whose radio it calibrated, from their next pass (the station map's
version changes: :mod:`app.station_map`). Sharded workers take their shard's sessions and
stations, and those of shards without a live worker.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, replace
from typing import Any

from singlelink.app import models as m
from singlelink.app import storage
from singlelink.app.db import Database
from singlelink.app.errors import ProblemError
from singlelink.app.estimation import session_evidence, stations_of
from singlelink.app.metrics import Metrics
from singlelink.app.settings import Settings
from singlelink.app.station_map import (
    MAX_EVIDENCE_SESSIONS,
    estimate_json,
    evidence_from_json,
    evidence_json,
    survey_of,
)
from singlelink.factors import StationEstimate, StationObservations, survey_station

log = logging.getLogger("singlelink.worker")
SURVEY_SESSIONS = 8  # sessions surveyed per survey pass at most (one whole-log solve each)
SURVEY_STATIONS = 100  # stations estimated per survey pass at most


@dataclass(frozen=True)
class SurveyPass:
    """What one :meth:`SurveyJob.once` did: sessions whose evidence it took (``sessions``;
    ``with_evidence`` of them measured some station) and stations it estimated (``stations``:
    new versions stored)."""

    sessions: int = 0
    with_evidence: int = 0
    stations: int = 0


class SurveyJob:
    """The survey job of one worker process (module docstring).

    Args:
        db, settings: the service's.
        shard: ``(i, n)``: this process's shard of ``n``, or None (unsharded).
        metrics: busy time is counted there.
        stop: set when the worker stops.
        elastic: this process's owner prefix when it shares the keys with the live workers
            (:func:`app.storage.home_owner`), else None.
    """

    def __init__(
        self,
        db: Database,
        settings: Settings,
        shard: tuple[int, int] | None,
        metrics: Metrics | None,
        stop: threading.Event,
        elastic: str | None = None,
    ) -> None:
        self.db, self.settings, self.shard, self.metrics = db, settings, shard, metrics
        self.elastic = elastic
        self._stop = stop

    def run(self) -> None:
        """Survey every ``survey_every_s`` until stopped, in chunks until caught up, resting
        between chunks so that the survey takes at most ``survey_max_share`` of the time (its
        whole-log solves share the process with the estimates: a fleet whose sessions end
        faster than the survey solves them must not starve the estimates; the station
        estimates need only their newest sessions' evidence)."""
        rest = 1.0 / self.settings.survey_max_share - 1.0
        while not self._stop.wait(self.settings.survey_every_s):
            try:
                while not self._stop.is_set():
                    started = time.perf_counter()
                    done = self.once()
                    if done.sessions < SURVEY_SESSIONS and done.stations < SURVEY_STATIONS:
                        break  # caught up; else the next chunk after a rest
                    if self._stop.wait(rest * (time.perf_counter() - started)):
                        break
            except Exception:  # try again at the next round
                log.exception("station survey pass failed")

    def once(
        self,
        now: float | None = None,
        quiet_s: float | None = None,
        max_sessions: int = SURVEY_SESSIONS,
        max_stations: int = SURVEY_STATIONS,
    ) -> SurveyPass:
        """One bounded pass of the fleet's station survey (module docstring): take the
        evidence of up to ``max_sessions`` sessions quiet for ``quiet_s`` (default
        ``survey_quiet_s``) whose log has entries their evidence does not reflect, then
        estimate up to ``max_stations`` stations whose evidence or survey changed, longest
        waiting first. Sharded workers take their shard's sessions and stations (and those of
        shards without a live worker). A second call with nothing new stores nothing."""
        now = time.time() if now is None else now
        quiet = self.settings.survey_quiet_s if quiet_s is None else quiet_s
        busy_from = time.perf_counter()
        try:
            sessions, with_evidence = self._survey_sessions(now - quiet, max_sessions)
            stations = self._estimate_stations(max_stations)
        finally:
            if self.metrics is not None:
                self.metrics.busy.inc(time.perf_counter() - busy_from)
        if sessions or stations:
            log.info(
                "station survey: %d sessions surveyed (%d with evidence), %d stations estimated",
                sessions,
                with_evidence,
                stations,
            )
        return SurveyPass(sessions, with_evidence, stations)

    def _mine(self, key: str, live: set[int] | list[str] | None) -> bool:
        """Whether this worker takes ``key``: always when unsharded, its shard's keys and
        those of shards without a live worker, or (elastic) the keys it is home to."""
        if live is None:
            return True
        if isinstance(live, list):
            return storage.home_owner(key, live) == self.elastic
        assert self.shard is not None
        home = storage.shard_of(key, self.shard[1])
        return home == self.shard[0] or home not in live

    def _live_shards(self) -> set[int] | list[str] | None:
        """The live shards (fixed shards), the live workers (elastic), or None."""
        if self.elastic is not None:
            with self.db.read() as s:
                owners = storage.live_owners(s, time.time(), self.settings.worker_dead_after_s)
            return sorted({*owners, self.elastic})
        if self.shard is None:
            return None
        with self.db.read() as s:
            live = storage.live_shards(
                s, self.shard[1], time.time(), self.settings.worker_dead_after_s
            )
        return live | {self.shard[0]}

    def _fetch(self, limit: int, live: set[int] | list[str] | None) -> int:
        """Candidates to read for ``limit`` of this worker's."""
        if isinstance(live, list):
            return limit * len(live) * 2
        return limit if self.shard is None else limit * self.shard[1] * 2

    def _survey_sessions(self, before: float, limit: int) -> tuple[int, int]:
        """Take the evidence of up to ``limit`` quiet sessions whose stored estimate is
        resolved (an unresolved one's log is marked as taken, its evidence kept: it measures
        nothing until new data); returns (sessions, those with evidence)."""
        live = self._live_shards()
        fetch = self._fetch(limit, live)
        with self.db.read() as s:
            candidates = storage.unsurveyed_sessions(s, before, fetch)
        done = with_evidence = 0
        for c in candidates:
            if done >= limit or self._stop.is_set():
                break
            if not self._mine(c.session_id, live):
                continue
            if c.status != "resolved":
                if c.estimate_seq is None or c.estimate_seq < c.log_seq:
                    continue  # not estimated up to its log yet: the next pass
                with self.db.write(durable=False) as s:  # nothing to take until new data
                    storage.store_evidence(s, c.session_id, c.log_seq, None)
                done += 1
                continue
            taken = self._session_evidence(c.session_id)
            if taken is None:
                continue  # deleted meanwhile
            log_seq, texts = taken
            with self.db.write(durable=False) as s:
                storage.store_evidence(s, c.session_id, log_seq, texts)
            done += 1
            with_evidence += bool(texts)
        return done, with_evidence

    def _session_evidence(self, session_id: str) -> tuple[int, dict[str, str] | None] | None:
        """``(log seq, station id -> evidence JSON)`` of a session's whole log (empty: it
        heard no station; None in place of the dict: the solve failed, the stored evidence is
        kept); None when the session is gone.

        The session is solved with the stations sessions take as known now; it measures every
        station it heard (an exact survey's radio, the others' position and radio), one it
        took as known from its poses without that station's ranges
        (:func:`factors.session_observations`), so that no evidence rests on the station it
        measures."""
        try:
            with self.db.read() as s:
                session_log = storage.load_log(s, session_id)
        except ProblemError:
            return None  # deleted meanwhile
        known, _, models = stations_of(
            session_log.stations, session_log.station_estimates, self.settings.default_range_sigma
        )
        heard = {r.station_id for r in session_log.ranges}
        wanted = heard & set(session_log.stations)
        if not wanted:
            return session_log.log_seq, {}
        try:
            found = session_evidence(
                session_log, known, self.settings.default_range_sigma, wanted, models
            )
        except Exception:  # the same log would fail again: keep what is stored
            log.exception("station evidence of session %s failed", session_id)
            return session_log.log_seq, None
        return session_log.log_seq, {sid: evidence_json(o) for sid, o in (found or {}).items()}

    def _estimate_stations(self, limit: int) -> int:
        """Estimate up to ``limit`` stations whose evidence or survey changed; returns how
        many new estimates were stored."""
        live = self._live_shards()
        fetch = self._fetch(limit, live)
        with self.db.read() as s:
            dirty = storage.dirty_stations(s, fetch)
        stored = done = 0
        for tenant, station_id, since in dirty:
            if done >= limit or self._stop.is_set():
                break
            if not self._mine(f"{tenant}/{station_id}", live):
                continue
            done += 1
            with self.db.read() as s:
                station = s.get(m.Station, (tenant, station_id))
                texts = storage.station_evidence(s, tenant, station_id, MAX_EVIDENCE_SESSIONS)
            if station is None:  # deleted while its evidence was being stored
                with self.db.write(durable=False) as s:
                    storage.drop_station_survey(s, tenant, station_id)
                continue
            est = _survey(station_id, _observations(station_id, texts), station)
            text = estimate_json(est)
            with self.db.write(durable=False) as s:
                if storage.store_station_estimate(s, tenant, station_id, text, since):
                    stored += 1
        return stored


def _observations(station_id: str, texts: list[str]) -> list[StationObservations]:
    """The stored evidence of one station; a damaged row is left out (logged)."""
    out = []
    for text in texts:
        try:
            out.append(evidence_from_json(text))
        except (ValueError, TypeError, KeyError):
            log.warning("unreadable evidence about station %s left out", station_id, exc_info=True)
    return out


def _survey(station_id: str, obs: list[StationObservations], station: Any) -> StationEstimate:
    """:func:`factors.survey_station` of one station, named; a failure is an estimate that
    says so (not ``ok``: sessions do not use it)."""
    try:
        est = survey_station(obs, survey_of(station))
    except Exception as exc:  # the same evidence would fail again: store why
        log.exception("survey of station %s failed", station_id)
        why = f"survey failed: {type(exc).__name__}: {exc}"
        est = StationEstimate.unlocated(station_id, len(obs), message=why)
    return replace(est, station_id=station_id)
