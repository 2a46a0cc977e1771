"""The one place the service calls the estimator (``factors``): log entries in, JSON out.

A :class:`SessionEstimator` folds a session's log entries (batches) in log-sequence order. Its
output after entry S is a pure function of entries 1..S, so a session's estimate can be rebuilt
from its log exactly (:func:`estimate_log` does that from scratch).

Two solvers (session option ``solver``):

- ``incremental`` (default): until the N->W transform is resolved, ``factors.solve_session``
  re-solves the whole log, but only at entries after which a station not yet located has twice
  as many ranges (and 8 more) as at the last solve, or all ranges have doubled (between
  solves, the current pose follows the VO and the ambiguity circle is updated). Once resolved,
  the session goes to ``factors.IncrementalFusion`` (iSAM2, Eq. 17): each entry adds its
  keyframes (initialised by chaining the VO motions from the current estimate) and ranges; the
  anchors and the transform stay those of the resolving solve. A keyframe older than the
  newest one folded (out of time order) or a range to a station the smoother does not know
  triggers a full re-solve. Per-keyframe trajectory covariances are not computed on this path
  (the current pose's is).
- ``batch``: every estimate is ``solve_session`` on the whole log (exact, O(log) per solve).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from app.storage import SessionLog
from app.vo_adapter import FrameRow, VoStream
from factors import IncrementalFusion, SessionResult, associate_ranges, solve_session
from factors.fusion import compose_motions, odometry_sigmas, relative_motions, tangent_to_world
from factors.session import AnchorCache, range_sigmas

TIME_TOLERANCE_S = 0.02  # a range this close to a keyframe is attached to it (solve_session's)
MAX_GAP_S = 2.0  # ranges inside a longer keyframe gap are not used (solve_session's)
VO_FRACTION = 0.01  # VO sigma as a fraction of the motion when the client gives no covariance
RESOLVE_GROWTH = 2.0  # unresolved: re-solve when the range count doubles
STATION_RETRY_GROWTH = 2.0  # ... or an unlocated station's ranges double
MIN_NEW_RANGES = 8  # ... and grow by at least this many (an anchor needs motion)
# iSAM2: relinearise a variable when its update exceeds 0.1 (GTSAM's default), check at every
# update, no extra iterations: 6x faster than 0.01/3 extra on Plaza1, ATE within 1 mm of batch
ISAM_RELINEARIZE_THRESHOLD = 0.1


@dataclass(frozen=True)
class EstimateOutput:
    """``summary``: status, anchors, transform and the current pose; ``trajectory``: per-keyframe
    times, world poses and covariances (or null) and nav-frame poses. Both JSON-able."""

    status: str
    summary: dict[str, Any]
    trajectory: dict[str, Any]
    solve_ms: float = 0.0


@dataclass(frozen=True)
class Entry:
    """One log entry: keyframes ``(t, x, y, phi, cov 3x3 | None)`` in N and ranges
    ``(t, station_id, range m, sigma m | None)``."""

    seq: int
    keyframes: list[tuple[float, float, float, float, Any]] = field(default_factory=list)
    ranges: list[tuple[float, str, float, float | None]] = field(default_factory=list)
    frames: list[FrameRow] = field(default_factory=list)  # stereo features / image pairs


def clean(value: Any) -> Any:
    """JSON-safe copy: arrays to lists, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean(v) for v in value]
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "biu" or (value.dtype.kind == "f" and np.isfinite(value).all()):
            return value.tolist()  # already JSON-safe: skip the per-element walk (big arrays)
        return clean(value.tolist())
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def entries_of(log: SessionLog) -> list[Entry]:
    """The log's keyframes and ranges grouped into entries by sequence number, in order."""
    by_seq: dict[int, Entry] = {}
    for k in log.keyframes:
        cov = json.loads(k.covariance_json) if k.covariance_json else None
        by_seq.setdefault(k.seq, Entry(k.seq)).keyframes.append((k.t, k.x, k.y, k.phi, cov))
    for r in log.ranges:
        by_seq.setdefault(r.seq, Entry(r.seq)).ranges.append(
            (r.t, r.station_id, r.range_m, r.sigma)
        )
    for f in log.frames:
        by_seq.setdefault(f.seq, Entry(f.seq)).frames.append(frame_row(f))
    return [by_seq[s] for s in sorted(by_seq)]


def frame_row(f: Any) -> FrameRow:
    """A stored frame as the front end adapter's row."""
    return (f.t, f.kind, f.features_json, f.left_image, f.right_image)


def stations_of(log: SessionLog) -> tuple[dict[str, tuple[float, float]], dict[str, float]]:
    """Station world coordinates (m, W) and configured range sigmas (m) of the log's tenant."""
    xy = {sid: (float(s.x), float(s.y)) for sid, s in sorted(log.stations.items())}
    sig = {sid: float(s.range_sigma) for sid, s in log.stations.items() if s.range_sigma}
    return xy, sig


def estimate_log(log: SessionLog, default_sigma: float = 1.0) -> EstimateOutput:
    """Rebuild a session's estimate from its log, from scratch. Deterministic."""
    estimator = SessionEstimator(log.options, default_sigma, log.rig)
    stations, sigmas = stations_of(log)

    def frames_upto(seq: int) -> list[FrameRow]:
        return [frame_row(f) for f in log.frames if f.seq <= seq]

    for entry in entries_of(log):
        estimator.fold(entry, stations, sigmas, frames_upto)
    estimator.applied_seq = log.log_seq
    return estimator.output()


class SessionEstimator:
    """A session's estimation state, fed one log entry at a time (see the module docstring).

    Args:
        options: the session's options (``estimate_bias``, ``estimate_scale``, ``robust``,
            ``solver``).
        default_sigma: range sigma, metres, when neither the range nor its station gives one.
    """

    def __init__(
        self,
        options: Mapping[str, Any],
        default_sigma: float,
        rig: Mapping[str, Any] | None = None,
    ) -> None:
        self.rig = dict(rig) if rig else None
        self.vo: VoStream | None = None
        self.client_keyframes: list[tuple[Any, ...]] = []  # pose keyframes as received
        self.estimate_bias = bool(options.get("estimate_bias", True))
        self.estimate_scale = bool(options.get("estimate_scale", False))
        self.robust = bool(options.get("robust", True))
        self.incremental = options.get("solver", "incremental") == "incremental"
        self.default_sigma = float(default_sigma)
        self.applied_seq = 0
        self.times = np.empty(0)
        self.poses = np.empty((0, 3))
        self.covs = np.empty((0, 3))  # per keyframe: the client's motion sigmas, or NaN
        self._default_sigmas = np.empty((0, 3))  # 1 % sigmas of the motions, cached
        self.rows: list[tuple[Any, ...]] = []  # (t, sid, r[, sigma]) sorted by (t, sid)
        self.stations: dict[str, tuple[float, float]] = {}
        self.result: SessionResult | None = None  # the latest solve_session result
        self.solved_at_ranges = 0
        self.needs_solve = False
        self.fusion: IncrementalFusion | None = None
        self.fused_keyframes = 0
        self.pending: list[tuple[Any, ...]] = []  # ranges newer than the newest keyframe
        self.resolved_seq: int | None = None
        self._tried: dict[str, int] = {}  # station -> its range count at the last solve
        self._anchor_cache = AnchorCache()  # closed contact windows are not searched again

    # ------------------------------------------------------------ folding

    def fold(
        self,
        entry: Entry,
        stations_w: Mapping[str, tuple[float, float]],
        station_sigmas: Mapping[str, float],
        frames_upto: Callable[[int], list[FrameRow]] | None = None,
    ) -> None:
        """Apply one log entry (entries must come in increasing ``seq``). ``frames_upto(seq)``
        returns every stored frame up to that entry (to re-run the front end in time order when
        a frame arrives out of order)."""
        if entry.seq <= self.applied_seq:
            raise ValueError(f"entry {entry.seq} already applied (at {self.applied_seq})")
        self.stations = dict(stations_w)
        new_rows = [self._row(r, station_sigmas) for r in sorted(entry.ranges, key=_range_key)]
        self.client_keyframes.extend(entry.keyframes)
        in_order = self._add_keyframes(sorted(entry.keyframes, key=lambda k: k[0]))
        if entry.frames:
            in_order = self._track_frames(entry, frames_upto) and in_order
        self.rows = sorted(self.rows + new_rows, key=_range_key)  # time order, whatever arrived
        self.applied_seq = entry.seq
        if self.fusion is not None and (
            not in_order or any(r[1] not in self.fusion.stations_w for r in new_rows)
        ):
            self._drop_fusion()
        if self.fusion is not None:
            self._extend_fusion(new_rows)
            return
        if not self.incremental:
            self.needs_solve = True
            return
        if (
            not in_order
            or self._new_station_worth_trying(new_rows)
            or len(self.rows) >= RESOLVE_GROWTH * max(self.solved_at_ranges, 1)
        ):
            self._solve()
            if self.result is not None and self.result.status == "resolved":
                self._start_fusion()

    def _new_station_worth_trying(self, new_rows: list[tuple[Any, ...]]) -> bool:
        """True when a station not yet located has gained enough ranges since the last try
        (STATION_RETRY_GROWTH times as many, and MIN_NEW_RANGES more): the anchor search is the
        costly part of an unresolved solve, and it needs motion within the contact window."""
        anchors = self.result.anchors if self.result is not None else {}
        located = {str(sid) for sid, a in anchors.items() if a.status == "ok"}
        fresh = {r[1] for r in new_rows} - located
        for sid in fresh:
            have = sum(1 for r in self.rows if r[1] == sid)
            tried = self._tried.get(sid, 0)
            if have >= max(STATION_RETRY_GROWTH * tried, tried + MIN_NEW_RANGES):
                return True
        return False

    def _track_frames(
        self, entry: Entry, frames_upto: Callable[[int], list[FrameRow]] | None
    ) -> bool:
        """Run the front end on the entry's frames; False when the keyframes were rebuilt."""
        if self.rig is None:
            return True  # not accepted by the API without a rig; nothing to track with
        frames = sorted(entry.frames, key=lambda f: f[0])
        if self.vo is not None and frames[0][0] > self.vo.last_t:
            return self._add_keyframes(self.vo.feed(frames))
        first_time = self.vo is None
        self.vo = VoStream(self.rig)
        if first_time:
            return self._add_keyframes(self.vo.feed(frames))
        # a frame older than one already tracked: re-track all frames in time order
        assert frames_upto is not None, "re-tracking needs the stored frames"
        every = sorted(frames_upto(entry.seq), key=lambda f: f[0])
        derived = self.vo.feed(every)
        self.times, self.poses = np.empty(0), np.empty((0, 3))
        self.covs, self._default_sigmas = np.empty((0, 3)), np.empty((0, 3))
        self._add_keyframes(sorted(self.client_keyframes + derived, key=lambda k: k[0]))
        return False

    def _row(self, r: tuple[Any, ...], station_sigmas: Mapping[str, float]) -> tuple[Any, ...]:
        t, sid, rng, sigma = r
        sigma = sigma or station_sigmas.get(sid)
        return (float(t), sid, float(rng)) + ((float(sigma),) if sigma else ())

    def _add_keyframes(self, new: Sequence[tuple[Any, ...]]) -> bool:
        """Merge keyframes by time; False when one is older than the newest already held."""
        if not new:
            return True
        in_order = len(self.times) == 0 or new[0][0] > self.times[-1]
        times = np.concatenate([self.times, [k[0] for k in new]])
        poses = np.vstack([self.poses, [[k[1], k[2], k[3]] for k in new]])
        covs = np.vstack([self.covs, [_sigmas_of(k[4]) for k in new]])
        if not in_order:
            self._default_sigmas = np.empty((0, 3))
            order = np.argsort(times, kind="stable")
            times, poses, covs = times[order], poses[order], covs[order]
        self.times, self.poses, self.covs = times, poses, covs
        return in_order

    def motion_sigmas(self) -> np.ndarray:
        """(K-1, 3) VO sigmas: the client's covariance diagonal where given, else 1 %."""
        motions = relative_motions(self.poses)
        if not len(motions):
            return np.empty((0, 3))
        known = len(self._default_sigmas)
        if known < len(motions):  # keyframes only ever append here (a reorder resets the cache)
            fresh = odometry_sigmas(motions[known:], VO_FRACTION)
            self._default_sigmas = np.vstack([self._default_sigmas, fresh])
        given = self.covs[1:]
        return np.where(np.isfinite(given), given, self._default_sigmas)

    def _solve(self) -> None:
        self.needs_solve = False
        self.solved_at_ranges = len(self.rows)
        self._tried = {}
        for row in self.rows:
            self._tried[row[1]] = self._tried.get(row[1], 0) + 1
        if len(self.times) < 2 or not self.rows:
            self.result = None
            return
        self.result = solve_session(
            self.times,
            self.poses,
            self.rows,
            self.stations,
            sigma_range=self.default_sigma,
            estimate_bias=self.estimate_bias,
            estimate_scale=self.estimate_scale,
            robust=self.robust,
            odometry_sigmas_n=self.motion_sigmas(),
            covariances=not self.incremental,
            time_tolerance=TIME_TOLERANCE_S,
            max_gap=MAX_GAP_S,
            anchor_cache=self._anchor_cache,
        )

    def _association(self, rows: list[tuple[Any, ...]]) -> tuple[Any, np.ndarray]:
        """Attach ranges to the keyframes held; ranges past the newest keyframe wait."""
        t_max = self.times[-1] + TIME_TOLERANCE_S
        known = [r for r in rows if r[1] in self.stations]
        ready = [r for r in known if r[0] <= t_max]
        self.pending = [r for r in known if r[0] > t_max]
        assoc = associate_ranges(
            self.times, self.poses, ready, tolerance=TIME_TOLERANCE_S, max_gap=MAX_GAP_S
        )
        return assoc, range_sigmas(assoc, self.default_sigma, 0.0)

    def _start_fusion(self) -> None:
        assert self.result is not None
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(ISAM_RELINEARIZE_THRESHOLD)
        params.relinearizeSkip = 1
        self.fusion = IncrementalFusion(
            self.stations,
            bias="shared" if self.estimate_bias else "none",
            estimate_scale=self.estimate_scale,
            robust=self.robust,
            params=params,
            extra_iterations=0,
        )
        assoc, sig = self._association(list(self.rows))
        self.fusion.add(
            self.result.world_poses,
            relative_motions(self.poses),
            self.motion_sigmas(),
            assoc if assoc.rows else None,
            sig,
        )
        self.fused_keyframes = len(self.times)
        self.resolved_seq = self.applied_seq

    def _extend_fusion(self, new_rows: list[tuple[Any, ...]]) -> None:
        assert self.fusion is not None
        start, count = self.fused_keyframes, len(self.times)
        motions = relative_motions(self.poses[start - 1 : count])
        sigmas = self.motion_sigmas()[start - 1 : count - 1]
        last = self.fusion.smoother.estimate().atPose2(_pose_key(start - 1))
        init = compose_motions([last.x(), last.y(), last.theta()], motions)[1:]
        assoc, sig = self._association(self.pending + new_rows)
        if len(init) or assoc.rows:
            self.fusion.add(init, motions, sigmas, assoc if assoc.rows else None, sig)
        self.fused_keyframes = count

    def _drop_fusion(self) -> None:
        self.fusion = None
        self.pending = []
        self.resolved_seq = None
        self.solved_at_ranges = 0  # forces a solve at this entry

    # ------------------------------------------------------------ output

    def output(self) -> EstimateOutput:
        """The estimate after the entries folded so far."""
        if self.needs_solve:
            self._solve()
        if self.fusion is not None:
            return self._fused_output()
        return self._batch_output()

    def _base_summary(self, status: str, message: str) -> dict[str, Any]:
        return {
            "status": status,
            "message": message,
            "solver": "incremental" if self.incremental else "batch",
            "keyframes": len(self.times),
            "ranges": len(self.rows),
            "front_end": None
            if self.vo is None
            else {
                "keyframes": self.vo.emitted - self.vo.lost_keyframes,
                "rejected_frames": self.vo.rejected_frames,
                "keyframes_after_lost_track": self.vo.lost_keyframes,
            },
        }

    def _anchors(self) -> list[dict[str, Any]]:
        result = self.result
        counts: dict[str, int] = {}
        for row in self.rows:
            counts[row[1]] = counts.get(row[1], 0) + 1
        found = {str(s): a for s, a in (result.anchors if result else {}).items()}
        out = []
        for sid in sorted(counts):
            a = found.get(sid)
            ok = a is not None and a.status == "ok"
            out.append(
                {
                    "station_id": sid,
                    "status": a.status if a is not None else "not_solved",
                    "position_n": clean(a.position_n) if ok and a is not None else None,
                    "covariance_n": clean(a.covariance_n) if ok and a is not None else None,
                    "ranges": counts[sid],
                }
            )
        return out

    def _transform(self, status: str) -> dict[str, Any]:
        tf = self.result.transform if self.result is not None else None
        alignment = self.result.alignment if self.result is not None else None
        return {
            "status": status,
            "rotation": float(tf.theta) if tf is not None else None,
            "translation": clean(tf.translation) if tf is not None else None,
            "covariance": clean(tf.covariance) if tf is not None else None,
            "stations": [str(s) for s in alignment.stations] if alignment and tf else [],
        }

    def _current(
        self, world: np.ndarray | None, cov: np.ndarray | None, nav: np.ndarray
    ) -> dict[str, Any]:
        if len(self.times) == 0:
            return {"t": None, "pose": None, "covariance": None, "pose_n": None, "ambiguity": None}
        ambiguity = None
        amb = self.result.ambiguity if self.result is not None and world is None else None
        if amb is not None:
            ambiguity = {
                "station_id": str(amb.station_id),
                "center_w": clean(amb.center_w),
                "radius": float(amb.radii(self.poses[-1:, :2])[0]),
            }
        return clean(
            {
                "t": float(self.times[-1]),
                "pose": world[-1] if world is not None else None,
                "covariance": cov,
                "pose_n": nav[-1],
                "ambiguity": ambiguity,
            }
        )

    def _batch_output(self) -> EstimateOutput:
        result = self.result
        if result is None:
            why = "fewer than two keyframes" if len(self.times) < 2 else "no ranges yet"
            status, message = "no_fix", why
        else:
            status, message = result.status, result.message
        resolved = result is not None and status == "resolved"
        world = np.asarray(result.world_poses) if resolved and result else None
        world_cov = np.asarray(result.world_covariances) if resolved and result else None
        if world is not None and len(world) != len(self.times):  # solved on fewer keyframes
            world, world_cov = None, None
        nav = np.asarray(result.nav_poses) if world is not None and result else self.poses
        summary = self._base_summary(status, message)
        summary.update(
            anchors=self._anchors(),
            transform=self._transform(status),
            current=self._current(world, world_cov[-1] if world_cov is not None else None, nav),
            bias=clean(result.bias) if result else {},
            bias_sigma=clean(result.bias_sigma) if result else {},
            scale=clean(result.scale) if result and self.estimate_scale else None,
            residuals=clean(result.residuals) if result else {},
            integrity=clean(result.integrity.to_dict()) if result and result.integrity else None,
            rejected=len(result.rejected) if result else 0,
        )
        if world_cov is not None and not np.all(np.isfinite(world_cov)):
            world_cov = None
        trajectory = {
            "times": clean(self.times),
            "world": clean(world) if world is not None else None,
            "world_covariances": clean(world_cov) if world_cov is not None else None,
            "nav": clean(nav),
        }
        return EstimateOutput(status, summary, trajectory)

    def _fused_output(self) -> EstimateOutput:
        assert self.fusion is not None and self.result is not None
        world = self.fusion.poses()
        last = len(world) - 1
        tangent = self.fusion.smoother.marginal_covariance(_pose_key(last))
        cov = tangent_to_world(world[-1:], tangent[None])[0]
        tf = self.result.transform
        nav = tf.inverse_poses(world) if tf is not None else self.poses
        message = (
            f"{self.result.message}; incremental since log entry {self.resolved_seq}"
            f" ({len(self.pending)} ranges wait for a newer keyframe)"
        )
        summary = self._base_summary("resolved", message)
        summary.update(
            anchors=self._anchors(),
            transform=self._transform("resolved"),
            current=self._current(world, cov, nav),
            bias=clean(self.fusion.bias()),
            bias_sigma={},
            scale=self.fusion.scale() if self.estimate_scale else None,
            residuals={},
            integrity=None,
            rejected=len(self.result.rejected),
        )
        trajectory = {
            "times": clean(self.times),
            "world": clean(world),
            "world_covariances": None,
            "nav": clean(nav),
        }
        return EstimateOutput("resolved", summary, trajectory)


def _sigmas_of(cov: Any) -> np.ndarray:
    """(3,) sigmas from a client's 3x3 motion covariance (its diagonal), or NaN without one."""
    if cov is None:
        return np.full(3, np.nan)
    diag = np.diag(np.asarray(cov, dtype=float))
    return np.sqrt(diag) if np.all(diag > 0.0) else np.full(3, np.nan)


def _range_key(r: tuple[Any, ...]) -> tuple[float, str]:
    return (float(r[0]), str(r[1]))


def _pose_key(k: int) -> int:
    from factors.fusion import pose_key

    return int(pose_key(k))
