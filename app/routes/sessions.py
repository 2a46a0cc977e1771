"""Sessions: one navigation frame N each; its log sequence and estimate bookkeeping."""

from __future__ import annotations

import json

from fastapi import APIRouter, Response, status
from sqlalchemy import update

from singlelink.app import models as m
from singlelink.app import storage
from singlelink.app.routes.deps import DB, SessionId, Tenant, Workers, problems
from singlelink.app.schemas import NoiseLevelsOut, SessionOptions, SessionOut, StereoRigIn

router = APIRouter(prefix="/v1/sessions", tags=["sessions"])


def session_out(s: m.Session) -> SessionOut:
    return SessionOut(
        session_id=s.client_id,
        vehicle_id=s.vehicle_id,
        created_at=s.created_at,
        t_start=s.t_start,
        t_end=s.t_end,
        rig=StereoRigIn(**json.loads(s.rig_json)) if s.rig_json else None,
        options=SessionOptions(**json.loads(s.options_json or "{}")),
        log_seq=s.log_seq,
        estimated_seq=s.estimated_seq,
        noise_levels=NoiseLevelsOut(**json.loads(s.noise_json)) if s.noise_json else None,
    )


@router.get(
    "/{session_id}", operation_id="get_session", summary="One session", responses=problems(404)
)
def get_session(session_id: SessionId, db: DB, tenant: Tenant) -> SessionOut:
    with db.read() as s:
        return session_out(storage.get_session(s, tenant, session_id))


@router.post(
    "/{session_id}/rebuild",
    operation_id="rebuild_session",
    summary="Drop the stored estimate and re-estimate the session from its log",
    status_code=status.HTTP_202_ACCEPTED,
    responses=problems(404)
    | {
        202: {
            "description": "The estimate was dropped; the session is re-estimated. Location: "
            "the session (its estimated_seq shows the progress).",
            "headers": {
                "Location": {
                    "description": "/v1/sessions/{session_id}",
                    "schema": {"type": "string"},
                }
            },
        }
    },
)
def rebuild_session(
    session_id: SessionId, db: DB, tenant: Tenant, worker: Workers, response: Response
) -> SessionOut:
    with db.write() as s:
        session = storage.get_session(s, tenant, session_id, lock=True)
        storage.delete_derived(s, session.session_id)
        s.execute(
            update(m.Session)
            .where(m.Session.session_id == session.session_id)
            .values(estimated_seq=0, dirty_since=session.last_batch_at)
            .execution_options(synchronize_session=False)
        )
        s.refresh(session)
        out = session_out(session)
    worker.notify()
    response.headers["Location"] = f"/v1/sessions/{out.session_id}"
    return out


@router.delete(
    "/{session_id}",
    operation_id="delete_session",
    summary="Delete a session: its log, batches, estimate, trajectory and checkpoint",
    status_code=204,
    response_class=Response,
    responses=problems(404) | {204: {"description": "Deleted."}},
)
def delete_session(session_id: SessionId, db: DB, tenant: Tenant, worker: Workers) -> Response:
    with db.write() as s:
        key = storage.delete_session(s, tenant, session_id)
    worker.forget(key)
    return Response(status_code=204)
