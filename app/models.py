"""The storage schema (SQLAlchemy 2). Measurements are an append-only log; estimates are derived.

Every measurement row carries ``seq``, the per-session log sequence number of the batch that
brought it, so the estimate "as of log entry S" is a function of the rows with ``seq <= S``.
Times are seconds on the client's clock; positions are metres (stations in W, keyframes in N).
"""

from __future__ import annotations

from sqlalchemy import (
    BigInteger,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column


class Base(DeclarativeBase):
    pass


class Station(Base):
    """A station as the operator states it: world coordinates (x, y metres in W; both null:
    unsurveyed), and for a rough survey their 2x2 covariance (JSON, m^2; null: exact)."""

    __tablename__ = "stations"
    tenant: Mapped[str] = mapped_column(String(64), primary_key=True)
    station_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    x: Mapped[float | None] = mapped_column(Float, nullable=True)
    y: Mapped[float | None] = mapped_column(Float, nullable=True)
    covariance_json: Mapped[str | None] = mapped_column(Text, nullable=True)
    coverage_radius: Mapped[float | None] = mapped_column(Float, nullable=True)
    range_sigma: Mapped[float | None] = mapped_column(Float, nullable=True)
    updated_at: Mapped[float] = mapped_column(Float)


class Vehicle(Base):
    __tablename__ = "vehicles"
    tenant: Mapped[str] = mapped_column(String(64), primary_key=True)
    vehicle_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    created_at: Mapped[float] = mapped_column(Float)
    # the noise levels its next sessions start from (storage.carry_noise_levels)
    noise_json: Mapped[str | None] = mapped_column(Text, nullable=True)


class Session(Base):
    __tablename__ = "sessions"
    # internal key: "<tenant>/<client id>" (sessions from before migration 0004: the client id)
    session_id: Mapped[str] = mapped_column(String(200), primary_key=True)
    client_id: Mapped[str] = mapped_column(String(128), server_default="")  # the API's id
    tenant: Mapped[str] = mapped_column(String(64))
    vehicle_id: Mapped[str] = mapped_column(String(128))
    created_at: Mapped[float] = mapped_column(Float)
    t_start: Mapped[float | None] = mapped_column(Float, nullable=True)
    t_end: Mapped[float | None] = mapped_column(Float, nullable=True)
    rig_json: Mapped[str | None] = mapped_column(Text, nullable=True)
    options_json: Mapped[str] = mapped_column(Text, default="{}")
    log_seq: Mapped[int] = mapped_column(Integer, default=0)
    last_batch_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    estimated_seq: Mapped[int] = mapped_column(Integer, default=0)
    dirty_since: Mapped[float | None] = mapped_column(Float, nullable=True)
    lease_owner: Mapped[str | None] = mapped_column(String(128), nullable=True)
    lease_until: Mapped[float | None] = mapped_column(Float, nullable=True)
    # the log entry up to which the fleet station survey took the session's evidence
    surveyed_seq: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    # the vehicle's carried noise levels when the session was created (its estimate's start)
    noise_json: Mapped[str | None] = mapped_column(Text, nullable=True)
    __table_args__ = (
        Index("ix_sessions_vehicle", "tenant", "vehicle_id", "created_at"),
        Index("ix_sessions_dirty", "estimated_seq", "log_seq"),
        Index("ux_sessions_tenant_client", "tenant", "client_id", unique=True),
        # the survey job's candidates (storage.unsurveyed_sessions): only the sessions with
        # log entries their evidence does not reflect, by how long they have been quiet
        Index(
            "ix_sessions_unsurveyed",
            text("coalesce(last_batch_at, created_at)"),
            postgresql_where=text("surveyed_seq < log_seq"),
            sqlite_where=text("surveyed_seq < log_seq"),
        ),
    )


class Batch(Base):
    __tablename__ = "batches"
    session_id: Mapped[str] = mapped_column(
        ForeignKey("sessions.session_id", ondelete="CASCADE"), primary_key=True
    )
    batch_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    body_sha256: Mapped[str] = mapped_column(String(64))
    seq: Mapped[int] = mapped_column(Integer)
    received_at: Mapped[float] = mapped_column(Float)
    n_items: Mapped[int] = mapped_column(Integer)
    n_new: Mapped[int] = mapped_column(Integer)
    n_duplicates: Mapped[int] = mapped_column(Integer)
    __table_args__ = (UniqueConstraint("session_id", "seq", name="uq_batches_session_seq"),)


class Keyframe(Base):
    """A VO pose in the session's N frame: (x, y) metres, phi radians, covariance 3x3 or none."""

    __tablename__ = "keyframes"
    session_id: Mapped[str] = mapped_column(
        ForeignKey("sessions.session_id", ondelete="CASCADE"), primary_key=True
    )
    t: Mapped[float] = mapped_column(Float, primary_key=True)
    x: Mapped[float] = mapped_column(Float)
    y: Mapped[float] = mapped_column(Float)
    phi: Mapped[float] = mapped_column(Float)
    covariance_json: Mapped[str | None] = mapped_column(Text, nullable=True)
    seq: Mapped[int] = mapped_column(Integer)
    __table_args__ = (Index("ix_keyframes_session_seq", "session_id", "seq"),)


class Frame(Base):
    """A raw stereo frame for the built-in front end: feature rows (JSON) or an image pair."""

    __tablename__ = "frames"
    session_id: Mapped[str] = mapped_column(
        ForeignKey("sessions.session_id", ondelete="CASCADE"), primary_key=True
    )
    t: Mapped[float] = mapped_column(Float, primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    features_json: Mapped[str | None] = mapped_column(Text, nullable=True)
    left_image: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    right_image: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    seq: Mapped[int] = mapped_column(Integer)
    __table_args__ = (Index("ix_frames_session_seq", "session_id", "seq"),)


class Range(Base):
    """One range to a known station: metres, sigma metres or none (station/default sigma)."""

    __tablename__ = "ranges"
    session_id: Mapped[str] = mapped_column(
        ForeignKey("sessions.session_id", ondelete="CASCADE"), primary_key=True
    )
    t: Mapped[float] = mapped_column(Float, primary_key=True)
    station_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    range_m: Mapped[float] = mapped_column(Float)
    sigma: Mapped[float | None] = mapped_column(Float, nullable=True)
    seq: Mapped[int] = mapped_column(Integer)
    __table_args__ = (Index("ix_ranges_session_seq", "session_id", "seq"),)


class Estimate(Base):
    """The latest stored estimate of a session, as of log entry ``log_seq``."""

    __tablename__ = "estimates"
    session_id: Mapped[str] = mapped_column(
        ForeignKey("sessions.session_id", ondelete="CASCADE"), primary_key=True
    )
    log_seq: Mapped[int] = mapped_column(Integer)
    computed_at: Mapped[float] = mapped_column(Float)
    solve_ms: Mapped[float] = mapped_column(Float)
    status: Mapped[str] = mapped_column(String(16))
    summary_json: Mapped[str] = mapped_column(Text)
    # the event number of this estimate (EventCounter): increases with every stored estimate
    event_seq: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    __table_args__ = (Index("ix_estimates_event_seq", "event_seq"),)


class EventCounter(Base):
    """The last event number handed out (one row, ``estimates``); see migration 0005."""

    __tablename__ = "event_counter"
    name: Mapped[str] = mapped_column(String(32), primary_key=True)
    value: Mapped[int] = mapped_column(BigInteger)


class TrajectoryRow(Base):
    """One keyframe of a session's estimated trajectory (derived state): the world pose (x, y
    metres, phi radians in W; null until resolved), the pose in N, the world covariance (3x3
    JSON, or null), and the log entry of the estimate that last wrote it. Rows are written as
    they change (new keyframes, keyframes leaving the fixed-lag window), never all at once."""

    __tablename__ = "trajectory_rows"
    session_id: Mapped[str] = mapped_column(
        ForeignKey("sessions.session_id", ondelete="CASCADE"), primary_key=True
    )
    t: Mapped[float] = mapped_column(Float, primary_key=True)
    x: Mapped[float | None] = mapped_column(Float, nullable=True)
    y: Mapped[float | None] = mapped_column(Float, nullable=True)
    phi: Mapped[float | None] = mapped_column(Float, nullable=True)
    nav_x: Mapped[float] = mapped_column(Float)
    nav_y: Mapped[float] = mapped_column(Float)
    nav_phi: Mapped[float] = mapped_column(Float)
    covariance_json: Mapped[str | None] = mapped_column(Text, nullable=True)
    log_seq: Mapped[int] = mapped_column(Integer)
    __table_args__ = (Index("ix_trajectory_rows_session_seq", "session_id", "log_seq"),)


class Checkpoint(Base):
    """The estimator's latest checkpoint of a session (derived state, O(fixed-lag window)): the
    estimate as of log entry ``log_seq`` resumes from it plus the entries after it."""

    __tablename__ = "checkpoints"
    session_id: Mapped[str] = mapped_column(
        ForeignKey("sessions.session_id", ondelete="CASCADE"), primary_key=True
    )
    log_seq: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[float] = mapped_column(Float)
    state_json: Mapped[str] = mapped_column(Text)


class StationEvidence(Base):
    """What one resolved session measured of one station it heard (derived
    state, :mod:`app.station_map`): its world positions at the range times, their common
    covariance, the ranges and their sigmas, as JSON (``StationObservations``)."""

    __tablename__ = "station_evidence"
    session_id: Mapped[str] = mapped_column(
        ForeignKey("sessions.session_id", ondelete="CASCADE"), primary_key=True
    )
    station_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    tenant: Mapped[str] = mapped_column(String(64))
    evidence_json: Mapped[str] = mapped_column(Text)
    created_at: Mapped[float] = mapped_column(Float)
    __table_args__ = (Index("ix_station_evidence_station", "tenant", "station_id", "created_at"),)


class StationEstimate(Base):
    """The fleet's estimate of a station from its evidence and survey (derived state, JSON of
    ``StationEstimate``; null until first computed), numbered by ``version``. ``dirty_since``:
    set when its evidence or survey changed since (the survey job computes it again)."""

    __tablename__ = "station_estimates"
    tenant: Mapped[str] = mapped_column(String(64), primary_key=True)
    station_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    estimate_json: Mapped[str | None] = mapped_column(Text, nullable=True)
    computed_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    dirty_since: Mapped[float | None] = mapped_column(Float, nullable=True)
    __table_args__ = (Index("ix_station_estimates_dirty", "dirty_since"),)


class WorkerBeat(Base):
    """A running worker process (``owner``: its lease-owner prefix) and its shard, with the time
    of its last heartbeat. A shard whose worker has not beaten recently is taken over."""

    __tablename__ = "worker_beats"
    owner: Mapped[str] = mapped_column(String(128), primary_key=True)
    shard_index: Mapped[int | None] = mapped_column(Integer, nullable=True)
    shard_count: Mapped[int | None] = mapped_column(Integer, nullable=True)
    beat_at: Mapped[float] = mapped_column(Float)
