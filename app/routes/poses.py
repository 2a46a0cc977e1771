"""The fleet's current poses: every vehicle's newest session's stored estimate, one page per
query."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response

from singlelink.app import storage
from singlelink.app.cursors import PAGE_MAX, decode_cursor, split_page
from singlelink.app.etags import weak_etag
from singlelink.app.routes.deps import (
    DB,
    DEFAULT_LIMIT,
    LINK_HEADER,
    Cursor,
    IfNoneMatch,
    Limit,
    Tenant,
    conditional,
    link_next,
    not_modified,
    problems,
)
from singlelink.app.routes.vehicles import pose_identity, pose_out
from singlelink.app.schemas import Identifier, PoseList

router = APIRouter(prefix="/v1/poses", tags=["vehicles"])
CURSOR_KIND = "poses"


@router.get(
    "",
    operation_id="list_poses",
    summary="The current pose of every vehicle (as GET /v1/vehicles/{vehicle_id}/pose), paged",
    responses=problems(422)
    | conditional("One page of poses.", log_seq=False, extra_headers=LINK_HEADER),
)
def list_poses(
    request: Request,
    response: Response,
    db: DB,
    tenant: Tenant,
    vehicle_id: Annotated[
        list[Identifier] | None,
        Query(
            max_length=PAGE_MAX,
            description="Only these vehicles (repeat the parameter); unknown ones are left out.",
        ),
    ] = None,
    limit: Limit = DEFAULT_LIMIT,
    cursor: Cursor = None,
    if_none_match: IfNoneMatch = None,
) -> PoseList:
    after = decode_cursor(CURSOR_KIND, cursor, (str,))
    with db.read() as s:
        rows = storage.fleet_pose_rows(
            s, tenant, after[0] if after else None, limit + 1, vehicle_id
        )
    now = time.time()
    page, next_cursor = split_page(rows, limit, CURSOR_KIND, lambda row: [row[0]])
    etag = weak_etag([(vid, *pose_identity(row)) for vid, row in page], next_cursor)
    unchanged = not_modified(response, if_none_match, etag)
    if unchanged is not None:
        return unchanged  # type: ignore[return-value]
    return PoseList(
        poses=[pose_out(vid, row, now) for vid, row in page],
        next_cursor=link_next(request, response, next_cursor),
    )
