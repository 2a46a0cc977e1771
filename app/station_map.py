"""The fleet's station map in the service: surveys from station rows, the sessions' evidence and
the fleet's estimates as JSON, and the station coordinates every session takes as known.

A station row states the operator's survey (:class:`factors.station_survey.StationSurvey`):
coordinates taken as exact (``x``, ``y``), a rough survey (coordinates with a 2x2 covariance,
m^2 in W) or none (unsurveyed). Sessions take as known (:func:`trusted_map`) the exact surveys
and the stations the fleet located to a largest position sigma of ``TRUSTED_SIGMA_M`` (status
``ok``; a flagged survey is replaced by the fleet's position); the others' ranges are rejected
by the sessions as to an unknown station. Every station's ranges become evidence
(``station_evidence`` rows, one :class:`factors.station_survey.StationObservations` each) that
the worker's survey job turns into the fleet's estimates (``station_estimates`` rows,
:func:`factors.survey_station`); sessions correct the ranges of the stations whose radio it
calibrated (:func:`located_models`).
"""

from __future__ import annotations

import json
from collections.abc import Hashable, Mapping
from typing import Any, Literal, cast

import numpy as np

from singlelink.factors.jsonsafe import jsonable
from singlelink.factors.range_model import RangeModel
from singlelink.factors.station_survey import (
    MAX_SESSIONS_PER_STATION,
    StationEstimate,
    StationObservations,
    StationSurvey,
    trusted_stations,
)

#: metres: a station the fleet located is given to sessions from this largest position sigma
TRUSTED_SIGMA_M = 0.5
#: sessions whose evidence a station's estimate uses at most (the newest): a bounded cost
MAX_EVIDENCE_SESSIONS = MAX_SESSIONS_PER_STATION
EVIDENCE_FORMAT = 1  # of the evidence JSON
UseSource = Literal[
    "survey", "fleet", "fleet+survey"
]  # where the coordinates sessions use are from
_ESTIMATE_ARRAYS = {
    "position_w": (2,),
    "covariance_w": (2, 2),
    "fleet_position_w": (2,),
    "fleet_covariance_w": (2, 2),
    "candidates": (-1, 2),
}
_ESTIMATE_FLOATS = (
    "offset",
    "offset_sigma",
    "scale",
    "scale_sigma",
    "sigma",
    "sigma_scale",
    "survey_distance",
    "survey_d2",
)


# ---------------------------------------------------------------- surveys


def covariance_json(covariance: Any) -> str | None:
    """A rough survey's 2x2 covariance (m^2) as stored, or None (exact or no survey)."""
    if covariance is None:
        return None
    return json.dumps(np.asarray(covariance, dtype=float).reshape(2, 2).tolist())


def survey_covariance(station: Any) -> list[list[float]] | None:
    """The stored 2x2 covariance of a station record (m^2), or None."""
    text = getattr(station, "covariance_json", None)
    if not text:
        return None
    return [[float(v) for v in row] for row in json.loads(text)]


def survey_of(station: Any) -> StationSurvey:
    """The operator's survey of a station record (the stations table's columns): coordinates
    (None when unsurveyed) and, for a rough survey, their covariance."""
    if station.x is None or station.y is None:
        return StationSurvey()
    cov = survey_covariance(station)
    return StationSurvey(
        np.array([float(station.x), float(station.y)]),
        None if cov is None else np.asarray(cov, dtype=float),
    )


# ---------------------------------------------------------------- evidence


def evidence_json(obs: StationObservations) -> str:
    """One session's observations of one station as stored (ids as the service's strings)."""
    return json.dumps(
        {
            "format": EVIDENCE_FORMAT,
            "station_id": str(obs.station_id),
            "session_id": str(obs.session_id),
            "positions_w": np.asarray(obs.positions_w, dtype=float).reshape(-1, 2).tolist(),
            "common_covariance_w": np.asarray(obs.common_covariance_w, dtype=float)
            .reshape(2, 2)
            .tolist(),
            "ranges": np.asarray(obs.ranges, dtype=float).reshape(-1).tolist(),
            "sigmas": np.asarray(obs.sigmas, dtype=float).reshape(-1).tolist(),
        },
        allow_nan=False,
    )


def evidence_from_json(text: str) -> StationObservations:
    """The stored observations back.

    Raises:
        ValueError: text that is not evidence of this format, or whose arrays do not match.
    """
    d = json.loads(text)
    if not isinstance(d, dict) or d.get("format") != EVIDENCE_FORMAT:
        raise ValueError("not station evidence of format 1")
    positions = np.asarray(d["positions_w"], dtype=float).reshape(-1, 2)
    ranges = np.asarray(d["ranges"], dtype=float).reshape(-1)
    sigmas = np.asarray(d["sigmas"], dtype=float).reshape(-1)
    if not len(positions) == len(ranges) == len(sigmas):
        raise ValueError(
            f"{len(positions)} positions, {len(ranges)} ranges and {len(sigmas)} sigmas"
        )
    return StationObservations(
        str(d["station_id"]),
        str(d["session_id"]),
        positions,
        np.asarray(d["common_covariance_w"], dtype=float).reshape(2, 2),
        ranges,
        sigmas,
    )


# ---------------------------------------------------------------- estimates


def estimate_json(est: StationEstimate) -> str:
    """A station's fleet estimate as stored (standard JSON: NaN as null)."""
    return json.dumps(jsonable(est.to_dict()), allow_nan=False)


def estimate_from_json(text: str) -> StationEstimate:
    """The stored estimate back (null as NaN).

    Raises:
        ValueError: text that is not a stored estimate.
    """
    d = json.loads(text)
    if not isinstance(d, dict) or "status" not in d:
        raise ValueError("not a station estimate")

    def array(key: str, shape: tuple[int, ...]) -> np.ndarray:
        value = d.get(key)
        if value is None or value == []:
            return np.full(shape, np.nan) if -1 not in shape else np.zeros((0, 2))
        return np.asarray(value, dtype=float).reshape(shape)

    def number(key: str) -> float:
        value = d.get(key)
        return float("nan") if value is None else float(value)

    fields: dict[str, Any] = {k: array(k, shape) for k, shape in _ESTIMATE_ARRAYS.items()}
    fields |= {k: number(k) for k in _ESTIMATE_FLOATS}
    return StationEstimate(
        station_id=str(d.get("station_id")),
        status=d["status"],
        source=str(d.get("source", "none")),
        sessions=int(d.get("sessions") or 0),
        ranges=int(d.get("ranges") or 0),
        flagged=bool(d.get("flagged")),
        # estimates stored before radios were calibrated: those the fleet located were
        calibrated=bool(d.get("calibrated", d["status"] == "ok")),
        message=str(d.get("message") or ""),
        **fields,
    )


def parsed_estimates(records: Mapping[str, Any]) -> dict[str, StationEstimate]:
    """Station id -> the fleet's estimate, from ``station_estimates`` records (those not yet
    computed, or unreadable, are left out)."""
    out: dict[str, StationEstimate] = {}
    for sid, rec in records.items():
        text = getattr(rec, "estimate_json", None)
        if not text:
            continue
        try:
            out[sid] = estimate_from_json(text)
        except (ValueError, TypeError, KeyError):
            continue  # a damaged row: the station is not trusted by the fleet
    return out


# ---------------------------------------------------------------- what sessions take as known


def trusted_map(
    stations: Mapping[str, Any], fleet: Mapping[str, StationEstimate]
) -> dict[str, tuple[float, float]]:
    """Station id -> (x, y) metres in W that sessions take as known, by id: the exact surveys,
    and the stations the fleet located to ``TRUSTED_SIGMA_M`` (:func:`trusted_stations`).
    ``stations``: station records; ``fleet``: the fleet's estimates (:func:`parsed_estimates`)."""
    surveys: dict[Hashable, StationSurvey] = {sid: survey_of(s) for sid, s in stations.items()}
    ours: dict[Hashable, StationEstimate] = {sid: e for sid, e in fleet.items() if sid in surveys}
    known = trusted_stations(surveys, ours, max_sigma=TRUSTED_SIGMA_M)
    xy = {str(sid): (float(p[0]), float(p[1])) for sid, p in known.items()}
    return dict(sorted(xy.items()))


def station_use(
    station: Any, estimate: StationEstimate | None
) -> tuple[float, float, UseSource] | None:
    """``(x, y, source)`` of what sessions take for one station now (source ``survey``,
    ``fleet`` or ``fleet+survey``), or None when they do not take it as known."""
    survey = survey_of(station)
    surveys: dict[Hashable, StationSurvey] = {station.station_id: survey}
    fleet: dict[Hashable, StationEstimate] = {}
    if estimate is not None:
        fleet[station.station_id] = estimate
    known = trusted_stations(surveys, fleet, max_sigma=TRUSTED_SIGMA_M)
    xy = known.get(station.station_id)
    if xy is None:
        return None
    exact = survey.position_w is not None and survey.covariance_w is None
    source = "survey" if exact or estimate is None else estimate.source
    return float(xy[0]), float(xy[1]), cast(UseSource, source)


def _calibrated(
    known: Mapping[str, tuple[float, float]], fleet: Mapping[str, StationEstimate]
) -> dict[str, StationEstimate]:
    """The fleet's estimates of the stations in ``known`` whose radio it calibrated (located,
    or surveyed exactly: :attr:`factors.StationEstimate.calibrated`)."""
    return {sid: fleet[sid] for sid in known if sid in fleet and fleet[sid].calibrated}


def located_sigmas(
    known: Mapping[str, tuple[float, float]],
    fleet: Mapping[str, StationEstimate],
    configured: Mapping[str, float],
    default_sigma: float,
) -> dict[str, float]:
    """Station id -> the sigma (m) of its ranges that give none: ``configured`` (the stations'
    ``range_sigma``), else for a station in ``known`` whose radio the fleet calibrated, the
    noise it found (else ``default_sigma``). What the fleet's estimate adds to it is its range
    model's (:func:`located_models`)."""
    out = dict(configured)
    for sid, est in _calibrated(known, fleet).items():
        if sid not in out:
            out[sid] = float(est.sigma) if np.isfinite(est.sigma) else float(default_sigma)
    return out


def located_models(
    known: Mapping[str, tuple[float, float]], fleet: Mapping[str, StationEstimate]
) -> dict[str, RangeModel]:
    """Station id -> the range model sessions correct its ranges by, for each station in
    ``known`` whose radio the fleet calibrated: the radio's offset and scale, and the
    estimate's uncertainty added to the sigma (:meth:`factors.StationEstimate.range_model`)."""
    out: dict[str, RangeModel] = {}
    for sid, est in _calibrated(known, fleet).items():
        model = est.range_model()
        if model is not None:
            out[sid] = model
    return out
