"""Stations: known world coordinates, optional coverage radius and range sigma."""

from __future__ import annotations

from fastapi import APIRouter

from singlelink.app import models as m
from singlelink.app import storage
from singlelink.app.routes.deps import DB, StationId, Tenant, problems
from singlelink.app.schemas import StationIn, StationList, StationOut

router = APIRouter(prefix="/v1/stations", tags=["stations"])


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


@router.get("", operation_id="list_stations", summary="All stations", responses=problems())
def list_stations(db: DB, tenant: Tenant) -> StationList:
    with db.read() as s:
        return StationList(stations=[station_out(x) for x in storage.list_stations(s, tenant)])
