"""Estimates of a session: station anchors in N, the N->W transform, trajectories."""

from __future__ import annotations

import json
import math
import time
from typing import Any, Literal

from fastapi import APIRouter, Query
from fastapi.responses import PlainTextResponse

from app import models as m
from app import storage
from app.routes.deps import DB, SessionId, Tenant, problems
from app.schemas import AnchorOut, AnchorsOut, EstimateSummaryOut, TrajectoryOut, TransformOut

router = APIRouter(prefix="/v1/sessions", tags=["estimates"])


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
        "age_s": max(0.0, now - computed_at) if computed_at is not None else None,
    }
    return meta, json.loads(summary_json) if summary_json else {}


def _meta(
    session: m.Session, estimate: m.Estimate | None, now: float
) -> tuple[dict[str, Any], dict[str, Any]]:
    if estimate is None:
        return estimate_meta(session.session_id, session.log_seq, None, None, None, now)
    return estimate_meta(
        session.session_id,
        session.log_seq,
        estimate.log_seq,
        estimate.computed_at,
        estimate.summary_json,
        now,
    )


def _load(db: DB, tenant: str, session_id: str) -> tuple[m.Session, m.Estimate | None]:
    with db.read() as s:
        session = storage.get_session(s, tenant, session_id)
        return session, storage.get_estimate(s, session_id)


@router.get(
    "/{session_id}/estimate",
    operation_id="get_estimate",
    summary="The stored estimate's status, message, range bias and scale, residuals and integrity",
    responses=problems(404),
)
def get_estimate(session_id: SessionId, db: DB, tenant: Tenant) -> EstimateSummaryOut:
    session, estimate = _load(db, tenant, session_id)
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
        solve_ms=estimate.solve_ms if estimate else None,
    )


@router.get(
    "/{session_id}/anchors",
    operation_id="get_anchors",
    summary="Each heard station's position in the session's N frame",
    responses=problems(404),
)
def get_anchors(session_id: SessionId, db: DB, tenant: Tenant) -> AnchorsOut:
    session, estimate = _load(db, tenant, session_id)
    meta, summary = _meta(session, estimate, time.time())
    return AnchorsOut(**meta, anchors=[AnchorOut(**a) for a in summary.get("anchors", [])])


_NO_TRANSFORM = {"status": "no_fix", "rotation": None, "translation": None, "covariance": None}


@router.get(
    "/{session_id}/transform",
    operation_id="get_transform",
    summary="The N->W transform: p_W = R(rotation) p_N + translation",
    responses=problems(404),
)
def get_transform(session_id: SessionId, db: DB, tenant: Tenant) -> TransformOut:
    session, estimate = _load(db, tenant, session_id)
    meta, summary = _meta(session, estimate, time.time())
    transform = {"stations": [], **_NO_TRANSFORM, **summary.get("transform", {})}
    return TransformOut(**meta, **transform)


def tum_text(times: list[float], poses: list[list[float]]) -> str:
    """TUM trajectory format: ``t tx ty tz qx qy qz qw`` per line (z = 0, yaw-only rotation)."""
    lines = []
    for t, (x, y, phi) in zip(times, poses, strict=True):
        qz, qw = math.sin(phi / 2.0), math.cos(phi / 2.0)
        lines.append(f"{t:.6f} {x:.6f} {y:.6f} 0.000000 0.000000 0.000000 {qz:.9f} {qw:.9f}")
    return "\n".join(lines) + ("\n" if lines else "")


@router.get(
    "/{session_id}/trajectory",
    operation_id="get_trajectory",
    summary="The smoothed trajectory in W (or N), as JSON or TUM text",
    responses=problems(404, 422)
    | {
        200: {
            "description": "JSON (format=json) or TUM text (format=tum).",
            "content": {"text/plain": {"example": "0.000000 1.0 2.0 0 0 0 0.0 1.0\n"}},
        }
    },
)
def get_trajectory(
    session_id: SessionId,
    db: DB,
    tenant: Tenant,
    frame: Literal["world", "nav"] = Query("world", description="world: W; nav: the session's N."),
    format: Literal["json", "tum"] = Query("json", description="json, or TUM text for evo."),
) -> Any:
    with db.read() as s:
        session = storage.get_session(s, tenant, session_id)
        estimate = storage.get_estimate(s, session_id)
        text = storage.get_trajectory_json(s, session_id) if estimate else None
    meta, summary = _meta(session, estimate, time.time())
    stored = json.loads(text) if text else {}
    times = stored.get("times") or []
    if frame == "world":
        poses = stored.get("world") or []
        covariances = stored.get("world_covariances")
        if not poses:
            times = []
    else:
        poses = stored.get("nav") or []
        covariances = None
    if format == "tum":
        return PlainTextResponse(
            tum_text(times, poses), headers={"X-Log-Seq": str(meta["log_seq"])}
        )
    return TrajectoryOut(
        **meta,
        frame=frame,
        status=summary.get("status", "no_fix"),
        times=times,
        poses=poses,
        covariances=covariances,
    )
