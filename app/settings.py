"""Service configuration from the environment (prefix ``SINGLELINK_``); README "Configuration"."""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

DEFAULT_DEV_KEY = "singlelink-dev-key"


class Settings(BaseSettings):
    """Every setting of the service; each is read from ``SINGLELINK_<NAME>`` (case-insensitive)."""

    model_config = SettingsConfigDict(env_prefix="SINGLELINK_", extra="ignore")

    database_url: str | None = Field(
        default=None,
        description="SQLAlchemy URL. Unset: the plain DATABASE_URL variable, else SQLite (WAL) "
        "at data_dir/singlelink.db. postgresql:// URLs use psycopg 3.",
    )
    data_dir: Path = Field(default=Path("data"), description="Directory of the SQLite file.")
    sqlite_synchronous: Literal["FULL", "NORMAL"] = Field(
        default="FULL",
        description="SQLite fsync policy in WAL mode. FULL: an acknowledged batch survives a "
        "power loss; NORMAL: it survives a process crash (faster; the OS may lose the tail).",
    )
    api_keys: dict[str, str] = Field(
        default={DEFAULT_DEV_KEY: "default"},
        description="API key -> tenant. Clients send 'Authorization: Bearer <key>' or "
        "'X-API-Key: <key>'. The default holds one documented development key.",
    )
    auth_required: bool = Field(
        default=True, description="false: requests without a key act as tenant 'default'."
    )
    max_body_bytes: int = Field(default=8_000_000, description="Largest request body (413).")
    max_batch_items: int = Field(
        default=10_000, description="Most keyframes, frames or ranges in one batch (413)."
    )
    max_fleet_items: int = Field(
        default=2_000, ge=1, description="Most batches in one fleet upload (413)."
    )
    max_features_per_frame: int = Field(
        default=5_000, description="Most feature rows in one stereo-feature frame (413)."
    )
    max_image_bytes: int = Field(default=4_000_000, description="Largest single image part (413).")
    max_image_pixels: int = Field(
        default=8_388_608,
        description="Most pixels (width x height, read from the header) of one image (413).",
    )
    http_threads: int = Field(
        default=100, description="Threads per HTTP process for request handlers."
    )
    worker_threads: int = Field(
        default=1, description="In-process estimation worker threads (0: none; run `worker`)."
    )
    worker_poll_s: float = Field(
        default=0.5, description="How often an idle worker looks for sessions with new data, s."
    )
    worker_steal_after_s: float = Field(
        default=10.0,
        description="A sharded worker also takes another shard's session waiting this long, s.",
    )
    lease_s: float = Field(
        default=5.0,
        gt=0,
        description="How long a worker's claim on a session lasts without renewal, s; a running "
        "worker renews its claims at every heartbeat, so a killed one's expire within this.",
    )
    worker_heartbeat_s: float = Field(
        default=1.0,
        gt=0,
        description="How often a running worker records that it is alive and renews its claims, s.",
    )
    worker_dead_after_s: float = Field(
        default=3.0,
        gt=0,
        description="A sharded worker takes over the shard of a worker silent this long, s.",
    )
    estimator_cache: int = Field(
        default=2000, description="Sessions whose estimator state a worker keeps in memory."
    )
    default_range_sigma: float = Field(
        default=1.0, description="Range sigma when neither range nor station gives one, metres."
    )

    retention_days: float | None = Field(
        default=None,
        gt=0,
        description="Delete sessions whose last batch (or, without one, creation) is older than "
        "this many days, with all their data; unset: keep everything. Applied by the workers.",
    )
    retention_every_s: float = Field(
        default=300.0, gt=0, description="How often a worker applies retention_days, s."
    )
    retention_chunk_rows: int = Field(
        default=5000,
        ge=1,
        description="Rows deleted per transaction when retention deletes a session.",
    )
    survey_quiet_s: float = Field(
        default=30.0,
        ge=0,
        description="A resolved session's ranges become the fleet's evidence about the "
        "stations it heard once no batch came for this long, s.",
    )
    survey_every_s: float = Field(
        default=30.0,
        gt=0,
        description="How often a worker takes quiet sessions' evidence and estimates the "
        "stations whose evidence or survey changed (the fleet's station map), s.",
    )
    survey_max_share: float = Field(
        default=0.1,
        gt=0,
        le=1,
        description="Most of a worker's time the station survey takes while it has a backlog "
        "(it rests between chunks so as to stay under it); the estimates take the rest.",
    )
    events_poll_s: float = Field(
        default=0.25,
        gt=0,
        le=60,
        description="How often each API process looks for new estimates for its event streams, s.",
    )
    events_keepalive_s: float = Field(
        default=15.0,
        gt=0,
        description="An event stream without events sends a ': keep-alive' comment this often, s.",
    )
    events_queue: int = Field(
        default=1000,
        ge=1,
        description="Events waiting for one event-stream client at most; a client that falls "
        "this far behind is disconnected (it resumes with Last-Event-ID).",
    )
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default=[],
        description="Origins allowed to call the API from a browser (CORS), comma-separated "
        "(e.g. 'https://ops.example.com,http://localhost:5173', or '*'); empty: no CORS headers.",
    )

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _comma_list(cls, value: Any) -> Any:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @model_validator(mode="after")
    def _heartbeat_within_lease(self) -> Settings:
        if not 2.0 * self.worker_heartbeat_s < min(self.lease_s, self.worker_dead_after_s):
            raise ValueError(
                "worker_heartbeat_s must be under half of lease_s and of worker_dead_after_s "
                f"(got {self.worker_heartbeat_s}, {self.lease_s}, {self.worker_dead_after_s})"
            )
        return self


@lru_cache
def get_settings() -> Settings:
    """The process-wide settings (read once from the environment)."""
    return Settings()


def resolve_database_url(settings: Settings, create_dir: bool = True) -> str:
    """The database URL in force: the setting, else ``DATABASE_URL``, else SQLite under data_dir
    (created unless ``create_dir`` is false, for commands that only read an existing database)."""
    url = settings.database_url or os.environ.get("DATABASE_URL")
    if url:
        if url.startswith("postgresql://") or url.startswith("postgres://"):
            url = "postgresql+psycopg://" + url.split("://", 1)[1]
        return url
    if create_dir:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{(settings.data_dir / 'singlelink.db').as_posix()}"
