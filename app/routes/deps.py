"""Dependencies shared by the routes: the database, the tenant, the settings, problem docs."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, Path, Query, Request, Response

from singlelink.app.auth import tenant
from singlelink.app.cursors import CURSOR_MAX_CHARS, PAGE_DEFAULT, PAGE_MAX, next_link
from singlelink.app.db import Database
from singlelink.app.errors import PROBLEM_JSON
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
