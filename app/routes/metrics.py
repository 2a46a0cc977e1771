"""``GET /metrics``: the process's Prometheus metrics (unauthenticated, not in the OpenAPI
document; see docs/service.md "Metrics")."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from singlelink.app.metrics import CONTENT_TYPE

router = APIRouter()


@router.get("/metrics", include_in_schema=False)
def metrics(request: Request) -> Response:
    return Response(request.app.state.metrics.text(), media_type=CONTENT_TYPE)
