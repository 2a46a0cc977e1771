"""Fleet uploads: many sessions' batches in one request, as columns.

A fleet backend that aggregates its vehicles sends one ``POST /v1/fleet/batches`` a second
instead of two requests per vehicle. Each item is a batch of one session (keyframes or ranges,
columnar: one array per field), checked on its own (its schema, the session's time range, known
stations, repeated keys); those that pass are stored together in one transaction with a few
statements (:func:`app.storage.append_batches`), each refused on its own where its session is
gone or its batch id was used with another body: a bad item never fails the others. Each
item is idempotent by its session and ``batch_id`` like the per-session uploads (a retry is
acknowledged again and applied once; the same id with another body is refused with 409).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi import APIRouter, Request, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import TypeAdapter, ValidationError
from sqlalchemy.orm import Session

from singlelink.app import storage
from singlelink.app.errors import ProblemError, invalid, problem_body
from singlelink.app.routes.batches import ack_of
from singlelink.app.routes.deps import DB, Config, Tenant, Workers, problems
from singlelink.app.schemas import (
    FleetItem,
    FleetKeyframes,
    FleetRanges,
    FleetResults,
    FleetUpload,
)
from singlelink.app.settings import Settings
from singlelink.app.worker import Worker

try:  # a fast codec for the hot path when installed (it is a dependency); json otherwise
    import orjson

    _loads: Any = orjson.loads
except ImportError:  # pragma: no cover
    _loads = json.loads

router = APIRouter(prefix="/v1/fleet", tags=["batches"])
_ITEM: TypeAdapter[FleetKeyframes | FleetRanges] = TypeAdapter(FleetItem)


@dataclass
class _Checked:
    """An item that passed its checks, and what :func:`storage.append_batches` stores."""

    index: int
    session_id: str  # the client's id
    batch: storage.NewBatch

    @property
    def kind(self) -> str:
        return self.batch.kind


@router.post(
    "/batches",
    operation_id="post_fleet_batches",
    summary="Upload many sessions' batches in one request (columnar keyframes and ranges)",
    response_model=FleetResults,
    status_code=status.HTTP_200_OK,
    responses=problems(413, 422),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/FleetUpload"}}
            },
        }
    },
)
async def post_fleet_batches(
    request: Request, db: DB, tenant: Tenant, config: Config, worker: Workers
) -> JSONResponse:
    """One result per item, in order: 202 with the batch's acknowledgement, or the item's
    problem (404 unknown session, 409 batch id reused with another body, 413 too many rows,
    422 invalid). The request itself fails only when it is not a JSON object with a list of
    items (400/422) or has more than ``max_fleet_items`` items (413)."""
    body = await request.body()
    results = await run_in_threadpool(ingest, body, db, tenant, config, worker)
    return JSONResponse(results)


def ingest(body: bytes, db: Any, tenant: str, config: Settings, worker: Worker) -> dict[str, Any]:
    """Check and store every item of a fleet upload (module docstring); the response body."""
    raw = _items(body, config.max_fleet_items)
    results: list[dict[str, Any] | None] = [None] * len(raw)
    items: list[tuple[int, FleetKeyframes | FleetRanges]] = []
    for i, item in enumerate(raw):
        try:
            items.append((i, _parsed(i, item, config)))
        except ProblemError as exc:
            results[i] = _refused(i, exc)
    checked = _check(db, tenant, items, results)

    def job(s: Session) -> list[storage.BatchResult | ProblemError]:
        return storage.append_batches(s, [c.batch for c in checked])

    results_of = db.write_grouped(job) if checked else []  # returns once committed
    stored = list(zip(checked, results_of, strict=True))
    fresh = 0
    for c, result in stored:
        if isinstance(result, ProblemError):
            results[c.index] = _refused(c.index, result)
            continue
        results[c.index] = {
            "index": c.index,
            "status": 202,
            "ack": ack_of(c.session_id, result).model_dump(mode="json"),
            "problem": None,
        }
        if not result.replayed:
            fresh += 1
            if worker.metrics is not None:
                worker.metrics.batches.labels(c.kind).inc()
                worker.metrics.rows.labels(c.kind).inc(result.batch.n_new)
    if fresh:
        worker.notify()
    done = [r for r in results if r is not None]
    ok = sum(r["status"] == 202 for r in done)
    return {"results": done, "stored": ok, "refused": len(done) - ok}


def _items(body: bytes, limit: int) -> list[Any]:
    """The request's raw items: 400 not JSON, 422 not ``{"items": [...]}``, 413 too many."""
    try:
        payload = _loads(body)
    except ValueError:
        try:  # NaN and Infinity tokens: Python's parser reads them, the item's check refuses
            payload = json.loads(body)
        except ValueError as exc:
            raise ProblemError(400, f"the body is not valid JSON: {exc}") from None
    items = payload.get("items") if isinstance(payload, dict) else None
    if not isinstance(items, list) or not items:
        raise invalid(
            "the body must be an object with a non-empty list of items", ["body", "items"]
        )
    extra = sorted(set(payload) - set(FleetUpload.model_fields))
    if extra:
        raise invalid(f"unknown field {extra[0]!r}", ["body", extra[0]])
    if len(items) > limit:
        raise ProblemError(413, f"{len(items)} items in one upload; the limit is {limit}")
    return items


def _parsed(index: int, item: Any, config: Settings) -> FleetKeyframes | FleetRanges:
    """One item, validated against its schema (422 naming its fields) and the row limit."""
    try:
        parsed = _ITEM.validate_python(item)
    except ValidationError as exc:
        errors = [
            {"loc": ["body", "items", index, *e["loc"]], "msg": e["msg"], "type": e["type"]}
            for e in exc.errors(include_url=False)
        ]
        where = ".".join(str(p) for p in errors[0]["loc"])
        raise ProblemError(422, f"{where}: {errors[0]['msg']}", errors=errors) from None
    n = len(parsed.keyframes.t) if isinstance(parsed, FleetKeyframes) else len(parsed.ranges.t)
    if n > config.max_batch_items:
        raise ProblemError(413, f"{n} rows in item {index}; the limit is {config.max_batch_items}")
    return parsed


def _check(
    db: Any,
    tenant: str,
    items: list[tuple[int, FleetKeyframes | FleetRanges]],
    results: list[dict[str, Any] | None],
) -> list[_Checked]:
    """The items that pass the checks needing the database (their sessions and the tenant's
    stations, read once for the whole upload); the others' problems go into ``results``."""
    if not items:
        return []
    with db.read() as s:
        sessions = storage.sessions_by_client(s, tenant, {it.session_id for _, it in items})
        wanted = {
            sid for _, it in items if isinstance(it, FleetRanges) for sid in it.ranges.station_id
        }
        known = storage.known_stations(s, tenant, wanted) if wanted else set()
    out = []
    for i, item in items:
        try:
            session = sessions.get(item.session_id)
            if session is None:
                raise ProblemError(404, f"session {item.session_id!r} not found")
            out.append(_checked(i, item, session, known))
        except ProblemError as exc:
            results[i] = _refused(i, exc)
    return out


def _checked(
    index: int, item: FleetKeyframes | FleetRanges, session: Any, known: set[str]
) -> _Checked:
    """The item as rows, after the session's time range, the stations and repeated keys."""
    where: list[str | int] = ["body", "items", index]
    if isinstance(item, FleetKeyframes):
        cols, field = item.keyframes, "keyframes"
        covs = cols.covariance or [None] * len(cols.t)
        rows = [
            {"t": t, "x": x, "y": y, "phi": phi, "covariance_json": json.dumps(c) if c else None}
            for t, x, y, phi, c in zip(cols.t, cols.x, cols.y, cols.phi, covs, strict=True)
        ]
    else:
        rcols, field = item.ranges, "ranges"
        sigmas = rcols.sigma or [None] * len(rcols.t)
        unknown = [j for j, sid in enumerate(rcols.station_id) if sid not in known]
        if unknown:
            j = unknown[0]
            raise invalid(
                f"items[{index}].ranges.station_id[{j}] {rcols.station_id[j]!r} is not a "
                "known station",
                [*where, field, "station_id", j],
            )
        rows = [
            {"t": t, "station_id": sid, "range_m": r, "sigma": sg}
            for t, sid, r, sg in zip(rcols.t, rcols.station_id, rcols.range, sigmas, strict=True)
        ]
    times = np.fromiter((r["t"] for r in rows), dtype=float, count=len(rows))
    outside = np.zeros(len(times), dtype=bool)
    if session.t_start is not None:
        outside |= times < session.t_start
    if session.t_end is not None:
        outside |= times > session.t_end
    if outside.any():
        j = int(np.argmax(outside))
        raise invalid(
            f"items[{index}].{field}.t[{j}] = {times[j]} is outside the session's time range "
            f"[{session.t_start}, {session.t_end}]",
            [*where, field, "t", j],
        )
    kind = item.kind
    if len(np.unique(times)) < len(times):  # a repeated time: only then compare the rows
        try:
            storage.check_repeats(kind, rows, field)
        except ProblemError as exc:
            raise invalid(f"items[{index}]: {exc.detail}", [*where, field]) from None
    digest = storage.body_digest(item.model_dump(mode="json", exclude={"session_id"}))
    batch = storage.NewBatch(session.session_id, kind, item.batch_id, digest, rows)
    return _Checked(index, item.session_id, batch)


def _refused(index: int, exc: ProblemError) -> dict[str, Any]:
    return {
        "index": index,
        "status": exc.status,
        "ack": None,
        "problem": problem_body(None, exc.status, exc.detail, exc.errors),
    }
