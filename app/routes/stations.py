"""Stations: world coordinates (exact, a rough survey with its covariance, or none), optional
coverage radius and range sigma, and the fleet's estimate of each (:mod:`app.station_map`)."""

from __future__ import annotations

import math
from typing import Any, cast

from fastapi import APIRouter, Request, Response

from singlelink.app import models as m
from singlelink.app import storage
from singlelink.app.cursors import decode_cursor, split_page
from singlelink.app.routes.deps import (
    DB,
    DEFAULT_LIMIT,
    LINK_HEADER,
    Cursor,
    Limit,
    StationId,
    Tenant,
    link_next,
    problems,
)
from singlelink.app.schemas import (
    EstimateSource,
    StationFleetOut,
    StationIn,
    StationList,
    StationOut,
    StationUse,
)
from singlelink.app.station_map import (
    covariance_json,
    estimate_from_json,
    station_use,
    survey_covariance,
)
from singlelink.factors import StationEstimate

router = APIRouter(prefix="/v1/stations", tags=["stations"])
CURSOR_KIND = "stations"


def _number(v: Any) -> float | None:
    return float(v) if v is not None and math.isfinite(float(v)) else None


def _matrix(a: Any) -> list[list[float]] | None:
    rows = [[float(v) for v in row] for row in a.tolist()]
    return rows if all(math.isfinite(v) for row in rows for v in row) else None


def fleet_out(row: m.StationEstimate, est: StationEstimate) -> StationFleetOut:
    """The stored estimate's fields (NaN as null)."""
    return StationFleetOut(
        version=row.version,
        computed_at=float(row.computed_at or 0.0),
        status=est.status,
        x=_number(est.position_w[0]),
        y=_number(est.position_w[1]),
        covariance=_matrix(est.covariance_w),
        source=cast(EstimateSource, est.source),
        fleet_x=_number(est.fleet_position_w[0]),
        fleet_y=_number(est.fleet_position_w[1]),
        fleet_covariance=_matrix(est.fleet_covariance_w),
        offset=_number(est.offset),
        offset_sigma=_number(est.offset_sigma),
        scale=_number(est.scale),
        scale_sigma=_number(est.scale_sigma),
        sigma=_number(est.sigma),
        sessions=est.sessions,
        ranges=est.ranges,
        survey_distance=_number(est.survey_distance),
        survey_d2=_number(est.survey_d2),
        flagged=bool(est.flagged),
        calibrated=bool(est.calibrated),
        candidates=[[float(v) for v in c] for c in est.candidates.tolist()],
        message=est.message,
    )


def station_out(s: m.Station, estimate: m.StationEstimate | None = None) -> StationOut:
    """A station row and the fleet's estimate of it (its ``station_estimates`` row)."""
    est = None
    if estimate is not None and estimate.estimate_json:
        est = estimate_from_json(estimate.estimate_json)
    use = station_use(s, est)
    return StationOut(
        station_id=s.station_id,
        x=s.x,
        y=s.y,
        covariance=survey_covariance(s),
        coverage_radius=s.coverage_radius,
        range_sigma=s.range_sigma,
        updated_at=s.updated_at,
        surveyed=s.x is not None and s.y is not None,
        fleet=fleet_out(estimate, est) if estimate is not None and est is not None else None,
        used_as=StationUse(x=use[0], y=use[1], source=use[2]) if use is not None else None,
    )


@router.put(
    "/{station_id}",
    operation_id="put_station",
    summary="Create or replace a station",
    responses=problems(422),
)
def put_station(station_id: StationId, body: StationIn, db: DB, tenant: Tenant) -> StationOut:
    """Without `x` and `y` the station is unsurveyed, with a `covariance` roughly surveyed:
    its ranges are accepted like any other's, and the fleet's resolved sessions locate it
    (`fleet`) before sessions take it as known (`used_as`). A new survey of a station the
    fleet has estimated is checked against its evidence again (by the workers, not in this
    request)."""
    fields = body.model_dump(exclude={"covariance"})
    fields["covariance_json"] = covariance_json(body.covariance)
    with db.write() as s:
        station = storage.put_station(s, tenant, station_id, fields)
        estimate = storage.station_estimates(s, tenant, [station_id]).get(station_id)
        return station_out(station, estimate)


@router.get(
    "/{station_id}", operation_id="get_station", summary="One station", responses=problems(404)
)
def get_station(station_id: StationId, db: DB, tenant: Tenant) -> StationOut:
    with db.read() as s:
        station = storage.get_station(s, tenant, station_id)
        estimate = storage.station_estimates(s, tenant, [station_id]).get(station_id)
        return station_out(station, estimate)


@router.get(
    "",
    operation_id="list_stations",
    summary="The stations, by id, one page at a time",
    responses=problems(422) | {200: {"description": "One page.", "headers": LINK_HEADER}},
)
def list_stations(
    request: Request,
    response: Response,
    db: DB,
    tenant: Tenant,
    limit: Limit = DEFAULT_LIMIT,
    cursor: Cursor = None,
) -> StationList:
    after = decode_cursor(CURSOR_KIND, cursor, (str,))
    with db.read() as s:
        rows = storage.list_stations(s, tenant, after[0] if after else None, limit + 1)
        page, next_cursor = split_page(rows, limit, CURSOR_KIND, lambda st: [st.station_id])
        estimates = storage.station_estimates(s, tenant, [st.station_id for st in page])
    return StationList(
        stations=[station_out(x, estimates.get(x.station_id)) for x in page],
        next_cursor=link_next(request, response, next_cursor),
    )


@router.delete(
    "/{station_id}",
    operation_id="delete_station",
    summary="Forget a station and the fleet's evidence about it: later ranges to it are "
    "refused; stored session estimates stay as they are",
    status_code=204,
    response_class=Response,
    responses=problems(404) | {204: {"description": "Deleted."}},
)
def delete_station(station_id: StationId, db: DB, tenant: Tenant) -> Response:
    with db.write() as s:
        storage.delete_station(s, tenant, station_id)
    return Response(status_code=204)
