"""Server-Sent Events: a pose event each time an estimate is stored, for the whole fleet of a
tenant or one vehicle.

Each event is ``event: pose``, ``id: <event number>`` (increasing), ``data: <the pose JSON>``
(what GET /v1/vehicles/{vehicle_id}/pose answers, for the session the estimate is of). A client
resumes with ``Last-Event-ID`` (header; browsers send it when they reconnect) or ``?since=``:
it first gets the newest estimate of every session estimated after that event (an estimate
replaced since comes once, under its new number), then the live events. Without either, only
estimates stored after it connected. ``: keep-alive`` comments keep idle connections open.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Annotated, Any

import anyio.to_thread
from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.responses import StreamingResponse

from singlelink.app import storage
from singlelink.app.auth import stream_tenant
from singlelink.app.broadcast import PoseBroadcaster, PoseEvent
from singlelink.app.errors import invalid
from singlelink.app.routes.deps import DB, Config, VehicleId, problems
from singlelink.app.routes.vehicles import pose_out

router = APIRouter(tags=["events"])
StreamTenant = Annotated[str, Depends(stream_tenant)]
CATCH_UP_ROWS = 500
MAX_EVENT_ID = 2**63 - 1

_STREAM: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "text/event-stream: `event: pose`, `id: <event number>`, `data: <pose "
        "JSON, as get_vehicle_pose>` per stored estimate; `: keep-alive` comments.",
        "content": {
            "text/event-stream": {
                "schema": {"type": "string"},
                "example": 'retry: 2000\n\nevent: pose\nid: 42\ndata: {"session_id": "drive-1", '
                '"vehicle_id": "car-1", "status": "resolved", ...}\n\n',
            }
        },
    }
}


def pose_json(row: storage.PoseEventRow, now: float) -> str:
    """The data of a pose event: the pose answer of the estimate's session."""
    return pose_out(row.vehicle_id, row.pose, now).model_dump_json()


def _start(last_event_id: str | None, since: int | None) -> int | None:
    if last_event_id is None or not last_event_id.strip():
        return since
    try:
        value = int(last_event_id.strip())
    except ValueError:
        value = -1
    if not 0 <= value <= MAX_EVENT_ID:
        raise invalid(
            "Last-Event-ID is not an event id this stream sent", ["header", "last-event-id"]
        )
    return value


def _frame(event: PoseEvent) -> str:
    return f"event: pose\nid: {event.event_id}\ndata: {event.data}\n\n"


async def _stream(
    events: PoseBroadcaster,
    tenant: str,
    vehicle_id: str | None,
    since: int | None,
    keepalive_s: float,
    timeout_s: float | None,
) -> AsyncIterator[str]:
    head = await anyio.to_thread.run_sync(events.read_head)
    sub = events.subscribe(tenant, vehicle_id, head)
    loop = asyncio.get_running_loop()
    deadline = None if timeout_s is None else loop.time() + timeout_s
    try:
        yield "retry: 2000\n\n"
        last = head if since is None else since
        while True:  # catch up from the database, then the live queue
            missed = await anyio.to_thread.run_sync(
                events.read_since, tenant, vehicle_id, last, CATCH_UP_ROWS
            )
            for event in missed:
                yield _frame(event)
                last = event.event_id
            if len(missed) < CATCH_UP_ROWS:
                break
        while True:
            if deadline is not None and loop.time() >= deadline:
                while not sub.queue.empty():  # what is already here, then the end
                    pending = sub.queue.get_nowait()
                    if pending is None:
                        return
                    if pending.event_id > last:
                        yield _frame(pending)
                        last = pending.event_id
                return
            wait = keepalive_s if deadline is None else min(keepalive_s, deadline - loop.time())
            try:
                item = await asyncio.wait_for(sub.queue.get(), wait)
            except TimeoutError:
                if deadline is None or loop.time() < deadline:
                    yield ": keep-alive\n\n"
                continue
            if item is None:  # dropped (too slow) or the server stops
                return
            if item.event_id > last:
                yield _frame(item)
                last = item.event_id
    finally:
        events.unsubscribe(sub)


def _response(
    request: Request,
    tenant: str,
    vehicle_id: str | None,
    since: int | None,
    config: Config,
    timeout_s: float | None,
) -> StreamingResponse:
    stream = _stream(
        request.app.state.events, tenant, vehicle_id, since, config.events_keepalive_s, timeout_s
    )
    headers = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    return StreamingResponse(stream, media_type="text/event-stream", headers=headers)


Since = Annotated[
    int | None,
    Query(
        ge=0,
        le=MAX_EVENT_ID,
        description="Resume after this event id (as Last-Event-ID; the header wins). 0: the "
        "newest pose of every session that has an estimate, then the live events.",
    ),
]
LastEventId = Annotated[
    str | None,
    Header(max_length=32, description="The id of the last event received (reconnects)."),
]
TimeoutS = Annotated[
    float | None,
    Query(
        ge=0,
        le=86400,
        description="End the stream after this many seconds (0: the catch-up only, then end); "
        "absent: never.",
    ),
]


@router.get(
    "/v1/events/poses",
    operation_id="stream_poses",
    summary="Server-Sent Events: a pose event for every estimate stored for the tenant's vehicles",
    response_class=StreamingResponse,
    responses=problems(422) | _STREAM,
)
async def stream_poses(
    request: Request,
    tenant: StreamTenant,
    config: Config,
    since: Since = None,
    last_event_id: LastEventId = None,
    timeout_s: TimeoutS = None,
) -> StreamingResponse:
    return _response(request, tenant, None, _start(last_event_id, since), config, timeout_s)


@router.get(
    "/v1/vehicles/{vehicle_id}/events",
    operation_id="stream_vehicle_poses",
    summary="Server-Sent Events: a pose event for every estimate stored for one vehicle",
    response_class=StreamingResponse,
    responses=problems(404, 422) | _STREAM,
)
async def stream_vehicle_poses(
    vehicle_id: VehicleId,
    request: Request,
    tenant: StreamTenant,
    config: Config,
    db: DB,
    since: Since = None,
    last_event_id: LastEventId = None,
    timeout_s: TimeoutS = None,
) -> StreamingResponse:
    start = _start(last_event_id, since)

    def known() -> None:
        with db.read() as s:
            storage.get_vehicle(s, tenant, vehicle_id)

    await anyio.to_thread.run_sync(known)  # 404 before the stream starts
    return _response(request, tenant, vehicle_id, start, config, timeout_s)
