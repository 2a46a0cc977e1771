"""One call for a whole drive: anchors, frame alignment, fusion and integrity (Eq. 7–17).

:func:`solve_session` takes a session's keyframe poses in N and its single-link ranges, and
returns a :class:`SessionResult` that the REST service serialises with ``to_dict()``:

1. each range is attached to a keyframe by time (:mod:`factors.association`);
2. each station heard is located in N (Eq. 7–12, :func:`factors.estimate_anchor`);
3. two or more anchored stations give ``T_NW`` (Eq. 14); one gives ``ambiguous``, none ``no_fix``;
4. the coarse world trajectory (Eq. 15–16) initialises the fusion of ranges and VO (Eq. 17);
5. residual tests and protection levels (:mod:`factors.integrity`).
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from singlelink.factors.alignment import Alignment, AmbiguityCircle, FrameTransform, align_frames
from singlelink.factors.anchor import estimate_anchor
from singlelink.factors.association import RangeAssociation, associate_ranges, validate_keyframes
from singlelink.factors.fault_detection import fusion_fault_tests
from singlelink.factors.fixed_lag import FixedLagConfig, FixedLagFusion
from singlelink.factors.fusion import (
    BiasMode,
    FusionResult,
    component_groups,
    dead_reckoning_covariances,
    fuse,
    odometry_sigmas,
    vo_groups,
)
from singlelink.factors.integrity import IntegrityReport, check_integrity, global_chi2
from singlelink.factors.linear_system import RowSelection, WhitenedSystem
from singlelink.factors.noise_calibration import (
    MODEL_PRIOR_DOF,
    PRIOR_DOF,
    RANGES,
    VO_HEADING,
    VO_TRANSLATION,
    Calibration,
    NoiseEstimate,
    NoiseLevels,
    restricted_log_likelihood,
)
from singlelink.factors.robust import HUBER_K
from singlelink.factors.se2 import relative_motions

SessionStatus = Literal["resolved", "ambiguous", "no_fix"]
Initialization = Literal["auto", "coarse", "chained"]
SCALE_SIGNIFICANCE = 3.0  # estimate_scale="auto": a scale error is kept beyond this many sigmas
CALIBRATION_ITERATIONS = 8  # solves at most per start, to settle the noise levels
CALIBRATION_TOLERANCE = 0.05  # variance factors this close to 1 have settled
#: VO sigma multipliers the calibration starts from, in turn, while the likelihood rises
VO_STARTS = (1.0, 10.0, 100.0)
#: LM iterations of an anchor search: a weakly observed bias is a long ridge along the range
#: (148 iterations on one 120 s drive of the integrity tests)
ANCHOR_ITERATIONS = 300
#: metres: the prior on an anchor's range bias (a radio errs additively by a few metres at
#: most). Without one a near-straight window can never separate the bias from the range and
#: the paper's two-station drive leaves its second station unplaced; with it, 0 misleading
#: answers in 4,000 near-straight windows with biases of 0.5-3 m.
ANCHOR_BIAS_PRIOR_SIGMA = 2.0
#: seconds: a station unheard this long has left contact; its next range opens a new contact
#: window (the anchor search locates a station from its first window, :func:`anchor_windows`)
CONTACT_GAP_S = 5.0
#: contact windows an anchor search grows through, one at a time, before it takes all the
#: station's ranges
ANCHOR_WINDOWS = 3
#: sigma scales of a solve (range, VO translation, VO heading): the calibration's groups
Levels = tuple[float, float, float]
_GROUPS = (RANGES, VO_TRANSLATION, VO_HEADING)
#: two-sided false-alarm probability of the test that keeps carried noise levels: a rejection
#: only costs the calibration's iterations, so the test is made sensitive
LEVELS_TEST_RISK = 0.01
CHAIN_AFTER_S = 60.0  # auto initialisation: drives longer than this also start from a chain

DEFAULT_SIGMA_RANGE = 0.5  # metres, when neither the call nor the rows give one
_SIGMA_FLOOR = 1e-3  # metres


@dataclass(frozen=True)
class AnchorSummary:
    """A station located in N (Eq. 12), as the session used it.

    Attributes:
        station_id: the station.
        status: ``ok``, ``not_observable`` or ``insufficient_data`` (from the anchor estimator).
        position_n: (2,) metres in N (NaN unless ``ok``).
        covariance_n: (2, 2) m² (NaN unless ``ok``).
        n_ranges: ranges to this station that were used.
        t_first, t_last: first and last range time, seconds.
    """

    station_id: Hashable
    status: str
    position_n: np.ndarray
    covariance_n: np.ndarray
    n_ranges: int
    t_first: float
    t_last: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "station_id": str(self.station_id),
            "status": self.status,
            "position_n": _floats(self.position_n),
            "covariance_n": _floats(self.covariance_n),
            "n_ranges": self.n_ranges,
            "t_first": float(self.t_first),
            "t_last": float(self.t_last),
        }


@dataclass(frozen=True)
class SessionResult:
    """Everything :func:`solve_session` found (frames: N the session's, W the world).

    Attributes:
        status: ``resolved`` (world poses available), ``ambiguous`` (one station: the vehicle
            is on a circle around it, see ``ambiguity``) or ``no_fix`` (no usable station).
        message: why, in words.
        anchors: station id → :class:`AnchorSummary`.
        transform: ``T_NW`` from the anchors (Eq. 14) with its covariance, or ``None``.
        world_poses: (K, 3) fused ``(x, y, phi)`` in W (NaN unless resolved).
        world_covariances: (K, 3, 3) in W axes (NaN unless resolved), the ones the protection
            levels are computed from: linearised with each station moved to the 1e-7 bound of
            its pass's ranges (:mod:`factors.range_fold`), which holds where the route crosses
            a station and over-covers at 95 % there.
        accuracy_covariances: (K, 3, 3) linearised at the estimate, for 95 % ellipses
            (94.0 % of simulated poses inside, bench/results/integrity.md; 97.3 % inside
            ``world_covariances``, docs/integrity.md); ``None`` unless resolved with covariances
            and ``accuracy_covariances``.
        nav_poses: (K, 3) the fused trajectory expressed in N by ``transform`` (the anchors'
            Eq. 14 estimate; NaN unless resolved).
        bias: station id or ``"shared"`` → range bias, metres; ``bias_sigma`` its 1-sigma.
        scale: the range scale error ``k`` (ranges read ``(1 + k)`` times the distance; 0.0
            unless ``estimate_scale``); ``scale_sigma`` its 1-sigma (NaN when not estimated).
        residuals: range residual statistics (metres: rms, mean, max_abs; chi2, dof).
        integrity: the residual tests and protection levels, or ``None`` unless resolved.
        ambiguity: the circle of possible positions when one station was heard.
        rejected: ``(range row index, reason)`` for ranges not used.
        noise: the range and VO noise levels estimated from the residuals
            (:class:`factors.noise_calibration.NoiseEstimate`), or ``None`` when not calibrated.
        association: the ranges the fusion holds (its factors ``K - 1 + i``), and ``system``
            its whitened linearisation at the solution: what the evidence about a station the
            session used is computed from without it (:mod:`factors.station_survey`). None
            unless resolved; not in :meth:`to_dict`.
    """

    status: SessionStatus
    message: str
    anchors: dict[Hashable, AnchorSummary]
    transform: FrameTransform | None
    world_poses: np.ndarray
    world_covariances: np.ndarray
    nav_poses: np.ndarray
    bias: dict[Hashable, float] = field(default_factory=dict)
    bias_sigma: dict[Hashable, float] = field(default_factory=dict)
    scale: float = 0.0
    scale_sigma: float = float("nan")
    residuals: dict[str, Any] = field(default_factory=dict)
    integrity: IntegrityReport | None = None
    ambiguity: AmbiguityCircle | None = None
    alignment: Alignment | None = None
    rejected: tuple[tuple[int, str], ...] = ()
    noise: NoiseEstimate | None = None
    association: RangeAssociation | None = None
    system: WhitenedSystem | None = None
    accuracy_covariances: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable form (lists, floats, str; NaN stays NaN → use a JSON encoder
        that maps it to null)."""
        return {
            "status": self.status,
            "message": self.message,
            "anchors": {str(k): a.to_dict() for k, a in self.anchors.items()},
            "transform": self.transform.to_dict() if self.transform else None,
            "world_poses": _floats(self.world_poses),
            "world_covariances": _floats(self.world_covariances),
            "accuracy_covariances": None
            if self.accuracy_covariances is None
            else _floats(self.accuracy_covariances),
            "nav_poses": _floats(self.nav_poses),
            "bias": {str(k): float(v) for k, v in self.bias.items()},
            "bias_sigma": {str(k): float(v) for k, v in self.bias_sigma.items()},
            "scale": float(self.scale),
            "scale_sigma": float(self.scale_sigma),
            "residuals": self.residuals,
            "integrity": self.integrity.to_dict() if self.integrity else None,
            "ambiguity": self.ambiguity.to_dict() if self.ambiguity else None,
            "rejected": [[int(i), str(r)] for i, r in self.rejected],
            "noise": self.noise.to_dict() if self.noise else None,
        }


def _floats(a: ArrayLike) -> Any:
    return np.asarray(a, dtype=float).tolist()


def range_sigmas(
    association: RangeAssociation, sigma_range: float | None, sigma_fraction: float
) -> np.ndarray:
    """(M,) range sigmas, metres: the row's own sigma if given, else
    ``hypot(sigma_range, sigma_fraction * range)`` (``sigma_range`` defaults to
    ``DEFAULT_SIGMA_RANGE`` when ``sigma_fraction`` is 0, else to 0), floored at 1 mm."""
    base = sigma_range
    if base is None:
        base = DEFAULT_SIGMA_RANGE if sigma_fraction <= 0.0 else 0.0
    model = np.hypot(base, sigma_fraction * association.ranges)
    own = association.sigmas
    return np.maximum(np.where(np.isfinite(own), own, model), _SIGMA_FLOOR)


def anchor_windows(
    times: ArrayLike, gap_s: float = CONTACT_GAP_S, windows: int = ANCHOR_WINDOWS
) -> list[np.ndarray]:
    """The range sets an anchor search tries for one station, in turn, until one locates it:
    its first contact window, the first two, ... the first ``windows``, then all its ranges.

    A contact window ends where the station goes unheard for more than ``gap_s`` seconds. An
    anchor is a position in N relative to the VO poses of its ranges, so it is only as good as
    the VO between them: on Plaza2 at R = 20 m, stations heard again 300 s later were placed
    34 m from where their first contact puts them, each with a 0.3 m sigma (the VO model knows
    nothing of the wheel odometry's heading-rate bias), and no two of them agreed with the
    stations' coordinates (alignment chi2 465,000 on 3 dof).

    Args:
        times: (M,) the station's range times, seconds, in the order of its rows.

    Returns:
        Index arrays into ``times`` (sorted by time), each a superset of the one before; the
        last is every index.
    """
    t = np.asarray(times, dtype=float).reshape(-1)
    order = np.argsort(t, kind="stable")
    ends = np.flatnonzero(np.diff(t[order]) > gap_s) + 1  # where each later window starts
    out = [np.sort(order[:e]) for e in ends[:windows]]
    return out + [np.sort(order)]


def _locate_anchors(
    association: RangeAssociation,
    positions: np.ndarray,
    sigmas: np.ndarray,
    motions: np.ndarray,
    motion_sigmas: np.ndarray,
    joint: bool,
    robust: bool,
    bias: bool,
    cache: AnchorCache | None,
) -> dict[Hashable, AnchorSummary]:
    """Every station heard, located in N from the first of its :func:`anchor_windows` that
    places it (or the last tried); ``positions`` (M, 2) are the ranges' keyframe positions."""
    anchors: dict[Hashable, AnchorSummary] = {}
    times, ranges, keyframe = association.times, association.ranges, association.keyframe
    rows_of: dict[Hashable, list[int]] = {}
    for i, sid in enumerate(association.station_ids):
        rows_of.setdefault(sid, []).append(i)
    for sid, rows in rows_of.items():
        mine = np.array(rows)
        locate = _locate_station if cache is None else partial(cache.locate, sid)
        for window in anchor_windows(times[mine]):
            m = mine[window]
            status, pos, cov = locate(
                positions[m], ranges[m], sigmas[m], keyframe[m],
                motions, motion_sigmas, joint, robust, bias,
            )  # fmt: skip
            if status == "ok":
                break
        tm = times[m]
        anchors[sid] = AnchorSummary(sid, status, pos, cov, len(m), tm.min(), tm.max())
    if cache is not None:
        cache.end_solve()
    return anchors


def _locate_station(
    positions: np.ndarray,
    ranges: np.ndarray,
    sigmas: np.ndarray,
    keyframes: np.ndarray,
    motions: np.ndarray,
    motion_sigmas: np.ndarray,
    joint: bool,
    robust: bool,
    bias: bool = False,
) -> tuple[str, np.ndarray, np.ndarray]:
    """Locate one station in N: ``(status, position (2,), covariance (2, 2))``.

    With ``bias`` the window's range bias is estimated, with a zero-mean prior of
    ``ANCHOR_BIAS_PRIOR_SIGMA``; its uncertainty stays in the covariance and in the mirror
    test, so a biased radio does not yield a confident anchor about the bias away from the
    station (bench/results/anchor_integrity.md)."""
    kwargs: dict[str, Any] = {}
    if joint:
        lo, hi = int(keyframes.min()), int(keyframes.max())
        kwargs["odometry"] = (motions[lo:hi], motion_sigmas[lo:hi], keyframes - lo)
    est = estimate_anchor(
        positions, ranges, sigmas, robust="huber" if robust else None, estimate_bias=bias,
        bias_prior_sigma=ANCHOR_BIAS_PRIOR_SIGMA if bias else None,
        max_iterations=ANCHOR_ITERATIONS, **kwargs,
    )  # fmt: skip
    if est.status != "ok" or not est.converged:
        return est.status if est.status != "ok" else "not_converged", _nan(2), _nan(2, 2)
    return "ok", np.asarray(est.position, dtype=float), np.asarray(est.covariance, dtype=float)


class AnchorCache:
    """Per-station memo of :func:`_locate_station` for repeated solves of one growing session.

    An anchor is a deterministic function of its inputs (the contact window's keyframe
    positions, ranges and sigmas, the robust flag, and in joint mode the window's VO motions),
    so a station whose inputs are byte-for-byte those of the last solve gets the stored answer:
    identical to recomputing it. Per station only the entries of the latest solve are kept
    (one per range set of :func:`anchor_windows` tried): a station still in contact changes at
    every solve; a located first window does not."""

    def __init__(self) -> None:
        self._entries: dict[Hashable, dict[tuple[Any, ...], tuple[str, np.ndarray, np.ndarray]]]
        self._entries = {}
        self._fresh: dict[Hashable, dict[tuple[Any, ...], tuple[str, np.ndarray, np.ndarray]]]
        self._fresh = {}
        self.hits = 0
        self.misses = 0

    def locate(self, station_id: Hashable, *args: Any) -> tuple[str, np.ndarray, np.ndarray]:
        """``_locate_station(*args)``, from the memo when its inputs are unchanged."""
        key = _anchor_key(*args)
        held = self._entries.get(station_id, {}).get(key)
        if held is not None:
            self.hits += 1
        else:
            self.misses += 1
            status, pos, cov = _locate_station(*args)
            held = (status, pos.copy(), cov.copy())
        self._fresh.setdefault(station_id, {})[key] = held
        status, pos, cov = held
        return status, pos.copy(), cov.copy()

    def end_solve(self) -> None:
        """Keep, for each station the solve looked up, the entries it used and no others
        (called by :func:`solve_session` after its anchors)."""
        self._entries |= self._fresh
        self._fresh = {}


def _anchor_key(
    positions: np.ndarray,
    ranges: np.ndarray,
    sigmas: np.ndarray,
    keyframes: np.ndarray,
    motions: np.ndarray,
    motion_sigmas: np.ndarray,
    joint: bool,
    robust: bool,
    bias: bool = False,
) -> tuple[Any, ...]:
    """Exact identity of an anchor's inputs (array bytes and shapes)."""

    def exact(a: np.ndarray) -> tuple[Any, ...]:
        a = np.ascontiguousarray(a)
        return (a.dtype.str, a.shape, a.tobytes())

    key: tuple[Any, ...] = (joint, robust, bias, exact(positions), exact(ranges), exact(sigmas))
    if joint:
        lo, hi = int(keyframes.min()), int(keyframes.max())
        key += (exact(keyframes - lo), exact(motions[lo:hi]), exact(motion_sigmas[lo:hi]))
    return key


def _nan(*shape: int) -> np.ndarray:
    return np.full(shape, np.nan)


def _unknown_station_rows(
    association: RangeAssociation, stations_w: Mapping[Any, ArrayLike]
) -> tuple[RangeAssociation, list[tuple[int, str]]]:
    known = np.array([s in stations_w for s in association.station_ids], dtype=bool)
    rejected = [
        (int(association.row_index[i]), f"unknown station {association.rows[i].station_id!r}")
        for i in np.flatnonzero(~known)
    ]
    return association.select(known), rejected


def solve_session(
    times: ArrayLike,
    poses_n: ArrayLike,
    ranges: Iterable[Sequence[object]],
    stations_w: Mapping[Any, ArrayLike],
    *,
    sigma_range: float | None = None,
    estimate_bias: bool = True,
    robust: bool = True,
    sigma_fraction: float = 0.0,
    vo_fraction: float = 0.01,
    odometry_sigmas_n: ArrayLike | None = None,
    bias: BiasMode | None = None,
    bias_prior_sigma: float = 10.0,
    estimate_scale: bool | Literal["auto"] = "auto",
    scale_prior_sigma: float = 0.1,
    covariances: bool = True,
    joint_anchors: bool = False,
    time_tolerance: float = 0.02,
    max_gap: float = 2.0,
    false_alarm: float = 1e-3,
    integrity_risk: float = 1e-7,
    anchor_cache: AnchorCache | None = None,
    initialization: Initialization = "auto",
    initial_poses_w: ArrayLike | None = None,
    calibrate_noise: bool = True,
    accuracy_covariances: bool = True,
    noise_levels: NoiseLevels | None = None,
) -> SessionResult:
    """Solve a whole drive: world trajectory from VO in N and single-link ranges (Eq. 7–17).

    Args:
        times: (K,) keyframe times, seconds, strictly increasing.
        poses_n: (K, 3) VO keyframe poses ``(x, y, phi)`` in N, metres and radians.
        ranges: ``(t, station_id, range_m[, sigma_m])`` rows; ranges to stations missing from
            ``stations_w``, or outside the keyframes' time span, are rejected with a reason.
        stations_w: station id → (2,) world coordinates, metres.
        sigma_range: range noise, metres (see :func:`range_sigmas` for the default).
        estimate_bias: estimate an additive range bias (shared by the radio unless ``bias``).
        robust: Huber kernel on the ranges in the anchor search and the fusion.
        sigma_fraction: range noise proportional to the range (the paper's 0.5 % is 0.005).
        vo_fraction: the VO model's level: translation noise as a fraction of the distance
            (paper: 1 %), heading 0.1 rad per metre per unit of it (1 mrad/m at 1 %,
            :func:`factors.vo_sigmas`), used unless ``odometry_sigmas_n`` (K-1, 3) gives the
            per-motion sigmas (NaN where the model's are wanted).
        bias: ``shared``, ``per_station`` or ``none``; overrides ``estimate_bias``.
        bias_prior_sigma: zero-mean prior on each bias, metres (bounds a weakly observed bias).
        estimate_scale: estimate a range scale error shared by the radio in the fusion (a range
            reads ``(1 + k) d + b``; the Plaza radios read 6.9 % long). The anchor search does
            not model it; the fusion, with the stations' world coordinates, does. ``auto``
            (default): estimated, and kept only when the data show it (``|k|`` at least
            ``SCALE_SIGNIFICANCE`` times its sigma); otherwise solved again without it, which
            costs nothing where the radio has no scale error (an unneeded scale variable
            raised Fig. 10's position RMSE 10 %).
        scale_prior_sigma: zero-mean prior on ``k`` (dimensionless).
        covariances: compute per-pose marginal covariances (and protection levels).
        joint_anchors: locate stations with the VO poses as variables (issue 3's joint mode),
            which absorbs VO drift over a long contact window.
        time_tolerance, max_gap: range-to-keyframe association (:func:`associate_ranges`).
        false_alarm, integrity_risk: of the integrity tests (:mod:`factors.integrity`).
        anchor_cache: an :class:`AnchorCache` kept across solves of the same session as it
            grows: stations whose contact window is unchanged are not searched again (the
            result is identical to a solve without it).
        initialization: where the fusion's LM starts. ``coarse``: the VO poses moved by the
            anchors' ``T_NW`` (Eq. 15-16), right on short drives but a local minimum on long
            ones (VO drift); ``chained``: a :class:`factors.FixedLagFusion` pass over the drive
            (each pose starts from its neighbours' smoothed estimate, O(N)); ``auto``: both when
            the drive is longer than ``CHAIN_AFTER_S``, keeping the lower robust cost, else
            ``coarse``.
        initial_poses_w: (K, 3) world poses to start from instead (e.g. the truth, for a
            reference), overriding ``initialization``.
        calibrate_noise: estimate the range and VO noise levels from the residuals (iterated
            variance-component estimation, :mod:`factors.noise_calibration`) and report the
            solution at those levels (``SessionResult.noise``); ``sigma_range`` and the VO
            sigmas are then starting values whose ratio to each other does not matter.
        accuracy_covariances: with ``covariances``, also ``SessionResult.accuracy_covariances``
            (covariances at the estimate, for 95 % ellipses; one more marginal solve where the
            route crosses a station).
        noise_levels: sigma scales calibrated on the vehicle's earlier drives
            (:class:`factors.NoiseLevels`, e.g. ``SessionResult.noise.levels()``): the range
            and VO sigmas are multiplied by them throughout. With ``calibrate_noise`` they are
            kept while this drive's residuals agree with them (its variance factor, tested
            two-sided at ``LEVELS_TEST_RISK`` allowing for the levels' own uncertainty;
            ``noise`` then says ``carried`` and the global integrity test stays on); where
            they do not, the drive is solved as without them
            (calibrated from the given sigmas). The calibration's iterations are then paid
            once per vehicle and whenever its noise changes, not once per drive.

    Returns:
        :class:`SessionResult`.

    Raises:
        ValueError: malformed keyframes or range rows, naming the first bad index.
    """
    ranges = ranges if isinstance(ranges, Sequence) else list(ranges)
    arguments: dict[str, Any] = dict(locals())  # to solve again without rejected levels
    t, p = validate_keyframes(times, poses_n)
    k_count = len(t)
    association = associate_ranges(t, p, ranges, tolerance=time_tolerance, max_gap=max_gap)
    association, unknown = _unknown_station_rows(association, stations_w)
    rejected = tuple(sorted(list(association.rejected) + unknown))
    sig = range_sigmas(association, sigma_range, sigma_fraction)
    motions = relative_motions(p)
    motion_sigmas, vo_stated = _motion_sigmas(motions, odometry_sigmas_n, vo_fraction)
    if noise_levels is not None:
        rs, vs, hs = noise_levels.scales()
        sig, motion_sigmas = sig * rs, motion_sigmas * [vs, vs, hs]
    positions = association.positions(p)
    mode: BiasMode = bias if bias is not None else ("shared" if estimate_bias else "none")
    anchor_bias = mode != "none"
    anchors = _locate_anchors(
        association, positions, sig, motions, motion_sigmas, joint_anchors, robust,
        anchor_bias, anchor_cache,
    )  # fmt: skip
    ok = {s: a for s, a in anchors.items() if a.status == "ok"}
    drift = dead_reckoning_covariances(p, motion_sigmas)
    alignment = align_frames(
        {s: a.position_n for s, a in ok.items()},
        stations_w,
        {s: _with_drift(a, p, drift, association) for s, a in ok.items()},
    )
    nan_poses, nan_covs = _nan(k_count, 3), _nan(k_count, 3, 3)
    if alignment.status != "resolved" or alignment.transform is None:
        fail: SessionStatus = "no_fix" if alignment.status == "no_fix" else "ambiguous"
        heard = ", ".join(f"{s!r}: {a.status}" for s, a in anchors.items()) or "none"
        return SessionResult(
            fail,
            f"{alignment.message} (stations heard: {heard})",
            anchors,
            None,
            nan_poses,
            nan_covs,
            nan_poses.copy(),
            ambiguity=alignment.ambiguity,
            alignment=alignment,
            rejected=rejected,
        )
    fuse_args = (motions, motion_sigmas, association, stations_w, sig)
    fuse_kwargs: dict[str, Any] = {
        "bias": mode,
        "bias_prior_sigma": bias_prior_sigma,
        "robust": robust,
        # a calibration solves them last; carried levels are most often kept
        "covariances": covariances and not (calibrate_noise and noise_levels is None),
        "estimate_scale": bool(estimate_scale),
        "scale_prior_sigma": scale_prior_sigma,
        "linearize": True,  # for the fault tests and the calibration's first iterations
        "accuracy": accuracy_covariances,
    }
    starts = _initial_trajectories(
        initialization, initial_poses_w, alignment.transform, t, p, fuse_args, fuse_kwargs
    )
    fits = (fuse(start, *fuse_args, **fuse_kwargs) for start in starts)
    fusion = min(fits, key=lambda f: f.error)  # the lower robust cost
    if (
        estimate_scale == "auto"
        and not abs(fusion.scale) >= SCALE_SIGNIFICANCE * fusion.scale_sigma
    ):
        fuse_kwargs["estimate_scale"] = False  # the data show no scale error (or cannot)
        fusion = fuse(
            fusion.poses, *fuse_args, **{**fuse_kwargs, "initial_bias": _first_bias(fusion)}
        )
    noise = None if noise_levels is None else NoiseEstimate.of_carried(noise_levels, _median(sig))
    if calibrate_noise and noise_levels is not None and not _levels_hold(fusion, noise_levels):
        # the drive rejects them: solved as without them (the calibration's prior is the
        # given level, not one the data just rejected)
        arguments["noise_levels"] = None
        return solve_session(**arguments)
    if calibrate_noise and noise_levels is None:
        vo_prior = PRIOR_DOF if vo_stated else MODEL_PRIOR_DOF
        fusion, noise = _calibrated(
            fusion, fuse_args, {**fuse_kwargs, "covariances": covariances}, vo_prior
        )
    transform = alignment.transform
    faults = fusion_fault_tests(
        fusion, motions, association, stations_w, huber_k=HUBER_K if robust else None,
        false_alarm=false_alarm, per_station_bias=mode == "per_station",
    )  # fmt: skip
    integrity = check_integrity(
        fusion.range_normalised,
        association.station_ids,
        fusion.odometry_normalised,
        fusion.covariances,
        dof=fusion.dof,
        alignment=alignment,
        faults=faults,
        range_keyframes=association.keyframe,
        global_test=noise is None or noise.carried,
        false_alarm=false_alarm,
        integrity_risk=integrity_risk,
    )
    integrity = replace(integrity, noise_levels=_noise_levels(noise, vo_stated))
    message = f"resolved from {len(alignment.stations)} stations"
    if integrity.noise_levels == "assumed" and noise is not None:
        message += (
            "; the VO noise level is not observable in this drive and was not stated: the "
            "protection levels assume the library's VO model"
        )
    if not integrity.consistent:
        message += "; integrity: " + " | ".join(integrity.flags)
    return SessionResult(
        "resolved",
        message,
        anchors,
        transform,
        fusion.poses,
        fusion.covariances if fusion.covariances is not None else nan_covs,
        transform.inverse_poses(fusion.poses),
        bias=fusion.bias,
        bias_sigma=fusion.bias_sigma,
        scale=fusion.scale,
        scale_sigma=fusion.scale_sigma,
        residuals=_residual_stats(fusion, association),
        integrity=integrity,
        alignment=alignment,
        rejected=rejected,
        noise=noise,
        association=association,
        system=fusion.system,
        accuracy_covariances=fusion.accuracy_covariances,
    )


def _noise_levels(noise: NoiseEstimate | None, vo_stated: bool) -> str:
    """``IntegrityReport.noise_levels``: ``calibrated`` when the range level and the VO's were
    estimated from the residuals (the VO's translation, its heading, or both: a component
    the data do not see is kept as given and reported so in ``SessionResult.noise``), else
    ``stated`` where the VO level is the caller's and ``assumed`` where it is the library's
    model."""
    if noise is not None and noise.carried:
        return "carried"
    vo_seen = noise is not None and "calibrated" in (noise.vo_status, noise.vo_heading_status)
    if noise is not None and vo_seen and noise.range_status == "calibrated":
        return "calibrated"
    return "stated" if vo_stated else "assumed"


def _median(sigmas: np.ndarray) -> float:
    return float(np.median(sigmas)) if len(sigmas) else float("nan")


def _levels_hold(fusion: FusionResult, levels: NoiseLevels) -> bool:
    """Whether a solution at carried noise ``levels`` agrees with them: its variance factor,
    the global chi-square (:func:`factors.integrity.global_chi2`) over its redundancy, equal
    to 1 at the two-sided ``LEVELS_TEST_RISK``, in log space, where its spread is the
    chi-square's (``2 / dof``) and the carried levels' own (``2 uncertainty``: a variance is
    a sigma squared). Too large: the noise grew; too small: it shrank, and the levels would
    weight the ranges against the VO wrongly."""
    chi2, dof = global_chi2(fusion.range_normalised, fusion.odometry_normalised, fusion.dof)
    spread = math.sqrt(2.0 / dof + (2.0 * levels.uncertainty) ** 2)
    z = float(stats.norm.isf(LEVELS_TEST_RISK / 2.0))
    return bool(abs(math.log(max(chi2, 1e-300) / dof)) <= z * spread)


def _motion_sigmas(
    motions: np.ndarray, given: ArrayLike | None, vo_fraction: float
) -> tuple[np.ndarray, bool]:
    """(K-1, 3) VO sigmas: the caller's where not NaN, else the model's (``vo_fraction``); and
    whether the caller stated every one (which makes them worth ``PRIOR_DOF`` to the noise
    calibration, against ``MODEL_PRIOR_DOF`` for the model)."""
    model = odometry_sigmas(motions, vo_fraction)
    if given is None:
        return model, False
    sig = np.asarray(given, dtype=float)
    sig = sig.reshape(model.shape) if sig.size == model.size else sig
    stated = ~np.isnan(sig)
    if sig.shape != model.shape or not np.all(np.isfinite(sig[stated]) & (sig[stated] > 0.0)):
        raise ValueError(
            f"odometry_sigmas_n must be ({len(model)}, 3) positive sigmas (NaN: the model's)"
        )
    return np.where(stated, sig, model), bool(stated.all())


def _calibrated(
    fusion: FusionResult,
    fuse_args: tuple[Any, ...],
    fuse_kwargs: Mapping[str, Any],
    vo_prior_dof: float,
) -> tuple[FusionResult, NoiseEstimate | None]:
    """Iterated VCE (:mod:`factors.noise_calibration`) from the given levels, then from the VO
    sigmas ``VO_STARTS`` times looser while that raises the restricted likelihood: VO far too
    tight for the data is a fixed point the iteration cannot leave (its redundancy vanishes;
    the library's VO model on wheel odometry is ~10x too tight). A looser start whose VO level
    falls back towards a level already calibrated is abandoned (the same fixed point).

    The iterations solve without covariances; when they are wanted, they are evaluated at
    the solution kept, which does not move (``fuse(max_iterations=0)``)."""
    best: tuple[FusionResult, NoiseEstimate | None, float, Levels] | None = None
    solves = starts = 0
    for start in VO_STARTS:
        starts += 1
        found = None if best is None else best[1]
        calibrated = found is not None and found.vo_status == "calibrated"
        floor = found.vo_sigma_scale * start if found is not None and calibrated else None
        # each start iterates first on the linearisation of the best solution so far
        origin, at = (fusion, (1.0, 1.0, 1.0)) if best is None else (best[0], best[3])
        fit, noise, score, used, levels = _calibrated_from(
            origin, at, fuse_args, fuse_kwargs, start, vo_prior_dof, floor
        )
        solves += used
        if best is not None and not score > best[2]:
            break
        best = (fit, noise, score, levels)
        if noise is None:
            break
    assert best is not None
    fit, found, _, levels = best
    if fuse_kwargs.get("covariances", True):
        fit = _solve_at(fit, fuse_args, fuse_kwargs, levels, evaluate=True)
    return fit, None if found is None else replace(found, iterations=solves, starts=starts)


def _levels(calibration: Calibration) -> Levels:
    """The sigma scales of ``calibration``'s total variance factors."""
    rs, vs, hs = (math.sqrt(calibration.factor(g)) for g in _GROUPS)
    return rs, vs, hs


def _variance_factors(levels: Levels) -> dict[str, float]:
    """Each calibration group's total variance factor at sigma scales ``levels``."""
    return {g: level**2 for g, level in zip(_GROUPS, levels, strict=True)}


def _solve_at(
    fit: FusionResult,
    fuse_args: tuple[Any, ...],
    fuse_kwargs: Mapping[str, Any],
    levels: Levels,
    covariances: bool = True,
    evaluate: bool = False,
) -> FusionResult:
    """:func:`fuse` from ``fit`` with the range, VO translation and VO heading sigmas times
    ``levels``, with the variance components (and covariances when asked); ``evaluate``: at
    ``fit`` itself, not moved (the covariances of a solution found without them)."""
    motions, motion_sigmas, association, stations_w, sigmas = fuse_args
    rs, vs, hs = levels
    extra = {
        "components": True,
        "initial_bias": fit.bias,
        "covariances": covariances or evaluate,
        "max_iterations": 0 if evaluate else 200,
    }
    if fuse_kwargs.get("estimate_scale"):
        extra["initial_scale"] = fit.scale
    return fuse(
        fit.poses, motions, motion_sigmas * [vs, vs, hs], association, stations_w, sigmas * rs,
        **{**fuse_kwargs, **extra},
    )  # fmt: skip


def _calibrated_from(
    origin: FusionResult,
    at: Levels,
    fuse_args: tuple[Any, ...],
    fuse_kwargs: Mapping[str, Any],
    vo_start: float,
    vo_prior_dof: float,
    abandon_below: float | None = None,
) -> tuple[FusionResult, NoiseEstimate | None, float, int, Levels]:
    """Iterated VCE from the VO sigmas times ``vo_start``, first on the linearisation of
    ``origin`` (a solution at sigma scales ``at``, :data:`Levels`), then solving the graph
    again (without covariances) at the levels found, until they settle in a solve; the
    solution, its levels, its :func:`restricted_log_likelihood` (-inf without the levels, or
    when the VO variance factor falls below ``abandon_below``), the solves made and the sigma
    scales (range, VO) it was solved at."""
    motions, motion_sigmas, association, stations_w, sigmas = fuse_args
    calibration = Calibration(vo_factor=vo_start**2, vo_prior_dof=vo_prior_dof)
    fit, levels, robust = origin, at, fuse_kwargs["robust"]
    for _ in range(CALIBRATION_ITERATIONS):
        if fit.system is not None:
            _settle_linear(calibration, fit, len(motion_sigmas), levels, robust)
            if abandon_below is not None and calibration.vo_factor < abandon_below:
                return fit, None, -np.inf, calibration.iterations, levels
        levels = _levels(calibration)
        fit = _solve_at(fit, fuse_args, fuse_kwargs, levels, covariances=False)
        if fit.components is None or fit.system is None:  # no covariance: nothing to estimate
            return fit, None, -np.inf, calibration.iterations + 1, levels
        comps = fit.components
        settled = calibration.update(comps, CALIBRATION_TOLERANCE)
        if abandon_below is not None and calibration.vo_factor < abandon_below:
            return fit, None, -np.inf, calibration.iterations, levels
        if settled or calibration.iterations == CALIBRATION_ITERATIONS:
            # the levels reported are those this solution was computed at
            k = len(motion_sigmas)
            score = restricted_log_likelihood(
                fit.system,
                fit.error,
                {RANGES: len(sigmas), VO_TRANSLATION: 2 * k, VO_HEADING: k},
                _variance_factors(levels),
                calibration.prior_dof,
            )
            noise = calibration.estimate(comps, sigmas * levels[0], levels, settled)
            return fit, noise, score, calibration.iterations, levels
    raise AssertionError("unreachable: the loop returns on its last iteration")


def _settle_linear(
    calibration: Calibration,
    fit: FusionResult,
    motions: int,
    levels: Levels,
    robust: bool,
) -> None:
    """Move ``calibration`` to where ``fit``'s linearisation (solved at sigma scales ``levels``)
    settles, so that the next solve of the graph starts near the fixed point."""
    assert fit.system is not None
    m = len(fit.range_normalised)
    weighted: dict[str, RowSelection] = {**vo_groups(motions), RANGES: motions + np.arange(m)}
    groups, consistency = component_groups(motions, fit.range_normalised, robust)
    at = _variance_factors(levels)
    calibration.settle_linear(fit.system, weighted, groups, at, consistency, CALIBRATION_TOLERANCE)


def _first_bias(fit: FusionResult) -> float:
    return float(next(iter(fit.bias.values()), 0.0))


def _initial_trajectories(
    initialization: Initialization,
    given: ArrayLike | None,
    transform: FrameTransform,
    times: np.ndarray,
    poses_n: np.ndarray,
    fuse_args: tuple[Any, ...],
    fuse_kwargs: Mapping[str, Any],
) -> list[np.ndarray]:
    """The LM start points (K, 3) in W of ``solve_session``'s fusion."""
    if given is not None:
        start = np.asarray(given, dtype=float)
        if start.shape != poses_n.shape:
            raise ValueError(f"initial_poses_w must be {poses_n.shape}, got {start.shape}")
        return [start]
    if initialization not in ("auto", "coarse", "chained"):
        raise ValueError(f"initialization must be auto, coarse or chained: {initialization!r}")
    coarse = transform.apply_poses(poses_n)  # Eq. 15-16
    long_drive = times[-1] - times[0] > CHAIN_AFTER_S
    out = [] if initialization == "chained" else [coarse]
    if initialization == "chained" or (initialization == "auto" and long_drive):
        try:
            out.append(chained_trajectory(times, poses_n, coarse[0], *fuse_args, **fuse_kwargs))
        except RuntimeError:
            # iSAM2 refuses a window it finds indeterminate (VO sigmas far too tight for the
            # data); the chain is only a second start point: go on from the coarse one
            if not out:
                out.append(coarse)
    return out


def chained_trajectory(
    times: np.ndarray,
    poses_n: np.ndarray,
    start_w: np.ndarray,
    motions: np.ndarray,
    motion_sigmas: np.ndarray,
    association: RangeAssociation,
    stations_w: Mapping[Any, ArrayLike],
    sigmas: np.ndarray,
    *,
    bias: BiasMode = "shared",
    estimate_scale: bool = False,
    robust: bool = True,
    chunk_s: float = 5.0,
    **_: Any,
) -> np.ndarray:
    """World poses (K, 3) from a :class:`factors.FixedLagFusion` pass over the drive, started at
    ``start_w`` (3,) with its weak prior and fed ``chunk_s`` seconds at a time: every pose is
    initialised from the smoothed poses before it, so VO drift never accumulates into the
    start point (the per-station bias mode is chained with one shared bias)."""
    config = FixedLagConfig(bias=bias != "none", estimate_scale=estimate_scale, robust=robust)
    fl = FixedLagFusion(stations_w, config)
    sig_in = np.vstack([np.full((1, 3), np.nan), motion_sigmas])  # sigma of the motion into k
    rows = [
        (r.t, r.station_id, r.range_m, float(s))
        for r, s in zip(association.rows, sigmas, strict=True)
    ]
    rows.sort(key=lambda r: r[0])
    fl.start(times[:1], poses_n[:1], np.asarray(start_w)[None], sig_in[:1])
    out: dict[float, np.ndarray] = {}
    j, lo = 0, times[0]
    while lo < times[-1]:
        hi = lo + chunk_s
        sel = np.flatnonzero((times > lo) & (times <= hi))
        batch = []
        while j < len(rows) and rows[j][0] <= hi:
            batch.append(rows[j])
            j += 1
        fl.add(times[sel], poses_n[sel], sig_in[sel], batch)
        out.update(fl.drain_rows())
        lo = hi
    fl.add([], np.empty((0, 3)), None, rows[j:])
    out.update(fl.drain_rows())
    out.update(zip(*fl.window_poses(), strict=True))
    return np.array([out[float(t)] for t in times])


def _with_drift(
    anchor: AnchorSummary, poses_n: np.ndarray, drift: np.ndarray, association: RangeAssociation
) -> np.ndarray:
    """The anchor's covariance relative to the origin of N: its own (relative to the contact
    window's poses) plus the VO drift of the window's first pose, carried to the anchor by the
    lever arm (a heading error ``d phi`` at the window moves the anchor by ``d phi x lever``)."""
    rows = [i for i, s in enumerate(association.station_ids) if s == anchor.station_id]
    k = int(association.keyframe[rows[0]])
    lever = anchor.position_n - poses_n[k, :2]
    j = np.array([[1.0, 0.0, -lever[1]], [0.0, 1.0, lever[0]]])
    return anchor.covariance_n + j @ drift[k] @ j.T


def _residual_stats(fusion: FusionResult, association: RangeAssociation) -> dict[str, Any]:
    r = fusion.range_residuals
    per_station: dict[str, dict[str, float]] = {}
    ids = association.station_ids
    for sid in dict.fromkeys(ids):
        rs = r[np.array([s == sid for s in ids], dtype=bool)]
        per_station[str(sid)] = {
            "n": int(len(rs)),
            "rms_m": float(np.sqrt(np.mean(rs**2))),
            "mean_m": float(np.mean(rs)),
        }
    return {
        "n_ranges": int(len(r)),
        "rms_m": float(np.sqrt(np.mean(r**2))) if len(r) else float("nan"),
        "mean_m": float(np.mean(r)) if len(r) else float("nan"),
        "max_abs_m": float(np.max(np.abs(r))) if len(r) else float("nan"),
        "rms_normalised": float(np.sqrt(np.mean(fusion.range_normalised**2)))
        if len(r)
        else float("nan"),
        "odometry_rms_normalised": float(np.sqrt(np.mean(fusion.odometry_normalised**2)))
        if fusion.odometry_normalised.size
        else float("nan"),
        "chi2": float(fusion.chi2),
        "dof": int(fusion.dof),
        "per_station": per_station,
    }
