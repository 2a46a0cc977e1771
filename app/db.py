"""Engines, transactions and schema migrations for SQLite (WAL) and PostgreSQL.

SQLite: the file is opened in WAL mode with ``synchronous=FULL`` (default) so that a committed
(and so acknowledged) batch survives a crash or a power loss (``NORMAL``: a process crash).
Write transactions start with ``BEGIN IMMEDIATE`` so that concurrent writers queue on the lock
instead of failing on a lock upgrade.
PostgreSQL: write transactions lock the session row (``SELECT ... FOR UPDATE``).
"""

from __future__ import annotations

import fcntl
import os
import queue
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from contextlib import AbstractContextManager, contextmanager, nullcontext
from pathlib import Path
from typing import Any, TypeVar

from alembic import command
from alembic.config import Config
from sqlalchemy import Engine, create_engine, event, make_url
from sqlalchemy.orm import Session as OrmSession
from sqlalchemy.orm import sessionmaker

MIGRATIONS_DIR = Path(__file__).parent / "migrations"
T = TypeVar("T")


_MIGRATION_LOCK_ID = 0x51A6_1E11  # PostgreSQL advisory lock key of schema migrations


class Database:
    """A database: a read sessionmaker and a write sessionmaker over one connection pool."""

    def __init__(self, url: str, sqlite_synchronous: str = "FULL") -> None:
        self.url = url
        self.is_sqlite = url.startswith("sqlite")
        if self.is_sqlite:
            self.engine = _sqlite_engine(url, sqlite_synchronous, pool_size=20)
            # derived state (estimates, worker leases) is rebuilt from the log, so its commits
            # need not wait for an fsync: a separate small pool with synchronous=NORMAL
            self.derived_engine = _sqlite_engine(url, "NORMAL", pool_size=4)
        else:
            self.engine = create_engine(url, pool_size=10, max_overflow=20, pool_pre_ping=True)
            self.derived_engine = self.engine
        # SQLite has one writer at a time; queueing writers on a lock (threads of this process,
        # then other processes through a lock file) avoids SQLite's busy-wait back-off, which
        # sleeps up to 100 ms at a time
        self._write_lock: AbstractContextManager[Any] = (
            _SqliteWriteLock(url) if self.is_sqlite else nullcontext()
        )
        writer = self.engine.execution_options(singlelink_write=True)
        derived = self.derived_engine.execution_options(singlelink_write=True)
        self._read = sessionmaker(self.engine, expire_on_commit=False)
        self._write = sessionmaker(writer, expire_on_commit=False)
        self._write_derived = sessionmaker(derived, expire_on_commit=False)
        self._committer = _GroupCommitter(self) if self.is_sqlite else None

    @contextmanager
    def read(self) -> Iterator[OrmSession]:
        """A read-only transaction (a consistent snapshot on SQLite WAL)."""
        with self._read() as session:
            yield session

    @contextmanager
    def write(self, durable: bool = True) -> Iterator[OrmSession]:
        """A write transaction, committed on normal exit and rolled back on an exception.

        ``durable=False`` (derived state only: estimates, leases): on SQLite the commit does
        not wait for an fsync; a power loss may lose it, never a measurement.
        """
        maker = self._write if durable else self._write_derived
        with self._write_lock, maker() as session, session.begin():
            yield session

    def write_grouped(self, job: Callable[[OrmSession], T]) -> T:
        """Run ``job`` in a durable write transaction and return its result once committed.

        On SQLite, jobs arriving together share one transaction (each in its own savepoint, so
        one job's error rolls back only that job) and so one fsync: group commit. Elsewhere it
        is ``with write() as s: job(s)``.
        """
        if self._committer is None:
            with self.write() as session:
                return job(session)
        return self._committer.submit(job)

    def migrate(self) -> None:
        """Bring the schema to the newest migration (Alembic ``upgrade head``).

        Safe when several processes start at once on one database (HTTP workers and estimation
        workers all migrate at start-up): on SQLite under the cross-process write lock in an
        immediate transaction, on PostgreSQL under a transaction-scoped advisory lock, so that
        one process migrates and the others then find the schema at head.
        """
        writer = self.engine.execution_options(singlelink_write=True)
        with self._write_lock, writer.begin() as connection:
            if not self.is_sqlite:
                connection.exec_driver_sql(f"SELECT pg_advisory_xact_lock({_MIGRATION_LOCK_ID})")
            config = alembic_config(self.url)
            config.attributes["connection"] = connection
            command.upgrade(config, "head")

    def dispose(self) -> None:
        if self._committer is not None:
            self._committer.stop()
        self.engine.dispose()
        self.derived_engine.dispose()


def _sqlite_engine(url: str, synchronous: str, pool_size: int) -> Engine:
    engine = create_engine(
        url,
        connect_args={"timeout": 30.0, "check_same_thread": False},
        pool_size=pool_size,
        max_overflow=2 * pool_size,
    )
    _configure_sqlite(engine, synchronous)
    return engine


class _GroupCommitter:
    """One thread that runs queued write jobs, as many as are waiting, per transaction."""

    def __init__(self, db: Database, max_group: int = 64) -> None:
        self._db = db
        self._max_group = max_group
        self._queue: queue.SimpleQueue[tuple[Callable[[OrmSession], Any], Future[Any]] | None] = (
            queue.SimpleQueue()
        )
        self._thread: threading.Thread | None = None
        self._start_lock = threading.Lock()

    def submit(self, job: Callable[[OrmSession], T]) -> T:
        with self._start_lock:
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name="singlelink-group-commit", daemon=True
                )
                self._thread.start()
        future: Future[T] = Future()
        self._queue.put((job, future))
        return future.result()

    def stop(self) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(30.0)
            self._thread = None

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            group = [item]
            while len(group) < self._max_group:
                try:
                    more = self._queue.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    self._queue.put(None)  # stop after this group
                    break
                group.append(more)
            outcomes: list[tuple[Future[Any], Any, BaseException | None]] = []
            try:
                with self._db.write() as session:
                    for job, future in group:
                        try:
                            with session.begin_nested():
                                outcomes.append((future, job(session), None))
                        except Exception as exc:  # this job only; the others go on
                            outcomes.append((future, None, exc))
            except Exception as exc:  # the commit failed: nothing in the group is stored
                for _, future in group:
                    future.set_exception(exc)
                continue
            for future, result, error in outcomes:
                if error is not None:
                    future.set_exception(error)
                else:
                    future.set_result(result)


class _SqliteWriteLock:
    """A thread lock plus an ``flock`` on ``<database>.writelock`` shared by processes.

    ``flock`` alone is not fair: a process that releases and at once re-acquires (the upload
    group committer) starves a waiting one (the estimation worker). A second lock file, taken
    before the main one and dropped once it is held, makes the next taker queue behind a
    waiter: processes alternate.
    """

    def __init__(self, url: str) -> None:
        self._thread_lock = threading.Lock()
        path = make_url(url).database
        self._path = f"{path}.writelock" if path and path != ":memory:" else None
        self._fd: int | None = None
        self._queue_fd: int | None = None

    def __enter__(self) -> None:
        self._thread_lock.acquire()
        if self._path is None:
            return
        try:
            if self._fd is None or self._queue_fd is None:
                self._fd = os.open(self._path, os.O_RDWR | os.O_CREAT, 0o644)
                self._queue_fd = os.open(self._path + ".queue", os.O_RDWR | os.O_CREAT, 0o644)
            fcntl.flock(self._queue_fd, fcntl.LOCK_EX)
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX)
            finally:
                fcntl.flock(self._queue_fd, fcntl.LOCK_UN)
        except BaseException:
            self._thread_lock.release()
            raise

    def __exit__(self, *_exc: object) -> None:
        try:
            if self._fd is not None:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            self._thread_lock.release()


def alembic_config(url: str) -> Config:
    """An Alembic config for this package's migrations, without an ini file."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def _configure_sqlite(engine: Engine, synchronous: str) -> None:
    if synchronous not in ("FULL", "NORMAL"):
        raise ValueError(f"sqlite synchronous must be FULL or NORMAL, not {synchronous!r}")

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection, _record) -> None:
        dbapi_connection.isolation_level = None  # we issue BEGIN ourselves, below
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA synchronous={synchronous}")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute("PRAGMA busy_timeout=30000")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection) -> None:
        if connection.get_execution_options().get("singlelink_write"):
            connection.exec_driver_sql("BEGIN IMMEDIATE")
        else:
            connection.exec_driver_sql("BEGIN")
