"""Server-Sent Events of stored estimates, over a real server: a replayed drive's every
estimate arrives once, in order, as the pose the API serves; resuming with Last-Event-ID or
?since=, keep-alives, ?api_key= on the streams only; one database poll per process whatever
the number of clients, and a slow client is dropped."""

from __future__ import annotations

import asyncio
import json
import queue
import threading
import time

import httpx
import pytest
from sqlalchemy import event as sa_event

from singlelink.app import replay, storage
from singlelink.app.broadcast import PoseBroadcaster, PoseEvent
from singlelink.app.db import Database
from singlelink.app.routes.events import pose_json
from singlelink.app.server import BackgroundServer
from singlelink.app.settings import DEFAULT_DEV_KEY, Settings
from singlelink.factors import simulation

HEADERS = {"X-API-Key": DEFAULT_DEV_KEY}


class Reader:
    """Reads an event stream in a thread: events (dicts) into ``events``, comments counted."""

    def __init__(self, url: str, headers: dict[str, str] | None = None) -> None:
        self.url, self.headers = url, headers or {}
        self.events: queue.Queue[dict] = queue.Queue()
        self.comments: list[str] = []
        self.status: int | None = None
        self.content_type = ""
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        with httpx.stream("GET", self.url, headers=self.headers, timeout=30.0) as r:
            self.status, self.content_type = r.status_code, r.headers.get("content-type", "")
            fields: dict[str, str] = {}
            for line in r.iter_lines():
                if line.startswith(":"):
                    self.comments.append(line)
                elif line == "":
                    if "event" in fields:
                        self.events.put(fields)
                    fields = {}
                else:
                    name, _, value = line.partition(": ")
                    fields[name] = value
                if self.stop.is_set():
                    return

    def next(self, timeout: float = 10.0) -> dict:
        return self.events.get(timeout=timeout)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10.0)


@pytest.fixture
def server(tmp_path):
    settings = Settings(
        data_dir=tmp_path / "db", worker_threads=0, events_poll_s=0.05, events_keepalive_s=0.2
    )
    with BackgroundServer(settings) as s:
        yield s


def _without_age(pose: dict) -> dict:
    return {k: v for k, v in pose.items() if k != "age_s"}


def test_a_replayed_drive_streams_every_estimate_in_order(server) -> None:
    drive = simulation.two_station_drive(1)
    api = httpx.Client(base_url=server.url, headers=HEADERS)
    replay.put_stations(api, drive.stations_w)
    api.post("/v1/vehicles/car-1/sessions", json={"session_id": "d1"}).raise_for_status()
    api.post("/v1/vehicles/car-2/sessions", json={"session_id": "other"}).raise_for_status()
    fleet = Reader(f"{server.url}/v1/events/poses", HEADERS)
    # the browser form: the key in the query string, no header
    one = Reader(f"{server.url}/v1/vehicles/car-1/events?api_key={DEFAULT_DEV_KEY}")
    got: list[dict] = []
    try:
        deadline = time.monotonic() + 20.0
        while not (fleet.comments and one.comments) and time.monotonic() < deadline:
            time.sleep(0.05)  # both connected: their first keep-alive came
        assert fleet.status == one.status == 200
        assert fleet.content_type.startswith("text/event-stream")
        for b in replay.batches(drive.times, drive.vo_n, drive.range_rows):
            ack = api.post(f"/v1/sessions/d1/{b.path}", json=b.body).json()
            assert server.app.state.worker.drain() == 1
            ev = fleet.next()
            assert (ev["event"], json.loads(ev["data"])["log_seq"]) == ("pose", ack["log_seq"])
            assert one.next() == ev
            got.append(ev)
        served = api.get("/v1/vehicles/car-1/pose").json()
        assert _without_age(json.loads(got[-1]["data"])) == _without_age(served)
        assert served["status"] == "resolved"
        # another vehicle's estimate: on the fleet stream only
        api.post(
            "/v1/sessions/other/keyframes",
            json={"batch_id": "k", "keyframes": [{"t": 0, "x": 0, "y": 0, "phi": 0}]},
        )
        server.app.state.worker.drain()
        other = fleet.next()
        assert json.loads(other["data"])["vehicle_id"] == "car-2"
        time.sleep(0.5)
        assert one.events.empty() and one.comments and set(fleet.comments) == {": keep-alive"}
    finally:
        fleet.close()
        one.close()
    ids = [int(e["id"]) for e in got]
    seqs = [json.loads(e["data"])["log_seq"] for e in got]
    assert ids == sorted(set(ids)) and seqs == list(range(1, len(seqs) + 1))
    assert int(other["id"]) > ids[-1]

    # resuming: the newest estimate of each session estimated after that event, then live
    def resumed(url: str, headers: dict[str, str]) -> list[dict]:
        reader = Reader(url, headers)
        reader.thread.join(10.0)  # timeout_s=0: the catch-up only, then the end
        return [reader.next() for _ in range(reader.events.qsize())]

    back = resumed(
        f"{server.url}/v1/events/poses?timeout_s=0", {**HEADERS, "Last-Event-ID": str(ids[5])}
    )
    assert [e["id"] for e in back] == [got[-1]["id"], other["id"]]
    back = resumed(f"{server.url}/v1/vehicles/car-1/events?since=0&timeout_s=0", HEADERS)
    assert [e["id"] for e in back] == [got[-1]["id"]]
    header_wins = {**HEADERS, "Last-Event-ID": other["id"]}
    assert resumed(f"{server.url}/v1/events/poses?since=0&timeout_s=0", header_wins) == []


def test_stream_auth_and_errors(server) -> None:
    url = server.url
    assert httpx.get(f"{url}/v1/events/poses?timeout_s=0").status_code == 401
    assert httpx.get(f"{url}/v1/events/poses?api_key=nope&timeout_s=0").status_code == 401
    # ?api_key= is for the two streams only
    assert httpx.get(f"{url}/v1/poses?api_key={DEFAULT_DEV_KEY}").status_code == 401
    assert httpx.get(f"{url}/v1/vehicles/car/events", headers=HEADERS).status_code == 404
    bad = httpx.get(
        f"{url}/v1/events/poses", headers={**HEADERS, "Last-Event-ID": "x"}, timeout=5.0
    )
    assert bad.status_code == 422 and bad.json()["errors"][0]["loc"] == ["header", "last-event-id"]
    ok = httpx.get(f"{url}/v1/events/poses?timeout_s=0&api_key={DEFAULT_DEV_KEY}")
    assert ok.status_code == 200 and ok.text == "retry: 2000\n\n"


def _store(db: Database, sid: str, seq: int) -> None:
    with db.write() as s:
        assert storage.store_estimate(s, sid, seq, "no_fix", "{}", 1.0)
        storage.stamp_events(s, [sid])


def test_one_poll_for_all_clients_and_slow_clients_are_dropped(tmp_path) -> None:
    db = Database(f"sqlite:///{tmp_path / 'e.db'}")
    db.migrate()
    with db.write() as s:
        for v in ("a", "b"):
            storage.create_session(s, "t", v, f"s-{v}", None, None, None, {})
    sid = {v: storage.session_key("t", f"s-{v}") for v in ("a", "b")}
    selects: list[str] = []

    def count(conn, cursor, statement, *args) -> None:
        if statement.lstrip().upper().startswith("SELECT"):
            selects.append(statement)

    async def scenario() -> None:
        events = PoseBroadcaster(db, pose_json, poll_s=60.0, queue_size=3)
        fleet = [events.subscribe("t", None, 0) for _ in range(40)]
        cars = [events.subscribe("t", "a", 0) for _ in range(40)]
        others = [events.subscribe("u", None, 0) for _ in range(5)]
        sa_event.listen(db.engine, "before_cursor_execute", count)
        for seq in (1, 2):
            _store(db, sid["a"], seq)
            _store(db, sid["b"], seq)
            selects.clear()
            assert await events.poll_once() == 2
            assert len(selects) == 1  # one query per poll, for 85 clients
        sa_event.remove(db.engine, "before_cursor_execute", count)
        # the fleet clients never read: their 4th event did not fit (a queue of 3), so they
        # were dropped: the queue holds only the end of their stream
        for sub in fleet:
            assert sub.dropped and sub.queue.qsize() == 1 and sub.queue.get_nowait() is None
        for sub in cars:
            got = [sub.queue.get_nowait() for _ in range(sub.queue.qsize())]
            assert [(e.event_id, json.loads(e.data)["log_seq"]) for e in got] == [(1, 1), (3, 2)]
        assert all(sub.queue.empty() for sub in others)
        # the fleet clients never read: at their 4th event (queue of 3) they were dropped
        assert events.clients == 45
        events.publish([PoseEvent(9, "t", "a", "{}")] * 2)
        assert events.clients == 45 and all(s.queue.qsize() == 2 for s in cars)
        events.publish([PoseEvent(10, "t", "a", "{}")] * 2)
        assert events.clients == 5 and all(s.queue.get_nowait() is None for s in cars)
        await events.stop()
        assert events.clients == 0 and all(s.queue.get_nowait() is None for s in others)

    asyncio.run(scenario())
    db.dispose()


def test_an_older_session_estimated_later_is_not_the_vehicle_pose(tmp_path) -> None:
    """A vehicle's pose is its newest session's: an estimate of an older session stored after
    the newer one began is not streamed (it would move the vehicle back), the newer one's is."""
    db = Database(f"sqlite:///{tmp_path / 'e.db'}")
    db.migrate()
    with db.write() as s:
        storage.create_session(s, "t", "a", "old", None, None, None, {})
    old, new = storage.session_key("t", "old"), storage.session_key("t", "new")
    _store(db, old, 1)
    with db.write() as s:
        storage.create_session(s, "t", "a", "new", None, None, None, {})
    _store(db, old, 2)  # the older session's log, estimated late
    _store(db, new, 1)

    async def scenario() -> list[tuple[int, str]]:
        events = PoseBroadcaster(db, pose_json, poll_s=60.0, queue_size=10)
        sub = events.subscribe("t", "a", 0)
        await events.poll_once()
        got = [sub.queue.get_nowait() for _ in range(sub.queue.qsize())]
        await events.stop()
        return [(e.event_id, json.loads(e.data)["session_id"]) for e in got]

    assert asyncio.run(scenario()) == [(3, "new")]
    with db.read() as s:  # a resuming client reads the same
        assert [e.pose.session_id for e in storage.pose_events(s, 0, 10, "t", "a")] == ["new"]
    db.dispose()
