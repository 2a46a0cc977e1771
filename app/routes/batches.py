"""Batch uploads: keyframes (VO poses, stereo features, stereo image pairs) and ranges.

A batch is stored durably in one transaction and acknowledged with 202; the estimate follows
off the request path. A retried batch (same ``batch_id``, same body) is acknowledged again and
applied once; the same ``batch_id`` with another body is a 409.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
from typing import Annotated, Any

from fastapi import APIRouter, Body, File, Form, Response, UploadFile, status
from sqlalchemy.orm import Session

from singlelink.app import storage
from singlelink.app.errors import ProblemError, invalid
from singlelink.app.image_header import image_format, image_size
from singlelink.app.routes.deps import DB, BatchId, Config, SessionId, Tenant, Workers, problems
from singlelink.app.schemas import (
    ID_PATTERN,
    VEHICLE_CLOCK,
    BatchAck,
    FeatureKeyframeBatch,
    KeyframeBatch,
    PoseKeyframeBatch,
    RangeBatch,
)
from singlelink.app.settings import Settings
from singlelink.app.vo_adapter import decode_image
from singlelink.factors import bounds

router = APIRouter(prefix="/v1/sessions", tags=["batches"])


def ack_of(session_id: str, result: storage.BatchResult) -> BatchAck:
    b = result.batch
    return BatchAck(
        session_id=session_id,
        batch_id=b.batch_id,
        kind=b.kind,  # type: ignore[arg-type]
        status="applied" if result.applied else "accepted",
        log_seq=b.seq,
        received_at=b.received_at,
        items=b.n_items,
        new=b.n_new,
        duplicates=b.n_duplicates,
        replayed=result.replayed,
    )


def _too_many(n: int, limit: int, what: str) -> None:
    if n > limit:
        raise ProblemError(413, f"{n} {what} in one batch; the limit is {limit}")


def _store(
    response: Response,
    db: DB,
    worker: Workers,
    tenant: str,
    session_id: str,
    kind: str,
    batch_id: str,
    digest: str,
    rows: list[dict[str, Any]],
    field: str,
) -> BatchAck:
    with db.read() as s:
        key = storage.validate_batch(s, tenant, session_id, kind, rows, field)

    def job(s: Session) -> storage.BatchResult:
        return storage.append_batch(s, key, kind, batch_id, digest, rows)

    result = db.write_grouped(job)  # returns once committed: only then acknowledged
    if not result.replayed:
        worker.notify()
        if worker.metrics is not None:
            worker.metrics.batches.labels(kind).inc()
            worker.metrics.rows.labels(kind).inc(result.batch.n_new)
    response.headers["Location"] = f"/v1/sessions/{session_id}/batches/{batch_id}"
    return ack_of(session_id, result)


ACCEPTED: dict[int | str, dict[str, Any]] = {
    202: {
        "description": "Stored durably; the estimate follows. Location: the batch's status "
        "(GET it to see when it is applied).",
        "headers": {
            "Location": {
                "description": "/v1/sessions/{session_id}/batches/{batch_id}",
                "schema": {"type": "string"},
            }
        },
    }
}


@router.post(
    "/{session_id}/keyframes",
    operation_id="post_keyframes",
    summary="Upload a batch of keyframes: VO poses in N, or stereo feature observations",
    status_code=status.HTTP_202_ACCEPTED,
    responses=problems(404, 409, 413, 422) | ACCEPTED,
)
def post_keyframes(
    session_id: SessionId,
    batch: Annotated[KeyframeBatch, Body()],
    db: DB,
    tenant: Tenant,
    config: Config,
    worker: Workers,
    response: Response,
) -> BatchAck:
    if isinstance(batch, PoseKeyframeBatch):
        _too_many(len(batch.keyframes), config.max_batch_items, "keyframes")
        rows = [
            {
                "t": k.t,
                "x": k.x,
                "y": k.y,
                "phi": k.phi,
                "covariance_json": json.dumps(k.covariance) if k.covariance else None,
            }
            for k in batch.keyframes
        ]
        field = "keyframes"
    else:
        assert isinstance(batch, FeatureKeyframeBatch)
        _too_many(len(batch.frames), config.max_batch_items, "frames")
        for i, frame in enumerate(batch.frames):
            _too_many(len(frame.features), config.max_features_per_frame, f"features (frame {i})")
            for j, row in enumerate(frame.features):
                if row[0] < 0 or row[0] != int(row[0]):
                    raise invalid(
                        f"frames[{i}].features[{j}]: track_id must be a non-negative integer",
                        ["body", "frames", i, "features", j, 0],
                    )
        rows = [
            {
                "t": f.t,
                "kind": "features",
                "features_json": json.dumps(f.features),
                "left_image": None,
                "right_image": None,
            }
            for f in batch.frames
        ]
        field = "frames"
    digest = storage.body_digest(batch.model_dump(mode="json"))
    return _store(
        response, db, worker, tenant, session_id, batch.kind, batch.batch_id, digest, rows, field
    )


# decoding is the memory-heavy step: at most this many at once per process
_DECODES = threading.BoundedSemaphore(2)


def _image_bytes(
    upload: UploadFile, index: int, side: str, config: Settings, size: tuple[int, int]
) -> bytes:
    """The image's bytes, checked: within the byte limit, PNG/JPEG, of the rig's size and
    within the pixel limit by its header (before decoding), then decodable."""
    limit = config.max_image_bytes
    data = upload.file.read(limit + 1)
    where: list[str | int] = ["body", side, index]
    if len(data) > limit:
        raise ProblemError(413, f"{side}[{index}] is larger than the {limit}-byte image limit")
    if image_format(data) is None:
        raise invalid(f"{side}[{index}] is not a PNG or JPEG image", where)
    declared = image_size(data)
    if declared is None:
        raise invalid(f"{side}[{index}] has no readable PNG/JPEG header", where)
    if declared[0] * declared[1] > config.max_image_pixels:
        raise ProblemError(
            413,
            f"{side}[{index}] is {declared[0]}x{declared[1]} px, more than the "
            f"{config.max_image_pixels}-pixel image limit",
        )
    if declared != size:
        raise invalid(
            f"{side}[{index}] is {declared[0]}x{declared[1]} px; the rig's is {size[0]}x{size[1]}",
            where,
        )
    with _DECODES:
        image = decode_image(data)
    if image is None or (image.shape[1], image.shape[0]) != size:
        raise invalid(f"{side}[{index}] does not decode to a {size[0]}x{size[1]} image", where)
    return data


@router.post(
    "/{session_id}/keyframes/images",
    operation_id="post_keyframe_images",
    summary="Upload rectified stereo image pairs (multipart PNG/JPEG) for the built-in VO",
    status_code=status.HTTP_202_ACCEPTED,
    responses=problems(404, 409, 413, 422) | ACCEPTED,
)
def post_keyframe_images(
    session_id: SessionId,
    db: DB,
    tenant: Tenant,
    config: Config,
    worker: Workers,
    response: Response,
    batch_id: Annotated[
        str, Form(max_length=128, pattern=ID_PATTERN, description="Client id of the batch.")
    ],
    t: Annotated[
        list[float], Form(description="Frame times: " + VEHICLE_CLOCK + "; one per image pair.")
    ],
    left: Annotated[list[UploadFile], File(description="Rectified left images, PNG/JPEG.")],
    right: Annotated[list[UploadFile], File(description="Rectified right images, PNG/JPEG.")],
) -> BatchAck:
    _too_many(len(t), config.max_batch_items, "image pairs")
    if not (len(t) == len(left) == len(right)):
        raise invalid(
            f"t, left and right must have one entry per pair (got {len(t)}, {len(left)}, "
            f"{len(right)})",
            ["body", "t"],
        )
    for i, ti in enumerate(t):
        if not (math.isfinite(ti) and abs(ti) <= bounds.MAX_TIME_S):
            raise invalid(
                f"t[{i}] must be finite with |t| <= {bounds.MAX_TIME_S:g} s", ["body", "t", i]
            )
    with db.read() as s:  # 404 before reading megabytes of images
        session = storage.get_session(s, tenant, session_id)
        if session.rig_json is None:
            raise invalid("image keyframes need a session created with a stereo rig", ["rig"])
        rig = json.loads(session.rig_json)
    size = (int(rig["width"]), int(rig["height"]))
    rows = []
    digest = hashlib.sha256(batch_id.encode())
    for i, ti in enumerate(t):
        left_bytes = _image_bytes(left[i], i, "left", config, size)
        right_bytes = _image_bytes(right[i], i, "right", config, size)
        for part in (repr(ti).encode(), left_bytes, right_bytes):
            digest.update(hashlib.sha256(part).digest())
        rows.append(
            {
                "t": ti,
                "kind": "images",
                "features_json": None,
                "left_image": left_bytes,
                "right_image": right_bytes,
            }
        )
    return _store(
        response, db, worker, tenant, session_id, "images", batch_id, digest.hexdigest(), rows, "t"
    )


@router.post(
    "/{session_id}/ranges",
    operation_id="post_ranges",
    summary="Upload a batch of ranges to known stations",
    status_code=status.HTTP_202_ACCEPTED,
    responses=problems(404, 409, 413, 422) | ACCEPTED,
)
def post_ranges(
    session_id: SessionId,
    batch: RangeBatch,
    db: DB,
    tenant: Tenant,
    config: Config,
    worker: Workers,
    response: Response,
) -> BatchAck:
    _too_many(len(batch.ranges), config.max_batch_items, "ranges")
    rows = [
        {"t": r.t, "station_id": r.station_id, "range_m": r.range, "sigma": r.sigma}
        for r in batch.ranges
    ]
    digest = storage.body_digest(batch.model_dump(mode="json"))
    return _store(
        response, db, worker, tenant, session_id, "ranges", batch.batch_id, digest, rows, "ranges"
    )


@router.get(
    "/{session_id}/batches/{batch_id}",
    operation_id="get_batch",
    summary="A stored batch's acknowledgement and whether the estimate reflects it",
    responses=problems(404),
)
def get_batch(session_id: SessionId, batch_id: BatchId, db: DB, tenant: Tenant) -> BatchAck:
    with db.read() as s:
        return ack_of(session_id, storage.get_batch(s, tenant, session_id, batch_id))
