"""Stations: known world coordinates, optional coverage radius and range sigma."""

from __future__ import annotations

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
from singlelink.app.schemas import StationIn, StationList, StationOut

router = APIRouter(prefix="/v1/stations", tags=["stations"])
CURSOR_KIND = "stations"


def station_out(s: m.Station) -> StationOut:
    return StationOut(
        station_id=s.station_id,
        x=s.x,
        y=s.y,
        coverage_radius=s.coverage_radius,
        range_sigma=s.range_sigma,
        updated_at=s.updated_at,
    )


@router.put(
    "/{station_id}",
    operation_id="put_station",
    summary="Create or replace a station",
    responses=problems(422),
)
def put_station(station_id: StationId, body: StationIn, db: DB, tenant: Tenant) -> StationOut:
    with db.write() as s:
        return station_out(storage.put_station(s, tenant, station_id, body.model_dump()))


@router.get(
    "/{station_id}", operation_id="get_station", summary="One station", responses=problems(404)
)
def get_station(station_id: StationId, db: DB, tenant: Tenant) -> StationOut:
    with db.read() as s:
        return station_out(storage.get_station(s, tenant, station_id))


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
    return StationList(
        stations=[station_out(x) for x in page],
        next_cursor=link_next(request, response, next_cursor),
    )


@router.delete(
    "/{station_id}",
    operation_id="delete_station",
    summary="Forget a station: later ranges to it are refused; stored estimates stay as they are",
    status_code=204,
    response_class=Response,
    responses=problems(404) | {204: {"description": "Deleted."}},
)
def delete_station(station_id: StationId, db: DB, tenant: Tenant) -> Response:
    with db.write() as s:
        storage.delete_station(s, tenant, station_id)
    return Response(status_code=204)
