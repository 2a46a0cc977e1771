"""Estimates of a session: station anchors in N, the N->W transform, trajectories."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Any, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import StreamingResponse

from singlelink.app import models as m
from singlelink.app import storage
from singlelink.app.errors import invalid
from singlelink.app.etags import estimate_identity, weak_etag
from singlelink.app.routes.deps import (
    DB,
    LINK_HEADER,
    IfNoneMatch,
    SessionId,
    Tenant,
    conditional,
    link_next,
    not_modified,
    problems,
)
from singlelink.app.schemas import (
    AnchorOut,
    AnchorsOut,
    EstimateSummaryOut,
    SetAside,
    TrajectoryOut,
    TransformOut,
)
from singlelink.factors import protection_levels
from singlelink.factors.trajectory_io import format_tum

router = APIRouter(prefix="/v1/sessions", tags=["estimates"])


def rfc3339(unix_s: float | None) -> str | None:
    """Unix epoch seconds as an RFC 3339 UTC timestamp with microseconds, or None."""
    if unix_s is None:
        return None
    return datetime.fromtimestamp(unix_s, UTC).isoformat(timespec="microseconds")[:-6] + "Z"


def estimate_meta(
    session_id: str,
    latest_log_seq: int,
    log_seq: int | None,
    computed_at: float | None,
    summary_json: str | None,
    now: float,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The common estimate fields (log_seq, age) and the stored summary ({} before any)."""
    meta = {
        "session_id": session_id,
        "log_seq": log_seq or 0,
        "latest_log_seq": latest_log_seq,
        "computed_at": computed_at,
        "computed_at_rfc3339": rfc3339(computed_at),
        "age_s": max(0.0, now - computed_at) if computed_at is not None else None,
    }
    return meta, json.loads(summary_json) if summary_json else {}


def _meta(
    session: m.Session, estimate: m.Estimate | None, now: float
) -> tuple[dict[str, Any], dict[str, Any]]:
    if estimate is None:
        return estimate_meta(session.client_id, session.log_seq, None, None, None, now)
    return estimate_meta(
        session.client_id,
        session.log_seq,
        estimate.log_seq,
        estimate.computed_at,
        estimate.summary_json,
        now,
    )


def _load(db: DB, tenant: str, session_id: str) -> tuple[m.Session, m.Estimate | None]:
    with db.read() as s:
        session = storage.get_session(s, tenant, session_id)
        return session, storage.get_estimate(s, session.session_id)


def _unchanged(
    session: m.Session,
    estimate: m.Estimate | None,
    response: Response,
    if_none_match: str | None,
) -> Response | None:
    """A 304 when the client holds the current estimate's ETag; else None, with the ETag and
    X-Log-Seq headers set on ``response``."""
    log_seq = estimate.log_seq if estimate is not None else 0
    computed_at = estimate.computed_at if estimate is not None else None
    identity = estimate_identity(session.client_id, log_seq, computed_at, session.log_seq)
    return not_modified(response, if_none_match, weak_etag([identity]), log_seq)


@router.get(
    "/{session_id}/estimate",
    operation_id="get_estimate",
    summary="The stored estimate's status, message, range bias and scale, residuals and integrity",
    responses=problems(404) | conditional("The estimate."),
)
def get_estimate(
    session_id: SessionId,
    db: DB,
    tenant: Tenant,
    response: Response,
    if_none_match: IfNoneMatch = None,
) -> EstimateSummaryOut:
    session, estimate = _load(db, tenant, session_id)
    if (unchanged := _unchanged(session, estimate, response, if_none_match)) is not None:
        return unchanged  # type: ignore[return-value]
    meta, summary = _meta(session, estimate, time.time())
    return EstimateSummaryOut(
        **meta,
        status=summary.get("status", "no_fix"),
        message=summary.get("message", "no estimate yet"),
        keyframes=summary.get("keyframes", 0),
        ranges=summary.get("ranges", 0),
        rejected=summary.get("rejected", 0),
        bias=summary.get("bias") or {},
        bias_sigma=summary.get("bias_sigma") or {},
        scale=summary.get("scale"),
        residuals=summary.get("residuals") or {},
        integrity=summary.get("integrity"),
        noise=summary.get("noise"),
        ignored=summary.get("ignored") or {},
        set_aside=summary.get("set_aside") or SetAside(),
        quarantined_entries=summary.get("quarantined_entries") or [],
        quarantined_count=summary.get("quarantined_count", 0),
        front_end=summary.get("front_end"),
        solve_ms=estimate.solve_ms if estimate else None,
    )


@router.get(
    "/{session_id}/anchors",
    operation_id="get_anchors",
    summary="Each heard station's position in the session's N frame",
    responses=problems(404) | conditional("The anchors."),
)
def get_anchors(
    session_id: SessionId,
    db: DB,
    tenant: Tenant,
    response: Response,
    if_none_match: IfNoneMatch = None,
) -> AnchorsOut:
    session, estimate = _load(db, tenant, session_id)
    if (unchanged := _unchanged(session, estimate, response, if_none_match)) is not None:
        return unchanged  # type: ignore[return-value]
    meta, summary = _meta(session, estimate, time.time())
    return AnchorsOut(**meta, anchors=[AnchorOut(**a) for a in summary.get("anchors", [])])


_NO_TRANSFORM = {"status": "no_fix", "rotation": None, "translation": None, "covariance": None}


@router.get(
    "/{session_id}/transform",
    operation_id="get_transform",
    summary="The N->W transform: p_W = R(rotation) p_N + translation",
    responses=problems(404) | conditional("The transform."),
)
def get_transform(
    session_id: SessionId,
    db: DB,
    tenant: Tenant,
    response: Response,
    if_none_match: IfNoneMatch = None,
) -> TransformOut:
    session, estimate = _load(db, tenant, session_id)
    if (unchanged := _unchanged(session, estimate, response, if_none_match)) is not None:
        return unchanged  # type: ignore[return-value]
    meta, summary = _meta(session, estimate, time.time())
    transform = {"stations": [], **_NO_TRANSFORM, **summary.get("transform", {})}
    return TransformOut(**meta, **transform)


PAGE_DEFAULT = 10_000
PAGE_MAX = 100_000
TUM_CHUNK = 5_000


def _row_pose(row: Any, frame: str) -> list[float]:
    """(x, y, phi) of a stored row in W (rows read with ``world_only``) or in N."""
    if frame == "world":
        return [row.x, row.y, row.phi]
    return [row.nav_x, row.nav_y, row.nav_phi]


def _parse_cursor(cursor: str | None) -> float | None:
    if cursor is None:
        return None
    try:
        value = float(cursor)
    except ValueError:
        value = float("nan")
    if not math.isfinite(value):
        raise invalid(f"cursor {cursor!r} is not one this API returned", ["query", "cursor"])
    return value


def _rows(
    db: DB,
    session_id: str,
    frame: str,
    window: tuple[float | None, float | None, int | None],
    after: float | None,
    limit: int,
) -> list[Any]:
    """Up to ``limit`` stored rows after the cursor, in the time window, that have a pose in
    ``frame`` (world rows exist once the session is resolved)."""
    since, until, changed_after = window
    with db.read() as s:
        return storage.trajectory_page(
            s, session_id, since, until, after, limit, changed_after, world_only=frame == "world"
        )


def _tum_stream(
    db: DB, session_id: str, frame: str, window: tuple[float | None, float | None, int | None]
) -> Iterator[str]:
    """The TUM text in chunks, one short read transaction per chunk (keyset pagination)."""
    after: float | None = None
    while page := _rows(db, session_id, frame, window, after, TUM_CHUNK):
        after = page[-1].t
        yield format_tum([r.t for r in page], [_row_pose(r, frame) for r in page])
        if len(page) < TUM_CHUNK:
            return


_TRAJECTORY_RESPONSES = conditional(
    "JSON (format=json, one page; next_cursor for the next) or the whole selection as TUM "
    "text (format=tum, streamed).",
    extra_headers=LINK_HEADER,
)
_TRAJECTORY_RESPONSES[200]["content"] = {
    "text/plain": {"example": "0.000000 1.0 2.0 0 0 0 0.0 1.0\n"}
}


@router.get(
    "/{session_id}/trajectory",
    operation_id="get_trajectory",
    summary="The smoothed trajectory in W (or N), as JSON pages or streamed TUM text",
    responses=problems(404, 422) | _TRAJECTORY_RESPONSES,
)
def get_trajectory(
    session_id: SessionId,
    db: DB,
    tenant: Tenant,
    request: Request,
    response: Response,
    frame: Literal["world", "nav"] = Query("world", description="world: W; nav: the session's N."),
    format: Literal["json", "tum"] = Query("json", description="json, or TUM text for evo."),
    since: float | None = Query(
        None,
        allow_inf_nan=False,
        description="Only keyframes at t >= since (seconds, the vehicle's clock).",
    ),
    until: float | None = Query(
        None,
        allow_inf_nan=False,
        description="Only keyframes at t <= until (seconds, the vehicle's clock).",
    ),
    changed_after_seq: int | None = Query(
        None,
        ge=0,
        le=2**31 - 1,  # the log sequence column is a 32-bit integer
        description="Only rows whose estimate was written after this log entry (a client that "
        "read the trajectory at log_seq S asks for changed_after_seq=S to get what changed).",
    ),
    cursor: str | None = Query(
        None, min_length=1, max_length=64, description="next_cursor of the previous page."
    ),
    limit: int = Query(PAGE_DEFAULT, ge=1, le=PAGE_MAX, description="Rows per JSON page."),
    if_none_match: IfNoneMatch = None,
) -> Any:
    window = (since, until, changed_after_seq)
    after = _parse_cursor(cursor)
    with db.read() as s:
        session = storage.get_session(s, tenant, session_id)
        estimate = storage.get_estimate(s, session.session_id)
    if (unchanged := _unchanged(session, estimate, response, if_none_match)) is not None:
        return unchanged
    meta, summary = _meta(session, estimate, time.time())
    key = session.session_id
    if format == "tum":
        return StreamingResponse(
            _tum_stream(db, key, frame, window),
            media_type="text/plain",
            headers={"X-Log-Seq": str(meta["log_seq"]), "ETag": response.headers["ETag"]},
        )
    rows = _rows(db, key, frame, window, after, limit + 1)
    page, more = rows[:limit], len(rows) > limit
    covariances: list[Any] = [
        json.loads(r.covariance_json) if r.covariance_json else None for r in page
    ]
    complete = frame == "world" and page and all(c is not None for c in covariances)
    return TrajectoryOut(
        **meta,
        frame=frame,
        status=summary.get("status", "no_fix"),
        times=[r.t for r in page],
        poses=[_row_pose(r, frame) for r in page],
        covariances=covariances if complete else None,
        protection_levels=protection_levels(covariances).tolist() if complete else None,
        next_cursor=link_next(request, response, repr(page[-1].t) if more and page else None),
    )
