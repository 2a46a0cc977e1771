"""A vehicle session estimated online: batches of keyframes and ranges in, world pose out.

:class:`OnlineSession` is what the REST service runs per session, and what a GTSAM user drives
directly: ``add()`` a batch of keyframes (VO poses in N) and ranges, read ``summary()`` (status,
anchors, transform, current pose, bias, scale) and ``drain_rows()`` (the trajectory rows that
changed). Two phases:

- **Unresolved** (the N->W transform not yet known): :func:`factors.solve_session` re-solves the
  data so far, but only when a station not yet located has gained enough ranges (twice as many,
  and 8 more) or all ranges have doubled since the last solve: the anchor search needs motion
  within the contact window, and this keeps the total cost O(N log N). Between solves the
  current pose follows the VO and the ambiguity circle is updated.
- **Resolved**: a :class:`factors.FixedLagFusion` (Eq. 17 over the last ``lag_s`` seconds, the
  past marginalised into a prior) starts from the resolving solve's world poses; each batch
  costs O(1) in the drive's length, late data inside the window are folded in, data older than
  the window are counted and not used. The anchors and the transform stay those of the
  resolving solve. :meth:`OnlineSession.checkpoint` gives the state (O(window)) from which
  :meth:`OnlineSession.from_checkpoint` resumes exactly.

With ``solver="batch"`` every estimate is instead :func:`factors.solve_session` on everything
(exact, O(N) per estimate, for short sessions and reference runs).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from singlelink.factors.alignment import FrameTransform
from singlelink.factors.bounds import (
    covariance_problem,
    keyframe_problem,
    range_problem,
    station_problem,
)
from singlelink.factors.fixed_lag import DEFAULT_LAG_S, FixedLagConfig, FixedLagFusion
from singlelink.factors.integrity import protection_levels
from singlelink.factors.jsonsafe import jsonable
from singlelink.factors.noise_calibration import NoiseEstimate, NoiseLevels
from singlelink.factors.range_model import RangeModel
from singlelink.factors.range_monitor import DEFAULT_RISK
from singlelink.factors.session import CONTACT_GAP_S, AnchorCache, SessionResult, solve_session

TIME_TOLERANCE_S = 0.02  # a range this close to a keyframe is attached to it
MAX_GAP_S = 2.0  # ranges inside a longer keyframe gap are not used
RESOLVE_GROWTH = 2.0  # unresolved: re-solve when the range count doubles
STATION_RETRY_GROWTH = 2.0  # ... or an unlocated station's ranges double
MIN_NEW_RANGES = 8  # ... and grow by at least this many (an anchor needs motion)
CHECKPOINT_VERSION = 1
MAX_TIME_JUMP_S = 86400.0  # a keyframe or range further than this from the session's span
DEFAULT_NODE_INTERVAL_S = 0.5  # a pose variable every 0.5 s: 1/5 of them at 10 Hz keyframes
RANGE_RECENT_S = 2.0  # a pose this close after a range is "range"-covered, else dead-reckoned
MAX_REASONS = 20  # reasons for set-aside rows kept (the first ones); the counts are complete

# (t, x, y, phi, covariance 3x3 | None): a VO keyframe in N, with the client's motion covariance
KeyframeRow = tuple[float, float, float, float, Any]
# (t, station_id, range m, sigma m | None)
RangeInput = tuple[float, str, float, float | None]
# (t, world pose (3,) | None, nav pose (3,), world covariance (3, 3) | None)
TrajectoryRow = tuple[float, np.ndarray | None, np.ndarray, np.ndarray | None]


@dataclass(frozen=True)
class OnlineConfig:
    """Options of an :class:`OnlineSession` (the service's session options).

    Attributes:
        estimate_bias: estimate a range bias shared by the radio, metres.
        estimate_scale: estimate the radio's range scale error.
        robust: Huber kernel on the ranges.
        solver: ``incremental`` (fixed-lag, bounded cost) or ``batch`` (whole solve each time).
        lag_s: seconds of keyframes smoothed jointly once resolved.
        default_sigma: range sigma, metres, when neither the range nor its station gives one.
        vo_fraction: the VO model's level where the client gives no covariance: translation
            sigma as a fraction of the motion, heading 0.1 rad per metre per unit of it
            (:func:`factors.vo_sigmas`).
        node_interval_s: once resolved, seconds between the smoother's pose variables; the
            keyframes between them are smoothed through them (:mod:`factors.decimation`), so
            the cost per second of drive does not grow with the keyframe rate. 0: every
            keyframe is a variable.
        max_time_jump_s: keyframes and ranges more than this many seconds after the newest
            keyframe (or before the first) are set aside, not used: one absurd time would
            otherwise make every later keyframe "late".
        calibrate_noise: calibrate the range and VO noise levels in the whole-data solves
            (:func:`factors.solve_session`'s ``calibrate_noise``); the fixed-lag smoother that
            takes over once resolved keeps the levels the resolving solve found.
        monitor_risk: false-alarm probability of each innovation test of the ranges once
            resolved (:mod:`factors.range_monitor`), or None for no tests.
        noise_levels: ``(range, vo_translation, vo_heading[, uncertainty])``, the sigma scales
            calibrated on the vehicle's earlier drives (:meth:`factors.NoiseLevels.as_tuple`),
            or None: the whole-data solves start from them and, with ``calibrate_noise``, keep
            them while the data agree (:func:`factors.solve_session`'s ``noise_levels``).
    """

    estimate_bias: bool = True
    estimate_scale: bool = False
    robust: bool = True
    solver: Literal["incremental", "batch"] = "incremental"
    lag_s: float = DEFAULT_LAG_S
    default_sigma: float = 1.0
    vo_fraction: float = 0.01
    max_time_jump_s: float = MAX_TIME_JUMP_S
    node_interval_s: float = DEFAULT_NODE_INTERVAL_S
    calibrate_noise: bool = True
    monitor_risk: float | None = DEFAULT_RISK
    noise_levels: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.noise_levels is not None:  # checked, and a tuple again from a checkpoint's list
            levels = NoiseLevels(*map(float, self.noise_levels)).as_tuple()
            object.__setattr__(self, "noise_levels", levels)

    def fixed_lag(self) -> FixedLagConfig:
        return FixedLagConfig(
            lag_s=self.lag_s,
            bias=self.estimate_bias,
            estimate_scale=self.estimate_scale,
            robust=self.robust,
            vo_fraction=self.vo_fraction,
            default_sigma=self.default_sigma,
            time_tolerance=TIME_TOLERANCE_S,
            max_gap=MAX_GAP_S,
            node_interval_s=self.node_interval_s,
            monitor_risk=self.monitor_risk,
        )


@dataclass
class _Resolved:
    """What the resolving solve found and the online phase keeps (small, O(stations))."""

    message: str
    anchors: list[dict[str, Any]]
    transform: FrameTransform
    stations: list[str]
    rejected: int
    noise: dict[str, Any] | None = None  # the calibrated levels the smoother uses


class OnlineSession:
    """One session's online estimator (see the module docstring).

    Args:
        stations_w: station id -> (2,) world coordinates, metres.
        config: :class:`OnlineConfig`.
        station_sigmas: station id -> range sigma, metres, for ranges that give none.
        range_models: station id -> its radio's :class:`factors.RangeModel` (a station the
            fleet calibrated, :meth:`factors.StationEstimate.range_model`): its ranges are
            corrected by it as they are added.
    """

    def __init__(
        self,
        stations_w: Mapping[str, ArrayLike],
        config: OnlineConfig | None = None,
        station_sigmas: Mapping[str, float] | None = None,
        range_models: Mapping[str, RangeModel] | None = None,
    ) -> None:
        self.config = config or OnlineConfig()
        self.set_stations(stations_w, station_sigmas, range_models)
        self.n_keyframes = 0
        self.range_counts: dict[str, int] = {}
        self.span: tuple[float, float] | None = None  # (first, newest) keyframe time used
        # rows outside the physical bounds (factors.bounds) or the time span: not used
        self.set_aside: dict[str, Any] = {
            "keyframes": 0,
            "covariances": 0,  # keyframes kept with the VO model's sigmas instead of theirs
            "ranges": 0,
            "reasons": [],
        }
        # unresolved phase: everything so far (emptied once resolved)
        self.times = np.empty(0)
        self.poses = np.empty((0, 3))
        self.sigmas = np.empty((0, 3))  # client motion sigmas into each keyframe, or NaN
        self.rows: list[tuple[Any, ...]] = []  # (t, sid, r[, sigma]) sorted by (t, sid)
        self.result: SessionResult | None = None
        self.solved_at_ranges = 0
        self._tried: dict[str, int] = {}
        self._station_last_t: dict[str, float] = {}  # newest range per station, s (unresolved)
        self._anchor_cache = AnchorCache()
        self._needs_solve = False
        # resolved phase
        self.fusion: FixedLagFusion | None = None
        self.resolved: _Resolved | None = None
        self._rows_out: dict[float, TrajectoryRow] = {}
        self._checkpoint: dict[str, Any] | None = None
        self._rebuilds_seen = 0
        self._anchors: dict[str, dict[str, Any]] | None = None  # see _resolved_anchors
        self.last_range_t: float | None = None  # the newest range to a known station, s

    def set_stations(
        self,
        stations_w: Mapping[str, ArrayLike],
        station_sigmas: Mapping[str, float] | None,
        range_models: Mapping[str, RangeModel] | None = None,
    ) -> None:
        """Station coordinates (m, W), range sigmas (m) and range models; a station added later
        is used from the next batch on (once resolved, a range to a station unknown at
        resolution is not). Ranges already added keep the model they were corrected by."""
        sigmas = dict(station_sigmas or {})
        self.stations, self.bad_stations = {}, {}
        for k, v in stations_w.items():
            xy = tuple(map(float, np.asarray(v, dtype=float).reshape(-1)[:2]))
            why = station_problem(xy, sigmas.get(k))
            if why is None:
                self.stations[str(k)] = xy
            else:  # its ranges are then "to an unknown station": not used
                self.bad_stations[str(k)] = why
        self.station_sigmas = {str(k): float(v) for k, v in sigmas.items() if k in self.stations}
        self.range_models = {
            str(k): m for k, m in (range_models or {}).items() if str(k) in self.stations
        }

    def calibrated_levels(self) -> NoiseLevels | None:
        """Once resolved, the noise levels its resolving solve calibrated from the residuals
        (some level ``calibrated``), to carry to the vehicle's next sessions
        (``OnlineConfig.noise_levels``); None before, without a calibration, or when the
        levels carried in were kept."""
        noise = self.resolved.noise if self.resolved is not None else None
        statuses = (
            [noise.get(k) for k in ("range_status", "vo_status", "vo_heading_status")]
            if noise
            else []
        )
        if noise is None or "calibrated" not in statuses:
            return None
        return NoiseEstimate.from_dict(noise).levels()

    @property
    def status(self) -> str:
        if self.fusion is not None:
            return "resolved"
        return self.result.status if self.result is not None else "no_fix"

    # ------------------------------------------------------------ adding data

    def add(self, keyframes: Sequence[KeyframeRow], ranges: Sequence[RangeInput]) -> None:
        """Add one batch: keyframes ``(t, x, y, phi, cov 3x3 | None)`` (VO in N) and ranges
        ``(t, station_id, range m, sigma m | None)``, any time order."""
        keyframes, ranges = self._screen(keyframes, ranges)
        rows = [self._row(r) for r in sorted(ranges, key=_range_key)]
        for r in rows:
            self.range_counts[r[1]] = self.range_counts.get(r[1], 0) + 1
            self._station_last_t[r[1]] = max(float(r[0]), self._station_last_t.get(r[1], -np.inf))
            if r[1] in self.stations and (self.last_range_t is None or r[0] > self.last_range_t):
                self.last_range_t = float(r[0])
        self._count_anchors(rows)
        self.n_keyframes += len(keyframes)
        if self.fusion is not None:
            self._add_resolved(keyframes, rows)
            return
        in_order = self._add_unresolved(keyframes, rows)
        if self.config.solver == "batch":
            self._needs_solve = True
            return
        if (
            not in_order
            or self._new_station_worth_trying(rows)
            or len(self.rows) >= RESOLVE_GROWTH * max(self.solved_at_ranges, 1)
        ):
            self._solve()
            if self.result is not None and self.result.status == "resolved":
                self._start_fusion()

    def _screen(
        self, keyframes: Sequence[KeyframeRow], ranges: Sequence[RangeInput]
    ) -> tuple[list[KeyframeRow], list[RangeInput]]:
        """The rows within the physical bounds and the session's time span, by time; the others
        are counted in ``set_aside`` with their reason."""
        good: list[KeyframeRow] = []
        for k in sorted(keyframes, key=lambda k: _sort_time(k[0])):
            why = keyframe_problem(*k[:4]) or self._time_problem(k[0])
            if why is not None:
                self._set_aside("keyframes", f"keyframe at t={k[0]!r}: {why}")
                continue
            bad_cov = covariance_problem(k[4]) if k[4] is not None else None
            if bad_cov is not None:  # the pose is fine: keep it with the VO model's sigmas
                self._set_aside("covariances", f"keyframe at t={k[0]!r}: {bad_cov}; VO model used")
                k = (k[0], k[1], k[2], k[3], None)
            good.append(k)
            first, newest = self.span or (k[0], k[0])
            self.span = (min(first, k[0]), max(newest, k[0]))
        fine: list[RangeInput] = []
        for r in ranges:
            sigma = r[3] if len(r) > 3 else None
            why = range_problem(r[0], r[2], sigma) or self._time_problem(r[0])
            if why is None:
                fine.append(r)
            else:
                self._set_aside("ranges", f"range at t={r[0]!r} to {r[1]!s}: {why}")
        return good, fine

    def _time_problem(self, t: float) -> str | None:
        if self.span is None:
            return None
        jump = self.config.max_time_jump_s
        if t > self.span[1] + jump or t < self.span[0] - jump:
            return (
                f"more than {jump:g} s outside the session's keyframes "
                f"[{self.span[0]:g}, {self.span[1]:g}] s"
            )
        return None

    def _set_aside(self, kind: str, reason: str) -> None:
        self.set_aside[kind] += 1
        if len(self.set_aside["reasons"]) < MAX_REASONS:
            self.set_aside["reasons"].append(reason)

    def _row(self, r: Sequence[Any]) -> tuple[Any, ...]:
        t, sid, rng, sigma = r[0], str(r[1]), r[2], (r[3] if len(r) > 3 else None)
        sigma = sigma or self.station_sigmas.get(sid)
        model = self.range_models.get(sid)
        if model is not None:  # the station's radio as the fleet calibrated it
            rng, sigma = model.correct(float(rng), float(sigma or self.config.default_sigma))
        return (float(t), sid, float(rng)) + ((float(sigma),) if sigma else ())

    def _add_unresolved(self, new: Sequence[KeyframeRow], rows: list[tuple[Any, ...]]) -> bool:
        """Merge keyframes and ranges by time; False when a keyframe is older than the newest."""
        self.rows = sorted(self.rows + rows, key=_range_key) if rows else self.rows
        if not new:
            return True
        in_order = len(self.times) == 0 or new[0][0] > self.times[-1]
        times = np.concatenate([self.times, [k[0] for k in new]])
        poses = np.vstack([self.poses, [[k[1], k[2], k[3]] for k in new]])
        sigmas = np.vstack([self.sigmas, [_sigmas_of(k[4]) for k in new]])
        if not in_order:
            order = np.argsort(times, kind="stable")
            times, poses, sigmas = times[order], poses[order], sigmas[order]
        self.times, self.poses, self.sigmas = times, poses, sigmas
        for k in new:
            self._rows_out[float(k[0])] = (float(k[0]), None, np.array(k[1:4], float), None)
        return in_order

    def _new_station_worth_trying(self, new_rows: list[tuple[Any, ...]]) -> bool:
        """True when a station not yet located has gained enough ranges since the last try, or
        its contact window has closed (no range for ``CONTACT_GAP_S``) with ranges it was
        not tried on: the whole window is then in (one extra solve per window at most)."""
        anchors = self.result.anchors if self.result is not None else {}
        located = {str(sid) for sid, a in anchors.items() if a.status == "ok"}
        for sid in {r[1] for r in new_rows} - located:
            have, tried = self.range_counts.get(sid, 0), self._tried.get(sid, 0)
            if have >= max(STATION_RETRY_GROWTH * tried, tried + MIN_NEW_RANGES):
                return True
        newest = self.span[1] if self.span is not None else -np.inf
        for sid, last in self._station_last_t.items():
            untried = self.range_counts.get(sid, 0) > self._tried.get(sid, 0)
            if untried and sid not in located and last < newest - CONTACT_GAP_S:
                return True
        return False

    def motion_sigmas(self) -> np.ndarray:
        """(K-1, 3) VO sigmas of the held keyframes as the client gave them (NaN: not given;
        ``solve_session`` then uses the model of ``vo_fraction``)."""
        return self.sigmas[1:] if len(self.poses) > 1 else np.empty((0, 3))

    def whole_solve(self, covariances: bool | None = None) -> SessionResult | None:
        """:func:`factors.solve_session` of everything held (the unresolved phase's keyframes
        and ranges, or the whole drive with the batch solver) with this session's options;
        ``covariances`` default: with the batch solver. None before two keyframes and a
        range."""
        if len(self.times) < 2 or not self.rows:
            return None
        levels = self.config.noise_levels
        return solve_session(
            self.times,
            self.poses,
            self.rows,
            self.stations,
            sigma_range=self.config.default_sigma,
            estimate_bias=self.config.estimate_bias,
            estimate_scale=self.config.estimate_scale,
            calibrate_noise=self.config.calibrate_noise,
            robust=self.config.robust,
            odometry_sigmas_n=self.motion_sigmas(),
            vo_fraction=self.config.vo_fraction,
            covariances=self.config.solver == "batch" if covariances is None else covariances,
            accuracy_covariances=False,  # the service serves the protection levels' covariances
            time_tolerance=TIME_TOLERANCE_S,
            max_gap=MAX_GAP_S,
            anchor_cache=self._anchor_cache,
            noise_levels=None if levels is None else NoiseLevels(*levels),
        )

    def _solve(self) -> None:
        self._needs_solve = False
        self.solved_at_ranges = len(self.rows)
        self._tried = dict(self.range_counts)
        result = self.whole_solve()
        # the solve's linear system (for downdates, O(drive) with its factor) is not kept:
        # a worker holds thousands of sessions
        self.result = None if result is None else replace(result, system=None)
        if self.result is not None and self.config.solver == "batch":
            self._batch_rows()

    def _batch_rows(self) -> None:
        """Every row, from the whole solve (the batch solver rewrites the trajectory)."""
        r = self.result
        ok = r is not None and r.status == "resolved" and len(r.world_poses) == len(self.times)
        for i, t in enumerate(self.times):
            world = r.world_poses[i] if ok and r is not None else None
            cov = r.world_covariances[i] if ok and r is not None else None
            nav = r.nav_poses[i] if ok and r is not None else self.poses[i]
            if cov is not None and not np.all(np.isfinite(cov)):
                cov = None
            self._rows_out[float(t)] = (float(t), world, nav, cov)

    def _start_fusion(self) -> None:
        """Resolved: hand the solve's world trajectory to the fixed-lag smoother and drop the
        unresolved phase's arrays (memory stays bounded from here on)."""
        r = self.result
        assert r is not None and r.transform is not None and r.alignment is not None
        self.resolved = _Resolved(
            message=r.message,
            anchors=jsonable(self._anchor_list()),
            transform=r.transform,
            stations=[str(s) for s in r.alignment.stations],
            rejected=len(r.rejected),
            noise=jsonable(r.noise.to_dict()) if r.noise is not None else None,
        )
        self.fusion = FixedLagFusion(self.stations, self._fixed_lag_config())
        self.fusion.start(self.times, self.poses, r.world_poses, self.sigmas, self.rows)
        self.times, self.poses, self.sigmas = np.empty(0), np.empty((0, 3)), np.empty((0, 3))
        self.rows, self.result = [], None
        self._anchor_cache = AnchorCache()
        self._take_fusion_rows()

    def _fixed_lag_config(self) -> FixedLagConfig:
        """The smoother's options, at the noise levels the resolving solve calibrated."""
        cfg = self.config.fixed_lag()
        noise = self.resolved.noise if self.resolved is not None else None
        if not noise:
            return cfg
        return replace(
            cfg,
            range_sigma_scale=float(noise["range_sigma_scale"]),
            vo_sigma_scale=float(noise["vo_sigma_scale"]),
            vo_heading_scale=float(noise.get("vo_heading_scale", noise["vo_sigma_scale"])),
        )

    def _add_resolved(self, keyframes: Sequence[KeyframeRow], rows: list[tuple[Any, ...]]) -> None:
        assert self.fusion is not None  # it counts ranges to stations it does not know as ignored
        self.fusion.add(
            [k[0] for k in keyframes],
            np.array([k[1:4] for k in keyframes], dtype=float).reshape(-1, 3),
            np.array([_sigmas_of(k[4]) for k in keyframes]).reshape(-1, 3),
            rows,
        )
        self._take_fusion_rows()

    def _take_fusion_rows(self) -> None:
        assert self.fusion is not None and self.resolved is not None
        rows = self.fusion.drain_rows()
        if rows:
            world = np.array([p for _, p in rows])
            nav = self.resolved.transform.inverse_poses(world)
            for (t, _), w, n in zip(rows, world, nav, strict=True):
                self._rows_out[t] = (t, w, n, None)
        if self.fusion.rebuilds != self._rebuilds_seen:
            self._rebuilds_seen = self.fusion.rebuilds
            self._checkpoint = self._snapshot()

    # ------------------------------------------------------------ reading

    def drain_rows(self) -> list[TrajectoryRow]:
        """The trajectory rows whose estimate changed since the last call, by time: new
        keyframes, keyframes leaving the fixed-lag window (final), the window after a rebuild;
        at resolution (and with the batch solver) every row."""
        if self._needs_solve:
            self._solve()
        out = [self._rows_out[t] for t in sorted(self._rows_out)]
        self._rows_out = {}
        return out

    def summary(self) -> dict[str, Any]:
        """Status, message, anchors, transform, current pose, bias, scale and counts, JSON-safe
        (:func:`factors.jsonsafe.jsonable`; O(stations heard), not O(drive))."""
        if self._needs_solve:
            self._solve()
        if self.fusion is not None:
            out = jsonable(self._resolved_summary())
            out["anchors"] = [dict(a) for a in self._resolved_anchors().values()]
        else:
            out = jsonable(self._unresolved_summary())
        current = out["current"]
        current.update(self._coverage(current["t"]))
        cov = current.get("covariance")
        ok = cov is not None and np.all(np.isfinite(np.asarray(cov, dtype=float)))
        current["protection_level"] = (
            float(protection_levels(np.asarray(cov, dtype=float)[None])[0]) if ok else None
        )
        if "alarm" not in current:  # the batch solve's fault tests cover every pose
            alarms = (out.get("integrity") or {}).get("alarms")
            current["alarm"] = bool(alarms[-1]) if alarms else None
        return out

    def _coverage(self, t: float | None) -> dict[str, Any]:
        """Whether the pose at ``t`` is held by a recent range or dead-reckoned, and since when:
        ``last_range_t`` (s), ``since_range_s`` (s, >= 0) and ``coverage`` (``range`` within
        ``RANGE_RECENT_S`` of a range, else ``dead_reckoning``; None without a pose)."""
        last = self.last_range_t
        if t is None:
            return {"last_range_t": last, "since_range_s": None, "coverage": None}
        since = None if last is None else max(0.0, float(t) - last)
        recent = since is not None and since <= RANGE_RECENT_S
        return {
            "last_range_t": last,
            "since_range_s": since,
            "coverage": "range" if recent else "dead_reckoning",
        }

    def _resolved_anchors(self) -> dict[str, dict[str, Any]]:
        """Once resolved, the summary's anchor entries (JSON-safe), kept between calls and
        updated by :meth:`add` (only the range counts change): the resolution's anchors, then
        every other station heard, by id."""
        if self._anchors is None:
            assert self.resolved is not None
            counts = self.range_counts
            anchors = {
                a["station_id"]: {**a, "ranges": counts.get(a["station_id"], 0)}
                for a in self.resolved.anchors
            }
            for s in sorted(counts):
                if s not in anchors:
                    anchors[s] = {"station_id": s, "status": "not_solved"}
                    anchors[s] |= {"position_n": None, "covariance_n": None, "ranges": counts[s]}
            self._anchors = anchors
        return self._anchors

    def _count_anchors(self, rows: list[tuple[Any, ...]]) -> None:
        if self._anchors is None:
            return
        for sid in {r[1] for r in rows}:
            if sid not in self._anchors:  # a station first heard now: rebuilt in id order
                self._anchors = None
                return
            self._anchors[sid]["ranges"] = self.range_counts[sid]

    def _base(self, status: str, message: str) -> dict[str, Any]:
        return {
            "status": status,
            "message": message,
            "solver": self.config.solver,
            "keyframes": self.n_keyframes,
            "ranges": sum(self.range_counts.values()),
            "set_aside": {
                "keyframes": self.set_aside["keyframes"],
                "covariances": self.set_aside["covariances"],
                "ranges": self.set_aside["ranges"],
                "stations": dict(self.bad_stations),
                "reasons": list(self.set_aside["reasons"]),
            },
        }

    def _anchor_list(self) -> list[dict[str, Any]]:
        found = {str(s): a for s, a in (self.result.anchors if self.result else {}).items()}
        out = []
        for sid in sorted(self.range_counts):
            a = found.get(sid)
            ok = a is not None and a.status == "ok"
            out.append(
                {
                    "station_id": sid,
                    "status": a.status if a is not None else "not_solved",
                    "position_n": a.position_n if ok and a is not None else None,
                    "covariance_n": a.covariance_n if ok and a is not None else None,
                    "ranges": self.range_counts[sid],
                }
            )
        return out

    def _unresolved_summary(self) -> dict[str, Any]:
        r = self.result
        if r is None:
            why = "fewer than two keyframes" if len(self.times) < 2 else "no ranges yet"
            status, message = "no_fix", why
        else:
            status, message = r.status, r.message
        resolved = r is not None and status == "resolved" and len(r.world_poses) == len(self.times)
        out = self._base(status, message)
        current: dict[str, Any] = {"t": None, "pose": None, "covariance": None, "pose_n": None}
        current["ambiguity"] = None
        if len(self.times):
            current.update(t=float(self.times[-1]), pose_n=self.poses[-1])
            if resolved and r is not None:
                current.update(
                    pose=r.world_poses[-1],
                    covariance=r.world_covariances[-1],
                    pose_n=r.nav_poses[-1],
                )
            elif r is not None and r.ambiguity is not None:
                amb = r.ambiguity
                current["ambiguity"] = {
                    "station_id": str(amb.station_id),
                    "center_w": amb.center_w,
                    "radius": float(amb.radii(self.poses[-1:, :2])[0]),
                }
        tf = r.transform if r is not None else None
        stations = [str(s) for s in r.alignment.stations] if r and r.alignment and tf else []
        out.update(
            anchors=self._anchor_list(),
            transform=_transform_dict(status, tf, stations),
            current=current,
            bias=r.bias if r else {},
            bias_sigma=r.bias_sigma if r else {},
            scale=r.scale if r and self.config.estimate_scale else None,
            residuals=r.residuals if r else {},
            integrity=r.integrity.to_dict() if r and r.integrity else None,
            noise=r.noise.to_dict() if r and r.noise else None,
            rejected=len(r.rejected) if r else 0,
            ignored={"keyframes": 0, "ranges": 0},
        )
        return out

    def _resolved_summary(self) -> dict[str, Any]:
        fl, res = self.fusion, self.resolved
        assert fl is not None and res is not None
        t, pose, cov = fl.current()
        message = (
            f"{res.message}; fixed-lag smoothing over the last {self.config.lag_s:g} s"
            f" ({len(fl.pending)} ranges wait for a newer keyframe)"
        )
        if fl.ignored["keyframes"] or fl.ignored["ranges"]:
            message += (
                f"; not used: {fl.ignored['keyframes']} keyframes, {fl.ignored['ranges']} ranges"
                " older than the window or to stations unknown at resolution"
            )
        out = self._base("resolved", message)
        out.update(
            anchors=[],  # :meth:`summary` adds the kept entries
            transform=_transform_dict("resolved", res.transform, res.stations),
            current={
                "t": t,
                "pose": pose,
                "covariance": cov,
                "pose_n": res.transform.inverse_poses(pose[None])[0],
                "ambiguity": None,
                # a range in the smoother's window failed its innovation test: the window's
                # poses, the current one included, rest on it
                "alarm": fl.monitor.alarm_since(t - self.config.lag_s)
                if fl.monitor is not None
                else None,
            },
            bias={"shared": fl.bias()} if self.config.estimate_bias else {},
            bias_sigma={},
            scale=fl.scale() if self.config.estimate_scale else None,
            residuals={},
            integrity=fl.monitor.summary() if fl.monitor is not None else None,
            noise=res.noise,
            rejected=res.rejected,
            ignored=dict(fl.ignored),
        )
        return out

    # ------------------------------------------------------------ checkpoints

    def checkpoint(self) -> dict[str, Any] | None:
        """The state at the smoother's last rebuild (JSON-able, O(window)), or ``None`` before
        the session is resolved (then only the whole data rebuild it). Adding the batches that
        came after it to :meth:`from_checkpoint`'s session gives this session's estimates."""
        return self._checkpoint

    def _snapshot(self) -> dict[str, Any]:
        assert self.fusion is not None and self.resolved is not None
        res = self.resolved
        return {
            "version": CHECKPOINT_VERSION,
            "config": asdict(self.config),
            "n_keyframes": self.n_keyframes,
            "range_counts": dict(self.range_counts),
            "last_range_t": self.last_range_t,
            "span": list(self.span) if self.span is not None else None,
            "set_aside": {**self.set_aside, "reasons": list(self.set_aside["reasons"])},
            "resolved": {
                "message": res.message,
                "anchors": res.anchors,
                "transform": res.transform.to_dict(),
                "stations": res.stations,
                "rejected": res.rejected,
                "noise": res.noise,
            },
            "fusion": self.fusion.checkpoint(),
        }

    @classmethod
    def from_checkpoint(
        cls,
        state: Mapping[str, Any],
        stations_w: Mapping[str, ArrayLike],
        station_sigmas: Mapping[str, float] | None = None,
        range_models: Mapping[str, RangeModel] | None = None,
    ) -> OnlineSession:
        """Resume from :meth:`checkpoint` (its config is the session's); the window's rows are
        reported by the next :meth:`drain_rows`.

        Raises:
            ValueError: a checkpoint of another version.
        """
        if state.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"checkpoint version {state.get('version')!r} is not supported")
        session = cls(stations_w, OnlineConfig(**state["config"]), station_sigmas, range_models)
        session.n_keyframes = int(state["n_keyframes"])
        session.range_counts = {str(k): int(v) for k, v in state["range_counts"].items()}
        last = state.get("last_range_t")  # absent in checkpoints of earlier releases
        session.last_range_t = None if last is None else float(last)
        if state.get("span") is not None:  # absent in checkpoints of earlier releases
            session.span = (float(state["span"][0]), float(state["span"][1]))
        aside = state.get("set_aside") or {}
        session.set_aside = {
            "keyframes": int(aside.get("keyframes", 0)),
            "covariances": int(aside.get("covariances", 0)),
            "ranges": int(aside.get("ranges", 0)),
            "reasons": [str(r) for r in aside.get("reasons", [])],
        }
        res, tf = state["resolved"], state["resolved"]["transform"]
        session.resolved = _Resolved(
            message=res["message"],
            anchors=jsonable([dict(a) for a in res["anchors"]]),
            transform=FrameTransform(
                float(tf["theta"]), np.array(tf["translation"]), np.array(tf["covariance"])
            ),
            stations=list(res["stations"]),
            rejected=int(res["rejected"]),
            noise=res.get("noise"),
        )
        session.fusion = FixedLagFusion.from_state(
            session.stations, session._fixed_lag_config(), state["fusion"]
        )
        session._checkpoint = dict(state)
        session._take_fusion_rows()
        return session


def _transform_dict(status: str, tf: FrameTransform | None, stations: list[str]) -> dict[str, Any]:
    return {
        "status": status,
        "rotation": float(tf.theta) if tf is not None else None,
        "translation": tf.translation if tf is not None else None,
        "covariance": tf.covariance if tf is not None else None,
        "stations": stations if tf is not None else [],
    }


def _xy(value: ArrayLike) -> tuple[float, float]:
    a = np.asarray(value, dtype=float).reshape(-1)
    return float(a[0]), float(a[1])


def _sigmas_of(cov: Any) -> np.ndarray:
    """(3,) sigmas from a client's 3x3 motion covariance (its diagonal), or NaN without one."""
    if cov is None:
        return np.full(3, np.nan)
    diag = np.diag(np.asarray(cov, dtype=float))
    return np.sqrt(diag) if np.all(diag > 0.0) else np.full(3, np.nan)


def _range_key(r: Sequence[Any]) -> tuple[float, str]:
    return (_sort_time(r[0]), str(r[1]))


def _sort_time(t: Any) -> float:
    """A sort key for times that may be NaN (set aside later): NaN sorts last."""
    t = float(t)
    return t if t == t else float("inf")


def feed(
    session: OnlineSession,
    times: ArrayLike,
    poses_n: ArrayLike,
    ranges: Iterable[Sequence[Any]],
    batch_s: float = 1.0,
) -> None:
    """Feed a whole drive to ``session`` in batches of ``batch_s`` seconds, in time order:
    keyframes ``times`` (K,), VO poses (K, 3) in N, range rows ``(t, station_id, range[, sigma])``
    (a convenience for replaying logs and for tests)."""
    t = np.asarray(times, dtype=float)
    p = np.asarray(poses_n, dtype=float)
    rows = sorted(ranges, key=_range_key)
    edges = np.arange(t[0], t[-1] + batch_s, batch_s)
    j = 0
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = np.flatnonzero((t >= lo) & (t < hi) if hi < edges[-1] else (t >= lo))
        batch: list[RangeInput] = []
        while j < len(rows) and (rows[j][0] < hi or hi >= edges[-1]):
            r = rows[j]
            batch.append((float(r[0]), str(r[1]), float(r[2]), r[3] if len(r) > 3 else None))
            j += 1
        kfs = [(float(t[i]), *map(float, p[i]), None) for i in sel]
        session.add(kfs, batch)  # type: ignore[arg-type]
