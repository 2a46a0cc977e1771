"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import text

from singlelink.app.routes.deps import DB

router = APIRouter(tags=["health"])


@router.get("/healthz", operation_id="health", summary="Service and database are up")
def health(db: DB) -> dict[str, str]:
    with db.read() as s:
        s.execute(text("SELECT 1"))
    return {"status": "ok"}
