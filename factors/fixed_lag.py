"""Eq. 17 over a sliding time window: bounded state and per-update cost on drives of any length.

:class:`FixedLagFusion` smooths the last ``lag_s`` seconds of keyframes with iSAM2 and
marginalises older keyframes into a Gaussian prior on the window's first pose, the range bias
and the range scale. Those three are the only variables that the past shares with the window,
so the window plus that prior is exactly the information of the whole drive, up to the
linearisation of the past at its final estimate (the standard fixed-lag approximation, as in
GTSAM's ``IncrementalFixedLagSmoother``). A keyframe that leaves the window keeps its last
smoothed pose: that is the drive's history (:meth:`FixedLagFusion.drain_rows`).

Marginalisation is explicit rather than GTSAM's in-tree ``marginalizeLeaves``: every
``hop_s`` seconds the keyframes older than the lag are eliminated from the factors that touch
them (``eliminatePartialMultifrontal``), the remaining dense factor on (first pose, bias, scale)
becomes the new prior (a ``LinearContainerFactor``), and iSAM2 is rebuilt on the window. This
costs O(window) once per hop and makes the estimator's state a small, JSON-able
:meth:`FixedLagFusion.state` (prior, window keyframes and ranges, their current estimates) from
which :meth:`FixedLagFusion.from_state` rebuilds an identical smoother: a checkpoint. A keyframe
that arrives late but inside the window is inserted and the window rebuilt from its prior
(bounded); keyframes and ranges older than the window are counted in ``ignored`` and not used.

With ``node_interval_s > 0`` the smoother's pose variables ("nodes") are at most that often:
the keyframes between two nodes are compounded into one VO factor between them and their ranges
attached to the node before with a lever arm, and their world poses are placed from the nodes
on either side (:mod:`factors.decimation`). At 10 Hz keyframes and 0.5 s that is a fifth of
the variables for the same rows.

Frames: keyframe poses arrive in the session's N (VO), the estimate is in W; a range's station
is at known W coordinates. Units: metres, radians, seconds.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import gtsam
import numpy as np
from numpy.typing import ArrayLike

from singlelink.factors.alignment import wrap_angle
from singlelink.factors.association import (
    RangeAssociation,
    RangeRow,
    associate_ranges,
    parse_range_rows,
)
from singlelink.factors.decimation import blend, compound_motion, place
from singlelink.factors.fusion import (
    bias_key,
    native_range_factor,
    odometry_factor,
    pose_key,
    range_factors,
    range_noise,
    scale_key,
    station_key,
    station_pin,
    tangent_to_world,
)
from singlelink.factors.incremental import IncrementalSmoother
from singlelink.factors.noise import vo_sigmas
from singlelink.factors.range_monitor import DEFAULT_RISK, RangeMonitor
from singlelink.factors.se2 import compose_covariance, relative_motions
from singlelink.factors.vectorized import FactorGraph

DEFAULT_LAG_S = 30.0
ROW_TOLERANCE_M = 0.01  # drain_rows reports a window pose once it moved this much
START_PRIOR_SIGMAS = (10.0, 10.0, 1.0)  # weak prior on the first keyframe (m, m, rad)
_MIN_WINDOW = 2  # nodes kept in the window whatever the lag
_TIME_EPS = 1e-6  # s: keyframes 0.1 s apart are 0.5 s apart after five, not 0.4999999


@dataclass
class _Keyframe:
    """A keyframe in the window: its id (GTSAM key index), time s, VO pose in N and the client's
    motion sigmas into it (NaN: the VO model's). A node (a pose variable) holds the keyframes
    between the node before it and itself in ``inner``; ``odometry`` caches its VO factor from
    the node before (``odometry_from``), which a window rebuild reuses."""

    kid: int
    t: float
    nav: np.ndarray
    sigmas: np.ndarray
    odometry: gtsam.NonlinearFactor | None = None
    odometry_from: int = -1
    motion: np.ndarray | None = None  # body-frame VO motion from ``odometry_from`` (3,)
    inner: list[_Keyframe] = field(default_factory=list)


@dataclass
class _Range:
    """A range in the window, attached to keyframe ``kid`` with a body-frame lever arm
    (``factor``: its cached range factor)."""

    row: RangeRow
    sigma: float
    kid: int
    offset: np.ndarray
    factor: gtsam.NonlinearFactor | None = None


@dataclass(frozen=True)
class FixedLagConfig:
    """Options of :class:`FixedLagFusion`.

    Attributes:
        lag_s: seconds of keyframes smoothed jointly; older ones are marginalised.
        hop_s: marginalise when the window spans ``lag_s + hop_s`` (default ``lag_s / 2``).
        bias: estimate one additive range bias shared by the radio (metres).
        estimate_scale: estimate the radio's range scale error ``k`` (ranges read ``(1+k) d``).
        robust: Huber kernel on the ranges.
        bias_prior_sigma, scale_prior_sigma: zero-mean priors (m; dimensionless).
        vo_fraction: the VO model's level where the client gives none (:func:`factors.vo_sigmas`:
            translation sigma as a fraction of the motion, heading 0.1 rad/m per unit of it).
        default_sigma: range sigma, metres, where a row gives none.
        time_tolerance, max_gap: range-to-keyframe association (:func:`associate_ranges`).
        optimizer: iSAM2's step: ``dogleg`` (Powell's dogleg, a trust region: an update never
            raises the cost) or ``gauss_newton`` (undamped). Where the route crosses a station
            the window's cost is not convex (:mod:`factors.range_fold`) and Gauss-Newton steps
            overshoot: on simulated street grids the window flipped between two solutions 2-3 m
            apart on alternate updates, up to 47 above the cost Levenberg-Marquardt finds on the
            same factors, and the current pose left its protection level (25 of 24,798 reads at
            1e-5); with ``dogleg`` and a 0.01 threshold, none (``bench.online_solver``).
        relinearize_threshold, relinearize_skip: iSAM2's (relinearise variables that moved
            more than the threshold, checked every ``relinearize_skip`` updates). A heading
            left unrelinearised below 0.1 rad is 2.5 m at 25 m from a station; 0.01 is the
            threshold the batch iSAM2 of :class:`factors.IncrementalFusion` uses.
        factorization: iSAM2's elimination, ``qr`` or ``cholesky``. Cholesky squares the
            condition number: a keyframe's weak start prior (10 m, 1 rad) followed by VO at
            its standstill floors (1 mm, 0.1 mrad, information 1e8 times the prior's) makes
            iSAM2 raise "indeterminate linear system" on the second or third keyframe, so a
            vehicle parked at the start could not be smoothed (both Plaza data sets begin so).
            QR solves it.
        node_interval_s: seconds between pose variables; keyframes closer than this to the last
            node are smoothed through the nodes around them (0: every keyframe is a node).
        refresh_s: :meth:`FixedLagFusion.drain_rows` re-reports the window's moved keyframes
            at most this often (seconds of drive time) between rebuilds.
        extra_iterations: further iSAM2 updates after a batch of keyframes spanning more than
            ``extra_after_s`` seconds (relinearisation steps: a long batch chained from drifting
            VO starts far from the optimum; short batches are relinearised by the next one).
        monitor_risk: false-alarm probability of each innovation test of the ranges
            (:class:`factors.range_monitor.RangeMonitor`), or None for no tests.
        range_sigma_scale, vo_sigma_scale, vo_heading_scale: factors on every range sigma, on
            the VO's translation sigmas and on its heading sigmas (None: ``vo_sigma_scale``),
            the noise levels a calibrated solve found (:mod:`factors.noise_calibration`).
        native_ranges: without ``estimate_scale``, the ranges are GTSAM's own C++ factors
            (:func:`factors.fusion.native_range_factor`, the stations pinned variables, the
            bias a ``double``) instead of :class:`factors.SingleRangeFactor`: iSAM2's dogleg
            evaluates every factor of the window at each update, which with Python callbacks
            was most of an update's cost. Same model, same estimates to rounding.
    """

    lag_s: float = DEFAULT_LAG_S
    hop_s: float | None = None
    bias: bool = True
    estimate_scale: bool = False
    robust: bool = True
    bias_prior_sigma: float = 10.0
    scale_prior_sigma: float = 0.1
    vo_fraction: float = 0.01
    default_sigma: float = 0.5
    time_tolerance: float = 0.02
    max_gap: float = 2.0
    optimizer: Literal["dogleg", "gauss_newton"] = "dogleg"
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    factorization: Literal["qr", "cholesky"] = "qr"
    extra_iterations: int = 1
    extra_after_s: float = 5.0
    refresh_s: float = 5.0
    node_interval_s: float = 0.0
    monitor_risk: float | None = DEFAULT_RISK
    range_sigma_scale: float = 1.0
    vo_sigma_scale: float = 1.0
    vo_heading_scale: float | None = None
    native_ranges: bool = True

    def __post_init__(self) -> None:
        if not (np.isfinite(self.lag_s) and self.lag_s > 0.0):
            raise ValueError(f"lag_s must be a positive number of seconds, got {self.lag_s}")
        if self.hop_s is not None and not (np.isfinite(self.hop_s) and self.hop_s > 0.0):
            raise ValueError(f"hop_s must be positive, got {self.hop_s}")
        if self.optimizer not in ("dogleg", "gauss_newton"):
            raise ValueError(
                f"optimizer must be 'dogleg' or 'gauss_newton', got {self.optimizer!r}"
            )
        if self.factorization not in ("qr", "cholesky"):
            raise ValueError(
                f"factorization must be 'qr' or 'cholesky', got {self.factorization!r}"
            )
        if not (np.isfinite(self.relinearize_threshold) and self.relinearize_threshold > 0.0):
            raise ValueError(
                f"relinearize_threshold must be positive, got {self.relinearize_threshold}"
            )
        if self.relinearize_skip < 1:
            raise ValueError(f"relinearize_skip must be >= 1, got {self.relinearize_skip}")
        if not (np.isfinite(self.node_interval_s) and 0.0 <= self.node_interval_s < self.lag_s):
            raise ValueError(f"node_interval_s must be in [0, lag_s), got {self.node_interval_s}")
        for name in ("range_sigma_scale", "vo_sigma_scale", "vo_heading_scale"):
            value = getattr(self, name)
            if value is None and name == "vo_heading_scale":
                continue
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a positive number, got {value}")

    @property
    def vo_scales(self) -> np.ndarray:
        """(3,) the factors on a VO motion's (x, y, phi) sigmas."""
        vs = self.vo_sigma_scale
        hs = vs if self.vo_heading_scale is None else self.vo_heading_scale
        return np.array([vs, vs, hs])

    @property
    def hop(self) -> float:
        return self.hop_s if self.hop_s is not None else 0.5 * self.lag_s


@dataclass
class _Prior:
    """A dense Gaussian factor ``|R local(x) - d|^2`` on (first pose, bias, scale), linearised
    at ``lin`` = the pose (3,) and the bias and scale values (those in use)."""

    kid: int
    lin: np.ndarray  # (3 + n_extra,) pose x, y, phi then bias, scale
    r: np.ndarray  # (n, n) upper triangular square-root information
    d: np.ndarray  # (n,)


class FixedLagFusion:
    """The fixed-lag smoother of Eq. 17 in W (see the module docstring).

    Args:
        stations_w: station id -> (2,) world coordinates, metres.
        config: :class:`FixedLagConfig`.

    Feed it with :meth:`start` (the first keyframes with initial world poses), then
    :meth:`add` per batch; read :meth:`current`, :meth:`bias`, :meth:`scale` (O(1)) and
    :meth:`drain_rows` (the rows whose estimate changed since the last drain).
    """

    def __init__(self, stations_w: Mapping[Any, ArrayLike], config: FixedLagConfig) -> None:
        self.stations_w = {k: tuple(map(float, np.asarray(v)[:2])) for k, v in stations_w.items()}
        self.config = config
        self.native = config.native_ranges and not config.estimate_scale
        self._slot_station = sorted(self.stations_w, key=str)
        self._station_slot = {sid: i for i, sid in enumerate(self._slot_station)}
        self._pinned: set[int] = set()  # station slots held in the current iSAM2 (native)
        self.window: list[_Keyframe] = []  # the nodes, oldest first
        self.tail: list[_Keyframe] = []  # keyframes after the newest node, not yet a node
        self.ranges: list[_Range] = []
        self.pending: list[tuple[RangeRow, float]] = []  # newer than the newest keyframe
        self.prior: _Prior | None = None
        self.ignored = {"keyframes": 0, "ranges": 0}  # older than the window: not used
        self.next_kid = 0
        self.smoother = IncrementalSmoother(self._params())
        self._reported: dict[int, np.ndarray] = {}  # kid -> pose last given by drain_rows
        self._refreshed_t = -np.inf  # drive time of the last full refresh of drain_rows
        self._refreshed_rebuilds = -1
        self._final: list[tuple[float, np.ndarray]] = []  # rows that left the window
        self._values_at_rebuild: dict[int, np.ndarray] = {}
        self._extra_at_rebuild = np.zeros(0)
        self.rebuilds = 0
        risk = config.monitor_risk
        self.monitor = RangeMonitor(risk) if risk is not None else None

    # ------------------------------------------------------------ set-up

    def _params(self) -> gtsam.ISAM2Params:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        params.setFactorization(self.config.factorization.upper())
        if self.config.optimizer == "dogleg":
            params.setOptimizationParams(gtsam.ISAM2DoglegParams())
        return params

    @property
    def extra_keys(self) -> list[int]:
        """Keys of the bias and scale variables in use (in the prior's order)."""
        keys = [bias_key(0)] if self.config.bias else []
        return keys + ([scale_key()] if self.config.estimate_scale else [])

    def start(
        self,
        times: ArrayLike,
        poses_n: ArrayLike,
        poses_w: ArrayLike,
        sigmas: ArrayLike | None = None,
        ranges: Iterable[Sequence[object]] = (),
    ) -> None:
        """Begin with keyframes ``times`` (K,), VO poses (K, 3) in N and their initial world
        poses (K, 3) in W (e.g. a resolved :func:`factors.solve_session`), client motion
        sigmas (K, 3) (NaN rows: VO model) and ranges; then marginalise down to the lag."""
        if self.window:
            raise ValueError("start() on a smoother that already has keyframes")
        t = np.asarray(times, dtype=float).reshape(-1)
        nav = np.asarray(poses_n, dtype=float).reshape(-1, 3)
        world = np.asarray(poses_w, dtype=float).reshape(-1, 3)
        sig = np.full((len(t), 3), np.nan) if sigmas is None else np.asarray(sigmas, dtype=float)
        if not (len(t) == len(nav) == len(world) == len(sig)) or len(t) == 0:
            raise ValueError("start() needs as many times, nav poses, world poses and sigmas")
        for i in np.argsort(t, kind="stable"):
            if not self.window or t[i] > self._newest_t():
                self._append(self._new_keyframe(t[i], nav[i], sig[i]))
            else:
                self.ignored["keyframes"] += 1  # a repeated time
        first = world[np.argmin(t)]
        lin = np.concatenate([first, np.zeros(len(self.extra_keys))])
        prior_sig = [*START_PRIOR_SIGMAS]
        prior_sig += [self.config.bias_prior_sigma] if self.config.bias else []
        prior_sig += [self.config.scale_prior_sigma] if self.config.estimate_scale else []
        self.prior = _Prior(self.window[0].kid, lin, np.diag(1.0 / np.array(prior_sig)), 0 * lin)
        at = {float(ti): i for i, ti in enumerate(t)}
        init = {k.kid: world[at[k.t]] for k in self.window}
        self._attach(parse_range_rows(ranges))
        self._rebuild(init, np.zeros(len(self.extra_keys)))
        self._slide_if_due()

    def _new_keyframe(self, t: float, nav: np.ndarray, sigmas: np.ndarray) -> _Keyframe:
        kf = _Keyframe(self.next_kid, float(t), np.asarray(nav, float), np.asarray(sigmas, float))
        self.next_kid += 1
        return kf

    def _newest_t(self) -> float:
        return self.tail[-1].t if self.tail else self.window[-1].t

    def _append(self, kf: _Keyframe) -> None:
        """An in-order keyframe: a new node once ``node_interval_s`` after the newest node
        (taking the tail as its inner keyframes), else one more tail keyframe."""
        if not self.window or kf.t - self.window[-1].t >= self.config.node_interval_s - _TIME_EPS:
            kf.inner, self.tail = self.tail, []
            self.window.append(kf)
        else:
            self.tail.append(kf)

    def _keyframes(self) -> list[_Keyframe]:
        """Every keyframe of the window, nodes and the rest, in time order (O(window))."""
        out: list[_Keyframe] = []
        for node in self.window:
            out += [*node.inner, node]
        return out + self.tail

    # ------------------------------------------------------------ adding data

    def add(
        self,
        times: ArrayLike,
        poses_n: ArrayLike,
        sigmas: ArrayLike | None = None,
        ranges: Iterable[Sequence[object]] = (),
    ) -> None:
        """Add keyframes (times (n,), VO poses (n, 3) in N, client motion sigmas (n, 3) or NaN)
        and ranges ``(t, station_id, range m[, sigma m])`` in any time order.

        In-order keyframes are chained from the current estimate and added to iSAM2; a keyframe
        older than the newest but inside the window is inserted and the window is rebuilt from
        its prior; older ones are ignored (counted). Ranges wait for the keyframe after them."""
        if not self.window:
            raise ValueError("add() before start()")
        t = np.asarray(times, dtype=float).reshape(-1)
        nav = np.asarray(poses_n, dtype=float).reshape(-1, 3)
        sig = np.full((len(t), 3), np.nan) if sigmas is None else np.asarray(sigmas, dtype=float)
        sig = sig.reshape(-1, 3)
        n_nodes = len(self.window)
        late = False
        for i in np.argsort(t, kind="stable"):
            if t[i] > self._newest_t():
                self._append(self._new_keyframe(t[i], nav[i], sig[i]))
            elif t[i] > self.window[0].t and not any(k.t == t[i] for k in self._keyframes()):
                self._insert(self._new_keyframe(t[i], nav[i], sig[i]))
                late = True
            else:
                self.ignored["keyframes"] += 1
        rows = parse_range_rows(ranges)
        if late:
            self._attach(rows, reassociate=True)
            self._rebuild(self._interpolated_values(), self._extra_values())
        else:
            self._extend(n_nodes, rows)
        self._slide_if_due()

    def _insert(self, kf: _Keyframe) -> None:
        """A late keyframe after the first node: a node where it is ``node_interval_s`` from
        the nodes on either side, else an inner keyframe of the node after it (or the tail)."""
        gap = self.config.node_interval_s - _TIME_EPS
        j = next((i for i, k in enumerate(self.window) if k.t > kf.t), len(self.window))
        after = self.window[j] if j < len(self.window) else None
        behind = after.inner if after is not None else self.tail
        if kf.t - self.window[j - 1].t >= gap and (after is None or after.t - kf.t >= gap):
            kf.inner = [k for k in behind if k.t < kf.t]
            behind[:] = [k for k in behind if k.t > kf.t]
            self.window.insert(j, kf)
        else:
            behind.append(kf)
            behind.sort(key=lambda k: k.t)
        if after is not None:
            after.odometry = None  # its chain changed

    def _extend(self, n_nodes: int, rows: list[RangeRow]) -> None:
        """Add the nodes after the first ``n_nodes`` and new ranges to iSAM2 (the O(1) path)."""
        graph = FactorGraph()
        values = gtsam.Values()
        prev = self.window[n_nodes - 1]
        prev_t = prev.t
        last = self.smoother.isam.calculateEstimatePose2(pose_key(prev.kid))
        fresh = self.window[n_nodes:]
        for kf in fresh:
            motion = self._odometry(prev, kf)
            last = last.compose(gtsam.Pose2(*motion))
            values.insert(pose_key(kf.kid), last)
            graph.add(kf.odometry)
            prev = kf
        new = self._attach(rows)
        if new and self.monitor is not None:
            self._monitor(new, self.window[n_nodes - 1], fresh, values)
        graph.push_back(self._range_graph(new))
        graph.push_back(self._pins(new, values))
        if graph.size() or values.size():
            long_batch = self._newest_t() - prev_t > self.config.extra_after_s
            extra = self.config.extra_iterations if long_batch else 0
            self.smoother.update(graph, values, extra)

    def _odometry(self, a: _Keyframe, b: _Keyframe) -> np.ndarray:
        """Body-frame VO motion from node a to node b (3,); makes (or reuses) ``b``'s VO factor
        from ``a`` with the client's sigmas, else the VO model's, compounded over ``b``'s
        inner keyframes."""
        if b.odometry is None or b.motion is None or b.odometry_from != a.kid:
            chain = [a, *b.inner, b]
            steps, sig = self._steps(chain)
            ka, kb = pose_key(a.kid), pose_key(b.kid)
            if len(steps) == 1:
                motion = steps[0]
                b.odometry = odometry_factor(ka, kb, motion, sig[0], native=True)
            else:
                motion, cov = compound_motion(steps, sig)
                b.odometry = odometry_factor(ka, kb, motion, None, native=True, covariance=cov)
            b.odometry_from, b.motion = a.kid, motion
        return b.motion

    def _steps(self, chain: Sequence[_Keyframe]) -> tuple[np.ndarray, np.ndarray]:
        """VO motions (n, 3) between consecutive keyframes of ``chain`` and their sigmas
        (n, 3): the client's, else the VO model's."""
        steps = relative_motions(np.array([k.nav for k in chain]))
        own = np.array([k.sigmas for k in chain[1:]])
        model = vo_sigmas(steps, self.config.vo_fraction)
        return steps, self.config.vo_scales * np.where(np.isfinite(own), own, model)

    def _monitor(
        self,
        new: Sequence[_Range],
        base: _Keyframe,
        fresh: Sequence[_Keyframe],
        values: gtsam.Values,
    ) -> None:
        """Each new range's innovation against the estimate before it is added
        (:mod:`factors.range_monitor`): the pose of its keyframe as chained by the VO (fresh
        nodes) or estimated, its position covariance carried from ``base``'s marginal."""
        assert self.monitor is not None
        isam = self.smoother.isam
        tangent = {base.kid: self.smoother.marginal_covariance(pose_key(base.kid))}
        prev = base
        for kf in fresh:
            motion, cov = compound_motion(*self._steps([prev, *kf.inner, kf]))
            tangent[kf.kid] = compose_covariance(tangent[prev.kid], motion, cov)
            prev = kf
        extra = self._extra_values()
        bias = float(extra[0]) if self.config.bias else 0.0
        scale = float(extra[-1]) if self.config.estimate_scale else 0.0
        per_station: dict[str, list[tuple[float, float, float, float]]] = {}
        for x in new:
            key = pose_key(x.kid)
            pose = values.atPose2(key) if values.exists(key) else isam.calculateEstimatePose2(key)
            ant = np.asarray(pose.transformFrom(gtsam.Point2(*x.offset)), dtype=float)
            los = ant - np.asarray(self.stations_w[x.row.station_id])
            dist = max(float(np.hypot(*los)), 1e-9)
            cov = tangent.get(x.kid, tangent[base.kid])
            p_xy = tangent_to_world(_pose_array(pose)[None], cov[None])[0][:2, :2]
            u = los / dist
            nu = x.row.range_m - ((1.0 + scale) * dist + bias)
            row = (x.row.t, nu, x.sigma, float(u @ p_xy @ u))
            per_station.setdefault(str(x.row.station_id), []).append(row)
        for sid, rows in per_station.items():
            cols = np.array(rows)  # (n, 4): t, innovation, sigma, common variance
            self.monitor.observe(cols[:, 0].max(), sid, cols[:, 1], cols[:, 2], cols[:, 3].mean())
        self.monitor.forget_before(self._newest_t() - self.config.lag_s)

    def _attach(self, rows: list[RangeRow], reassociate: bool = False) -> list[_Range]:
        """Associate the ranges that have a keyframe after them to the window's keyframes
        (and, with ``reassociate``, every range already in the window). Returns the new ones."""
        cfg = self.config
        known = [r for r in rows if r.station_id in self.stations_w]
        self.ignored["ranges"] += len(rows) - len(known)
        waiting = [(r, s) for r, s in self.pending] + [
            (r, cfg.range_sigma_scale * (r.sigma if np.isfinite(r.sigma) else cfg.default_sigma))
            for r in known
        ]
        if reassociate:
            waiting += [(x.row, x.sigma) for x in self.ranges]
            self.ranges = []
        t_max = self._newest_t() + cfg.time_tolerance
        t_min = self.window[0].t - cfg.time_tolerance
        self.pending = [(r, s) for r, s in waiting if r.t > t_max]
        ready = [(r, s) for r, s in waiting if t_min <= r.t <= t_max]
        self.ignored["ranges"] += len(waiting) - len(self.pending) - len(ready)
        if not ready:
            return []
        # only the keyframes around the ranges: O(batch), not O(window), on the in-order path
        t_lo = min(r.t for r, _ in ready)
        first = len(self.window) - 1
        while first > 0 and self.window[first].t > t_lo:
            first -= 1
        span, owner = self._span(first)
        navs = np.array([k.nav for k in span])
        assoc = associate_ranges(
            np.array([k.t for k in span]),
            navs,
            [r for r, _ in ready],
            tolerance=cfg.time_tolerance,
            max_gap=cfg.max_gap,
        )
        self.ignored["ranges"] += len(assoc.rejected)
        own = np.array([owner[int(k)] for k in assoc.keyframe], dtype=int)
        offsets = _lever_arms(navs[assoc.keyframe], navs[own], assoc.offset_body)
        new = [
            _Range(row, ready[int(i)][1], span[int(k)].kid, off)
            for row, i, k, off in zip(assoc.rows, assoc.row_index, own, offsets, strict=True)
        ]
        self.ranges.extend(new)
        return new

    def _span(self, first: int) -> tuple[list[_Keyframe], list[int]]:
        """The keyframes from node ``first`` on, in time order, and for each the index (in that
        list) of the node its ranges attach to: itself, or the node before it."""
        span: list[_Keyframe] = [self.window[first]]
        owner = [0]
        last = 0
        for node in self.window[first + 1 :]:
            span += node.inner
            owner += [last] * len(node.inner)
            span.append(node)
            last = len(span) - 1
            owner.append(last)
        span += self.tail
        owner += [last] * len(self.tail)
        return span, owner

    def _range_graph(self, ranges: Sequence[_Range]) -> gtsam.NonlinearFactorGraph:
        """The range factors of ``ranges`` (made once per range, then reused)."""
        fresh = [x for x in ranges if x.factor is None]
        if fresh and self.native:
            for x in fresh:
                x.factor = native_range_factor(
                    pose_key(x.kid),
                    station_key(self._station_slot[x.row.station_id]),
                    x.row.range_m,
                    range_noise(x.sigma, self.config.robust),
                    bias_key(0) if self.config.bias else None,
                    x.offset,
                )
        elif fresh:
            assoc = RangeAssociation(
                tuple(x.row for x in fresh),
                np.arange(len(fresh)),
                np.array([x.kid for x in fresh], dtype=int),
                np.array([x.offset for x in fresh], dtype=float).reshape(-1, 2),
            )
            slots: dict[Hashable, int] = {"shared": 0} if self.config.bias else {}
            sig = np.array([x.sigma for x in fresh])
            made = range_factors(
                assoc,
                self.stations_w,
                sig,
                slots,
                self.config.robust,
                scale=self.config.estimate_scale,
            )
            assert isinstance(made, FactorGraph)
            for x, factor in zip(fresh, made._held, strict=True):
                x.factor = factor
        graph = FactorGraph()
        for x in ranges:
            graph.add(x.factor)
        return graph

    def _pins(self, ranges: Sequence[_Range], values: gtsam.Values) -> gtsam.NonlinearFactorGraph:
        """Native ranges: the station variables of ``ranges`` that the current iSAM2 does not
        hold yet, pinned at their coordinates (their values go into ``values``)."""
        graph = gtsam.NonlinearFactorGraph()
        if not self.native:
            return graph
        for x in ranges:
            slot = self._station_slot[x.row.station_id]
            if slot not in self._pinned:
                self._pinned.add(slot)
                xy = np.array(self.stations_w[x.row.station_id])
                values.insert(station_key(slot), xy)
                graph.add(station_pin(station_key(slot), xy))
        return graph

    def _insert_extra(self, values: gtsam.Values, key: int, value: float) -> None:
        """A bias or scale value: a ``double`` for native ranges, else a 1-vector."""
        values.insert(key, float(value) if self.native else np.array([float(value)]))

    # ------------------------------------------------------------ the window

    def _prior_factor(self) -> gtsam.NonlinearFactor:
        """The marginalised past as a ``LinearContainerFactor`` on (first pose, bias, scale)."""
        assert self.prior is not None
        p = self.prior
        keys = [pose_key(p.kid), *self.extra_keys]
        dims = [3] + [1] * len(self.extra_keys)
        cols = np.cumsum([0, *dims])
        blocks: list[Any] = []
        for key, a, b in zip(keys, cols[:-1], cols[1:], strict=True):
            blocks += [key, p.r[:, a:b]]
        model = gtsam.noiseModel.Unit.Create(len(p.d))
        jf = gtsam.JacobianFactor(*blocks, p.d.reshape(-1, 1), model)  # type: ignore[call-overload]
        lin = gtsam.Values()
        lin.insert(keys[0], gtsam.Pose2(*p.lin[:3]))
        for j, key in enumerate(self.extra_keys):
            self._insert_extra(lin, key, p.lin[3 + j])
        return gtsam.LinearContainerFactor(jf, lin)

    def _window_graph(self, keyframes: Sequence[_Keyframe]) -> gtsam.NonlinearFactorGraph:
        """The prior, the VO factors between consecutive ``keyframes`` and their ranges."""
        graph = FactorGraph()
        graph.add(self._prior_factor())
        for a, b in zip(keyframes[:-1], keyframes[1:], strict=True):
            self._odometry(a, b)
            graph.add(b.odometry)
        kids = {k.kid for k in keyframes}
        graph.push_back(self._range_graph([x for x in self.ranges if x.kid in kids]))
        return graph

    def _rebuild(self, poses: Mapping[int, np.ndarray], extra: np.ndarray) -> None:
        """A fresh iSAM2 on the window from the prior and initial values (the checkpoint)."""
        values = gtsam.Values()
        for k in self.window:
            values.insert(pose_key(k.kid), gtsam.Pose2(*poses[k.kid]))
        for j, key in enumerate(self.extra_keys):
            self._insert_extra(values, key, extra[j])
        self._values_at_rebuild = {k.kid: np.asarray(poses[k.kid], float) for k in self.window}
        self._extra_at_rebuild = np.asarray(extra, dtype=float).copy()
        self.smoother = IncrementalSmoother(self._params())
        self._pinned = set()
        graph = self._window_graph(self.window)
        kids = {k.kid for k in self.window}
        graph.push_back(self._pins([x for x in self.ranges if x.kid in kids], values))
        self.smoother.update(graph, values)
        self.rebuilds += 1
        self._checkpoint = self._snapshot()

    def _slide_if_due(self) -> None:
        """Marginalise the keyframes older than the lag once the window spans lag + hop."""
        cfg = self.config
        if self.window[-1].t - self.window[0].t <= cfg.lag_s + cfg.hop:
            return
        cut = self.window[-1].t - cfg.lag_s
        n_old = min(sum(1 for k in self.window if k.t < cut), len(self.window) - _MIN_WINDOW)
        if n_old <= 0:
            return
        estimate = self.smoother.isam.calculateEstimate()
        poses = {k.kid: _pose_array(estimate.atPose2(pose_key(k.kid))) for k in self.window}
        extra = self._extra_values(estimate)
        old, kept = self.window[:n_old], self.window[n_old:]
        self.prior = self._marginal(old, kept[0], estimate)
        leaving = _entries([*old, kept[0]], [])[:-1]  # old nodes and every keyframe before kept[0]
        for (k, _, _), pose in zip(leaving, _placed(leaving, poses), strict=True):
            self._final.append((k.t, pose))
            self._reported.pop(k.kid, None)
        kept[0].inner = []
        old_ids = {k.kid for k in old}
        self.ranges = [x for x in self.ranges if x.kid not in old_ids]
        self.window = kept
        self._rebuild(poses, extra)

    def _marginal(self, old: list[_Keyframe], first: _Keyframe, estimate: gtsam.Values) -> _Prior:
        """Eliminate ``old`` keyframes from the factors touching them: the dense factor left on
        (``first``'s pose, bias, scale), linearised at ``estimate``."""
        graph = self._window_graph([*old, first])
        old_keys = {pose_key(k.kid) for k in old}
        sub = gtsam.NonlinearFactorGraph()
        pinned = {station_key(slot): slot for slot in self._pinned}
        stations: set[int] = set()
        for i in range(graph.size()):
            if any(key in old_keys for key in graph.at(i).keys()):
                sub.add(graph.at(i))
                stations |= {key for key in graph.at(i).keys() if key in pinned}
        for key in sorted(stations):  # pinned: eliminated with the old poses
            sub.add(station_pin(key, self.stations_w[self._slot_station[pinned[key]]]))
        linear = sub.linearize(estimate)
        ordering = gtsam.Ordering()
        for k in old:
            ordering.push_back(pose_key(k.kid))
        for key in sorted(stations):
            ordering.push_back(key)
        _, remaining = linear.eliminatePartialMultifrontal(ordering)
        keep = gtsam.Ordering()
        keep.push_back(pose_key(first.kid))
        for key in self.extra_keys:
            keep.push_back(key)
        a, b = remaining.jacobian(keep)
        n = a.shape[1]
        r = np.asarray(np.linalg.qr(np.column_stack([a, b]), mode="r"))
        if r.shape[0] < n:  # cannot happen: the prior has full rank
            raise RuntimeError("marginal prior is rank deficient")
        lin = np.concatenate(
            [_pose_array(estimate.atPose2(pose_key(first.kid))), self._extra_values(estimate)]
        )
        return _Prior(first.kid, lin, r[:n, :n].copy(), r[:n, n].copy())

    def _extra_values(self, estimate: gtsam.Values | None = None) -> np.ndarray:
        """Current bias and scale values (those in use)."""
        if self.native:  # a double each
            if estimate is None:
                isam = self.smoother.isam
                return np.array([isam.calculateEstimateDouble(k) for k in self.extra_keys])
            return np.array([estimate.atDouble(k) for k in self.extra_keys])
        if estimate is None:
            isam = self.smoother.isam
            return np.array([isam.calculateEstimateVector(k)[0] for k in self.extra_keys])
        return np.array([estimate.atVector(k)[0] for k in self.extra_keys])

    def _interpolated_values(self) -> dict[int, np.ndarray]:
        """Initial values for a rebuild after late keyframes: the current estimate where known,
        new keyframes chained by VO from the keyframe before them."""
        estimate = self.smoother.isam.calculateEstimate()
        out: dict[int, np.ndarray] = {}
        prev: _Keyframe | None = None
        for k in self.window:
            if estimate.exists(pose_key(k.kid)):
                out[k.kid] = _pose_array(estimate.atPose2(pose_key(k.kid)))
            else:
                assert prev is not None  # the first window keyframe is always known
                step = gtsam.Pose2(*relative_motions(np.vstack([prev.nav, k.nav]))[0])
                out[k.kid] = _pose_array(gtsam.Pose2(*out[prev.kid]).compose(step))
            prev = k
        return out

    # ------------------------------------------------------------ reading

    def current(self) -> tuple[float, np.ndarray, np.ndarray]:
        """The newest keyframe: ``(t s, pose (3,) in W, covariance (3, 3) in W axes)``; after
        the newest node, carried from it by the VO and its covariance."""
        node = self.window[-1]
        pose = _pose_array(self.smoother.isam.calculateEstimatePose2(pose_key(node.kid)))
        tangent = self.smoother.marginal_covariance(pose_key(node.kid))
        if self.tail:
            motion, cov = compound_motion(*self._steps([node, *self.tail]))
            pose = place(pose, node.nav, self.tail[-1].nav)[0]
            tangent = compose_covariance(tangent, motion, cov)
        return self._newest_t(), pose, tangent_to_world(pose[None], tangent[None])[0]

    def optimality_gap(self) -> float:
        """The window's cost at the smoother's estimate minus the cost Levenberg-Marquardt
        reaches on the same factors started there (0 at the optimum; a convergence check for
        diagnostics and benchmarks: it solves the window in batch, O(window))."""
        factors = self.smoother.isam.getFactorsUnsafe()
        graph = gtsam.NonlinearFactorGraph()
        for i in range(factors.size()):
            if factors.exists(i):
                graph.push_back(factors.at(i))
        estimate = self.smoother.isam.calculateEstimate()
        optimum = gtsam.LevenbergMarquardtOptimizer(graph, estimate).optimize()
        return float(graph.error(estimate) - graph.error(optimum))

    def bias(self) -> float:
        """The shared range bias, metres (0.0 when not estimated)."""
        return float(self._extra_values()[0]) if self.config.bias else 0.0

    def scale(self) -> float:
        """The range scale error ``k`` (0.0 when not estimated)."""
        return float(self._extra_values()[-1]) if self.config.estimate_scale else 0.0

    def drain_rows(
        self, tolerance_m: float | None = None, refresh: bool | None = None
    ) -> list[tuple[float, np.ndarray]]:
        """``(t, world pose (3,))`` of the keyframes to (re)store, in time order: new keyframes,
        keyframes that left the window (their final smoothed pose) and, on a refresh, every
        window keyframe whose estimate moved by more than ``tolerance_m`` (default
        :data:`ROW_TOLERANCE_M`; heading: that over 10 m) since it was last reported.

        ``refresh=None`` refreshes after each window rebuild and otherwise at most every
        ``config.refresh_s`` seconds of drive time, so that a store of the trajectory writes
        O(new keyframes) rows per update and is never staler than that (O(window) work)."""
        tol = ROW_TOLERANCE_M if tolerance_m is None else float(tolerance_m)
        out = list(self._final)
        self._final = []
        newest = self.window[-1].t
        if refresh is None:
            due = newest - self._refreshed_t >= self.config.refresh_s
            refresh = due or self.rebuilds != self._refreshed_rebuilds
        chosen = _entries(self.window, self.tail) if refresh else self._unreported()
        if not chosen:
            return sorted(out, key=lambda r: r[0])
        kids = np.array([e[0].kid for e in chosen])
        times = np.array([e[0].t for e in chosen])
        nodes = {int(e[1].kid) for e in chosen} | {int(e[2].kid) for e in chosen if e[2]}
        ids = np.array(sorted(nodes))
        at = self._window_array(ids) if refresh else self._poses_of(ids)
        poses = _placed(chosen, dict(zip(ids.tolist(), at, strict=True)))
        held = np.array([self._reported.get(int(k), (np.nan,) * 3) for k in kids], dtype=float)
        moved = ~(
            (np.hypot(*(poses[:, :2] - held[:, :2]).T) <= tol)
            & (np.abs(wrap_angle(poses[:, 2] - held[:, 2])) <= tol / 10.0)
        )
        for i in np.flatnonzero(moved):
            self._reported[int(kids[i])] = poses[i]
            out.append((float(times[i]), poses[i]))
        if refresh:
            self._refreshed_t, self._refreshed_rebuilds = newest, self.rebuilds
        return sorted(out, key=lambda r: r[0])

    def _unreported(self) -> list[_Entry]:
        """The entries of the keyframes after the newest reported one (new keyframes are at the
        end; a late one makes a rebuild, which refreshes every row)."""
        out: list[_Entry] = []
        last = self.window[-1]
        for k in reversed(self.tail):
            if k.kid in self._reported:
                return out[::-1]
            out.append((k, last, None))
        for i in range(len(self.window) - 1, -1, -1):
            node = self.window[i]
            prev = self.window[i - 1] if i else None
            for k, a, b in [(node, node, None)] + [_inner(k, prev, node) for k in node.inner[::-1]]:
                if k.kid in self._reported:
                    return out[::-1]
                out.append((k, a, b))
        return out[::-1]

    def _poses_of(self, kids: np.ndarray) -> np.ndarray:
        """(n, 3) current world poses of a few keyframes (``calculateEstimatePose2`` each)."""
        isam = self.smoother.isam
        return np.array([_pose_array(isam.calculateEstimatePose2(pose_key(int(k)))) for k in kids])

    def _window_array(self, kids: np.ndarray) -> np.ndarray:
        """(W, 3) current world poses of keyframes ``kids`` (one C++ extraction)."""
        values = gtsam.utilities.allPose2s(self.smoother.isam.calculateEstimate())
        index = {int(gtsam.Symbol(key).index()): i for i, key in enumerate(values.keys())}
        array = gtsam.utilities.extractPose2(values).reshape(-1, 3)
        return array[[index[int(k)] for k in kids]]

    def window_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """``(times (W,), world poses (W, 3))`` of the window's keyframes, nodes and those
        between them, in time order (O(window))."""
        entries = _entries(self.window, self.tail)
        kids = np.array([k.kid for k in self.window])
        nodes = dict(zip(kids.tolist(), self._window_array(kids), strict=True))
        return np.array([e[0].t for e in entries]), _placed(entries, nodes)

    # ------------------------------------------------------------ checkpoints

    def checkpoint(self) -> dict[str, Any]:
        """The smoother's state at its last rebuild (``rebuilds`` counts them), from which
        :meth:`from_state` builds an identical smoother; adding the data that came after it
        gives the same estimates as this smoother. JSON-able, floats exact. O(window)."""
        return self._checkpoint

    def _snapshot(self) -> dict[str, Any]:
        assert self.prior is not None
        p = self.prior
        return {
            "next_kid": self.next_kid,
            "ignored": dict(self.ignored),
            "prior": {"kid": p.kid, "lin": p.lin.tolist(), "r": p.r.tolist(), "d": p.d.tolist()},
            "keyframes": _keyframes_state(self._keyframes()),
            "nodes": [k.kid for k in self.window],
            "ranges": [
                [x.row.t, x.row.station_id, x.row.range_m, _nan_float(x.row.sigma), x.sigma]
                + [x.kid, x.offset.tolist()]
                for x in self.ranges
            ],
            "pending": [
                [r.t, r.station_id, r.range_m, _nan_float(r.sigma), s] for r, s in self.pending
            ],
            "values": [[k, v.tolist()] for k, v in self._values_at_rebuild.items()],
            "extra": self._extra_at_rebuild.tolist(),
            "monitor": self.monitor.state() if self.monitor is not None else None,
        }

    @classmethod
    def from_state(
        cls, stations_w: Mapping[Any, ArrayLike], config: FixedLagConfig, state: Mapping[str, Any]
    ) -> FixedLagFusion:
        """Rebuild a smoother from :meth:`checkpoint`; the window's rows are reported
        by the next :meth:`drain_rows`."""
        fl = cls(stations_w, config)
        fl.next_kid = int(state["next_kid"])
        fl.ignored = {k: int(v) for k, v in state["ignored"].items()}
        p = state["prior"]
        fl.prior = _Prior(int(p["kid"]), np.array(p["lin"]), np.array(p["r"]), np.array(p["d"]))
        if "keyframes" in state:
            fl.window, fl.tail = _nodes_of(_keyframes_of(state["keyframes"]), state["nodes"])
        else:  # a checkpoint of a release before node_interval_s: every keyframe a node
            fl.window = [_kf_of(row) for row in state["window"]]
        fl.ranges = [
            _Range(RangeRow(t, sid, rng, _from_nan(own)), float(s), int(kid), np.array(off))
            for t, sid, rng, own, s, kid, off in state["ranges"]
        ]
        fl.pending = [
            (RangeRow(t, sid, rng, _from_nan(own)), float(s))
            for t, sid, rng, own, s in state["pending"]
        ]
        values = {int(k): np.array(v, float) for k, v in state["values"]}
        fl._rebuild(values, np.array(state["extra"], dtype=float))
        fl.rebuilds = 0
        if state.get("monitor") is not None and fl.monitor is not None:
            fl.monitor = RangeMonitor.from_state(state["monitor"])
        return fl


def _lever_arms(at: np.ndarray, owner: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """(n, 2) body-frame positions in the owner keyframes (N poses ``owner`` (n, 3)) of points
    at ``offset`` (n, 2) in the body frames of keyframes ``at`` (n, 3)."""
    c, s = np.cos(at[:, 2]), np.sin(at[:, 2])
    px = at[:, 0] + c * offset[:, 0] - s * offset[:, 1] - owner[:, 0]
    py = at[:, 1] + s * offset[:, 0] + c * offset[:, 1] - owner[:, 1]
    c, s = np.cos(owner[:, 2]), np.sin(owner[:, 2])
    return np.column_stack([c * px + s * py, -s * px + c * py])


_Entry = tuple[_Keyframe, _Keyframe, "_Keyframe | None"]
"""A keyframe, the node it is placed from and the node after it (None: itself, or the tail)."""


def _inner(k: _Keyframe, before: _Keyframe | None, node: _Keyframe) -> _Entry:
    return (k, before, node) if before is not None else (k, node, None)


def _entries(nodes: Sequence[_Keyframe], tail: Sequence[_Keyframe]) -> list[_Entry]:
    """Every keyframe of ``nodes`` (their inner keyframes included) and ``tail``, in time
    order, with the nodes they are placed from."""
    out: list[_Entry] = []
    prev: _Keyframe | None = None
    for node in nodes:
        out += [_inner(k, prev, node) for k in node.inner]
        out.append((node, node, None))
        prev = node
    return out + [(k, nodes[-1], None) for k in tail]


def _placed(entries: Sequence[_Entry], nodes: Mapping[int, np.ndarray]) -> np.ndarray:
    """World poses (n, 3) of ``entries`` from their nodes' world poses ``nodes`` (kid -> (3,)):
    a node its own, another keyframe placed by VO from the node before and after it, blended
    by time (:mod:`factors.decimation`)."""
    out = np.array([nodes[a.kid] for _, a, _ in entries], dtype=float).reshape(-1, 3)
    moved = [i for i, (k, a, _) in enumerate(entries) if k is not a]
    if not moved:
        return out
    kf = np.array([entries[i][0].nav for i in moved])
    a_nav = np.array([entries[i][1].nav for i in moved])
    fwd = place(out[moved], a_nav, kf)
    b = [entries[i][2] or entries[i][1] for i in moved]
    bwd = place(np.array([nodes[x.kid] for x in b]), np.array([x.nav for x in b]), kf)
    t_a = np.array([entries[i][1].t for i in moved])
    t_b = np.array([x.t for x in b])
    t_k = np.array([entries[i][0].t for i in moved])
    weight = np.where(t_b > t_a, (t_k - t_a) / np.where(t_b > t_a, t_b - t_a, 1.0), 0.0)
    out[moved] = blend(fwd, bwd, weight)
    return out


def _keyframes_state(kfs: Sequence[_Keyframe]) -> dict[str, list[Any]]:
    """Keyframes as JSON-able columns (one ``tolist`` per column, not per keyframe: a 10 Hz
    window holds hundreds)."""
    sig = np.array([k.sigmas for k in kfs], dtype=float).reshape(-1, 3)
    return {
        "kid": [k.kid for k in kfs],
        "t": [k.t for k in kfs],
        "nav": np.array([k.nav for k in kfs], dtype=float).reshape(-1, 3).tolist(),
        "sigmas": [[v if math.isfinite(v) else None for v in row] for row in sig.tolist()],
    }


def _keyframes_of(cols: Mapping[str, Any]) -> list[_Keyframe]:
    sig = np.array(cols["sigmas"], dtype=float).reshape(-1, 3)  # None -> NaN
    nav = np.array(cols["nav"], dtype=float).reshape(-1, 3)
    return [
        _Keyframe(int(kid), float(t), nav[i], sig[i])
        for i, (kid, t) in enumerate(zip(cols["kid"], cols["t"], strict=True))
    ]


def _nodes_of(
    kfs: list[_Keyframe], node_kids: Sequence[int]
) -> tuple[list[_Keyframe], list[_Keyframe]]:
    """``(nodes with their inner keyframes, tail)`` from keyframes in time order."""
    nodes: list[_Keyframe] = []
    pending: list[_Keyframe] = []
    wanted = set(node_kids)
    for k in kfs:
        if k.kid in wanted:
            k.inner, pending = pending, []
            nodes.append(k)
        else:
            pending.append(k)
    return nodes, pending


def _kf_of(row: Sequence[Any]) -> _Keyframe:
    """A node from a checkpoint of a release before ``node_interval_s``."""
    kid, t, nav, sig = row[:4]
    return _Keyframe(int(kid), float(t), np.array(nav, float), _from_nan_list(sig))


def _pose_array(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def _nan_float(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _from_nan(x: float | None) -> float:
    return float("nan") if x is None else float(x)


def _from_nan_list(a: Sequence[float | None]) -> np.ndarray:
    return np.array([_from_nan(v) for v in a], dtype=float)
