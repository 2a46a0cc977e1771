"""Request and response bodies (pydantic 2). Units and frames are in each field's description.

Frames: W is the world frame of the stations (metres); N is a session's navigation frame (origin
at its first keyframe, x along the initial heading; metres and radians). Times ``t`` are seconds
on the vehicle's own clock, finite, and within the session's [t_start, t_end] when those are set;
``*_at`` times are Unix epoch seconds (UTC) on the service's clock.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    model_validator,
)

from singlelink.factors import OnlineConfig
from singlelink.factors import bounds as b

ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._:\-]*$"
# the two clocks of the API: measurement times are the vehicle's, bookkeeping the service's
VEHICLE_CLOCK = (
    "seconds on the vehicle's own clock (whatever epoch it counts from: the service only orders "
    "and subtracts the times of one session, never compares them with its own clock)"
)
SERVER_CLOCK = "Unix epoch seconds (UTC) on the service's clock"
Finite = Annotated[float, Field(allow_inf_nan=False)]
# physical bounds (factors.bounds): a finite but absurd value would swamp an estimate
Coordinate = Annotated[
    float, Field(allow_inf_nan=False, ge=-b.MAX_COORDINATE_M, le=b.MAX_COORDINATE_M)
]
Heading = Annotated[float, Field(allow_inf_nan=False, ge=-b.MAX_HEADING_RAD, le=b.MAX_HEADING_RAD)]
Time = Annotated[float, Field(allow_inf_nan=False, ge=-b.MAX_TIME_S, le=b.MAX_TIME_S)]
RangeM = Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=b.MAX_RANGE_M)]
SigmaM = Annotated[float, Field(allow_inf_nan=False, ge=b.MIN_SIGMA_M, le=b.MAX_SIGMA_M)]
Pixel = Annotated[float, Field(allow_inf_nan=False, ge=-1.0e6, le=1.0e6)]
Identifier = Annotated[str, Field(min_length=1, max_length=128, pattern=ID_PATTERN)]


def _check_covariance(value: list[list[float]]) -> list[list[float]]:
    problem = b.covariance_problem(value)
    if problem is not None:
        raise ValueError(problem)
    return value


Matrix3 = Annotated[
    list[
        Annotated[
            list[Annotated[float, Field(ge=-3 * b.MAX_VARIANCE, le=3 * b.MAX_VARIANCE)]],
            Field(min_length=3, max_length=3),
        ]
    ],
    Field(min_length=3, max_length=3),
    AfterValidator(_check_covariance),
]
Status = Literal["resolved", "ambiguous", "no_fix"]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)  # no "1" -> 1.0, no 0 -> false


# ---------------------------------------------------------------- stations and vehicles


# a rough survey's 2x2 covariance, m^2: sigmas from 1 mm to the coordinates' bound
SURVEY_MIN_VARIANCE = 1.0e-6
SURVEY_MAX_VARIANCE = b.MAX_COORDINATE_M**2


def survey_covariance_problem(value: Any) -> str | None:
    """Why a rough survey's 2x2 covariance (m^2) is unusable, or None: it must be finite,
    symmetric and positive definite with eigenvalues in [SURVEY_MIN_VARIANCE,
    SURVEY_MAX_VARIANCE]."""
    try:
        c = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return "covariance must be a finite 2x2 matrix"
    if c.shape != (2, 2) or not np.isfinite(c).all():
        return "covariance must be a finite 2x2 matrix"
    scale = float(np.max(np.abs(c)))
    if np.max(np.abs(c - c.T)) > b.SYMMETRY_TOLERANCE * max(scale, 1e-300):
        return "covariance must be symmetric"
    eig = np.linalg.eigvalsh(c)
    if eig[0] < SURVEY_MIN_VARIANCE or eig[-1] > SURVEY_MAX_VARIANCE:
        hint = "; give none for exact coordinates" if 0.0 < eig[0] < SURVEY_MIN_VARIANCE else ""
        return (
            "covariance must be positive definite with eigenvalues in "
            f"[{SURVEY_MIN_VARIANCE:g}, {SURVEY_MAX_VARIANCE:g}] m^2 (got {eig[0]:.3g} .. "
            f"{eig[-1]:.3g}){hint}"
        )
    return None


def _check_survey_covariance(value: list[list[float]]) -> list[list[float]]:
    problem = survey_covariance_problem(value)
    if problem is not None:
        raise ValueError(problem)
    return value


SurveyVariance = Annotated[
    float, Field(allow_inf_nan=False, ge=-SURVEY_MAX_VARIANCE, le=SURVEY_MAX_VARIANCE)
]
Matrix2 = Annotated[
    list[Annotated[list[SurveyVariance], Field(min_length=2, max_length=2)]],
    Field(min_length=2, max_length=2),
    AfterValidator(_check_survey_covariance),
]


class StationIn(_Body):
    """A station as surveyed: coordinates taken as exact (``x``, ``y``), a rough survey (the
    coordinates with their ``covariance``), or none (unsurveyed: ``x`` and ``y`` absent or
    null). Sessions take as known the exact surveys and the stations the fleet's sessions have
    located (see ``fleet`` and ``used_as`` of the station); the ranges to the others are stored
    and become the fleet's evidence about them."""

    x: Coordinate | None = Field(
        default=None,
        description="Station x in W, metres (|x| <= 1e7); absent or null, with y: unsurveyed.",
    )
    y: Coordinate | None = Field(
        default=None,
        description="Station y in W, metres (|y| <= 1e7); absent or null, with x: unsurveyed.",
    )
    covariance: Matrix2 | None = Field(
        default=None,
        description="A rough survey: the 2x2 covariance of (x, y) in W, m^2, symmetric positive "
        "definite (eigenvalues 1e-6 to 1e14). Sessions do not use a rough survey until the "
        "fleet's data confirm or correct it. Absent or null: x and y are exact.",
    )
    coverage_radius: Finite | None = Field(
        default=None,
        gt=0,
        le=b.MAX_RANGE_M,
        description="Radius within which the station is heard, metres (<= 1e6).",
    )
    range_sigma: SigmaM | None = Field(
        default=None, description="Standard deviation of its ranges, metres (1e-3 to 1e4)."
    )

    @model_validator(mode="after")
    def _coordinates_together(self) -> StationIn:
        if (self.x is None) != (self.y is None):
            raise ValueError(
                "x and y must be given together (both absent or null: an unsurveyed station)"
            )
        if self.covariance is not None and self.x is None:
            raise ValueError("a covariance needs the coordinates it is of (x and y)")
        return self


SurveyStatus = Literal["ok", "ambiguous", "not_observable", "insufficient_data"]
EstimateSource = Literal["fleet", "fleet+survey", "survey", "none"]
UseSource = Literal["survey", "fleet", "fleet+survey"]


class StationFleetOut(BaseModel):
    """The fleet's estimate of a station from the resolved sessions that heard it (their world
    positions, without the station where they used it, and their ranges), checked against its
    survey: its position and radio, or for an exact survey its radio."""

    version: int = Field(description="Number of this estimate; each new one is one higher.")
    computed_at: float = Field(description="When it was computed: " + SERVER_CLOCK + ".")
    status: SurveyStatus = Field(
        description="ok: located; ambiguous: a second minimum (e.g. the mirror image across a "
        "straight pass) is not rejected; not_observable: the data do not determine it (a "
        "singular problem, or the position's largest sigma over 2 m); insufficient_data: "
        "fewer than 6 ranges."
    )
    x: float | None = Field(
        description="Position x in W, metres, that the estimate gives for the station: the "
        "fleet's fused with a consistent rough survey, the fleet's alone when there is no "
        "survey or it is flagged, the survey when the data do not locate it; null: none."
    )
    y: float | None = Field(description="Position y in W, metres (see x); null: none.")
    covariance: list[list[float]] | None = Field(
        description="2x2 covariance of (x, y) in W, m^2; null: none."
    )
    source: EstimateSource = Field(description="Where x, y come from.")
    fleet_x: float | None = Field(
        description="The data's position x alone, W metres (null unless ok)."
    )
    fleet_y: float | None = Field(
        description="The data's position y alone, W metres (null unless ok)."
    )
    fleet_covariance: list[list[float]] | None = Field(
        description="2x2 covariance of the data's position, W m^2 (null unless ok)."
    )
    offset: float | None = Field(description="The station's range offset b, metres.")
    offset_sigma: float | None = Field(description="1-sigma of the offset, metres.")
    scale: float | None = Field(
        description="The station's range scale error k (ranges read (1 + k) x distance + b), "
        "dimensionless."
    )
    scale_sigma: float | None = Field(description="1-sigma of the scale error.")
    sigma: float | None = Field(description="The noise of its ranges, metres.")
    sessions: int = Field(description="Sessions whose ranges the estimate uses.")
    ranges: int = Field(description="Ranges the estimate uses.")
    survey_distance: float | None = Field(
        description="Distance from the data's position to the survey, metres (null without a "
        "survey, or unless ok)."
    )
    survey_d2: float | None = Field(
        description="Squared Mahalanobis distance of that difference (covariances of both)."
    )
    flagged: bool = Field(
        description="The survey is inconsistent with the data (beyond the chi-square bound at "
        "a false-alarm rate of 1e-3): the data's position is used for a rough survey; an exact "
        "one is used as stated, but its radio is not calibrated."
    )
    calibrated: bool = Field(
        description="Sessions that use the station correct its ranges by this offset and "
        "scale, and add the estimate's uncertainty to their sigma: the fleet located it, or it "
        "is surveyed exactly (its radio then found with the position held there) and the data "
        "do not flag the survey."
    )
    candidates: list[list[float]] = Field(
        description="The distinct minima found, best first: (x, y) in W, metres."
    )
    message: str = Field(description="Why this status, in words.")


class StationUse(BaseModel):
    """The coordinates sessions take for a station now."""

    x: float = Field(description="x in W, metres.")
    y: float = Field(description="y in W, metres.")
    source: UseSource = Field(
        description="survey: the exact survey; fleet: the fleet's data (no survey, or a rough "
        "one they flagged); fleet+survey: the data fused with a consistent rough survey."
    )


class StationOut(StationIn):
    station_id: str = Field(description="The station's identifier.")
    updated_at: float = Field(description="Last change: " + SERVER_CLOCK + ".")
    surveyed: bool = Field(description="It has coordinates (exact or rough).")
    fleet: StationFleetOut | None = Field(
        default=None,
        description="The fleet's estimate of it; null until the workers first evaluated "
        "evidence about it (sessions give none about a station they take as known, so an "
        "exactly surveyed station has none).",
    )
    used_as: StationUse | None = Field(
        default=None,
        description="What sessions take as its coordinates now; null: they do not use it (its "
        "ranges are rejected as to an unknown station and become the fleet's evidence).",
    )


class StationList(BaseModel):
    stations: list[StationOut]
    next_cursor: str | None = Field(
        default=None,
        description="Pass as cursor for the next page; null on the last page.",
    )


class VehicleOut(BaseModel):
    vehicle_id: str
    created_at: float = Field(description="First seen: " + SERVER_CLOCK + ".")
    sessions: int = Field(description="Number of sessions of this vehicle.")


class VehicleList(BaseModel):
    vehicles: list[VehicleOut]
    next_cursor: str | None = Field(
        default=None,
        description="Pass as cursor for the next page; null on the last page.",
    )


# ---------------------------------------------------------------- sessions


class StereoRigIn(_Body):
    """A rectified stereo rig (pinhole, pixels); the right camera sits at [baseline, 0, 0] in C."""

    fx: Finite = Field(gt=0, le=1e5, description="Focal length along u, pixels.")
    fy: Finite = Field(gt=0, le=1e5, description="Focal length along v, pixels.")
    cx: Pixel = Field(description="Principal point u, pixels.")
    cy: Pixel = Field(description="Principal point v, pixels.")
    baseline: Finite = Field(gt=0, le=100.0, description="Stereo baseline, metres.")
    width: int = Field(gt=0, le=16384, description="Image width, pixels.")
    height: int = Field(gt=0, le=16384, description="Image height, pixels.")
    camera_height: Finite | None = Field(
        default=None,
        gt=0,
        le=100.0,
        description="Height of the left camera above the ground, metres.",
    )
    pitch: Finite | None = Field(
        default=None,
        ge=-1.5708,
        le=1.5708,
        description="Camera pitch, radians (positive: tilted down).",
    )


class SessionOptions(_Body):
    estimate_bias: bool = Field(default=True, description="Estimate one shared range bias, m.")
    estimate_scale: bool = Field(
        default=False,
        description="Estimate one shared range scale error k (ranges read (1 + k) x distance), "
        "for radios whose ranges grow too long with distance.",
    )
    robust: bool = Field(default=True, description="Huber kernel on the ranges.")
    calibrate_noise: bool = Field(
        default=True,
        description="Calibrate the range sigma and a factor on the VO covariances from the "
        "residuals of the whole-data solves; the fixed-lag smoother keeps the resolving "
        "solve's levels. The stations' and rows' sigmas are then starting values.",
    )
    solver: Literal["incremental", "batch"] = Field(
        default="incremental",
        description="incremental: once resolved, a fixed-lag smoother over the last lag_s "
        "seconds (bounded cost per batch; per-keyframe covariances omitted); batch: re-solve "
        "the whole log for every estimate (cost grows with the drive).",
    )
    lag_s: float = Field(
        default=30.0,
        gt=0.0,
        le=3600.0,
        description="incremental solver: seconds of keyframes smoothed jointly; older keyframes "
        "keep their smoothed pose, and data arriving older than the window are not used online.",
    )
    node_interval_s: float = Field(
        default=OnlineConfig.node_interval_s,
        ge=0.0,
        le=10.0,
        description="incremental solver: seconds between the smoother's pose variables, less "
        "than lag_s; the keyframes between two are smoothed through them by their VO motion and "
        "keep a trajectory row each. 0: every keyframe is a variable (cost per second of drive "
        "then grows with the keyframe rate).",
    )

    @model_validator(mode="after")
    def _interval_inside_lag(self) -> SessionOptions:
        if self.node_interval_s >= self.lag_s:
            raise ValueError("node_interval_s must be less than lag_s")
        return self


class SessionCreate(_Body):
    session_id: Identifier | None = Field(
        default=None, description="Client-chosen id (idempotent create); generated when absent."
    )
    t_start: Time | None = Field(
        default=None, description="Earliest accepted time t: " + VEHICLE_CLOCK + "."
    )
    t_end: Time | None = Field(
        default=None, description="Latest accepted time t: " + VEHICLE_CLOCK + "."
    )
    rig: StereoRigIn | None = Field(
        default=None, description="Stereo rig; needed for feature and image keyframes."
    )
    options: SessionOptions = Field(default_factory=SessionOptions)


class NoiseLevelsOut(BaseModel):
    range: float = Field(description="Factor on every range sigma given (or the default).")
    vo_translation: float = Field(description="Factor on the VO motions' x, y sigmas.")
    vo_heading: float = Field(description="Factor on the VO motions' heading sigmas.")
    uncertainty: float = Field(
        default=0.0,
        description="How well the drive that calibrated them determined them (relative 1-sigma); "
        "the test that keeps them allows for it.",
    )


class SessionOut(BaseModel):
    session_id: str
    vehicle_id: str
    created_at: float = Field(description="Created: " + SERVER_CLOCK + ".")
    t_start: float | None = Field(description="Earliest accepted time t: " + VEHICLE_CLOCK + ".")
    t_end: float | None = Field(description="Latest accepted time t: " + VEHICLE_CLOCK + ".")
    rig: StereoRigIn | None
    options: SessionOptions
    log_seq: int = Field(description="Sequence number of the newest log entry (batch).")
    estimated_seq: int = Field(description="Log entry the latest stored estimate reflects.")
    noise_levels: NoiseLevelsOut | None = Field(
        default=None,
        description="The noise levels the session started from: its vehicle's, calibrated by "
        "the newest of its earlier sessions that calibrated them when this one was created "
        "(kept while this drive's residuals agree with them, calibrated again where they do "
        "not); null for a vehicle's first session (calibrated from the given sigmas).",
    )


class SessionList(BaseModel):
    sessions: list[SessionOut]
    next_cursor: str | None = Field(
        default=None,
        description="Pass as cursor for the next page; null on the last page.",
    )


# ---------------------------------------------------------------- batches


class PoseKeyframe(_Body):
    t: Time = Field(description="Keyframe time: " + VEHICLE_CLOCK + " (|t| <= 1e10).")
    x: Coordinate = Field(description="Position x in N, metres (|x| <= 1e7).")
    y: Coordinate = Field(description="Position y in N, metres (|y| <= 1e7).")
    phi: Heading = Field(
        description="Heading in N, radians (counter-clockwise from N's x axis; |phi| <= 1e6)."
    )
    covariance: Matrix3 | None = Field(
        default=None,
        description="3x3 covariance of the relative motion from the previous keyframe, in that "
        "keyframe's body frame (x, y in m^2, phi in rad^2): symmetric, eigenvalues in "
        "[1e-14, 1e4]. Absent: 1 % of the motion.",
    )


class PoseKeyframeBatch(_Body):
    batch_id: Identifier = Field(description="Client id of the batch; retries reuse it.")
    kind: Literal["poses"] = "poses"
    keyframes: list[PoseKeyframe] = Field(min_length=1)


class FeatureFrame(_Body):
    t: Time = Field(description="Frame time: " + VEHICLE_CLOCK + " (|t| <= 1e10).")
    features: list[Annotated[list[Pixel], Field(min_length=4, max_length=4)]] = Field(
        description="Rows (track_id, u_left, u_right, v) of rectified pixel coordinates."
    )


class FeatureKeyframeBatch(_Body):
    batch_id: Identifier = Field(description="Client id of the batch; retries reuse it.")
    kind: Literal["features"]
    frames: list[FeatureFrame] = Field(min_length=1)


def _keyframe_kind(value: Any) -> str:
    kind = value.get("kind", "poses") if isinstance(value, dict) else getattr(value, "kind", None)
    return str(kind)


KeyframeBatch = Annotated[
    Annotated[PoseKeyframeBatch, Tag("poses")] | Annotated[FeatureKeyframeBatch, Tag("features")],
    Discriminator(_keyframe_kind),
]


class RangeIn(_Body):
    t: Time = Field(description="Measurement time: " + VEHICLE_CLOCK + " (|t| <= 1e10).")
    station_id: Identifier = Field(description="A station registered with PUT /v1/stations.")
    range: RangeM = Field(description="Measured range, metres (0 to 1e6).")
    sigma: SigmaM | None = Field(
        default=None,
        description="Range standard deviation, m (1e-3 to 1e4; default: the station's).",
    )


class RangeBatch(_Body):
    batch_id: Identifier = Field(description="Client id of the batch; retries reuse it.")
    ranges: list[RangeIn] = Field(min_length=1)


# ---------------------------------------------------------------- fleet uploads (columnar)


class KeyframeColumns(_Body):
    """Keyframes as columns, one entry per keyframe (as :class:`PoseKeyframe`'s fields)."""

    t: list[Time] = Field(min_length=1, description="Keyframe times: " + VEHICLE_CLOCK + ".")
    x: list[Coordinate] = Field(description="Positions x in N, metres.")
    y: list[Coordinate] = Field(description="Positions y in N, metres.")
    phi: list[Heading] = Field(description="Headings in N, radians.")
    covariance: list[Matrix3 | None] | None = Field(
        default=None,
        description="Each keyframe's motion covariance as in PoseKeyframe (null entries, or "
        "no column: 1 % of the motion).",
    )

    @model_validator(mode="after")
    def _same_lengths(self) -> KeyframeColumns:
        n = len(self.t)
        columns = {"x": self.x, "y": self.y, "phi": self.phi}
        if self.covariance is not None:
            columns["covariance"] = self.covariance  # type: ignore[assignment]
        for name, column in columns.items():
            if len(column) != n:
                raise ValueError(f"{name} has {len(column)} entries; t has {n}")
        return self


class RangeColumns(_Body):
    """Ranges as columns, one entry per range (as :class:`RangeIn`'s fields)."""

    t: list[Time] = Field(min_length=1, description="Measurement times: " + VEHICLE_CLOCK + ".")
    station_id: list[Identifier] = Field(description="Stations registered with PUT /v1/stations.")
    range: list[RangeM] = Field(description="Measured ranges, metres.")
    sigma: list[SigmaM | None] | None = Field(
        default=None, description="Range standard deviations, m (null: the station's)."
    )

    @model_validator(mode="after")
    def _same_lengths(self) -> RangeColumns:
        n = len(self.t)
        columns: dict[str, list[Any]] = {"station_id": self.station_id, "range": self.range}
        if self.sigma is not None:
            columns["sigma"] = self.sigma
        for name, column in columns.items():
            if len(column) != n:
                raise ValueError(f"{name} has {len(column)} entries; t has {n}")
        return self


class FleetKeyframes(_Body):
    session_id: Identifier = Field(description="The session (created with POST .../sessions).")
    batch_id: Identifier = Field(description="Client id of the batch; retries reuse it.")
    kind: Literal["poses"]
    keyframes: KeyframeColumns


class FleetRanges(_Body):
    session_id: Identifier = Field(description="The session (created with POST .../sessions).")
    batch_id: Identifier = Field(description="Client id of the batch; retries reuse it.")
    kind: Literal["ranges"]
    ranges: RangeColumns


FleetItem = Annotated[FleetKeyframes | FleetRanges, Field(discriminator="kind")]


class FleetUpload(_Body):
    """Many sessions' batches in one request (a fleet backend's aggregate)."""

    items: list[FleetItem] = Field(
        min_length=1,
        description="Batches of any of the tenant's sessions; each is stored, or refused, on "
        "its own.",
    )


class BatchAck(BaseModel):
    session_id: str
    batch_id: str
    kind: Literal["poses", "features", "images", "ranges"]
    status: Literal["accepted", "applied"] = Field(
        description="accepted: stored durably; applied: reflected in the stored estimate."
    )
    log_seq: int = Field(description="The batch's sequence number in the session's log.")
    received_at: float = Field(description="When it was first stored: " + SERVER_CLOCK + ".")
    items: int = Field(description="Measurements in the batch.")
    new: int = Field(description="Measurements stored (first seen).")
    duplicates: int = Field(description="Measurements already in the log (same time), ignored.")
    replayed: bool = Field(description="true when this is a retry of an already stored batch.")


class FleetItemResult(BaseModel):
    index: int = Field(description="The item's position in the request's items.")
    status: int = Field(
        description="202: stored durably (or a retry of a stored batch); 404, 409, 413, 422: "
        "refused, nothing of this item stored (see problem)."
    )
    ack: BatchAck | None = Field(default=None, description="As the per-session upload's.")
    problem: Problem | None = Field(default=None, description="Why the item was refused.")


class FleetResults(BaseModel):
    results: list[FleetItemResult] = Field(description="One per item, in the request's order.")
    stored: int = Field(description="Items stored (202).")
    refused: int = Field(description="Items refused.")


# ---------------------------------------------------------------- estimates


class _EstimateMeta(BaseModel):
    session_id: str
    log_seq: int = Field(description="Log entry this estimate reflects (0: no data).")
    latest_log_seq: int = Field(description="Newest log entry of the session.")
    computed_at: float | None = Field(
        description="When the estimate was stored: " + SERVER_CLOCK + "; null before any."
    )
    computed_at_rfc3339: str | None = Field(
        default=None,
        description="computed_at as an RFC 3339 UTC timestamp (2026-01-31T12:00:00.123456Z); "
        "null before any.",
    )
    age_s: float | None = Field(
        description="Seconds from computed_at to this answer (the service's clock); null before "
        "any."
    )


class SetAside(BaseModel):
    keyframes: int = Field(default=0, description="Keyframes not used.")
    covariances: int = Field(
        default=0, description="Keyframes used with the VO model's sigmas, not their covariance."
    )
    ranges: int = Field(default=0, description="Ranges not used.")
    stations: dict[str, str] = Field(
        default_factory=dict, description="Stations not used (their ranges neither), and why."
    )
    reasons: list[str] = Field(default_factory=list, description="Why, for the first 20 rows.")


class QuarantinedEntry(BaseModel):
    log_seq: int = Field(description="The log entry (batch) left out.")
    reason: str = Field(description="The estimator's error on it.")


class FrontEndOut(BaseModel):
    """The built-in stereo front end of a session fed frames (features or images)."""

    keyframes: int = Field(description="Keyframes it made that are in the session's N.")
    rejected_frames: int = Field(description="Frames it could not read (malformed rows).")
    keyframes_after_lost_track: int = Field(
        description="Keyframes of VO sessions after a loss too long to link: not used."
    )
    bridged_losses: int = Field(
        default=0,
        description="Short losses bridged by a constant-velocity motion with an inflated "
        "covariance (the session went on).",
    )
    linked_sessions: int = Field(
        default=0,
        description="Longer losses after which the front end's new VO session was put into N "
        "through the predicted motion over the gap (with its covariance).",
    )


class EstimateSummaryOut(_EstimateMeta):
    status: Status
    message: str | None = Field(description="Why this status, in words.")
    keyframes: int = Field(description="Keyframes in the solved log.")
    ranges: int = Field(description="Ranges in the solved log.")
    rejected: int = Field(description="Ranges not used (outside the keyframes' span, gaps).")
    bias: dict[str, float | None] = Field(description="Estimated range bias, metres.")
    bias_sigma: dict[str, float | None] = Field(description="1-sigma of the bias, metres.")
    scale: float | None = Field(
        default=None,
        description="Estimated range scale error k, dimensionless (null unless estimate_scale).",
    )
    residuals: dict[str, Any] = Field(description="Range residual statistics, metres.")
    integrity: dict[str, Any] | None = Field(description="Residual tests, protection levels.")
    noise: dict[str, Any] | None = Field(
        default=None,
        description="The range and VO noise levels calibrated from the residuals "
        "(range_sigma m; range_sigma_scale, vo_sigma_scale on the VO translation and "
        "vo_heading_scale on its heading, each with its 1-sigma, status and redundancy), "
        "or null when not calibrated; once resolved, those of the resolving solve, which the "
        "fixed-lag smoother keeps. Status carried: the session's noise_levels (its vehicle's, "
        "from an earlier session) were kept, as the residuals agreed with them.",
    )
    ignored: dict[str, int] = Field(
        default_factory=dict,
        description="keyframes and ranges in the log that the online (fixed-lag) estimate does "
        "not use: older than its window when they arrived, or to a station added after the "
        "session was resolved. A rebuild with solver=batch uses them.",
    )
    set_aside: SetAside = Field(
        default_factory=lambda: SetAside(),
        description="Rows in the log that are not used because they are outside the physical "
        "bounds (a row stored before they were checked) or far outside the session's time span.",
    )
    quarantined_entries: list[QuarantinedEntry] = Field(
        default_factory=list,
        description="Log entries (the first 20) whose estimation failed: the session is "
        "estimated without them.",
    )
    quarantined_count: int = Field(default=0, description="Quarantined log entries, all.")
    front_end: FrontEndOut | None = Field(
        default=None, description="The stereo front end's counts; null for pose keyframes."
    )
    solve_ms: float | None = Field(description="Time the last estimate took, milliseconds.")


class AnchorOut(BaseModel):
    station_id: str
    status: str = Field(
        description="ok, or why not (not_observable, insufficient_data, not_converged)."
    )
    position_n: list[float] | None = Field(description="Station position in N, metres (x, y).")
    covariance_n: list[list[float]] | None = Field(description="2x2 covariance in N, m^2.")
    ranges: int = Field(description="Ranges to this station in the log.")


class AnchorsOut(_EstimateMeta):
    anchors: list[AnchorOut]


class TransformOut(_EstimateMeta):
    status: Status = Field(
        description="resolved: >= 2 stations located; ambiguous: one (rotation about it "
        "unobservable); no_fix: none."
    )
    rotation: float | None = Field(description="Rotation angle of N in W, radians.")
    translation: list[float] | None = Field(description="Position of N's origin in W, metres.")
    covariance: list[list[float]] | None = Field(
        description="3x3 covariance of (tx, ty, theta), m^2 and rad^2."
    )
    stations: list[str] = Field(description="Stations the transform rests on.")


class TrajectoryOut(_EstimateMeta):
    frame: Literal["world", "nav"]
    status: Status
    times: list[float] = Field(description="Keyframe times t: " + VEHICLE_CLOCK + ".")
    poses: list[list[float]] = Field(description="(x, y, phi) per keyframe: metres, radians.")
    covariances: list[list[list[float]]] | None = Field(
        description="3x3 marginal covariance per keyframe (world frame), or null (the "
        "incremental solver stores the current pose's only, see the pose endpoint)."
    )
    protection_levels: list[float] | None = Field(
        default=None,
        description="Fault-free horizontal protection level per keyframe at integrity risk "
        "1e-7, metres, from its covariance; null with the covariances.",
    )
    next_cursor: str | None = Field(
        None, description="Pass as cursor for the next page; null on the last page."
    )


class Ambiguity(BaseModel):
    station_id: str
    center_w: list[float] = Field(description="The one located station, W metres.")
    radius: float = Field(description="Distance of the vehicle from it, metres.")


class PoseOut(_EstimateMeta):
    vehicle_id: str
    status: Status
    t: float | None = Field(
        description="Time of the newest estimated keyframe: " + VEHICLE_CLOCK + "."
    )
    pose: list[float] | None = Field(description="(x, y, phi) in W: metres, radians.")
    covariance: list[list[float]] | None = Field(description="3x3, m^2 and rad^2.")
    pose_n: list[float] | None = Field(description="(x, y, phi) in N: metres, radians.")
    ambiguity: Ambiguity | None = Field(
        description="With one station: the circle of possible positions, else null."
    )
    coverage: Literal["range", "dead_reckoning"] | None = Field(
        default=None,
        description="range: the pose is within 2 s of a range to a known station; "
        "dead_reckoning: it is carried by the VO since since_range_s (its covariance grows "
        "with that motion); null without a pose.",
    )
    last_range_t: float | None = Field(
        default=None,
        description="Time of the newest range to a known station: " + VEHICLE_CLOCK + ".",
    )
    since_range_s: float | None = Field(
        default=None,
        description="Seconds from that range to the pose's time t (both on the vehicle's clock).",
    )
    protection_level: float | None = Field(
        default=None,
        description="Fault-free horizontal protection level of the pose at integrity risk "
        "1e-7, metres, from its covariance (which grows with the motion since the last range "
        "and carries the bias uncertainty); it does not bound an undetected fault.",
    )
    alarm: bool | None = Field(
        default=None,
        description="True when a fault test of the estimate concerns this pose (a station "
        "off its coordinates, a station's ranges biased, a VO scale error or jump, a burst of "
        "outliers: the estimate's integrity.flags say which; on the fixed-lag path, a range in "
        "the smoother's window failed its innovation test: integrity.events), so the "
        "protection level does not hold; null before any test ran.",
    )


class PoseList(BaseModel):
    poses: list[PoseOut] = Field(
        description="The current pose of each vehicle (its newest session), by vehicle_id."
    )
    next_cursor: str | None = Field(
        default=None,
        description="Pass as cursor for the next page; null on the last page.",
    )


class FieldError(BaseModel):
    """One invalid field of a request."""

    loc: list[str | int] = Field(description="Where: 'body', 'path' or 'query', then the path.")
    msg: str = Field(description="What is wrong, in words.")
    type: str = Field(description="Machine-readable kind of error.")


class Problem(BaseModel):
    """RFC 9457 problem details (``application/problem+json``)."""

    type: str = Field(description="urn:singlelink:problem:<kind>.")
    title: str
    status: int
    detail: str | None = None
    instance: str | None = Field(default=None, description="The request path.")
    errors: list[FieldError] | None = Field(
        default=None, description="Per-field validation errors (422)."
    )
