"""Pose events for the event streams: ONE poller per API process reads the estimates stored
since the last it saw (by any worker thread or process sharing the database) and fans them out
to the connected clients through bounded per-client queues.

The poll is one indexed range query on the estimates' event numbers (migration 0005), so its
cost is the number of new estimates: it does not grow with the number of clients or the length
of the drives. Each event's pose JSON is made once and shared by every client it goes to. A
client whose queue is full is dropped (its stream ends; it resumes with ``Last-Event-ID``),
never buffered without bound. Everything here runs on the server's event loop except the
database reads, which go to a thread.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import anyio.to_thread

from singlelink.app import storage
from singlelink.app.db import Database

log = logging.getLogger("singlelink.events")
POLL_ROWS = 1000  # estimates read per query; a poll reads until it has them all


@dataclass(frozen=True)
class PoseEvent:
    """One stored estimate, ready to send: its event number and the pose JSON."""

    event_id: int
    tenant: str
    vehicle_id: str
    data: str


PoseJson = Callable[[storage.PoseEventRow, float], str]


@dataclass(eq=False)
class Subscriber:
    """One connected client: its tenant, optionally one vehicle, and its queue (``None`` in
    the queue ends the stream)."""

    tenant: str
    vehicle_id: str | None
    queue: asyncio.Queue[PoseEvent | None]
    dropped: bool = field(default=False)


def to_events(rows: list[storage.PoseEventRow], pose_json: PoseJson, now: float) -> list[PoseEvent]:
    return [PoseEvent(r.event_seq, r.tenant, r.vehicle_id, pose_json(r, now)) for r in rows]


class PoseBroadcaster:
    """The process's poller and its subscribers."""

    def __init__(self, db: Database, pose_json: PoseJson, poll_s: float, queue_size: int) -> None:
        self.db = db
        self.pose_json = pose_json
        self.poll_s = poll_s
        self.queue_size = queue_size
        self._subs: dict[tuple[str, str | None], set[Subscriber]] = {}
        self._count = 0
        self._last: int | None = None  # the newest event seen; None while nobody listens
        self._task: asyncio.Task[None] | None = None
        self.polls = 0  # database polls made (tests, metrics)

    # ------------------------------------------------------------ subscribers

    def subscribe(self, tenant: str, vehicle_id: str | None, start: int) -> Subscriber:
        """Register a client that has (or will get by catch-up) every event up to ``start``."""
        sub = Subscriber(tenant, vehicle_id, asyncio.Queue(self.queue_size))
        self._subs.setdefault((tenant, vehicle_id), set()).add(sub)
        self._count += 1
        if self._last is None:
            self._last = start
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        group = self._subs.get((sub.tenant, sub.vehicle_id))
        if group is not None and sub in group:
            group.discard(sub)
            self._count -= 1
            if not group:
                del self._subs[(sub.tenant, sub.vehicle_id)]

    @property
    def clients(self) -> int:
        return self._count

    def publish(self, events: list[PoseEvent]) -> None:
        """Hand each event to the clients of its tenant (all of it, or its vehicle)."""
        for event in events:
            for key in ((event.tenant, None), (event.tenant, event.vehicle_id)):
                for sub in list(self._subs.get(key, ())):
                    try:
                        sub.queue.put_nowait(event)
                    except asyncio.QueueFull:
                        self._drop(sub)

    def _drop(self, sub: Subscriber) -> None:
        log.warning("event stream client of tenant %s too slow; disconnected", sub.tenant)
        self.unsubscribe(sub)
        sub.dropped = True
        while not sub.queue.empty():
            sub.queue.get_nowait()
        sub.queue.put_nowait(None)

    # ------------------------------------------------------------ the poller

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="pose-events")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        for group in list(self._subs.values()):
            for sub in list(group):
                self.unsubscribe(sub)
                sub.queue.put_nowait(None)

    async def _run(self) -> None:
        while True:
            try:
                await self.poll_once()
            except asyncio.CancelledError:
                raise
            except Exception:  # the database may be briefly unavailable: poll again later
                log.exception("pose event poll failed")
            await asyncio.sleep(self.poll_s)

    async def poll_once(self) -> int:
        """Read and publish the estimates stored since the last poll. Returns how many."""
        if self._count == 0:
            self._last = None  # nobody listens: the next subscriber sets where to start
            return 0
        after = self._last
        assert after is not None
        rows = await anyio.to_thread.run_sync(self._read, after)
        self.polls += 1
        if self._last is None or not rows:
            return 0
        self._last = max(self._last, rows[-1].event_seq)
        self.publish(to_events(rows, self.pose_json, time.time()))
        return len(rows)

    def _read(self, after: int) -> list[storage.PoseEventRow]:
        rows: list[storage.PoseEventRow] = []
        with self.db.read() as s:
            while True:
                page = storage.pose_events(s, after, POLL_ROWS)
                rows += page
                if len(page) < POLL_ROWS:
                    return rows
                after = page[-1].event_seq

    # ------------------------------------------------------------ a client's own reads

    def read_head(self) -> int:
        with self.db.read() as s:
            return storage.last_event(s)

    def read_since(
        self, tenant: str, vehicle_id: str | None, after: int, limit: int
    ) -> list[PoseEvent]:
        with self.db.read() as s:
            rows = storage.pose_events(s, after, limit, tenant, vehicle_id)
        return to_events(rows, self.pose_json, time.time())
