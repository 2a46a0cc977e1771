"""Dependencies shared by the routes: the database, the tenant, the settings, problem docs."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, Header, Path, Query, Request, Response

from singlelink.app.auth import tenant
from singlelink.app.cursors import CURSOR_MAX_CHARS, PAGE_DEFAULT, PAGE_MAX, next_link
from singlelink.app.db import Database
from singlelink.app.errors import PROBLEM_JSON
from singlelink.app.etags import none_match
from singlelink.app.schemas import ID_PATTERN, Problem
from singlelink.app.settings import Settings
from singlelink.app.worker import Worker


async def get_db(request: Request) -> Database:
    return request.app.state.db


async def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


async def get_worker(request: Request) -> Worker:
    return request.app.state.worker


DB = Annotated[Database, Depends(get_db)]
Tenant = Annotated[str, Depends(tenant)]
Config = Annotated[Settings, Depends(get_settings_dep)]
Workers = Annotated[Worker, Depends(get_worker)]


def _id_path(what: str) -> Any:
    return Path(description=f"{what} identifier.", max_length=128, pattern=ID_PATTERN)


StationId = Annotated[str, _id_path("Station")]
VehicleId = Annotated[str, _id_path("Vehicle")]
SessionId = Annotated[str, _id_path("Session")]
BatchId = Annotated[str, _id_path("Batch")]

Limit = Annotated[
    int, Query(ge=1, le=PAGE_MAX, description=f"Items per page ({PAGE_MAX} at most).")
]
Cursor = Annotated[
    str | None,
    Query(
        min_length=1,
        max_length=CURSOR_MAX_CHARS,
        description="next_cursor of the previous page (opaque); absent: the first page.",
    ),
]
DEFAULT_LIMIT = PAGE_DEFAULT


def link_next(request: Request, response: Response, cursor: str | None) -> str | None:
    """Set ``Link: <...>; rel="next"`` when there is a next page; returns ``cursor``."""
    if cursor is not None:
        query = request.query_params.multi_items()
        response.headers["Link"] = next_link(request.url.path, query, cursor)
    return cursor


LINK_HEADER = {
    "Link": {
        "description": 'The next page, `<path?...&cursor=...>; rel="next"`; absent on the last.',
        "schema": {"type": "string"},
    }
}


def problems(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for problem+json errors."""
    text = {
        401: "Missing or unknown API key.",
        404: "Unknown (or another tenant's) resource.",
        409: "Conflict (batch_id reused with a different body).",
        413: "Body or batch larger than the configured limits.",
        422: "Malformed input.",
    }
    return {
        s: {"model": Problem, "description": text[s], "content": {PROBLEM_JSON: {}}}
        for s in (401, *statuses)
    }


IfNoneMatch = Annotated[
    str | None,
    Header(
        max_length=4096,
        description="ETags the client holds (a list, or *): 304 without a body when the "
        "current one is among them (weak comparison).",
    ),
]


def not_modified(
    response: Response, if_none_match: str | None, etag: str, log_seq: int | None = None
) -> Response | None:
    """A 304 (``ETag``, ``X-Log-Seq``, no body) when ``If-None-Match`` holds ``etag``; else
    None, with the headers set on ``response``."""
    headers = {"ETag": etag}
    if log_seq is not None:
        headers["X-Log-Seq"] = str(log_seq)
    if none_match(if_none_match, etag):
        return Response(status_code=304, headers=headers)
    response.headers.update(headers)
    return None


_ETAG = {
    "description": 'Weak tag of the estimate this answer is made of (`W/"..."`): send it back '
    "as If-None-Match to get a 304 while it has not changed.",
    "schema": {"type": "string"},
}
_LOG_SEQ = {
    "description": "The log entry the estimate reflects (log_seq).",
    "schema": {"type": "string"},
}


def conditional(
    description: str, *, log_seq: bool = True, extra_headers: dict[str, Any] | None = None
) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` of a conditional GET: 200 with ``ETag`` (and ``X-Log-Seq``),
    304 without a body."""
    headers = {"ETag": _ETAG, **({"X-Log-Seq": _LOG_SEQ} if log_seq else {})}
    return {
        200: {"description": description, "headers": headers | (extra_headers or {})},
        304: {
            "description": "Not modified: If-None-Match holds the current ETag; no body.",
            "headers": headers,
        },
    }
