"""The one place the service calls the estimator (``factors.OnlineSession``): log entries in,
JSON-able summaries, trajectory rows and checkpoints out.

A :class:`SessionEstimator` folds a session's log entries (batches) in log-sequence order into
one :class:`factors.OnlineSession` (the estimation logic, phases and costs are documented
there). Its output after entry S is a pure function of entries 1..S and of the station map
they were folded with (coordinates, sigmas and the fleet's range models, :func:`stations_of`),
so a session's estimate can be rebuilt from its log exactly (:func:`estimate_log` does that
from scratch, with today's map) or, once the session is resolved, from its latest checkpoint
plus the entries after it (:meth:`SessionEstimator.from_checkpoint`), at a cost independent of
the drive's length.

Sessions with a stereo rig run the built-in front end (:mod:`app.vo_adapter`) on their frames;
its tracker state is not checkpointed, so those sessions rebuild from their whole log, and a
frame older than one already tracked re-tracks every frame in time order.

For the fleet's station survey, :func:`session_evidence` solves a quiet session's whole log
once more with world covariances and returns what it measures of the stations it did not take
as known (:mod:`app.station_map`).
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from singlelink.app.station_map import (
    located_models,
    located_sigmas,
    parsed_estimates,
    trusted_map,
)
from singlelink.app.storage import SessionLog
from singlelink.app.vo_adapter import FrameRow, VoStream
from singlelink.factors import (
    KeyframeRow,
    NoiseLevels,
    OnlineConfig,
    OnlineSession,
    RangeInput,
    RangeModel,
    StationObservations,
    TrajectoryRow,
    session_observations,
)
from singlelink.factors.bounds import range_problem
from singlelink.factors.online import MAX_GAP_S, TIME_TOLERANCE_S

CHECKPOINT_FORMAT = 1  # of the service's checkpoint wrapper around OnlineSession's
MAX_LISTED = 20  # quarantined log entries listed in an estimate (all are counted)


@dataclass(frozen=True)
class EstimateOutput:
    """``summary``: status, anchors, transform, current pose (JSON-able); ``rows``: trajectory
    rows whose estimate changed; ``checkpoint``: ``(log seq, state)`` when a new one exists."""

    status: str
    summary: dict[str, Any]
    rows: list[TrajectoryRow] = field(default_factory=list)
    checkpoint: tuple[int, dict[str, Any]] | None = None
    solve_ms: float = 0.0
    reset: bool = False  # the rows replace every stored row (a re-track or rebuild)
    # the noise levels the session's resolving solve calibrated, on the output that resolved
    # it: the vehicle carries them to its next sessions (storage.carry_noise_levels)
    calibrated_levels: NoiseLevels | None = None


@dataclass(frozen=True)
class Entry:
    """One log entry: keyframes ``(t, x, y, phi, cov 3x3 | None)`` in N and ranges
    ``(t, station_id, range m, sigma m | None)``."""

    seq: int
    keyframes: list[KeyframeRow] = field(default_factory=list)
    ranges: list[RangeInput] = field(default_factory=list)
    frames: list[FrameRow] = field(default_factory=list)  # stereo features / image pairs


def entries_of(log: SessionLog) -> list[Entry]:
    """The log's keyframes and ranges grouped into entries by sequence number, in order."""
    by_seq: dict[int, Entry] = {}
    for k in log.keyframes:
        cov = _covariance(k.covariance_json)
        by_seq.setdefault(k.seq, Entry(k.seq)).keyframes.append((k.t, k.x, k.y, k.phi, cov))
    for r in log.ranges:
        by_seq.setdefault(r.seq, Entry(r.seq)).ranges.append(
            (r.t, r.station_id, r.range_m, r.sigma)
        )
    for f in log.frames:
        by_seq.setdefault(f.seq, Entry(f.seq)).frames.append(frame_row(f))
    return [by_seq[s] for s in sorted(by_seq)]


def _covariance(text: str | None) -> Any:
    """A stored keyframe covariance; text that is not JSON (a damaged row) is passed on as is,
    for the estimator to set the keyframe aside with a reason."""
    if not text:
        return None
    try:
        return json.loads(text)
    except ValueError:
        return text


def frame_row(f: Any) -> FrameRow:
    """A stored frame as the front end adapter's row."""
    return (f.t, f.kind, f.features_json, f.left_image, f.right_image)


def stations_of(
    stations: Mapping[str, Any],
    estimates: Mapping[str, Any] | None = None,
    default_sigma: float = 1.0,
) -> tuple[dict[str, tuple[float, float]], dict[str, float], dict[str, RangeModel]]:
    """The station map a session uses: world coordinates (m, W) of the stations it takes as
    known (:func:`app.station_map.trusted_map`: exact surveys, and stations the fleet located,
    from ``estimates``, the ``station_estimates`` records by id); the range sigmas (m) for
    ranges that give none, from station records (``SessionLog.stations``): the configured
    one, else for a station whose radio the fleet calibrated the noise it found
    (:func:`app.station_map.located_sigmas`); and the range models of those stations, their
    radios' offset and scale, and the estimate's position and offset uncertainty added to the
    sigma (:func:`app.station_map.located_models`)."""
    fleet = parsed_estimates(estimates or {})  # each estimate's JSON read once
    xy = trusted_map(stations, fleet)
    sig = {sid: float(s.range_sigma) for sid, s in stations.items() if s.range_sigma}
    return xy, located_sigmas(xy, fleet, sig, default_sigma), located_models(xy, fleet)


def online_config(
    options: Mapping[str, Any],
    default_sigma: float,
    noise_levels: tuple[float, ...] | None = None,
) -> OnlineConfig:
    """The library's configuration from a session's options and the noise levels its vehicle
    carried into it."""
    base = OnlineConfig()
    return OnlineConfig(
        noise_levels=noise_levels,
        estimate_bias=bool(options.get("estimate_bias", base.estimate_bias)),
        estimate_scale=bool(options.get("estimate_scale", base.estimate_scale)),
        robust=bool(options.get("robust", base.robust)),
        calibrate_noise=bool(options.get("calibrate_noise", base.calibrate_noise)),
        solver="batch" if options.get("solver") == "batch" else "incremental",
        lag_s=float(options.get("lag_s") or base.lag_s),
        node_interval_s=float(options.get("node_interval_s", base.node_interval_s)),
        default_sigma=float(default_sigma),
    )


def estimate_log(log: SessionLog, default_sigma: float = 1.0) -> EstimateOutput:
    """Rebuild a session's estimate from its whole log, from scratch. Deterministic."""
    stations, sigmas, models = stations_of(log.stations, log.station_estimates, default_sigma)
    entries = entries_of(log)

    def fresh() -> SessionEstimator:
        return SessionEstimator(log.options, default_sigma, log.rig, log.noise_levels)

    estimator = fold_entries(
        fresh(),
        entries,
        stations,
        sigmas,
        lambda seq: [e for e in entries if e.seq <= seq],
        fresh,
        range_models=models,
    )
    estimator.applied_seq = log.log_seq
    return estimator.output()


def fold_entries(
    estimator: SessionEstimator,
    entries: list[Entry],
    stations_w: Mapping[str, tuple[float, float]],
    station_sigmas: Mapping[str, float],
    entries_upto: Callable[[int], list[Entry]],
    fresh: Callable[[], SessionEstimator],
    *,
    range_models: Mapping[str, RangeModel] | None = None,
) -> SessionEstimator:
    """Fold ``entries`` (in ``seq`` order) into ``estimator`` and return it, or the estimator
    that replaces it: a log entry whose fold raises is quarantined (the session goes on without
    it, and its estimate says so). A failed fold may have changed the estimator's state, so it
    is replaced by ``fresh()`` folded with every entry up to that one except the quarantined;
    the outcome depends only on the log, as every estimate must. ``range_models``: see
    :meth:`SessionEstimator.fold`."""
    pending = deque(entries)
    while pending:
        entry = pending.popleft()
        if entry.seq in estimator.quarantined:
            continue
        try:
            estimator.fold(
                entry, stations_w, station_sigmas, entries_upto, range_models=range_models
            )
        except Exception as exc:  # noqa: BLE001 - any failure of one entry is quarantined
            quarantined = {**estimator.quarantined, entry.seq: f"{type(exc).__name__}: {exc}"}
            estimator = fresh()
            estimator.quarantined = quarantined
            earlier = [e for e in entries_upto(entry.seq) if e.seq not in quarantined]
            pending.extendleft(reversed(earlier))
    return estimator


class SessionEstimator:
    """A session's estimation state, fed one log entry at a time (see the module docstring).

    Args:
        options: the session's options (``estimate_bias``, ``estimate_scale``, ``robust``,
            ``solver``, ``lag_s``).
        default_sigma: range sigma, metres, when neither the range nor its station gives one.
        rig: the session's stereo rig (frames are tracked by the built-in front end), or None.
        noise_levels: the noise levels its vehicle carried into it
            (``OnlineConfig.noise_levels``), or None.
    """

    def __init__(
        self,
        options: Mapping[str, Any],
        default_sigma: float,
        rig: Mapping[str, Any] | None = None,
        noise_levels: tuple[float, ...] | None = None,
    ) -> None:
        self.options = dict(options)
        self.default_sigma = float(default_sigma)
        self.rig = dict(rig) if rig else None
        self.noise_levels = noise_levels
        self._levels_sent = False  # the resolving solve's calibrated levels were output
        self.vo: VoStream | None = None
        self.online: OnlineSession | None = None
        self.applied_seq = 0
        self._checkpoint_seen: dict[str, Any] | None = None
        self._pending_checkpoint: tuple[int, dict[str, Any]] | None = None
        self._reset = True  # the first output replaces whatever rows are stored
        self.quarantined: dict[int, str] = {}  # log entry -> why its fold failed
        self._stations_seen: Mapping[str, tuple[float, float]] | None = None

    @classmethod
    def from_checkpoint(
        cls,
        options: Mapping[str, Any],
        default_sigma: float,
        seq: int,
        state: Mapping[str, Any],
        stations_w: Mapping[str, tuple[float, float]],
        station_sigmas: Mapping[str, float],
        range_models: Mapping[str, RangeModel] | None = None,
    ) -> SessionEstimator:
        """Resume at log entry ``seq`` from a stored checkpoint (sessions without a rig).

        Raises:
            ValueError: a checkpoint this version cannot read.
        """
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"checkpoint format {state.get('format')!r} is not supported")
        estimator = cls(options, default_sigma)
        estimator.online = OnlineSession.from_checkpoint(
            state["session"], stations_w, station_sigmas, range_models
        )
        estimator.applied_seq = int(seq)
        estimator.quarantined = {int(k): str(v) for k, v in state.get("quarantined", {}).items()}
        estimator._checkpoint_seen = estimator.online.checkpoint()
        estimator._reset = False
        estimator._levels_sent = True  # a checkpoint is taken after resolution: sent then
        return estimator

    # ------------------------------------------------------------ folding

    def fold(
        self,
        entry: Entry,
        stations_w: Mapping[str, tuple[float, float]],
        station_sigmas: Mapping[str, float],
        entries_upto: Callable[[int], list[Entry]] | None = None,
        *,
        range_models: Mapping[str, RangeModel] | None = None,
    ) -> None:
        """Apply one log entry (entries must come in increasing ``seq``). ``entries_upto(seq)``
        returns every entry up to that one (needed to re-track when a frame arrives older than
        one already tracked). ``range_models``: the stations the fleet calibrated, whose
        ranges are corrected as they are added (:class:`factors.OnlineSession`)."""
        if entry.seq <= self.applied_seq:
            raise ValueError(f"entry {entry.seq} already applied (at {self.applied_seq})")
        if self.online is None:
            config = online_config(self.options, self.default_sigma, self.noise_levels)
            self.online = OnlineSession(stations_w, config, station_sigmas, range_models)
        elif stations_w is not self._stations_seen:  # the same map for every entry of a pass
            self.online.set_stations(stations_w, station_sigmas, range_models)
        self._stations_seen = stations_w
        keyframes = list(entry.keyframes)
        frames = sorted(entry.frames, key=lambda f: f[0])
        if frames and self.rig is not None:
            if self.vo is not None and frames[0][0] <= self.vo.last_t:
                assert entries_upto is not None, "re-tracking needs the log"
                self._retrack(entries_upto(entry.seq), stations_w, station_sigmas, range_models)
                self.applied_seq = entry.seq
                return
            self.vo = self.vo or VoStream(self.rig)
            keyframes += self.vo.feed(frames)
        self.online.add(keyframes, entry.ranges)
        self.applied_seq = entry.seq
        self._note_checkpoint()

    def _retrack(
        self,
        entries: list[Entry],
        stations_w: Mapping[str, tuple[float, float]],
        station_sigmas: Mapping[str, float],
        range_models: Mapping[str, RangeModel] | None = None,
    ) -> None:
        """Run the front end on every frame in time order and estimate everything anew."""
        self.vo = VoStream(self.rig or {})
        frames = sorted((f for e in entries for f in e.frames), key=lambda f: f[0])
        keyframes = [k for e in entries for k in e.keyframes] + self.vo.feed(frames)
        config = online_config(self.options, self.default_sigma, self.noise_levels)
        self.online = OnlineSession(stations_w, config, station_sigmas, range_models)
        self.online.add(keyframes, [r for e in entries for r in e.ranges])
        self._reset = True

    def _note_checkpoint(self) -> None:
        assert self.online is not None
        state = self.online.checkpoint()
        if state is not None and state is not self._checkpoint_seen and self.rig is None:
            self._checkpoint_seen = state
            wrapped = {
                "format": CHECKPOINT_FORMAT,
                "session": state,
                "quarantined": {str(k): v for k, v in self.quarantined.items()},
            }
            self._pending_checkpoint = (self.applied_seq, wrapped)

    # ------------------------------------------------------------ output

    def output(self) -> EstimateOutput:
        """The estimate after the entries folded so far, and the trajectory rows and checkpoint
        that changed since the last output."""
        if self.online is None:
            why = "no usable log entries yet" if self.quarantined else "no log entries yet"
            summary = self._with_quarantine(_empty_summary(why))
            return EstimateOutput("no_fix", summary, [], None, reset=self._reset)
        summary = self._with_quarantine(self.online.summary())
        summary["front_end"] = (
            None
            if self.vo is None
            else {
                "keyframes": self.vo.emitted - self.vo.lost_keyframes,
                "rejected_frames": self.vo.rejected_frames,
                "keyframes_after_lost_track": self.vo.lost_keyframes,
                "bridged_losses": self.vo.bridged,
                "linked_sessions": self.vo.linked,
            }
        )
        rows = self.online.drain_rows()
        levels = None if self._levels_sent else self.online.calibrated_levels()
        self._levels_sent = self._levels_sent or self.online.resolved is not None
        out = EstimateOutput(
            summary["status"],
            summary,
            rows,
            self._pending_checkpoint,
            reset=self._reset,
            calibrated_levels=levels,
        )
        self._pending_checkpoint, self._reset = None, False
        return out

    def _with_quarantine(self, summary: dict[str, Any]) -> dict[str, Any]:
        summary["quarantined_entries"] = [
            {"log_seq": seq, "reason": why}
            for seq, why in sorted(self.quarantined.items())[:MAX_LISTED]
        ]
        summary["quarantined_count"] = len(self.quarantined)
        return summary


def _empty_summary(message: str) -> dict[str, Any]:
    return {
        "status": "no_fix",
        "message": message,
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


def session_evidence(
    log: SessionLog,
    stations_w: Mapping[str, tuple[float, float]],
    default_sigma: float,
    wanted: Collection[str],
    range_models: Mapping[str, RangeModel] | None = None,
) -> dict[str, StationObservations] | None:
    """What a session's whole log measures of the ``wanted`` stations (those it heard), for
    the fleet's station survey; None when the log, solved with
    ``stations_w`` as known, is not resolved. A wanted station it took as known is measured
    from its poses without that station's ranges (a downdate of the solve).

    The log is screened as the session's estimator screens it (physical bounds, the time span;
    the front end tracks a rig session's frames) and solved once as a whole with the session's
    options and world covariances (:func:`factors.solve_session`), the ranges to the stations
    of ``range_models`` corrected as the sessions correct them; the ranges to each wanted
    station, as measured (the evidence calibrates the station's radio), become its
    :func:`factors.session_observations` (ranges without a sigma take the station's configured
    one, else ``default_sigma``). Deterministic: a function of the log, ``stations_w`` and
    ``range_models``. Exceptions of the estimator propagate.
    """
    config = replace(online_config(log.options, default_sigma, log.noise_levels), solver="batch")
    # a range's sigma is the radio's: the station's configured one, for the solve and for the
    # evidence (not what a located station's own uncertainty adds in the sessions' solves:
    # the evidence about it is taken without it); else ``default_sigma``
    configured = {sid: float(st.range_sigma) for sid, st in log.stations.items() if st.range_sigma}
    online = OnlineSession(stations_w, config, configured, range_models)  # batch: no solve
    entries = entries_of(log)
    keyframes = [k for e in entries for k in e.keyframes]
    frames = sorted((f for e in entries for f in e.frames), key=lambda f: f[0])
    if frames and log.rig is not None:
        keyframes += VoStream(log.rig).feed(frames)
    ranges = [r for e in entries for r in e.ranges]
    online.add(keyframes, ranges)
    result = online.whole_solve(covariances=True)
    if result is None or result.status != "resolved":
        return None
    found = session_observations(
        log.session_id,
        online.times,
        result,
        _measured(ranges, configured, set(wanted)),
        stations=set(wanted),
        default_sigma=config.default_sigma,
        time_tolerance=TIME_TOLERANCE_S,
        max_gap=MAX_GAP_S,
    )
    return {str(sid): obs for sid, obs in found.items()}


def _measured(
    ranges: list[RangeInput], configured: Mapping[str, float], wanted: set[str]
) -> list[tuple[Any, ...]]:
    """The usable ranges to the ``wanted`` stations as measured, with the station's
    configured sigma where a row gives none (the physical bounds screen them as a session
    does: :func:`factors.bounds.range_problem`)."""
    out: list[tuple[Any, ...]] = []
    for r in ranges:
        sid, sigma = str(r[1]), (r[3] if len(r) > 3 else None)
        if sid not in wanted or range_problem(r[0], r[2], sigma) is not None:
            continue
        sigma = sigma or configured.get(sid)
        out.append((float(r[0]), sid, float(r[2])) + ((float(sigma),) if sigma else ()))
    return out


def failed_output(message: str) -> EstimateOutput:
    """The estimate stored when the estimator raised (the session keeps its log)."""
    return EstimateOutput("no_fix", _empty_summary(f"estimator failed: {message}"))
