"""Stations located in W, and their radios calibrated, by the sessions that hear them.

The paper takes every station's world coordinates as known and every radio as erring alike. A
resolved session turns that around: its world poses (with their covariance) and its ranges to a
station measure the station in W, the anchor problem of Eq. 7-12 with the roles swapped (the
vehicle positions known, the station unknown). Over many sessions, per station ``j``:

    rho_i = (1 + k_j) |x_i + delta_s - p_j| + b_j + e_i,     e_i ~ N(0, f_j sigma_i^2),

``x_i`` the session's world position at the range time, ``delta_s ~ N(0, C_s)`` the error the
positions of session ``s`` share near the station (its transform and drift: a translation common
to the pass, with ``C_s`` the poses' own covariance there), ``p_j`` the station, ``b_j`` its range
offset and ``k_j`` its scale error (zero-mean priors bound both), ``f_j`` the variance factor of
its ranges (estimated from the residuals). A Huber kernel bounds NLOS ranges. The ``delta_s``
are eliminated per session (Schur complement), so a solve is O(ranges + sessions).

Like the anchor search, a station is ``ok`` only when it is determined: no second minimum (the
mirror image across a straight pass) within :func:`factors.anchor.mirror_threshold` of the best,
and its position's largest sigma below ``max_sigma``. A survey (coordinates with a covariance) is
then checked against the fleet's data alone: ``d^2 = (p_fleet - p_survey)^T (C_fleet +
C_survey)^-1 (p_fleet - p_survey)`` beyond the chi-square bound of ``false_alarm`` flags it,
and the data's estimate is used; a consistent survey is fused with it.

A station surveyed exactly is located by the data all the same, from the survey (the data's
minimum nearest it; a survey they contradict is flagged), and its radio is calibrated with the
position held at the survey: every station's ranges are corrected by its own offset and scale
once the fleet has heard it enough.

A session's poses lean towards the stations it used, so its evidence about one of them is taken
from its fusion without that station's ranges (a linear downdate of the solution, local to
where the station was heard: :mod:`factors.session_downdate`):
every session measures every station it heard, whether it used it or not. Sessions take as
known the exact surveys and the stations the fleet located well enough
(:func:`trusted_stations`); :class:`StationMap` runs that loop.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from singlelink.factors.anchor import mirror_threshold
from singlelink.factors.association import associate_ranges
from singlelink.factors.range_model import RangeModel
from singlelink.factors.robust import Kernel
from singlelink.factors.session import SessionResult
from singlelink.factors.session_downdate import DOWNDATE_MARGIN, StationDowndate
from singlelink.factors.station_solver import (
    OFFSET_PRIOR_SIGMA,
    SCALE_PRIOR_SIGMA,
    Problem,
    Solution,
)

SurveyStatus = Literal["ok", "ambiguous", "not_observable", "insufficient_data"]
#: ranges of one session kept per station, evenly spaced (bounds a session's weight and cost)
MAX_RANGES_PER_SESSION = 200
MIN_RANGES = 6  # fewer ranges to a station than this: insufficient data
#: sessions whose evidence a station's estimate uses at most (the newest): a bounded cost
MAX_SESSIONS_PER_STATION = 100
#: metres: a session whose positions near a station share a larger error does not measure it
MAX_COMMON_SIGMA_M = 10.0
#: an exact survey's radio is calibrated once the data know its offset and scale to this
#: fraction of their priors' sigmas
RADIO_DETERMINED = 0.5
_DISTINCT_M = 1.0  # minima closer than this (metres) are one
_DISTINCT_SIGMAS = 3.0  # ... or closer than this many sigmas of the best one's position


@dataclass(frozen=True)
class StationSurvey:
    """What the operator states about a station: ``position_w`` (2,) metres in W, or None
    (unsurveyed); ``covariance_w`` (2, 2) m² of a rough survey, or None for coordinates taken
    as exact (as the paper does)."""

    position_w: np.ndarray | None = None
    covariance_w: np.ndarray | None = None

    @property
    def rough(self) -> bool:
        """Surveyed with a stated uncertainty, or not at all: the fleet's data decide."""
        return self.position_w is None or self.covariance_w is not None


@dataclass(frozen=True)
class StationObservations:
    """One session's ranges to one station, with where the vehicle was (W).

    Attributes:
        station_id, session_id: whose.
        positions_w: (M, 2) the vehicle's (antenna's) world positions at the range times, m.
        common_covariance_w: (2, 2) m², the error those positions share (their mean marginal
            covariance).
        ranges: (M,) measured ranges, m; ``sigmas`` (M,) their stated sigmas, m.
    """

    station_id: Hashable
    session_id: Hashable
    positions_w: np.ndarray
    common_covariance_w: np.ndarray
    ranges: np.ndarray
    sigmas: np.ndarray


@dataclass(frozen=True)
class StationEstimate:
    """A station as the fleet's sessions locate it (module docstring).

    Attributes:
        station_id: which.
        status: ``ok``, ``ambiguous`` (a second minimum, e.g. the mirror image, not rejected),
            ``not_observable`` (position sigma above ``max_sigma``) or ``insufficient_data``;
            for an exact survey, that of the data's minimum nearest the survey (the one the
            check compares with it; other minima are not searched).
        position_w, covariance_w: what sessions should use, (2,) m and (2, 2) m² in W: the
            fleet's estimate fused with a consistent survey, the fleet's alone when the survey
            is flagged or absent, the survey when the data do not determine the station
            (NaN when there is none).
        source: ``fleet``, ``fleet+survey``, ``survey`` or ``none``.
        fleet_position_w, fleet_covariance_w: the data's estimate alone (NaN unless ``ok``).
        offset, offset_sigma: the range offset ``b``, metres; ``scale``, ``scale_sigma``: ``k``.
        sigma: the ranges' noise, metres (median stated sigma times ``sqrt(f)``);
            ``sigma_scale`` is ``sqrt(f)``.
        sessions, ranges: how many of each support it.
        survey_distance: metres between the fleet's estimate and the survey (NaN without one);
            ``survey_d2`` its squared Mahalanobis distance; ``flagged``: beyond the bound.
        calibrated: the offset, scale and noise describe the station's radio for sessions
            that use it (:meth:`range_model`): a station the fleet located (``ok``), or one
            surveyed exactly whose data do not flag the survey and determine its radio (found
            with the position held at the survey, whatever ``status`` the data alone give it;
            both sigmas at most ``RADIO_DETERMINED`` of their priors').
        candidates: (n, 2) the distinct minima found, best first; ``message``: why, in words.
    """

    station_id: Hashable
    status: SurveyStatus
    position_w: np.ndarray
    covariance_w: np.ndarray
    source: str
    fleet_position_w: np.ndarray
    fleet_covariance_w: np.ndarray
    offset: float = float("nan")
    offset_sigma: float = float("nan")
    scale: float = float("nan")
    scale_sigma: float = float("nan")
    sigma: float = float("nan")
    sigma_scale: float = float("nan")
    sessions: int = 0
    ranges: int = 0
    survey_distance: float = float("nan")
    survey_d2: float = float("nan")
    flagged: bool = False
    calibrated: bool = False
    candidates: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    message: str = ""

    @classmethod
    def unlocated(
        cls, station_id: Hashable, sessions: int = 0, ranges: int = 0, message: str = ""
    ) -> StationEstimate:
        """An ``insufficient_data`` estimate with no position (NaN), from this evidence."""
        nan2, nan22 = np.full(2, np.nan), np.full((2, 2), np.nan)
        return cls(
            station_id,
            "insufficient_data",
            nan2,
            nan22,
            "none",
            nan2,
            nan22,
            sessions=sessions,
            ranges=ranges,
            message=message,
        )

    @property
    def usable(self) -> bool:
        """Sessions can use it (a position with a covariance)."""
        return bool(np.all(np.isfinite(self.position_w)))

    def range_model(self) -> RangeModel | None:
        """The station's radio as sessions that use it should correct its ranges (offset and
        scale, and for a position the fleet found the estimate's uncertainty:
        :func:`station_range_sigma`), or None when the fleet did not calibrate it
        (:attr:`calibrated`). An exact survey adds nothing to the sigma: what is left of its
        offset is one error common to all its ranges, not noise (added to each range it would
        only weaken the station in every session; uncalibrated, its ranges carry their whole
        offset unmodelled, as the paper takes them)."""
        if not (self.calibrated and np.isfinite(self.offset) and np.isfinite(self.scale)):
            return None
        extra = 0.0 if self.source == "survey" else station_range_sigma(self, 0.0)
        return RangeModel(self.offset, self.scale, extra)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k in self.__dataclass_fields__:
            v = getattr(self, k)
            out[k] = v.tolist() if isinstance(v, np.ndarray) else v
        out["station_id"] = str(self.station_id)
        return out


def session_observations(
    session_id: Hashable,
    times: ArrayLike,
    result: SessionResult,
    ranges: Iterable[Sequence[object]],
    *,
    stations: Iterable[Hashable] | None = None,
    default_sigma: float = 1.0,
    time_tolerance: float = 0.02,
    max_gap: float = 2.0,
    max_ranges: int = MAX_RANGES_PER_SESSION,
    radio: bool = True,
    margin: int = DOWNDATE_MARGIN,
) -> dict[Hashable, StationObservations]:
    """A resolved session's evidence about each station it heard (``stations``: only these).

    Args:
        session_id: names the session (its positions share one error, ``delta_s``).
        times: (K,) the session's keyframe times, s (those ``result`` was solved on).
        result: its :func:`factors.solve_session` result; must be ``resolved``.
        ranges: ``(t, station_id, range_m[, sigma_m])`` rows, those to unsurveyed stations
            included (the session rejected them as unknown; here they are the evidence).
        default_sigma: metres, for rows without a sigma.
        max_ranges: at most this many ranges per station, evenly spaced in time.
        radio: remove the session's shared range bias and scale (``result.bias["shared"]``,
            ``result.scale``: the vehicle's radio) first, so that a station's offset and scale
            are its own.
        margin: keyframes either side of a station's ranges that its downdate moves
            (:class:`factors.session_downdate.StationDowndate`).

    Raises:
        ValueError: an unresolved ``result``, or keyframes that do not match it.
    """
    if result.status != "resolved":
        raise ValueError(f"session {session_id!r} is {result.status}: it measures no station")
    t = np.asarray(times, dtype=float)
    if len(t) != len(result.world_poses):
        raise ValueError(f"{len(t)} times for {len(result.world_poses)} world poses")
    assoc = associate_ranges(
        t, result.world_poses, ranges, tolerance=time_tolerance, max_gap=max_gap
    )
    wanted = None if stations is None else set(stations)
    positions = assoc.positions(result.world_poses)
    sig = np.where(np.isnan(assoc.sigmas), default_sigma, assoc.sigmas)
    # the vehicle's radio as the session found it (a shared bias and scale): what is left is
    # the station's own
    gain = 1.0 + (result.scale if np.isfinite(result.scale) else 0.0)
    radio_bias = float(result.bias.get("shared", 0.0)) if radio else 0.0
    gain = gain if radio else 1.0
    rho = (assoc.ranges - radio_bias) / gain
    sig = sig / gain
    rows_of: dict[Hashable, list[int]] = {}
    for i, sid in enumerate(assoc.station_ids):
        if wanted is None or sid in wanted:
            rows_of.setdefault(sid, []).append(i)
    downdate = StationDowndate(result, margin=margin)
    out: dict[Hashable, StationObservations] = {}
    for sid, rows in rows_of.items():
        idx = np.asarray(rows)
        if len(idx) > max_ranges:
            idx = idx[np.linspace(0, len(idx) - 1, max_ranges).round().astype(int)]
        kf = assoc.keyframe[idx]
        cov = result.world_covariances[kf][:, :2, :2]
        xy = positions[idx]
        if downdate.used(sid):  # the session used the station: its poses without it
            left_out = downdate.without(sid, kf)
            if left_out is None:
                continue  # its poses rest on this station: they do not measure it
            poses, extra = left_out
            xy = assoc.positions(poses, idx)
            cov = cov + extra
        common = cov.mean(axis=0) if len(cov) else np.full((2, 2), np.nan)
        if not _measures(common):
            continue  # no covariance, or poses that do not locate anything
        out[sid] = StationObservations(sid, session_id, xy, common, rho[idx], sig[idx])
    return out


def _measures(common: np.ndarray) -> bool:
    """Whether positions with this (2, 2) common covariance (m^2) are a measurement: finite,
    positive definite, and a largest sigma within ``MAX_COMMON_SIGMA_M``."""
    if not np.all(np.isfinite(common)):
        return False
    eig = np.linalg.eigvalsh(0.5 * (common + common.T))
    return bool(eig[0] > 0.0 and eig[-1] <= MAX_COMMON_SIGMA_M**2)


def survey_station(
    observations: Sequence[StationObservations],
    survey: StationSurvey | None = None,
    *,
    max_sigma: float = 2.0,
    false_alarm: float = 1e-3,
    mirror_risk: float = 1e-3,
    robust: bool = True,
) -> StationEstimate:
    """Locate one station in W from every session's observations of it, and calibrate its
    radio (module docstring); for an exact survey the data do not flag, the radio is found with
    the station held there.

    Args:
        observations: the sessions' :class:`StationObservations` of this one station.
        survey: what the operator stated (None: nothing).
        max_sigma: metres; a larger largest position sigma is ``not_observable``.
        false_alarm: the probability of flagging a survey that is right.
        mirror_risk: as in :func:`factors.estimate_anchor`.
        robust: Huber kernel on the ranges.

    Raises:
        ValueError: observations of several stations, or non-finite values.
    """
    obs = [o for o in observations if len(o.ranges)]
    sid = obs[0].station_id if obs else None
    if any(o.station_id != sid for o in obs):
        raise ValueError("survey_station: observations of more than one station")
    problem = Problem.of(obs, Kernel.parse("huber" if robust else None))
    base = StationEstimate.unlocated(sid, len(obs), problem.m)
    exact = survey is not None and survey.position_w is not None and survey.covariance_w is None
    # an exact survey is used as stated: the data's minimum nearest it is what checks it
    starts = [np.asarray(survey.position_w, dtype=float)] if exact and survey else None
    est = _located(problem, base, max_sigma, mirror_risk, starts)
    return _radio_at_survey(_with_survey(est, survey, false_alarm), problem, survey)


def _located(
    problem: Problem,
    base: StationEstimate,
    max_sigma: float,
    mirror_risk: float,
    starts: list[np.ndarray] | None = None,
) -> StationEstimate:
    """The station located from the data alone (the survey not used): :func:`survey_station`;
    from ``starts`` (default: ``Problem.starts``, about the positions)."""
    if problem.m < MIN_RANGES:
        return replace(base, message=f"{problem.m} ranges (< {MIN_RANGES})")
    tried = problem.starts() if starts is None else starts
    minima = sorted((problem.solve(start) for start in tried), key=lambda s: s.cost)
    distinct = _distinct(minima)
    best = distinct[0]
    cands = np.array([s.theta[:2] for s in distinct])
    est = replace(base, candidates=cands)
    if best.covariance is None:
        return replace(est, status="not_observable", message="singular")
    threshold = mirror_threshold(mirror_risk)
    if len(distinct) > 1 and 2.0 * (distinct[1].cost - best.cost) < threshold:
        gap = 2.0 * (distinct[1].cost - best.cost)
        msg = (
            f"a second minimum {np.linalg.norm(cands[1] - cands[0]):.1f} m away, "
            f"delta chi2 {gap:.2f} < {threshold:.2f}"
        )
        return replace(est, status="ambiguous", message=msg)
    f = problem.variance_factor(best)
    cov = best.covariance * max(f, 1.0)  # never tighter than the stated sigmas give
    pos_cov = cov[:2, :2]
    worst = float(np.sqrt(np.linalg.eigvalsh(pos_cov)[-1]))
    est = replace(
        est,
        fleet_position_w=best.theta[:2].copy(),
        fleet_covariance_w=pos_cov,
        offset=float(best.theta[2]),
        offset_sigma=float(np.sqrt(cov[2, 2])),
        scale=float(best.theta[3]),
        scale_sigma=float(np.sqrt(cov[3, 3])),
        sigma=float(np.median(problem.sigma) * np.sqrt(f)),
        sigma_scale=float(np.sqrt(f)),
    )
    if worst > max_sigma:
        msg = f"position sigma {worst:.2f} m > {max_sigma:.2f} m"
        return replace(est, status="not_observable", message=msg)
    return replace(
        est,
        status="ok",
        calibrated=True,
        position_w=est.fleet_position_w,
        covariance_w=pos_cov,
        source="fleet",
        message=f"located from {est.sessions} sessions",
    )


def survey_stations(
    observations: Iterable[StationObservations],
    surveys: Mapping[Hashable, StationSurvey] | None = None,
    **kwargs: Any,
) -> dict[Hashable, StationEstimate]:
    """:func:`survey_station` of every station observed or surveyed (``kwargs`` passed on): the
    fleet's station map."""
    by_station: dict[Hashable, list[StationObservations]] = {}
    for o in observations:
        by_station.setdefault(o.station_id, []).append(o)
    surveys = dict(surveys or {})
    ids = list(dict.fromkeys([*by_station, *surveys]))
    return {
        s: _named(survey_station(by_station.get(s, []), surveys.get(s), **kwargs), s) for s in ids
    }


def trusted_stations(
    surveys: Mapping[Hashable, StationSurvey],
    estimates: Mapping[Hashable, StationEstimate] | None = None,
    *,
    max_sigma: float = 0.5,
) -> dict[Hashable, np.ndarray]:
    """Station id -> (2,) world coordinates a session can take as known: exact surveys, and
    stations the fleet located (alone or with a consistent survey) to a largest sigma of
    ``max_sigma`` metres. The rest (unsurveyed, rough, flagged or poorly located) are left out
    of the sessions' solves; their ranges become evidence (:func:`session_observations`)."""
    out: dict[Hashable, np.ndarray] = {}
    for sid, sv in surveys.items():
        if sv.position_w is not None and sv.covariance_w is None:
            out[sid] = np.asarray(sv.position_w, dtype=float)
    for sid, est in (estimates or {}).items():
        if sid in out or est.status != "ok" or not est.usable:
            continue
        if float(np.sqrt(np.linalg.eigvalsh(est.covariance_w)[-1])) <= max_sigma:
            out[sid] = est.position_w.copy()
    return out


def correct_ranges(
    ranges: Iterable[Sequence[object]],
    estimates: Mapping[Hashable, StationEstimate],
    default_sigma: float = 1.0,
) -> list[tuple[Any, ...]]:
    """Ranges ``(t, station_id, range_m[, sigma_m])`` for a session that takes the stations of
    ``estimates`` as known, corrected by their station's :meth:`StationEstimate.range_model`
    (:mod:`factors.range_model`); the sigma is the row's, else the station's calibrated noise,
    else ``default_sigma``, with the model's uncertainty added. Rows of stations without an
    ``ok`` estimate are returned unchanged.

    The position term weighs a station the fleet located against surveyed ones; it treats the
    station's error as independent from range to range, which it is not (a session near it
    cannot average it away), so the session's covariance stays optimistic by up to that term.
    """
    models = {sid: est.range_model() for sid, est in estimates.items()}
    out: list[tuple[Any, ...]] = []
    for row in ranges:
        t, sid, rho = row[0], row[1], float(row[2])  # type: ignore[arg-type]
        given = float(row[3]) if len(row) > 3 and row[3] is not None else float("nan")  # type: ignore[arg-type]
        model = models.get(sid)
        if model is None:
            out.append(tuple(row))
            continue
        sigma = given if np.isfinite(given) else estimates[sid].sigma
        out.append((t, sid, *model.correct(rho, sigma if np.isfinite(sigma) else default_sigma)))
    return out


def station_range_sigma(estimate: StationEstimate, sigma: float) -> float:
    """metres: a range's ``sigma`` with what the station's estimate adds to it, its offset's
    sigma and, for a position the fleet found, its largest position variance (the station's
    uncertainty along any line of sight): ``sqrt(sigma^2 + sigma_b^2 + lambda_max(C_p))``."""
    located = estimate.source in ("fleet", "fleet+survey") and estimate.usable
    spread = float(np.linalg.eigvalsh(estimate.covariance_w)[-1]) if located else 0.0
    offset = estimate.offset_sigma if np.isfinite(estimate.offset_sigma) else 0.0
    return float(np.sqrt(sigma**2 + offset**2 + spread))


class StationMap:
    """A fleet's station map: the operator's surveys, the sessions' evidence, the estimates.

    The loop a fleet runs: solve each session with :meth:`known` (exact surveys and stations
    the fleet has located), give it to :meth:`add_session` (its ranges to every other station it
    heard become evidence), and :meth:`update` now and then (a new ``version`` of
    ``estimates``). Evidence is kept per station at most ``MAX_RANGES_PER_SESSION`` ranges a
    session, from every station heard (a station the session used is measured from its poses
    without it); the sessions' ranges are corrected by each calibrated station's radio
    (:meth:`session_ranges`).

    Args:
        surveys: station id -> :class:`StationSurvey` (a station not listed is unsurveyed).
        max_sigma: metres; a located station is trusted from this largest position sigma.
        calibrate_surveyed: calibrate the radios of the exactly surveyed stations too (False:
            they are neither measured nor corrected, as the paper takes them).
        max_sessions: evidence kept per station, of the newest sessions (a station's update
            then costs at most that many sessions' evidence, however long the fleet runs).
        kwargs: passed to :func:`survey_station`.
    """

    def __init__(
        self,
        surveys: Mapping[Hashable, StationSurvey] | None = None,
        *,
        max_sigma: float = 0.5,
        calibrate_surveyed: bool = True,
        max_sessions: int = MAX_SESSIONS_PER_STATION,
        **kwargs: Any,
    ) -> None:
        self.surveys = dict(surveys or {})
        self.max_sigma = max_sigma
        self.calibrate_surveyed = calibrate_surveyed
        self.max_sessions = max_sessions
        self.kwargs = kwargs
        self.evidence: dict[Hashable, list[StationObservations]] = {}  # by station
        self.estimates: dict[Hashable, StationEstimate] = {}
        self.version = 0
        self._changed: set[Hashable] = set(self.surveys)  # to be surveyed by the next update

    def known(self) -> dict[Hashable, np.ndarray]:
        """Station id -> (2,) world coordinates sessions should take as known now."""
        return trusted_stations(self.surveys, self.estimates, max_sigma=self.max_sigma)

    def add_session(
        self,
        session_id: Hashable,
        times: ArrayLike,
        result: SessionResult,
        ranges: Iterable[Sequence[object]],
        **kwargs: Any,
    ) -> dict[Hashable, StationObservations]:
        """Keep a resolved session's evidence about the stations it heard (``kwargs``:
        :func:`session_observations`; ``ranges`` as measured, uncorrected); an unresolved one
        gives none."""
        if result.status != "resolved":
            return {}
        rows = list(ranges)
        heard = {r[1] for r in rows}
        if not self.calibrate_surveyed:
            heard -= {s for s, sv in self.surveys.items() if not sv.rough}
        found = session_observations(session_id, times, result, rows, stations=heard, **kwargs)
        for sid, obs in found.items():
            kept = self.evidence.setdefault(sid, [])
            kept.append(obs)
            del kept[: -self.max_sessions]  # the newest sessions only
        self._changed |= set(found)
        return found

    def session_ranges(self, ranges: Iterable[Sequence[object]]) -> list[tuple[Any, ...]]:
        """A session's raw ranges as it should solve them with :meth:`known`: those to the
        stations the fleet calibrated corrected (:func:`correct_ranges`)."""
        known = self.known()
        used = {s: e for s, e in self.estimates.items() if s in known}
        return correct_ranges(ranges, used)

    def update(self) -> dict[Hashable, StationEstimate]:
        """Survey again, from all their evidence, the stations that gained evidence since the
        last update (every surveyed one the first time): the next version of the map. Its
        cost is that of those stations' evidence, not of the whole map's."""
        for sid in self._changed:
            est = survey_station(self.evidence.get(sid, []), self.surveys.get(sid), **self.kwargs)
            self.estimates[sid] = _named(est, sid)
        self._changed = set()
        self.version += 1
        return self.estimates


def _distinct(minima: list[Solution]) -> list[Solution]:
    """The minima (best first) that are not the same one: further than ``_DISTINCT_M`` and than
    ``_DISTINCT_SIGMAS`` of the best one's position covariance from every one kept."""
    best_cov = minima[0].covariance
    info = None if best_cov is None else np.linalg.inv(best_cov[:2, :2])
    out: list[Solution] = []
    for s in minima:
        apart = True
        for o in out:
            diff = s.theta[:2] - o.theta[:2]
            far = info is None or float(diff @ info @ diff) > _DISTINCT_SIGMAS**2
            apart &= bool(np.linalg.norm(diff) > _DISTINCT_M and far)
        if apart:
            out.append(s)
    return out


def _with_survey(
    est: StationEstimate, survey: StationSurvey | None, false_alarm: float
) -> StationEstimate:
    """The fleet's estimate checked against and fused with the survey (module docstring)."""
    if survey is None or survey.position_w is None:
        return est
    ps = np.asarray(survey.position_w, dtype=float).reshape(2)
    exact = survey.covariance_w is None
    cs = np.zeros((2, 2)) if exact else np.asarray(survey.covariance_w, dtype=float).reshape(2, 2)
    if est.status != "ok":
        source = "survey"
        return replace(est, position_w=ps, covariance_w=cs, source=source)
    diff = est.fleet_position_w - ps
    d2 = float(diff @ np.linalg.solve(est.fleet_covariance_w + cs, diff))
    flagged = d2 > float(stats.chi2.isf(false_alarm, 2))
    est = replace(est, survey_distance=float(np.linalg.norm(diff)), survey_d2=d2, flagged=flagged)
    if flagged:
        msg = f"{est.message}; the survey is {est.survey_distance:.2f} m off (d2 {d2:.1f})"
        return replace(est, message=msg)
    if exact:
        return replace(est, position_w=ps, covariance_w=cs, source="survey")
    info_f, info_s = np.linalg.inv(est.fleet_covariance_w), np.linalg.inv(cs)
    cov = np.linalg.inv(info_f + info_s)
    pos = cov @ (info_f @ est.fleet_position_w + info_s @ ps)
    return replace(est, position_w=pos, covariance_w=cov, source="fleet+survey")


def _radio_at_survey(
    est: StationEstimate, problem: Problem, survey: StationSurvey | None
) -> StationEstimate:
    """For an exact survey the data do not flag: the radio (offset, scale, noise) found with
    the station held at the survey, which the data may determine whether or not they locate
    the station (a straight pass does not); ``calibrated`` when they do: both sigmas at most
    ``RADIO_DETERMINED`` of their priors'."""
    exact = survey is not None and survey.position_w is not None and survey.covariance_w is None
    if exact and est.flagged:  # sessions take the survey, which the data contradict
        return replace(est, calibrated=False)
    if not exact or problem.m < MIN_RANGES:
        return est
    assert survey is not None and survey.position_w is not None
    at = np.asarray(survey.position_w, dtype=float).reshape(2)
    held = replace(problem, known=at)
    sol = held.solve(at)
    if sol.covariance is None:
        return replace(est, calibrated=False)
    f = held.variance_factor(sol)
    cov = sol.covariance * max(f, 1.0)
    noise = float(np.median(problem.sigma) * np.sqrt(f))
    determined = (
        np.sqrt(cov[2, 2]) <= RADIO_DETERMINED * OFFSET_PRIOR_SIGMA
        and np.sqrt(cov[3, 3]) <= RADIO_DETERMINED * SCALE_PRIOR_SIGMA
    )
    return replace(
        est,
        calibrated=bool(determined),
        offset=float(sol.theta[2]),
        offset_sigma=float(np.sqrt(cov[2, 2])),
        scale=float(sol.theta[3]),
        scale_sigma=float(np.sqrt(cov[3, 3])),
        sigma=noise,
        sigma_scale=float(np.sqrt(f)),
    )


def _named(est: StationEstimate, sid: Hashable) -> StationEstimate:
    return est if est.station_id == sid else replace(est, station_id=sid)
