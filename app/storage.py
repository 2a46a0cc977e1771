"""Storage operations: the append-only measurement log, idempotent batches, stored estimates.

Every function takes an open ORM session from :class:`app.db.Database` (``read()`` or
``write()``); the caller owns the transaction. Tenancy: every lookup is scoped by tenant, and
another tenant's object is reported exactly like a missing one.
"""

from __future__ import annotations

import functools
import hashlib
import json
import time
import uuid
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, cast

from sqlalchemy import Table, and_, bindparam, case, func, insert, or_, select, tuple_, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session as OrmSession

from singlelink.app import models as m
from singlelink.app.errors import ProblemError, invalid, not_found
from singlelink.factors import NoiseLevels


def body_digest(payload: Any) -> str:
    """SHA-256 of a canonical JSON form, to recognise a retried batch (same id, same body)."""
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


# ---------------------------------------------------------------- stations, vehicles, sessions


def _insert_new(db: OrmSession, table: Table, keys: Sequence[str]) -> Any:
    """``INSERT .. ON CONFLICT (keys) DO NOTHING``: racing first-time creates do not fail."""
    q: Any = (pg_insert if db.get_bind().dialect.name == "postgresql" else sqlite_insert)(table)
    return q.on_conflict_do_nothing(index_elements=list(keys))


_STATION_FIELDS = ("x", "y", "covariance_json", "coverage_radius", "range_sigma")


def put_station(db: OrmSession, tenant: str, station_id: str, fields: dict[str, Any]) -> m.Station:
    """Create or replace a station (one upsert: concurrent puts of a new id never collide).
    ``fields``: the stations table's columns (``x`` and ``y`` None: unsurveyed;
    ``covariance_json``: a rough survey's). The fleet's estimate of it, if any, is marked out of
    date (the survey job checks the new survey against the evidence)."""
    row = {name: fields.get(name) for name in _STATION_FIELDS}
    now = time.time()
    row.update(tenant=tenant, station_id=station_id, updated_at=now)
    table = cast(Table, m.Station.__table__)
    query = _upsert(db, table, ("tenant", "station_id"), (*_STATION_FIELDS, "updated_at"))
    conn = db.connection()
    conn.execute(query, row)
    conn.execute(_MARK_STATION_DIRTY, {"b_tenant": tenant, "sid": station_id, "now": now})
    station = db.get(m.Station, (tenant, station_id), populate_existing=True)
    assert station is not None
    return station


def get_station(db: OrmSession, tenant: str, station_id: str) -> m.Station:
    station = db.get(m.Station, (tenant, station_id))
    if station is None:
        raise not_found(f"station {station_id!r}")
    return station


def list_stations(
    db: OrmSession, tenant: str, after: str | None = None, limit: int | None = None
) -> list[m.Station]:
    """The tenant's stations by id, after ``after`` (a keyset cursor), at most ``limit``."""
    q = select(m.Station).where(m.Station.tenant == tenant)
    if after is not None:
        q = q.where(m.Station.station_id > after)
    q = q.order_by(m.Station.station_id)
    if limit is not None:
        q = q.limit(limit)
    return list(db.scalars(q))


def stations_by_id(db: OrmSession, tenant: str) -> dict[str, m.Station]:
    return {s.station_id: s for s in list_stations(db, tenant)}


def station_estimates(
    db: OrmSession, tenant: str, station_ids: Sequence[str]
) -> dict[str, m.StationEstimate]:
    """The fleet's stored estimates of these stations (those that have one), by id."""
    if not station_ids:
        return {}
    q = select(m.StationEstimate).where(
        m.StationEstimate.tenant == tenant,
        m.StationEstimate.station_id.in_(list(station_ids)),
    )
    return {e.station_id: e for e in db.scalars(q)}


def get_vehicle(db: OrmSession, tenant: str, vehicle_id: str) -> m.Vehicle:
    vehicle = db.get(m.Vehicle, (tenant, vehicle_id))
    if vehicle is None:
        raise not_found(f"vehicle {vehicle_id!r}")
    return vehicle


def list_vehicles(
    db: OrmSession, tenant: str, after: str | None = None, limit: int | None = None
) -> list[tuple[m.Vehicle, int]]:
    """The tenant's vehicles by id with their session counts, after ``after`` (a keyset
    cursor), at most ``limit`` (the counts: one indexed count per vehicle of the page)."""
    counts = (
        select(func.count())
        .where(m.Session.tenant == tenant, m.Session.vehicle_id == m.Vehicle.vehicle_id)
        .correlate(m.Vehicle)
        .scalar_subquery()
    )
    q = select(m.Vehicle, counts).where(m.Vehicle.tenant == tenant)
    if after is not None:
        q = q.where(m.Vehicle.vehicle_id > after)
    q = q.order_by(m.Vehicle.vehicle_id)
    if limit is not None:
        q = q.limit(limit)
    return [(v, int(n)) for v, n in db.execute(q)]


def session_count(db: OrmSession, tenant: str, vehicle_id: str) -> int:
    q = select(func.count()).where(m.Session.tenant == tenant, m.Session.vehicle_id == vehicle_id)
    return int(db.scalar(q) or 0)


def create_session(
    db: OrmSession,
    tenant: str,
    vehicle_id: str,
    session_id: str | None,
    t_start: float | None,
    t_end: float | None,
    rig: dict[str, Any] | None,
    options: dict[str, Any],
) -> tuple[m.Session, bool]:
    """Create a session (and its vehicle on first sight). Returns (session, created).

    A repeated create with the same client ``session_id`` and the same fields returns the
    existing session; the same id with different fields is a 409.
    """
    if t_start is not None and t_end is not None and t_end < t_start:
        raise invalid("t_end is before t_start", ["body", "t_end"])
    now = time.time()
    conn = db.connection()
    vehicles = cast(Table, m.Vehicle.__table__)
    conn.execute(
        _insert_new(db, vehicles, ("tenant", "vehicle_id")),
        {"tenant": tenant, "vehicle_id": vehicle_id, "created_at": now},
    )
    rig_json = json.dumps(rig, sort_keys=True) if rig is not None else None
    options_json = json.dumps(options, sort_keys=True)
    carried = conn.execute(_VEHICLE_NOISE, {"tenant": tenant, "vid": vehicle_id}).scalar()
    client = session_id or uuid.uuid4().hex
    fields = {
        "tenant": tenant,
        "vehicle_id": vehicle_id,
        "t_start": t_start,
        "t_end": t_end,
        "rig_json": rig_json,
        "options_json": options_json,
    }
    row = {"session_id": session_key(tenant, client), "client_id": client, **fields}
    row |= {"created_at": now, "log_seq": 0, "estimated_seq": 0}
    row["noise_json"] = _levels_json(carried)
    insert_new = _insert_new(db, _SESSIONS, ("tenant", "client_id"))
    insert_new = insert_new.returning(_SESSIONS.c.session_id)
    created = conn.execute(insert_new, row).first() is not None  # (rowcount is not portable)
    session = get_session(db, tenant, client, populate=True)
    if not created and not _same_fields(session, fields, options):
        raise ProblemError(409, f"session {client!r} exists with other fields")
    return session, created


_VEHICLES = cast(Table, m.Vehicle.__table__)
_VEHICLE_NOISE = select(_VEHICLES.c.noise_json).where(
    _VEHICLES.c.tenant == bindparam("tenant"), _VEHICLES.c.vehicle_id == bindparam("vid")
)


def _levels_json(carried: str | None) -> str | None:
    """The levels of a vehicle's carried record (:func:`carry_noise_levels`), as a session
    stores them; None without one (or an unreadable one: the session then calibrates)."""
    if not carried:
        return None
    try:
        levels = NoiseLevels.from_dict(json.loads(carried)["levels"])
    except (ValueError, KeyError, TypeError):
        return None
    return json.dumps(levels.to_dict(), sort_keys=True)


def carry_noise_levels(db: OrmSession, session_id: str, levels: NoiseLevels) -> bool:
    """Record ``levels``, calibrated in session ``session_id``'s resolving solve, as its
    vehicle's: the sessions the vehicle creates from now on start from them. A session older
    than the one the vehicle's levels came from changes nothing (a rebuild of an old log).
    Returns whether they were stored."""
    conn = db.connection()
    sess = conn.execute(
        select(_SESSIONS.c.tenant, _SESSIONS.c.vehicle_id, _SESSIONS.c.created_at).where(
            _SESSIONS.c.session_id == session_id
        )
    ).first()
    if sess is None:
        return False
    key = {"tenant": sess.tenant, "vid": sess.vehicle_id}
    stored = conn.execute(_VEHICLE_NOISE, key).scalar()
    if stored:
        try:
            if float(json.loads(stored)["session_created_at"]) > sess.created_at:
                return False
        except (ValueError, KeyError, TypeError):
            pass  # unreadable: replaced
    record = {
        "levels": levels.to_dict(),
        "session_id": session_id,
        "session_created_at": sess.created_at,
        "at": time.time(),
    }
    conn.execute(
        update(_VEHICLES)
        .where(_VEHICLES.c.tenant == sess.tenant, _VEHICLES.c.vehicle_id == sess.vehicle_id)
        .values(noise_json=json.dumps(record, sort_keys=True))
    )
    return True


def vehicle_noise_levels(db: OrmSession, tenant: str, vehicle_id: str) -> dict[str, Any] | None:
    """The vehicle's carried noise record (:func:`carry_noise_levels`), or None."""
    text_ = db.connection().execute(_VEHICLE_NOISE, {"tenant": tenant, "vid": vehicle_id}).scalar()
    try:
        return json.loads(text_) if text_ else None
    except ValueError:
        return None


def _same_fields(session: m.Session, fields: dict[str, Any], options: dict[str, Any]) -> bool:
    """A repeated create's fields equal the stored ones; an option that the stored session
    lacks (made by a release without that option) is not compared."""
    if any(getattr(session, k) != v for k, v in fields.items() if k != "options_json"):
        return False
    return {**options, **json.loads(session.options_json or "{}")} == options


def session_key(tenant: str, client_id: str) -> str:
    """The internal key of a new session: ``<tenant>/<client id>`` (client ids have no "/"),
    so that tenants never share, or learn of, each other's ids. Sessions created before
    migration 0004 keep their client id as their key; the API finds both by client id."""
    return f"{tenant}/{client_id}"


def get_session(
    db: OrmSession, tenant: str, session_id: str, *, lock: bool = False, populate: bool = False
) -> m.Session:
    """The tenant's session with client id ``session_id`` (404 if none)."""
    q = select(m.Session).where(m.Session.tenant == tenant, m.Session.client_id == session_id)
    if populate:
        q = q.execution_options(populate_existing=True)
    if lock:
        q = q.with_for_update()
    session = db.scalars(q).first()
    if session is None:
        raise not_found(f"session {session_id!r}")
    return session


def sessions_by_client(db: OrmSession, tenant: str, client_ids: set[str]) -> dict[str, m.Session]:
    """The tenant's sessions with these client ids (one query), by client id."""
    q = select(m.Session).where(m.Session.tenant == tenant, m.Session.client_id.in_(client_ids))
    return {s.client_id: s for s in db.scalars(q)}


def known_stations(db: OrmSession, tenant: str, station_ids: set[str]) -> set[str]:
    """Which of ``station_ids`` the tenant has registered (one query)."""
    q = select(m.Station.station_id).where(
        m.Station.tenant == tenant, m.Station.station_id.in_(station_ids)
    )
    return set(db.scalars(q))


def session_by_id(db: OrmSession, session_id: str) -> m.Session:
    """A session whatever its tenant (for the workers)."""
    session = db.get(m.Session, session_id)
    if session is None:
        raise not_found(f"session {session_id!r}")
    return session


def list_sessions(
    db: OrmSession,
    tenant: str,
    vehicle_id: str,
    after: tuple[float, str] | None = None,
    limit: int | None = None,
) -> list[m.Session]:
    """The vehicle's sessions oldest first (``created_at``, then id), after ``after`` (the
    keyset cursor ``(created_at, client id)``), at most ``limit``."""
    q = select(m.Session).where(m.Session.tenant == tenant, m.Session.vehicle_id == vehicle_id)
    if after is not None:
        q = q.where(tuple_(m.Session.created_at, m.Session.client_id) > tuple_(*after))
    q = q.order_by(m.Session.created_at, m.Session.client_id)
    if limit is not None:
        q = q.limit(limit)
    return list(db.scalars(q))


def latest_session(db: OrmSession, tenant: str, vehicle_id: str) -> m.Session | None:
    q = (
        select(m.Session)
        .where(m.Session.tenant == tenant, m.Session.vehicle_id == vehicle_id)
        .order_by(m.Session.created_at.desc(), m.Session.client_id.desc())
        .limit(1)
    )
    return db.scalars(q).first()


# ---------------------------------------------------------------- batches


@dataclass(frozen=True)
class BatchRecord:
    """A stored batch's acknowledgement fields."""

    batch_id: str
    kind: str
    body_sha256: str
    seq: int
    received_at: float
    n_items: int
    n_new: int
    n_duplicates: int


@dataclass(frozen=True)
class BatchResult:
    batch: BatchRecord
    replayed: bool
    applied: bool


_ROW_MODELS: dict[str, type[m.Keyframe] | type[m.Frame] | type[m.Range]] = {
    "poses": m.Keyframe,
    "features": m.Frame,
    "images": m.Frame,
    "ranges": m.Range,
}


def _row_key(kind: str, row: dict[str, Any]) -> tuple[Any, ...]:
    return (row["t"], row["station_id"]) if kind == "ranges" else (row["t"],)


# Prebuilt Core statements on the tables for the upload path: it runs under the write lock,
# where building ORM statements per request cost more CPU than the SQL itself
_SESSIONS = cast(Table, m.Session.__table__)
_BATCHES = cast(Table, m.Batch.__table__)
_TIMES_OF = {
    "ranges": select(m.Range.__table__.c.t, m.Range.__table__.c.station_id),
    "keyframes": select(m.Keyframe.__table__.c.t),
    "frames": select(m.Frame.__table__.c.t),
}
_HEAD = (
    select(_SESSIONS.c.log_seq, _SESSIONS.c.estimated_seq)
    .where(_SESSIONS.c.session_id == bindparam("sid"))
    .with_for_update()
)
_HEADS = (
    select(_SESSIONS.c.session_id, _SESSIONS.c.log_seq, _SESSIONS.c.estimated_seq)
    .where(_SESSIONS.c.session_id.in_(bindparam("sids", expanding=True)))
    .order_by(_SESSIONS.c.session_id)  # rows locked in one order (PostgreSQL: no deadlock)
    .with_for_update()
)
_ADVANCE = update(_SESSIONS).where(_SESSIONS.c.session_id == bindparam("sid"))
_ADVANCE_CLEAN = _ADVANCE.values(log_seq=bindparam("seq"), last_batch_at=bindparam("now"))
_ADVANCE_DIRTY = _ADVANCE_CLEAN.values(dirty_since=bindparam("now"))
_INSERT_BATCH = insert(_BATCHES)
_INSERT_ROWS = {kind: insert(cast(Table, model.__table__)) for kind, model in _ROW_MODELS.items()}


def check_times(session: m.Session, times: Sequence[float], field: str) -> None:
    """422 naming the first time outside the session's [t_start, t_end]."""
    for i, t in enumerate(times):
        if (session.t_start is not None and t < session.t_start) or (
            session.t_end is not None and t > session.t_end
        ):
            raise invalid(
                f"{field}[{i}].t = {t} is outside the session's time range "
                f"[{session.t_start}, {session.t_end}]",
                ["body", field, i, "t"],
            )


def check_repeats(kind: str, rows: Sequence[dict[str, Any]], field: str) -> None:
    """422 when two rows of one batch share a key (time; time and station for ranges) with
    different values: which one is meant is not knowable. Identical repeats are duplicates."""
    first: dict[tuple[Any, ...], int] = {}
    for i, r in enumerate(rows):
        key = _row_key(kind, r)
        j = first.setdefault(key, i)
        if j != i and rows[j] != r:
            raise invalid(
                f"{field}[{i}] has the key {key!r} of {field}[{j}] with other values",
                ["body", field, i],
            )


def validate_batch(
    db: OrmSession,
    tenant: str,
    session_id: str,
    kind: str,
    rows: Sequence[dict[str, Any]],
    field: str,
) -> str:
    """The checks that need no write lock (a session's time range never changes; a session
    deleted meanwhile is a 404 in :func:`append_batch`, a range to a station deleted meanwhile
    is stored like one that came just before the delete): 404 unknown session, 422 time or
    station. Returns the session's internal key (for :func:`append_batch`)."""
    session = get_session(db, tenant, session_id)
    if kind in ("features", "images") and session.rig_json is None:
        raise invalid(f"{kind} keyframes need a session created with a stereo rig", ["body", field])
    check_times(session, [r["t"] for r in rows], field)
    check_repeats(kind, rows, field)
    if kind == "ranges":
        wanted = {r["station_id"] for r in rows}
        known = set(
            db.scalars(
                select(m.Station.station_id).where(
                    m.Station.tenant == tenant, m.Station.station_id.in_(wanted)
                )
            )
        )
        for i, r in enumerate(rows):
            if r["station_id"] not in known:
                raise invalid(
                    f"{field}[{i}].station_id {r['station_id']!r} is not a known station",
                    ["body", field, i, "station_id"],
                )
    return session.session_id


_BATCH_COLUMNS = (
    m.Batch.batch_id,
    m.Batch.kind,
    m.Batch.body_sha256,
    m.Batch.seq,
    m.Batch.received_at,
    m.Batch.n_items,
    m.Batch.n_new,
    m.Batch.n_duplicates,
)


def append_batch(
    db: OrmSession,
    session_id: str,
    kind: str,
    batch_id: str,
    digest: str,
    rows: Sequence[dict[str, Any]],
) -> BatchResult:
    """Store a validated batch once (Core statements: this runs under the write lock).

    A retry (same id, same digest) returns the stored batch, a reuse of the id with another
    body is a 409. Rows whose key (time; time and station for ranges) is already in the log,
    or repeated inside the batch, are counted as duplicates and not stored
    (:func:`append_batches` of one batch).
    """
    (result,) = append_batches(db, [NewBatch(session_id, kind, batch_id, digest, rows)])
    if isinstance(result, ProblemError):
        raise result
    return result


@dataclass(frozen=True)
class NewBatch:
    """A checked batch for :func:`append_batches`: the session's internal key, its kind (as
    :func:`append_batch`'s), the client's batch id, the body's digest and the rows."""

    session_key: str
    kind: str
    batch_id: str
    digest: str
    rows: Sequence[dict[str, Any]]


SPAN_TERMS = 200  # per-batch time spans OR-ed in one duplicate query (SQLite's parse depth)


def append_batches(db: OrmSession, batches: Sequence[NewBatch]) -> list[BatchResult | ProblemError]:
    """Store many sessions' batches as :func:`append_batch` stores each (its retry, 409 and
    duplicate rules, in order: a later batch of the same session sees the earlier ones), with
    a few statements for all of them (reads of every head, batch id and time span at once,
    then one executemany per table): a fleet upload's cost per batch is then the rows', not
    the statements'. Returns each batch's result, or its 404 (session gone) or 409."""
    conn = db.connection()
    keys = sorted({b.session_key for b in batches})
    heads = {r.session_id: r for r in conn.execute(_HEADS, {"sids": keys})}
    pairs = sorted({(b.session_key, b.batch_id) for b in batches})
    stored = {
        (r.session_id, r.batch_id): BatchRecord(*r[1:]) for r in conn.execute(_found_batches(pairs))
    }
    seen = _existing_spans(conn, [b for b in batches if b.session_key in heads])
    log_seq = {k: h.log_seq for k, h in heads.items()}
    now = time.time()
    out: list[BatchResult | ProblemError] = []
    records: list[dict[str, Any]] = []
    rows_by_table: dict[str, list[dict[str, Any]]] = {}
    for b in batches:
        head = heads.get(b.session_key)
        if head is None:  # deleted since the batch was checked
            out.append(not_found("session"))
            continue
        record = stored.get((b.session_key, b.batch_id))
        if record is not None:
            if record.body_sha256 != b.digest:
                out.append(
                    ProblemError(
                        409, f"batch_id {b.batch_id!r} was already used with a different body"
                    )
                )
            else:
                out.append(BatchResult(record, True, head.estimated_seq >= record.seq))
            continue
        known = seen.setdefault((b.session_key, _key_group(b.kind)), set())
        fresh = []
        for r in b.rows:
            key = _row_key(b.kind, r)
            if key not in known:
                known.add(key)
                fresh.append(r)
        seq = log_seq[b.session_key] = log_seq[b.session_key] + 1
        record = BatchRecord(
            b.batch_id,
            b.kind,
            b.digest,
            seq,
            now,
            len(b.rows),
            len(fresh),
            len(b.rows) - len(fresh),
        )
        stored[(b.session_key, b.batch_id)] = record
        records.append({"session_id": b.session_key, **record.__dict__})
        table = rows_by_table.setdefault(b.kind if b.kind != "images" else "features", [])
        table += [{**r, "session_id": b.session_key, "seq": seq} for r in fresh]
        out.append(BatchResult(record, False, False))
    _advance_all(conn, heads, log_seq, now)
    if records:
        conn.execute(_INSERT_BATCH, records)
    for kind, rows in rows_by_table.items():
        if rows:
            conn.execute(_INSERT_ROWS[kind], rows)
    return out


def _key_group(kind: str) -> str:
    """Keyframes of every form share one time axis per session; ranges have their own."""
    return "ranges" if kind == "ranges" else "keyframes"


def _found_batches(pairs: Sequence[tuple[str, str]]) -> Any:
    return select(_BATCHES.c.session_id, *_BATCH_COLUMNS).where(
        tuple_(_BATCHES.c.session_id, _BATCHES.c.batch_id).in_(pairs)
    )


def _existing_spans(conn: Any, batches: Sequence[NewBatch]) -> dict[tuple[str, str], set[Any]]:
    """``(session key, key group) -> keys in the log`` within each batch's time span (the
    duplicates :func:`append_batch` finds one batch at a time), ``SPAN_TERMS`` spans a query."""
    out: dict[tuple[str, str], set[Any]] = {}
    for group, tables in (("ranges", ("ranges",)), ("keyframes", ("keyframes", "frames"))):
        spans = [
            (b.session_key, min(r["t"] for r in b.rows), max(r["t"] for r in b.rows))
            for b in batches
            if _key_group(b.kind) == group and b.rows
        ]
        for name in tables:
            q = _TIMES_OF[name]
            c = q.selected_columns[0].table.c
            for lo in range(0, len(spans), SPAN_TERMS):
                chunk = spans[lo : lo + SPAN_TERMS]
                where = or_(*(and_(c.session_id == k, c.t.between(a, z)) for k, a, z in chunk))
                for row in conn.execute(q.add_columns(c.session_id).where(where)):
                    key = (row[0], row[1]) if group == "ranges" else (row[0],)
                    out.setdefault((row[-1], group), set()).add(key)
    return out


def _advance_all(conn: Any, heads: dict[str, Any], log_seq: dict[str, int], now: float) -> None:
    """Each session's head moved to its newest batch (dirty since now if it was clean)."""
    moved = [(k, seq) for k, seq in log_seq.items() if seq != heads[k].log_seq]
    clean = [{"sid": k, "seq": q, "now": now} for k, q in moved if _is_clean(heads[k])]
    dirty = [{"sid": k, "seq": q, "now": now} for k, q in moved if not _is_clean(heads[k])]
    if clean:
        conn.execute(_ADVANCE_DIRTY, clean)  # a clean session becomes dirty now
    if dirty:
        conn.execute(_ADVANCE_CLEAN, dirty)  # a dirty one keeps when it became so


def _is_clean(head: Any) -> bool:
    return bool(head.estimated_seq >= head.log_seq)


def get_batch(db: OrmSession, tenant: str, session_id: str, batch_id: str) -> BatchResult:
    session = get_session(db, tenant, session_id)
    found = db.execute(
        select(*_BATCH_COLUMNS).where(
            m.Batch.session_id == session.session_id, m.Batch.batch_id == batch_id
        )
    ).first()
    if found is None:
        raise not_found(f"batch {batch_id!r}")
    record = BatchRecord(*found)
    return BatchResult(record, True, session.estimated_seq >= record.seq)


# ---------------------------------------------------------------- the log, for the estimator


@dataclass(frozen=True)
class SessionLog:
    """A session's log entries up to ``log_seq`` (all, or those after a given one), by time."""

    session_id: str
    tenant: str
    log_seq: int
    estimated_seq: int
    options: dict[str, Any]
    rig: dict[str, Any] | None
    # records with the table's columns as attributes
    keyframes: list[Any]
    frames: list[Any]
    ranges: list[Any]
    stations: dict[str, Any]  # station id -> record with the stations table's columns
    # station id -> record with the station_estimates table's columns (the fleet's estimates)
    station_estimates: dict[str, Any] = field(default_factory=dict)
    # the vehicle's carried noise levels the session was created with (NoiseLevels.as_tuple)
    noise_levels: tuple[float, ...] | None = None


def _log_rows(table: Any) -> Any:
    c = table.c
    return (
        select(table)
        .where(c.session_id == bindparam("sid"), c.seq > bindparam("after"))
        .where(c.seq <= bindparam("upto"))
        .order_by(*([c.t, c.station_id] if "station_id" in c else [c.t]))
    )


# prebuilt: the worker reads every dirty session's new entries at every pass
_STATION_TABLE = cast(Table, m.Station.__table__)
_TENANT_STATIONS = select(_STATION_TABLE).where(_STATION_TABLE.c.tenant == bindparam("tenant"))
_LOG_ROWS = {model: _log_rows(model.__table__) for model in (m.Keyframe, m.Frame, m.Range)}


_LOG_HEAD = select(
    _SESSIONS.c.tenant,
    _SESSIONS.c.log_seq,
    _SESSIONS.c.estimated_seq,
    _SESSIONS.c.options_json,
    _SESSIONS.c.rig_json,
    _SESSIONS.c.noise_json,
).where(_SESSIONS.c.session_id == bindparam("sid"))
_STATION_ESTIMATES = cast(Table, m.StationEstimate.__table__)
_EVIDENCE = cast(Table, m.StationEvidence.__table__)
_TENANT_ESTIMATES = select(_STATION_ESTIMATES).where(
    _STATION_ESTIMATES.c.tenant == bindparam("tenant"),
    _STATION_ESTIMATES.c.estimate_json.is_not(None),
)
_OF_TENANT = _STATION_ESTIMATES.c.tenant == bindparam("tenant")
_STATION_VERSION = select(
    func.count(),
    func.max(_STATION_TABLE.c.updated_at),
    func.sum(_STATION_TABLE.c.updated_at),
    select(func.count()).select_from(_STATION_ESTIMATES).where(_OF_TENANT).scalar_subquery(),
    select(func.sum(_STATION_ESTIMATES.c.version)).where(_OF_TENANT).scalar_subquery(),
).where(_STATION_TABLE.c.tenant == bindparam("tenant"))


def log_head(db: OrmSession, session_id: str) -> Any:
    """``(tenant, log_seq, estimated_seq, options_json, rig_json)`` of a session, any tenant
    (the workers' read; one prebuilt query)."""
    head = db.connection().execute(_LOG_HEAD, {"sid": session_id}).first()
    if head is None:
        raise not_found(f"session {session_id!r}")
    return head


def station_version(db: OrmSession, tenant: str) -> tuple[Any, ...]:
    """A value that changes whenever the tenant's station table does (stations are put, never
    edited otherwise: each put sets ``updated_at``) or the fleet's estimates do (each new one
    raises its station's ``version``), so readers can cache the map."""
    return tuple(db.connection().execute(_STATION_VERSION, {"tenant": tenant}).one())


def tenant_stations(db: OrmSession, tenant: str) -> dict[str, Any]:
    """Station id -> record with the stations table's columns, for one tenant."""
    rows = db.connection().execute(_TENANT_STATIONS, {"tenant": tenant}).mappings()
    return {r.station_id: SimpleNamespace(**r) for r in rows}


def tenant_station_estimates(db: OrmSession, tenant: str) -> dict[str, Any]:
    """Station id -> record with the station_estimates table's columns, for one tenant's
    computed estimates (the fleet's station map)."""
    rows = db.connection().execute(_TENANT_ESTIMATES, {"tenant": tenant}).mappings()
    return {r.station_id: SimpleNamespace(**r) for r in rows}


def load_log(
    db: OrmSession,
    session_id: str,
    upto_seq: int | None = None,
    after_seq: int = 0,
    with_stations: bool = True,
) -> SessionLog:
    """The log entries ``after_seq < seq <= upto_seq`` (default: all) of a session, and (unless
    not ``with_stations``: then ``stations`` and ``station_estimates`` are empty) its tenant's
    stations and the fleet's estimates of them."""
    session = log_head(db, session_id)
    seq = session.log_seq if upto_seq is None else min(upto_seq, session.log_seq)

    conn = db.connection()
    span = {"sid": session_id, "after": after_seq, "upto": seq}

    def rows(model: Any) -> list[Any]:
        # plain attribute records (a Core Row's ``.t`` is its tuple(), not the column)
        return [SimpleNamespace(**r) for r in conn.execute(_LOG_ROWS[model], span).mappings()]

    return SessionLog(
        session_id=session_id,
        tenant=session.tenant,
        log_seq=seq,
        estimated_seq=session.estimated_seq,
        options=json.loads(session.options_json or "{}"),
        rig=json.loads(session.rig_json) if session.rig_json else None,
        keyframes=rows(m.Keyframe),
        frames=rows(m.Frame),
        ranges=rows(m.Range),
        stations=tenant_stations(db, session.tenant) if with_stations else {},
        station_estimates=tenant_station_estimates(db, session.tenant) if with_stations else {},
        noise_levels=session_levels(session.noise_json),
    )


def session_levels(noise_json: str | None) -> tuple[float, ...] | None:
    """A session's stored carried levels as ``NoiseLevels.as_tuple()``, or None
    (none, or unreadable: the session then calibrates from the given sigmas)."""
    if not noise_json:
        return None
    try:
        return NoiseLevels.from_dict(json.loads(noise_json)).as_tuple()
    except (ValueError, KeyError, TypeError):
        return None


def load_frames(db: OrmSession, session_id: str, upto_seq: int) -> list[m.Frame]:
    """A session's stored frames up to log entry ``upto_seq``, by time."""
    q = (
        select(m.Frame)
        .where(m.Frame.session_id == session_id, m.Frame.seq <= upto_seq)
        .order_by(m.Frame.t)
    )
    return list(db.scalars(q))


# ---------------------------------------------------------------- estimates and worker leases


def get_estimate(db: OrmSession, session_id: str) -> m.Estimate | None:
    """The stored estimate summary."""
    return db.get(m.Estimate, session_id)


# ---------------------------------------------------------------- trajectory rows, checkpoints

_TRAJ = cast(Table, m.TrajectoryRow.__table__)
_CKPT = cast(Table, m.Checkpoint.__table__)
_TRAJ_COLUMNS = ("x", "y", "phi", "nav_x", "nav_y", "nav_phi", "covariance_json", "log_seq")


def _upsert(db: OrmSession, table: Table, keys: Sequence[str], columns: Sequence[str]) -> Any:
    """``INSERT .. ON CONFLICT (keys) DO UPDATE`` for SQLite and PostgreSQL."""
    return _upsert_statement(db.get_bind().dialect.name, table, tuple(keys), tuple(columns))


@functools.cache
def _upsert_statement(
    dialect: str, table: Table, keys: tuple[str, ...], columns: tuple[str, ...]
) -> Any:
    # built once: making ``excluded`` costs ~1 ms of Python per statement, once per store
    q: Any = (pg_insert if dialect == "postgresql" else sqlite_insert)(table)
    return q.on_conflict_do_update(
        index_elements=list(keys), set_={c: q.excluded[c] for c in columns}
    )


def store_rows(
    db: OrmSession, session_id: str, log_seq: int, rows: Sequence[dict[str, Any]], reset: bool
) -> None:
    """Insert or update trajectory rows (dicts with ``t`` and :class:`app.models.TrajectoryRow`'s
    columns); with ``reset`` the session's other rows are deleted first."""
    conn = db.connection()
    if reset:
        conn.execute(_TRAJ.delete().where(_TRAJ.c.session_id == session_id))
    if rows:
        fields = _TRAJ_COLUMNS[:-1]
        values = [(session_id, r["t"], *(r[c] for c in fields), log_seq) for r in rows]
        conn.exec_driver_sql(_rows_upsert_sql(conn.dialect.paramstyle), values)


@functools.cache
def _rows_upsert_sql(paramstyle: str) -> str:
    # the driver's own executemany with tuples: the worker writes tens of rows per session and
    # pass under the write lock, and SQLAlchemy's per-row parameter processing cost more than
    # SQLite's insert
    columns = ("session_id", "t", *_TRAJ_COLUMNS)
    mark = "?" if paramstyle == "qmark" else "%s"
    marks = ", ".join([mark] * len(columns))
    updates = ", ".join(f"{c} = excluded.{c}" for c in _TRAJ_COLUMNS)
    return (
        f"INSERT INTO {_TRAJ.name} ({', '.join(columns)}) VALUES ({marks}) "
        f"ON CONFLICT (session_id, t) DO UPDATE SET {updates}"
    )


def store_checkpoint(db: OrmSession, session_id: str, log_seq: int, state_json: str) -> None:
    """Keep the session's newest checkpoint (one row per session)."""
    row = {"session_id": session_id, "log_seq": log_seq, "created_at": time.time()}
    row["state_json"] = state_json
    query = _upsert(db, _CKPT, ("session_id",), ("log_seq", "created_at", "state_json"))
    db.connection().execute(query, row)


def get_checkpoint(db: OrmSession, session_id: str) -> tuple[int, str] | None:
    """``(log_seq, state JSON)`` of the session's checkpoint, or None."""
    q = select(_CKPT.c.log_seq, _CKPT.c.state_json).where(_CKPT.c.session_id == session_id)
    row = db.connection().execute(q).first()
    return (int(row[0]), str(row[1])) if row is not None else None


def delete_derived(db: OrmSession, session_id: str) -> None:
    """Drop a session's estimate, trajectory rows and checkpoint (a rebuild starts over)."""
    conn = db.connection()
    for table in (cast(Table, m.Estimate.__table__), _TRAJ, _CKPT):
        conn.execute(table.delete().where(table.c.session_id == session_id))


def trajectory_page(
    db: OrmSession,
    session_id: str,
    since: float | None = None,
    until: float | None = None,
    after: float | None = None,
    limit: int | None = None,
    changed_after_seq: int | None = None,
    world_only: bool = False,
) -> list[Any]:
    """Trajectory rows with ``since <= t <= until``, ``t > after`` (a cursor), written by an
    estimate after log entry ``changed_after_seq`` and, with ``world_only``, with a world pose;
    by time, at most ``limit``."""
    c = _TRAJ.c
    q = select(_TRAJ).where(c.session_id == session_id)
    if world_only:
        q = q.where(c.x.is_not(None))
    if changed_after_seq is not None:
        q = q.where(c.log_seq > changed_after_seq)
    if since is not None:
        q = q.where(c.t >= since)
    if until is not None:
        q = q.where(c.t <= until)
    if after is not None:
        q = q.where(c.t > after)
    q = q.order_by(c.t)
    if limit is not None:
        q = q.limit(limit)
    return [SimpleNamespace(**r) for r in db.connection().execute(q).mappings()]


@dataclass(frozen=True)
class PoseRow:
    """What GET /pose needs, read in one query."""

    session_id: str  # the client's id
    latest_log_seq: int
    log_seq: int | None
    computed_at: float | None
    summary_json: str | None


_ESTIMATES = cast(Table, m.Estimate.__table__)
_LATEST_POSE = (
    select(
        _SESSIONS.c.client_id,
        _SESSIONS.c.log_seq,
        _ESTIMATES.c.log_seq,
        _ESTIMATES.c.computed_at,
        _ESTIMATES.c.summary_json,
    )
    .select_from(_SESSIONS.outerjoin(_ESTIMATES, _ESTIMATES.c.session_id == _SESSIONS.c.session_id))
    .where(_SESSIONS.c.tenant == bindparam("tenant"), _SESSIONS.c.vehicle_id == bindparam("vid"))
    .order_by(_SESSIONS.c.created_at.desc(), _SESSIONS.c.client_id.desc())
    .limit(1)
)


def latest_pose_row(db: OrmSession, tenant: str, vehicle_id: str) -> PoseRow | None:
    """The vehicle's newest session and its stored estimate summary (one prebuilt Core query:
    it is the polled read), or None."""
    row = db.connection().execute(_LATEST_POSE, {"tenant": tenant, "vid": vehicle_id}).first()
    return PoseRow(*row) if row is not None else None


_VEHICLES = cast(Table, m.Vehicle.__table__)


def fleet_pose_rows(
    db: OrmSession,
    tenant: str,
    after: str | None,
    limit: int,
    vehicle_ids: Sequence[str] | None = None,
) -> list[tuple[str, PoseRow]]:
    """``(vehicle id, its newest session's PoseRow)`` of the tenant's vehicles that have a
    session, by vehicle id, after ``after`` (a keyset cursor), at most ``limit``, only
    ``vehicle_ids`` when given: one query for the whole page (the page's vehicles from the
    primary key, each one's newest session from ``ix_sessions_vehicle``)."""
    v, s, e = _VEHICLES.c, _SESSIONS.c, _ESTIMATES.c
    has_session = (
        select(s.session_id).where(s.tenant == v.tenant, s.vehicle_id == v.vehicle_id).exists()
    )
    page_q = select(v.vehicle_id).where(v.tenant == tenant, has_session)
    if after is not None:
        page_q = page_q.where(v.vehicle_id > after)
    if vehicle_ids is not None:
        page_q = page_q.where(v.vehicle_id.in_(list(vehicle_ids)))
    page = page_q.order_by(v.vehicle_id).limit(limit).subquery()
    newest = (
        select(s.session_id)
        .where(s.tenant == tenant, s.vehicle_id == page.c.vehicle_id)
        .order_by(s.created_at.desc(), s.client_id.desc())
        .limit(1)
        .correlate(page)
        .scalar_subquery()
    )
    q = (
        select(page.c.vehicle_id, s.client_id, s.log_seq, e.log_seq, e.computed_at, e.summary_json)
        .select_from(
            page.join(_SESSIONS, s.session_id == newest).outerjoin(
                _ESTIMATES, e.session_id == s.session_id
            )
        )
        .order_by(page.c.vehicle_id)
    )
    return [(row[0], PoseRow(*row[1:])) for row in db.connection().execute(q)]


_ESTIMATE_SEQ = select(_ESTIMATES.c.log_seq).where(_ESTIMATES.c.session_id == bindparam("sid"))
_INSERT_ESTIMATE = insert(_ESTIMATES)
_ESTIMATE_COLUMNS = ("log_seq", "computed_at", "solve_ms", "status", "summary_json")
_UPDATE_ESTIMATE = (
    update(_ESTIMATES)
    .where(_ESTIMATES.c.session_id == bindparam("sid"))
    .values({c: bindparam(f"v_{c}") for c in _ESTIMATE_COLUMNS})
)
_MARK_ESTIMATED = _ADVANCE.values(estimated_seq=bindparam("est"), dirty_since=bindparam("dirty"))


def store_estimate(
    db: OrmSession,
    session_id: str,
    log_seq: int,
    status: str,
    summary: dict[str, Any] | str,
    solve_ms: float,
) -> bool:
    """Store an estimate summary unless a newer one is already stored. Returns whether it was
    stored. ``summary`` is a JSON-able dict or its JSON text (serialise before taking the write
    lock). Its trajectory rows and checkpoint go in with :func:`store_rows` and
    :func:`store_checkpoint` in the same transaction. Prebuilt Core statements: the worker
    runs this for every session of a pass under the write lock."""
    conn = db.connection()
    head = conn.execute(_HEAD, {"sid": session_id}).first()
    if head is None:
        return False
    current = conn.execute(_ESTIMATE_SEQ, {"sid": session_id}).scalar_one_or_none()
    if current is not None and current > log_seq:
        return False
    now = time.time()
    values = {
        "log_seq": log_seq,
        "computed_at": now,
        "solve_ms": solve_ms,
        "status": status,
        "summary_json": summary if isinstance(summary, str) else json.dumps(summary),
    }
    if current is None:
        conn.execute(_INSERT_ESTIMATE, {"session_id": session_id, **values})
    else:
        params = {f"v_{c}": v for c, v in values.items()}
        conn.execute(_UPDATE_ESTIMATE, {"sid": session_id, **params})
    estimated = max(head.estimated_seq, log_seq)
    dirty = None if estimated >= head.log_seq else now
    conn.execute(_MARK_ESTIMATED, {"sid": session_id, "est": estimated, "dirty": dirty})
    return True


_LEASE_FREE = or_(
    _SESSIONS.c.lease_until.is_(None),
    _SESSIONS.c.lease_until < bindparam("now"),
    _SESSIONS.c.lease_owner == bindparam("owner"),
)
_DIRTY = (
    select(_SESSIONS.c.session_id, _SESSIONS.c.dirty_since)
    .where(_SESSIONS.c.estimated_seq < _SESSIONS.c.log_seq, _LEASE_FREE)
    .order_by(_SESSIONS.c.dirty_since)
    .limit(bindparam("limit"))
)
_CLAIM = (
    update(_SESSIONS)
    .where(_SESSIONS.c.session_id == bindparam("sid"), _LEASE_FREE)
    .values(lease_owner=bindparam("owner"), lease_until=bindparam("until"))
)
_RELEASE = (
    update(_SESSIONS)
    .where(
        _SESSIONS.c.session_id == bindparam("sid"), _SESSIONS.c.lease_owner == bindparam("owner")
    )
    .values(lease_owner=None, lease_until=None)
)


_BEATS = cast(Table, m.WorkerBeat.__table__)
BEATS_KEPT_S = 86400.0  # heartbeats of processes gone this long are deleted
_LIVE_OWNERS = select(_BEATS.c.owner).where(
    _BEATS.c.shard_count.is_(None), _BEATS.c.beat_at >= bindparam("since")
)
_LIVE_SHARDS = select(_BEATS.c.shard_index).where(
    _BEATS.c.shard_count == bindparam("count"), _BEATS.c.beat_at >= bindparam("since")
)


_RENEW = (
    update(_SESSIONS)
    .where(
        _SESSIONS.c.session_id == bindparam("sid"), _SESSIONS.c.lease_owner == bindparam("owner")
    )
    .values(lease_until=bindparam("until"))
)


def beat(
    db: OrmSession,
    owner: str,
    shard: tuple[int, int] | None,
    now: float,
    lease_s: float,
    held: Sequence[tuple[str, str]] = (),
) -> None:
    """A worker process's heartbeat: record it, and extend the leases it holds (``held``:
    ``(session id, lease owner)``) to ``now + lease_s``."""
    row = {"owner": owner, "beat_at": now}
    row["shard_index"], row["shard_count"] = shard if shard is not None else (None, None)
    conn = db.connection()
    conn.execute(_upsert(db, _BEATS, ("owner",), ("shard_index", "shard_count", "beat_at")), row)
    conn.execute(_BEATS.delete().where(_BEATS.c.beat_at < now - BEATS_KEPT_S))  # dead processes
    if held:
        until = now + lease_s
        conn.execute(_RENEW, [{"sid": sid, "owner": o, "until": until} for sid, o in held])


def end_beats(db: OrmSession, owner: str) -> None:
    """A worker process stops: drop its heartbeat (its shard is taken over at once)."""
    db.connection().execute(_BEATS.delete().where(_BEATS.c.owner == owner))


def live_shards(db: OrmSession, count: int, now: float, dead_after_s: float) -> set[int]:
    """Shards of ``count`` whose worker beat within the last ``dead_after_s`` seconds."""
    params = {"count": count, "since": now - dead_after_s}
    return {int(i) for (i,) in db.connection().execute(_LIVE_SHARDS, params) if i is not None}


def live_owners(db: OrmSession, now: float, dead_after_s: float) -> list[str]:
    """The worker processes without a fixed shard that beat within ``dead_after_s`` seconds
    (their owner prefixes, sorted): the members among which elastic workers share the
    sessions (:func:`home_owner`)."""
    params = {"since": now - dead_after_s}
    return sorted(str(o) for (o,) in db.connection().execute(_LIVE_OWNERS, params))


def home_owner(key: str, owners: Sequence[str]) -> str | None:
    """The live worker that owns ``key`` (a session, or a station's ``tenant/id``): the owner
    of the highest hash of (owner, key), rendezvous hashing. Every worker computes the same
    answer from the same members; when one joins it takes about 1/N of the keys from the
    others and when one leaves its keys spread over the rest, with no shard count to set."""
    if not owners:
        return None
    return max(
        owners, key=lambda o: hashlib.blake2b(f"{o}\n{key}".encode(), digest_size=8).digest()
    )


def shard_of(session_id: str, shards: int) -> int:
    """The worker shard ``0 .. shards-1`` that owns a session (stable across processes)."""
    return zlib.crc32(session_id.encode()) % shards


def dirty_sessions(
    db: OrmSession,
    owner: str,
    now: float,
    limit: int = 8,
    shard: tuple[int, int] | None = None,
    steal_after_s: float = 10.0,
    dead_after_s: float = 3.0,
    owners: Sequence[str] | None = None,
) -> list[str]:
    """Sessions with log entries newer than their estimate, not leased by another worker,
    oldest waiting first.

    With ``shard = (i, n)`` only sessions of shard ``i`` of ``n`` (:func:`shard_of`), so that
    each worker process keeps the estimator state of its own sessions; a session of another
    shard is taken too when that shard has no worker that beat within ``dead_after_s`` seconds
    (:func:`beat`; its process died or was never started), or once it has waited
    ``steal_after_s`` seconds (its worker is behind).

    With ``owners`` (the live elastic workers, :func:`live_owners`; ``owner`` starts with one
    of them) only the sessions whose :func:`home_owner` is this worker, or that have waited
    ``steal_after_s`` seconds.
    """
    if owners is not None:
        me = next((o for o in owners if owner.startswith(o + ":")), None)
        params = {"now": now, "owner": owner, "limit": limit * max(len(owners), 1) * 2}
        picked = []
        for sid, since in db.connection().execute(_DIRTY, params):
            waited = since is not None and now - since > steal_after_s
            if waited or me is None or home_owner(sid, owners) == me:
                picked.append(sid)
        return picked[:limit]
    if shard is None:
        params = {"now": now, "owner": owner, "limit": limit}
        return [sid for sid, _ in db.connection().execute(_DIRTY, params)]
    index, count = shard
    live = live_shards(db, count, now, dead_after_s) | {index}
    params = {"now": now, "owner": owner, "limit": limit * count * 2}
    rows = db.connection().execute(_DIRTY, params)
    mine = []
    for sid, since in rows:
        home = shard_of(sid, count)
        if home == index or home not in live or (since is not None and now - since > steal_after_s):
            mine.append(sid)
    return mine[:limit]


def claim_session(db: OrmSession, session_id: str, owner: str, now: float, lease_s: float) -> bool:
    """Take the solver lease on a session (one solver per session across processes)."""
    params = {"sid": session_id, "now": now, "owner": owner, "until": now + lease_s}
    return db.connection().execute(_CLAIM, params).rowcount == 1


def release_session(db: OrmSession, session_id: str, owner: str) -> None:
    db.connection().execute(_RELEASE, {"sid": session_id, "owner": owner})


# ---------------------------------------------------------------- pose events

_COUNTER = cast(Table, m.EventCounter.__table__)
_TAKE_EVENTS = (
    update(_COUNTER)
    .where(_COUNTER.c.name == "estimates")
    .values(value=_COUNTER.c.value + bindparam("n"))
    .returning(_COUNTER.c.value)
)
_STAMP = (
    update(_ESTIMATES)
    .where(_ESTIMATES.c.session_id == bindparam("sid"))
    .values(event_seq=bindparam("event"))
)


def stamp_events(db: OrmSession, session_ids: Sequence[str]) -> None:
    """Number the estimates just stored for ``session_ids`` with the next event numbers, in
    order. Call it last in the transaction: the counter row's lock is then held only until the
    commit, and no other lock is taken after it (no deadlock with concurrent stores)."""
    if not session_ids:
        return
    conn = db.connection()
    last = int(conn.execute(_TAKE_EVENTS, {"n": len(session_ids)}).scalar_one())
    first = last - len(session_ids) + 1
    conn.execute(_STAMP, [{"sid": sid, "event": first + i} for i, sid in enumerate(session_ids)])


@dataclass(frozen=True)
class PoseEventRow:
    """A stored estimate as a pose event: its number, whose it is, and the pose's fields."""

    event_seq: int
    tenant: str
    vehicle_id: str
    pose: PoseRow


_NEWER = _SESSIONS.alias("newer")
# the session a vehicle's pose is read from (latest_session's order): an index seek on
# ix_sessions_vehicle per event
_NEWEST_OF_VEHICLE = (
    select(_NEWER.c.session_id)
    .where(_NEWER.c.tenant == _SESSIONS.c.tenant, _NEWER.c.vehicle_id == _SESSIONS.c.vehicle_id)
    .order_by(_NEWER.c.created_at.desc(), _NEWER.c.client_id.desc())
    .limit(1)
    .correlate(_SESSIONS)
    .scalar_subquery()
)
_EVENTS = (
    select(
        _ESTIMATES.c.event_seq,
        _SESSIONS.c.tenant,
        _SESSIONS.c.vehicle_id,
        _SESSIONS.c.client_id,
        _SESSIONS.c.log_seq,
        _ESTIMATES.c.log_seq,
        _ESTIMATES.c.computed_at,
        _ESTIMATES.c.summary_json,
    )
    .select_from(_ESTIMATES.join(_SESSIONS, _SESSIONS.c.session_id == _ESTIMATES.c.session_id))
    .where(_SESSIONS.c.session_id == _NEWEST_OF_VEHICLE)
)
_LAST_EVENT = select(func.max(_ESTIMATES.c.event_seq))


def last_event(db: OrmSession) -> int:
    """The highest event number stored (0: none); one index lookup."""
    return int(db.connection().execute(_LAST_EVENT).scalar() or 0)


def pose_events(
    db: OrmSession,
    after: int,
    limit: int,
    tenant: str | None = None,
    vehicle_id: str | None = None,
) -> list[PoseEventRow]:
    """Stored estimates numbered above ``after``, in number order, at most ``limit``: all
    tenants' (the poller: an index range scan on ``ix_estimates_event_seq``, whose length is
    the number of new estimates) or one tenant's, or one vehicle's (a resuming client). An
    estimate replaced since is found once, under its new number. Only the estimates of each
    vehicle's newest session are its pose (as ``GET /pose`` reads it): an older session
    estimated again later is not an event."""
    q = _EVENTS.where(_ESTIMATES.c.event_seq > after)
    if tenant is not None:
        q = q.where(_SESSIONS.c.tenant == tenant)
    if vehicle_id is not None:
        q = q.where(_SESSIONS.c.vehicle_id == vehicle_id)
    q = q.order_by(_ESTIMATES.c.event_seq).limit(limit)
    return [
        PoseEventRow(int(r[0]), r[1], r[2], PoseRow(*r[3:])) for r in db.connection().execute(q)
    ]


# ---------------------------------------------------------------- deletes and retention

_LOG_TABLES = tuple(
    cast(Table, model.__table__) for model in (m.Keyframe, m.Frame, m.Range, m.TrajectoryRow)
)
# every table holding a session's rows, children first (foreign keys)
_SESSION_TABLES = (*_LOG_TABLES, _BATCHES, _ESTIMATES, _CKPT, _EVIDENCE)


def delete_station(db: OrmSession, tenant: str, station_id: str) -> None:
    """Forget a station (404 unknown) with the sessions' evidence about it and the fleet's
    estimate: later ranges to it are refused like those to any unknown station; stored
    session estimates keep what they computed with it."""
    station = get_station(db, tenant, station_id)
    db.delete(station)
    drop_station_survey(db, tenant, station_id)


def drop_station_survey(db: OrmSession, tenant: str, station_id: str) -> None:
    """Delete the sessions' evidence about a station and the fleet's estimate of it."""
    conn = db.connection()
    for table in (_EVIDENCE, _STATION_ESTIMATES):
        conn.execute(
            table.delete().where(table.c.tenant == tenant, table.c.station_id == station_id)
        )


def _delete_session_rows(db: OrmSession, session_id: str) -> None:
    conn = db.connection()
    # the stations it gave evidence about are estimated again without it
    conn.execute(_MARK_HEARD_DIRTY, {"sid": session_id, "now": time.time()})
    for table in _SESSION_TABLES:
        conn.execute(table.delete().where(table.c.session_id == session_id))
    conn.execute(_SESSIONS.delete().where(_SESSIONS.c.session_id == session_id))


def delete_session(db: OrmSession, tenant: str, session_id: str) -> str:
    """Delete a session (404 unknown) with its log, batches, estimate, trajectory rows,
    checkpoint and station evidence (the stations it measured are marked for the survey job
    to estimate again), in this transaction. Returns its internal key."""
    session = get_session(db, tenant, session_id, lock=True)
    key = session.session_id
    db.expunge(session)
    _delete_session_rows(db, key)
    return key


def delete_vehicle(db: OrmSession, tenant: str, vehicle_id: str) -> list[str]:
    """Delete a vehicle (404 unknown) and all its sessions. Returns their internal keys."""
    vehicle = get_vehicle(db, tenant, vehicle_id)
    keys = [s.session_id for s in list_sessions(db, tenant, vehicle_id)]
    db.expunge_all()
    for key in keys:
        _delete_session_rows(db, key)
    db.connection().execute(
        _VEHICLES.delete().where(
            _VEHICLES.c.tenant == vehicle.tenant, _VEHICLES.c.vehicle_id == vehicle_id
        )
    )
    return keys


_EXPIRED = (
    select(_SESSIONS.c.session_id)
    .where(
        func.coalesce(_SESSIONS.c.last_batch_at, _SESSIONS.c.created_at) < bindparam("before"),
        or_(_SESSIONS.c.lease_until.is_(None), _SESSIONS.c.lease_until < bindparam("now")),
    )
    .limit(bindparam("limit"))
)


def expired_sessions(db: OrmSession, before: float, now: float, limit: int) -> list[str]:
    """Up to ``limit`` sessions (any tenant) whose last batch (or, without one, creation) is
    older than ``before`` and that no worker holds."""
    params = {"before": before, "now": now, "limit": limit}
    return [sid for (sid,) in db.connection().execute(_EXPIRED, params)]


def purge_chunk(db: OrmSession, session_id: str, rows: int) -> int:
    """Delete at most about ``rows`` of a session's log or trajectory rows (the oldest by time,
    one table at a time; rows sharing the cut's time go too), then, once none is left, its
    batches, estimate, checkpoint, station evidence and the session itself. Returns the rows
    deleted (0: the session is gone). Each call is one short transaction of the caller's."""
    conn = db.connection()
    for table in _LOG_TABLES:
        cut = conn.execute(
            select(table.c.t)
            .where(table.c.session_id == session_id)
            .order_by(table.c.t)
            .offset(rows - 1)
            .limit(1)
        ).scalar()
        where = table.c.session_id == session_id
        if cut is not None:
            where = where & (table.c.t <= cut)
        done = conn.execute(table.delete().where(where)).rowcount
        if done:
            return int(done)
    gone = conn.execute(_BATCHES.delete().where(_BATCHES.c.session_id == session_id)).rowcount
    _delete_session_rows(db, session_id)
    return int(gone or 0)


_RECEIVED = select(_BATCHES.c.received_at).where(
    _BATCHES.c.session_id == bindparam("sid"),
    _BATCHES.c.seq > bindparam("after"),
    _BATCHES.c.seq <= bindparam("upto"),
)


def batches_received(db: OrmSession, session_id: str, after: int, upto: int) -> list[float]:
    """When the batches ``after < seq <= upto`` of a session were stored (the estimate lag)."""
    params = {"sid": session_id, "after": after, "upto": upto}
    return [float(t) for (t,) in db.connection().execute(_RECEIVED, params)]


# ---------------------------------------------------------------- the fleet's station survey

_MARK_STATION_DIRTY = (
    update(_STATION_ESTIMATES)
    .where(
        _STATION_ESTIMATES.c.tenant == bindparam("b_tenant"),
        _STATION_ESTIMATES.c.station_id == bindparam("sid"),
    )
    .values(dirty_since=bindparam("now"))
)
_MARK_HEARD_DIRTY = (
    update(_STATION_ESTIMATES)
    .where(
        tuple_(_STATION_ESTIMATES.c.tenant, _STATION_ESTIMATES.c.station_id).in_(
            select(_EVIDENCE.c.tenant, _EVIDENCE.c.station_id).where(
                _EVIDENCE.c.session_id == bindparam("sid")
            )
        )
    )
    .values(dirty_since=bindparam("now"))
)
_QUIET_SINCE = func.coalesce(_SESSIONS.c.last_batch_at, _SESSIONS.c.created_at)
_UNSURVEYED = (
    select(
        _SESSIONS.c.session_id,
        _SESSIONS.c.log_seq,
        _ESTIMATES.c.log_seq,
        _ESTIMATES.c.status,
    )
    .select_from(_SESSIONS.outerjoin(_ESTIMATES, _ESTIMATES.c.session_id == _SESSIONS.c.session_id))
    .where(_SESSIONS.c.surveyed_seq < _SESSIONS.c.log_seq, _QUIET_SINCE < bindparam("before"))
    .order_by(_QUIET_SINCE, _SESSIONS.c.session_id)
    .limit(bindparam("limit"))
)


@dataclass(frozen=True)
class SurveyCandidate:
    """A session with log entries its station evidence does not reflect: its internal key,
    newest log entry, and its stored estimate's log entry and status (None: none yet)."""

    session_id: str
    log_seq: int
    estimate_seq: int | None
    status: str | None


def unsurveyed_sessions(db: OrmSession, before: float, limit: int) -> list[SurveyCandidate]:
    """Up to ``limit`` sessions (any tenant) with log entries after ``surveyed_seq`` whose last
    batch (or, without one, creation) is older than ``before``, longest quiet first."""
    params = {"before": before, "limit": limit}
    return [SurveyCandidate(*row) for row in db.connection().execute(_UNSURVEYED, params)]


def evidence_stations(db: OrmSession, session_id: str) -> set[str]:
    """The stations a session has given evidence about."""
    q = select(_EVIDENCE.c.station_id).where(_EVIDENCE.c.session_id == session_id)
    return {sid for (sid,) in db.connection().execute(q)}


def store_evidence(
    db: OrmSession,
    session_id: str,
    log_seq: int,
    evidence: dict[str, str] | None,
) -> bool:
    """Record that a session's evidence reflects its log up to ``log_seq`` and, unless
    ``evidence`` is None (keep what is stored), replace its evidence rows by ``evidence``
    (station id -> :func:`app.station_map.evidence_json`; stations deleted meanwhile are left
    out). The fleet's estimates of the stations whose evidence changed are marked out of date
    (created, not yet computed, for a station heard for the first time). Returns False, storing
    nothing, when the session is gone or its evidence already reflects ``log_seq``."""
    conn = db.connection()
    head = conn.execute(
        select(_SESSIONS.c.tenant, _SESSIONS.c.surveyed_seq)
        .where(_SESSIONS.c.session_id == session_id)
        .with_for_update()
    ).first()
    if head is None or head.surveyed_seq >= log_seq:
        return False
    tenant, now = head.tenant, time.time()
    if evidence is not None:
        old = evidence_stations(db, session_id)
        existing = set(
            db.scalars(
                select(m.Station.station_id).where(
                    m.Station.tenant == tenant, m.Station.station_id.in_(list(evidence))
                )
            )
        )
        rows = [
            {
                "session_id": session_id,
                "station_id": sid,
                "tenant": tenant,
                "evidence_json": text,
                "created_at": now,
            }
            for sid, text in sorted(evidence.items())
            if sid in existing
        ]
        conn.execute(_EVIDENCE.delete().where(_EVIDENCE.c.session_id == session_id))
        if rows:
            conn.execute(insert(_EVIDENCE), rows)
        changed = sorted(old | {r["station_id"] for r in rows})
        if changed:
            queue = _upsert(db, _STATION_ESTIMATES, ("tenant", "station_id"), ("dirty_since",))
            conn.execute(
                queue,
                [
                    {"tenant": tenant, "station_id": sid, "version": 0, "dirty_since": now}
                    for sid in changed
                ],
            )
    conn.execute(
        update(_SESSIONS).where(_SESSIONS.c.session_id == session_id).values(surveyed_seq=log_seq)
    )
    return True


_DIRTY_STATIONS = (
    select(
        _STATION_ESTIMATES.c.tenant,
        _STATION_ESTIMATES.c.station_id,
        _STATION_ESTIMATES.c.dirty_since,
    )
    .where(_STATION_ESTIMATES.c.dirty_since.is_not(None))
    .order_by(_STATION_ESTIMATES.c.dirty_since)
    .limit(bindparam("limit"))
)


def dirty_stations(db: OrmSession, limit: int) -> list[tuple[str, str, float]]:
    """Up to ``limit`` ``(tenant, station id, dirty_since)`` of stations (any tenant) whose
    evidence or survey changed since the fleet's estimate, longest waiting first."""
    rows = db.connection().execute(_DIRTY_STATIONS, {"limit": limit})
    return [(str(t), str(sid), float(since)) for t, sid, since in rows]


def station_evidence(db: OrmSession, tenant: str, station_id: str, limit: int) -> list[str]:
    """The evidence JSON of the ``limit`` sessions that measured a station most recently."""
    q = (
        select(_EVIDENCE.c.evidence_json)
        .where(_EVIDENCE.c.tenant == tenant, _EVIDENCE.c.station_id == station_id)
        .order_by(_EVIDENCE.c.created_at.desc(), _EVIDENCE.c.session_id)
        .limit(limit)
    )
    return [text for (text,) in db.connection().execute(q)]


def store_station_estimate(
    db: OrmSession, tenant: str, station_id: str, estimate_json: str, dirty_since: float
) -> int | None:
    """Store the fleet's new estimate of a station (its ``version`` one higher), computed from
    what was stored when it was marked at ``dirty_since``: the mark is cleared unless it was
    set again meanwhile (then the station is estimated once more). Returns the new version,
    or None when the station is gone."""
    e = _STATION_ESTIMATES.c
    key = (e.tenant == tenant) & (e.station_id == station_id)
    conn = db.connection()
    version = conn.execute(select(e.version).where(key).with_for_update()).scalar()
    if version is None:
        return None
    still = case((e.dirty_since == dirty_since, None), else_=e.dirty_since)
    conn.execute(
        update(_STATION_ESTIMATES)
        .where(key)
        .values(
            version=int(version) + 1,
            estimate_json=estimate_json,
            computed_at=time.time(),
            dirty_since=still,
        )
    )
    return int(version) + 1
