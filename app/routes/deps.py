"""Dependencies shared by the routes: the database, the tenant, the settings, problem docs."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, Path, Request

from singlelink.app.auth import tenant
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
