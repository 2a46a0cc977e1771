"""Vehicles, their sessions, and the current world pose."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request, Response, status

from singlelink.app import storage
from singlelink.app.cursors import decode_cursor, split_page
from singlelink.app.etags import Identity, estimate_identity, weak_etag
from singlelink.app.routes.deps import (
    DB,
    DEFAULT_LIMIT,
    LINK_HEADER,
    Cursor,
    IfNoneMatch,
    Limit,
    Tenant,
    VehicleId,
    Workers,
    conditional,
    link_next,
    not_modified,
    problems,
)
from singlelink.app.routes.estimates import estimate_meta
from singlelink.app.routes.sessions import session_out
from singlelink.app.schemas import (
    Ambiguity,
    PoseOut,
    SessionCreate,
    SessionList,
    SessionOut,
    VehicleList,
    VehicleOut,
)

router = APIRouter(prefix="/v1/vehicles", tags=["vehicles"])


@router.get(
    "",
    operation_id="list_vehicles",
    summary="The vehicles, by id, one page at a time",
    responses=problems(422) | {200: {"description": "One page.", "headers": LINK_HEADER}},
)
def list_vehicles(
    request: Request,
    response: Response,
    db: DB,
    tenant: Tenant,
    limit: Limit = DEFAULT_LIMIT,
    cursor: Cursor = None,
) -> VehicleList:
    after = decode_cursor("vehicles", cursor, (str,))
    with db.read() as s:
        rows = storage.list_vehicles(s, tenant, after[0] if after else None, limit + 1)
    page, next_cursor = split_page(rows, limit, "vehicles", lambda row: [row[0].vehicle_id])
    return VehicleList(
        vehicles=[
            VehicleOut(vehicle_id=v.vehicle_id, created_at=v.created_at, sessions=n)
            for v, n in page
        ],
        next_cursor=link_next(request, response, next_cursor),
    )


@router.get(
    "/{vehicle_id}", operation_id="get_vehicle", summary="One vehicle", responses=problems(404)
)
def get_vehicle(vehicle_id: VehicleId, db: DB, tenant: Tenant) -> VehicleOut:
    with db.read() as s:
        v = storage.get_vehicle(s, tenant, vehicle_id)
        n = storage.session_count(s, tenant, vehicle_id)
    return VehicleOut(vehicle_id=v.vehicle_id, created_at=v.created_at, sessions=n)


@router.delete(
    "/{vehicle_id}",
    operation_id="delete_vehicle",
    summary="Delete a vehicle and all its sessions (their logs, estimates and trajectories)",
    status_code=204,
    response_class=Response,
    responses=problems(404) | {204: {"description": "Deleted."}},
)
def delete_vehicle(vehicle_id: VehicleId, db: DB, tenant: Tenant, worker: Workers) -> Response:
    with db.write() as s:
        keys = storage.delete_vehicle(s, tenant, vehicle_id)
    for key in keys:
        worker.forget(key)
    return Response(status_code=204)


@router.post(
    "/{vehicle_id}/sessions",
    operation_id="create_session",
    summary="Start a session (a new navigation frame N); the vehicle is created on first use",
    status_code=status.HTTP_201_CREATED,
    responses=problems(409, 422)
    | {200: {"description": "The session already existed with these fields."}},
)
def create_session(
    vehicle_id: VehicleId, body: SessionCreate, db: DB, tenant: Tenant, response: Response
) -> SessionOut:
    with db.write() as s:
        session, created = storage.create_session(
            s,
            tenant,
            vehicle_id,
            body.session_id,
            body.t_start,
            body.t_end,
            body.rig.model_dump() if body.rig else None,
            body.options.model_dump(),
        )
        out = session_out(session)
    if not created:
        response.status_code = status.HTTP_200_OK
    response.headers["Location"] = f"/v1/sessions/{out.session_id}"
    return out


@router.get(
    "/{vehicle_id}/sessions",
    operation_id="list_sessions",
    summary="The vehicle's sessions, oldest first, one page at a time",
    responses=problems(404, 422) | {200: {"description": "One page.", "headers": LINK_HEADER}},
)
def list_sessions(
    vehicle_id: VehicleId,
    request: Request,
    response: Response,
    db: DB,
    tenant: Tenant,
    limit: Limit = DEFAULT_LIMIT,
    cursor: Cursor = None,
) -> SessionList:
    after = decode_cursor("sessions", cursor, (float, str))
    with db.read() as s:
        storage.get_vehicle(s, tenant, vehicle_id)
        key = (after[0], after[1]) if after else None
        rows = storage.list_sessions(s, tenant, vehicle_id, key, limit + 1)
    page, next_cursor = split_page(
        rows, limit, "sessions", lambda last: [last.created_at, last.client_id]
    )
    return SessionList(
        sessions=[session_out(x) for x in page],
        next_cursor=link_next(request, response, next_cursor),
    )


@router.get(
    "/{vehicle_id}/pose",
    operation_id="get_vehicle_pose",
    summary="Current world pose of the vehicle (its newest session), with covariance and status",
    responses=problems(404) | conditional("The pose."),
)
async def get_vehicle_pose(
    vehicle_id: VehicleId,
    db: DB,
    tenant: Tenant,
    response: Response,
    if_none_match: IfNoneMatch = None,
) -> PoseOut:
    # async on purpose: one indexed read (a WAL snapshot on SQLite, never waiting for writers)
    # is cheaper on the event loop than a hop through the thread pool, where batch uploads may
    # be queued waiting for their commit
    row = _pose_row(vehicle_id, db, tenant)
    etag = weak_etag([pose_identity(row)])
    unchanged = not_modified(response, if_none_match, etag, row.log_seq or 0)
    if unchanged is not None:
        return unchanged  # type: ignore[return-value]
    return pose_out(vehicle_id, row, time.time())


def _pose_row(vehicle_id: str, db: DB, tenant: str) -> storage.PoseRow:
    with db.read() as s:
        row = storage.latest_pose_row(s, tenant, vehicle_id)
        if row is None:
            storage.get_vehicle(s, tenant, vehicle_id)  # 404 for an unknown vehicle first
            raise storage.not_found(f"session of vehicle {vehicle_id!r}")
    return row


def pose_identity(row: storage.PoseRow) -> Identity:
    """What the pose answer's ETag is made of."""
    return estimate_identity(row.session_id, row.log_seq, row.computed_at, row.latest_log_seq)


def pose_out(vehicle_id: str, row: storage.PoseRow, now: float) -> PoseOut:
    """The pose answer of a vehicle from its newest session's stored estimate."""
    meta, summary = estimate_meta(
        row.session_id,
        row.latest_log_seq,
        row.log_seq,
        row.computed_at,
        row.summary_json,
        now,
    )
    current = summary.get("current") or {}
    ambiguity = current.get("ambiguity")
    return PoseOut(
        **meta,
        vehicle_id=vehicle_id,
        status=summary.get("status", "no_fix"),
        t=current.get("t"),
        pose=current.get("pose"),
        covariance=current.get("covariance"),
        pose_n=current.get("pose_n"),
        ambiguity=Ambiguity(**ambiguity) if ambiguity else None,
        coverage=current.get("coverage"),
        last_range_t=current.get("last_range_t"),
        since_range_s=current.get("since_range_s"),
        protection_level=current.get("protection_level"),
        alarm=current.get("alarm"),
    )
