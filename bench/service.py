"""Service load benchmark: N simulated vehicles post 10 Hz keyframes and ranges in 1 s batches
over loopback HTTP to uvicorn on SQLite, while one reader per vehicle polls ``/pose`` at 1 Hz.

Measures sustained ingest (measurements/s), POST and GET latency (p50/p99), the estimate lag
(from a batch's acknowledgement to the stored estimate that reflects it, on the server's own
``computed_at`` clock) and the CPU the server (and worker) processes used. Writes
``bench/results/service.md`` with ``--write``.

    python -m bench.service --write              # 10 and 100 vehicles, 60 s each
    python -m bench.service --vehicles 100 --workers process --api-workers 2 --append --write
    python -m bench.service --vehicles 100 --read individual fleet sse --output \
        bench/results/service_fleet_read.md --write   # the fleet backend's read paths

``--read``: the backend reads every vehicle's pose once a second with one
``GET /v1/vehicles/{id}/pose`` each (``individual``), with one ``GET /v1/poses`` (``fleet``), or
follows the ``GET /v1/events/poses`` stream (``sse``). "Seen by the reader" is the lag from a
batch's acknowledgement to the moment the reader holds a pose that reflects it.

Every vehicle drives ``factors.simulation.two_station_drive`` (0.2 m keyframes at 2 m/s = 10 Hz,
two stations, single link), one session per drive, drives back to back; vehicle starts are
staggered over the first 20 s so that the fleet is spread over the drive's phases. With
``--long-drive-s S`` each vehicle instead drives a street grid (10 Hz keyframes at 5 m/s, a
station every 100 m): its session is first seeded with the drive's first S seconds (60 s
batches, waited for until estimated), then the measured load goes on with the same drive.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from bench.cli import bench_parser, progress, write_result
from singlelink.app import replay
from singlelink.app.server import free_port
from singlelink.factors import simulation

ROOT = Path(__file__).resolve().parents[1]

KEY = {"Authorization": "Bearer singlelink-dev-key"}
STAGGER_S = 20.0


class HttpError(Exception):
    pass


class Connection:
    """A minimal keep-alive HTTP/1.1 JSON client on one loopback connection: httpx costs about
    1 ms of client CPU per request, which on 2 shared cores would throttle the load it makes."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def request(self, method: str, path: str, body: object | None = None) -> tuple[int, dict]:
        try:
            return await self._request(method, path, body)
        except (HttpError, ConnectionError) as exc:
            if "connection closed" not in str(exc) and not isinstance(exc, ConnectionError):
                raise
            # the server closes a keep-alive connection idle for longer than its timeout;
            # every request the benchmark makes is idempotent, so send it again once
            self.close()
            self.writer = None
            return await self._request(method, path, body)

    async def _request(
        self, method: str, path: str, body: object | None = None
    ) -> tuple[int, dict]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        assert self.reader is not None
        payload = json.dumps(body).encode() if body is not None else b""
        head = (
            f"{method} {path} HTTP/1.1\r\nHost: {self.host}\r\n"
            f"Authorization: {KEY['Authorization']}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(payload)}\r\n\r\n"
        ).encode()
        self.writer.write(head + payload)
        await self.writer.drain()
        status_line = await self.reader.readline()
        if not status_line:
            self.writer = None
            raise HttpError("connection closed")
        status = int(status_line.split()[1])
        length = 0
        while True:
            line = await self.reader.readline()
            if line in (b"\r\n", b""):
                break
            name, _, value = line.decode().partition(":")
            if name.lower() == "content-length":
                length = int(value)
        data = await self.reader.readexactly(length) if length else b""
        if status >= 400:
            raise HttpError(f"{status}: {data[:200]!r}")
        return status, json.loads(data) if data else {}

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


@dataclass
class Stats:
    post_ms: list[float] = field(default_factory=list)
    get_ms: list[float] = field(default_factory=list)
    lag_s: list[float] = field(default_factory=list)
    seen_s: list[float] = field(default_factory=list)  # ack -> the reader holding the pose
    measurements: int = 0
    post_errors: int = 0
    get_errors: int = 0
    behind_s: list[float] = field(default_factory=list)  # sender lateness vs its 1 s schedule


@dataclass
class VehicleState:
    vehicle_id: str
    # session -> (log_seq, ack wall time, acked inside the measured window)
    acked: dict[str, list[tuple[int, float, bool]]] = field(default_factory=dict)
    session_id: str | None = None
    # long drives: the session seeded with the drive's first part, and its remaining windows
    windows: list[list[replay.Batch]] | None = None


def _drive_batches(seed: int) -> list[replay.Batch]:
    drive = simulation.two_station_drive(seed, step_m=0.2)
    rows = [(t, s, r, g) for (t, s, r), g in zip(drive.range_rows, drive.range_sigmas, strict=True)]
    return list(replay.batches(drive.times, drive.vo_n, rows, 1.0))


def _window_batches(batches: list[replay.Batch]) -> list[list[replay.Batch]]:
    """Group a drive's batches by 1 s window (keyframes then ranges)."""
    out: list[list[replay.Batch]] = []
    last = None
    for b in batches:
        window = b.body["batch_id"][2:]
        if window != last:
            out.append([])
            last = window
        out[-1].append(b)
    return out


async def vehicle(
    client: Connection,
    state: VehicleState,
    index: int,
    t0: float,
    t_end: float,
    t_measure: float,
    stats: Stats,
) -> None:
    # staggered over the drive's phases, and at a random phase within the second (real
    # vehicles are not synchronised; aligned ticks would make every batch arrive at once)
    phase = np.random.default_rng(index).uniform(0.0, 1.0)
    start = t0 + STAGGER_S * index / max(1, int(os.environ.get("BENCH_N", "1"))) + phase
    await asyncio.sleep(max(0.0, start - time.monotonic()))
    drive_no = 0
    tick = time.monotonic()
    while time.monotonic() < t_end:
        if state.windows is not None:  # a long drive: go on with the seeded session
            assert state.session_id is not None
            windows, session_id = state.windows, state.session_id
        else:
            windows = _window_batches(_DRIVES[(index + drive_no) % len(_DRIVES)])
            path = f"/v1/vehicles/{state.vehicle_id}/sessions"
            _, created = await client.request("POST", path, dict(_SESSION_BODY))
            session_id = created["session_id"]
            state.session_id = session_id
        state.acked[session_id] = []
        for window in windows:
            tick += 1.0
            delay = tick - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            now = time.monotonic()
            if now >= t_end:
                return
            if now > t_measure:
                stats.behind_s.append(max(0.0, -delay))
            for b in window:
                if _FLEET is not None:  # the fleet backend aggregates: it sends the batch
                    _FLEET.put(state, session_id, b)
                    continue
                sent = time.perf_counter()
                try:
                    _, ack = await client.request(
                        "POST", f"/v1/sessions/{session_id}/{b.path}", b.body
                    )
                except HttpError:
                    stats.post_errors += 1
                    continue
                took = time.perf_counter() - sent
                measured = time.monotonic() > t_measure
                state.acked[session_id].append((ack["log_seq"], time.time(), measured))
                if time.monotonic() > t_measure:
                    stats.post_ms.append(1000.0 * took)
                    stats.measurements += len(b.body.get("keyframes", b.body.get("ranges", [])))
        drive_no += 1
        if state.windows is not None:
            return


def fleet_item(session_id: str, batch: replay.Batch) -> dict:
    """A per-session batch as a ``POST /v1/fleet/batches`` item (columns)."""
    body = batch.body
    if batch.path == "ranges":
        rows = body["ranges"]
        cols = {k: [r[k] for r in rows] for k in ("t", "station_id", "range")}
        cols["sigma"] = [r.get("sigma") for r in rows]
        return {"session_id": session_id, "batch_id": body["batch_id"], "kind": "ranges",
                "ranges": cols}  # fmt: skip
    rows = body["keyframes"]
    cols = {k: [r[k] for r in rows] for k in ("t", "x", "y", "phi")}
    return {"session_id": session_id, "batch_id": body["batch_id"], "kind": "poses",
            "keyframes": cols}  # fmt: skip


class FleetSender:
    """The fleet backend of ``--ingest fleet``: it collects its vehicles' batches and sends
    what has come in every ``FLEET_FLUSH_S`` as ``POST /v1/fleet/batches`` requests of at most
    ``FLEET_ITEMS`` items, over a few connections."""

    def __init__(self, conns: list[Connection], stats: Stats, t_measure: float) -> None:
        self.conns, self.stats, self.t_measure = conns, stats, t_measure
        self.queue: list[tuple[VehicleState, str, replay.Batch]] = []

    def put(self, state: VehicleState, session_id: str, batch: replay.Batch) -> None:
        self.queue.append((state, session_id, batch))

    async def run(self, t_end: float) -> None:
        while time.monotonic() < t_end:
            await asyncio.sleep(FLEET_FLUSH_S)
            pending, self.queue = self.queue, []
            chunks = [pending[i : i + FLEET_ITEMS] for i in range(0, len(pending), FLEET_ITEMS)]
            for lo in range(0, len(chunks), len(self.conns)):
                group = chunks[lo : lo + len(self.conns)]
                await asyncio.gather(
                    *(self._send(c, g) for c, g in zip(self.conns, group, strict=False))
                )

    async def _send(
        self, conn: Connection, chunk: list[tuple[VehicleState, str, replay.Batch]]
    ) -> None:
        body = {"items": [fleet_item(sid, b) for _, sid, b in chunk]}
        sent = time.perf_counter()
        try:
            _, out = await conn.request("POST", "/v1/fleet/batches", body)
        except HttpError:
            self.stats.post_errors += len(chunk)
            return
        took, now = time.perf_counter() - sent, time.time()
        measured = time.monotonic() > self.t_measure
        if measured:
            self.stats.post_ms.append(1000.0 * took)
        for (state, sid, b), res in zip(chunk, out["results"], strict=True):
            if res["status"] != 202:
                self.stats.post_errors += 1
                continue
            state.acked[sid].append((res["ack"]["log_seq"], now, measured))
            if measured:
                self.stats.measurements += len(b.body.get("keyframes", b.body.get("ranges", [])))


async def seed(base_url: str, states: list[VehicleState], seed_s: float) -> float:
    """Long drives: create each vehicle's session and upload its drive's first ``seed_s``
    seconds in 60 s batches, then wait until every session's estimate has caught up. Sets each
    state's remaining 1 s windows. Returns the seconds it took."""
    host, port = base_url.rsplit("//", 1)[1].split(":")
    started = time.monotonic()

    async def one(i: int, state: VehicleState, conn: Connection) -> None:
        drive = _LONG[i % len(_LONG)]
        early = drive.times < seed_s
        rows = [r for r in drive.range_rows if r[0] < seed_s]
        path = f"/v1/vehicles/{state.vehicle_id}/sessions"
        body = {**_SESSION_BODY, "session_id": f"long-{i:04d}"}
        _, created = await conn.request("POST", path, body)
        state.session_id = created["session_id"]
        for b in replay.batches(drive.times[early], drive.vo_n[early], rows, 60.0, "s"):
            await conn.request("POST", f"/v1/sessions/{state.session_id}/{b.path}", b.body)
        late = ~early
        rest = [r for r in drive.range_rows if r[0] >= drive.times[late][0]]
        batches = replay.batches(drive.times[late], drive.vo_n[late], rest, 1.0)
        state.windows = _window_batches(list(batches))

    conns = [Connection(host, int(port)) for _ in range(8)]
    for lo in range(0, len(states), len(conns)):
        group = list(enumerate(states))[lo : lo + len(conns)]
        await asyncio.gather(*(one(i, st, conns[j]) for j, (i, st) in enumerate(group)))
    while True:  # until every seeded session is estimated
        behind = 0
        for st in states:
            _, head = await conns[0].request("GET", f"/v1/sessions/{st.session_id}")
            behind += head["estimated_seq"] < head["log_seq"]
        if not behind:
            break
        await asyncio.sleep(2.0)
    for c in conns:
        c.close()
    return time.monotonic() - started


def _credit(state: VehicleState, pose: dict, credited: dict[str, int], stats: Stats) -> None:
    """Lag samples of the vehicle's measured batches that this pose is the first to reflect:
    to the estimate's ``computed_at`` (server) and to now, when the reader holds the pose."""
    sid = pose["session_id"]
    done = credited.get(sid, 0)
    now = time.time()
    for seq, t_ack, measured in state.acked.get(sid, []):
        if measured and done < seq <= pose["log_seq"] and pose["computed_at"]:
            stats.lag_s.append(max(0.0, pose["computed_at"] - t_ack))
            stats.seen_s.append(max(0.0, now - t_ack))
    credited[sid] = max(done, pose["log_seq"])


async def reader(
    client: Connection, state: VehicleState, t_end: float, t_measure: float, stats: Stats
) -> None:
    """One vehicle's ``GET /v1/vehicles/{id}/pose`` once a second."""
    credited: dict[str, int] = {}
    await asyncio.sleep(np.random.default_rng(hash(state.vehicle_id) % 2**32).uniform(0, 1))
    while time.monotonic() < t_end:
        next_at = time.monotonic() + 1.0
        if state.session_id is not None:
            sent = time.perf_counter()
            try:
                _, pose = await client.request("GET", f"/v1/vehicles/{state.vehicle_id}/pose")
            except HttpError:
                stats.get_errors += 1
                pose = None
            took = time.perf_counter() - sent
            if pose is not None and time.monotonic() > t_measure:
                stats.get_ms.append(1000.0 * took)
                _credit(state, pose, credited, stats)
        await asyncio.sleep(max(0.0, next_at - time.monotonic()))


async def fleet_reader(
    client: Connection, states: list[VehicleState], t_end: float, t_measure: float, stats: Stats
) -> None:
    """The whole fleet's poses through ``GET /v1/poses`` once a second (every page)."""
    by_id = {s.vehicle_id: s for s in states}
    credited: dict[str, dict[str, int]] = {s.vehicle_id: {} for s in states}
    while time.monotonic() < t_end:
        next_at = time.monotonic() + 1.0
        sent, cursor, poses = time.perf_counter(), None, []
        try:
            while True:
                query = "?limit=1000" + (f"&cursor={cursor}" if cursor else "")
                _, page = await client.request("GET", "/v1/poses" + query)
                poses += page["poses"]
                cursor = page.get("next_cursor")
                if not cursor:
                    break
        except HttpError:
            stats.get_errors += 1
        if time.monotonic() > t_measure:
            stats.get_ms.append(1000.0 * (time.perf_counter() - sent))
            for pose in poses:
                _credit(by_id[pose["vehicle_id"]], pose, credited[pose["vehicle_id"]], stats)
        await asyncio.sleep(max(0.0, next_at - time.monotonic()))


async def _sse_events(host: str, port: int, path: str) -> AsyncIterator[dict]:
    """The ``data`` JSON of each event of a Server-Sent Events stream (chunked HTTP/1.1)."""
    reader_, writer = await asyncio.open_connection(host, port)
    head = f"GET {path} HTTP/1.1\r\nHost: {host}\r\nAuthorization: {KEY['Authorization']}\r\n"
    writer.write((head + "Accept: text/event-stream\r\n\r\n").encode())
    await writer.drain()
    status = int((await reader_.readline()).split()[1])
    while (await reader_.readline()) not in (b"\r\n", b""):
        pass
    if status != 200:
        raise HttpError(f"{path}: {status}")
    buffer, data = b"", []
    try:
        while True:
            size = int((await reader_.readline()).strip() or b"0", 16)
            if size == 0:
                return
            buffer += await reader_.readexactly(size)
            await reader_.readexactly(2)  # the chunk's CRLF
            *lines, buffer = buffer.split(b"\n")
            for line in lines:
                if line.startswith(b"data:"):
                    data.append(line[5:].strip())
                elif not line.strip() and data:
                    yield json.loads(b"\n".join(data))
                    data = []
    finally:
        writer.close()


async def sse_reader(
    base: tuple[str, int], states: list[VehicleState], t_end: float, t_measure: float, stats: Stats
) -> None:
    """The whole fleet's pose updates through the ``GET /v1/events/poses`` stream."""
    by_id = {s.vehicle_id: s for s in states}
    credited: dict[str, dict[str, int]] = {s.vehicle_id: {} for s in states}

    async def consume() -> None:
        async for pose in _sse_events(*base, "/v1/events/poses"):
            stats.get_ms.append(0.0)  # events received (no request latency to measure)
            if time.monotonic() > t_measure and pose.get("vehicle_id") in by_id:
                vid = pose["vehicle_id"]
                _credit(by_id[vid], pose, credited[vid], stats)

    try:
        await asyncio.wait_for(consume(), timeout=max(0.0, t_end - time.monotonic()))
    except TimeoutError:
        pass


_DRIVES: list[list[replay.Batch]] = []


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def drive_history(base_url: str, states: list[VehicleState]) -> float:
    """``--history``: every vehicle first drives one earlier session (a whole short drive,
    sent as fleet uploads, waited for until estimated), so that the measured sessions are
    each vehicle's second and later ones, which start from the noise levels it carried.
    Returns the seconds it took."""
    host, port = base_url.rsplit("//", 1)[1].split(":")
    conn, started = Connection(host, int(port)), time.monotonic()
    sids = []
    for i, st in enumerate(states):
        path = f"/v1/vehicles/{st.vehicle_id}/sessions"
        _, created = await conn.request("POST", path, {**_SESSION_BODY, "session_id": f"h-{i}"})
        sids.append(created["session_id"])
    items = [
        fleet_item(sid, b) for i, sid in enumerate(sids) for b in _DRIVES[(i + 3) % len(_DRIVES)]
    ]
    for lo in range(0, len(items), FLEET_ITEMS):
        await conn.request("POST", "/v1/fleet/batches", {"items": items[lo : lo + FLEET_ITEMS]})
    while True:
        behind = 0
        for sid in sids:
            _, head = await conn.request("GET", f"/v1/sessions/{sid}")
            behind += head["estimated_seq"] < head["log_seq"]
        if not behind:
            break
        await asyncio.sleep(2.0)
    conn.close()
    return time.monotonic() - started


async def prepare(
    base_url: str, n: int, seed_s: float, history: bool = False
) -> tuple[list[VehicleState], float]:
    """Stations, with ``history`` each vehicle's earlier drive (:func:`drive_history`), and
    with long drives the seeded sessions (:func:`seed`): ``(states, s)``."""
    host, port = base_url.rsplit("//", 1)[1].split(":")
    setup = Connection(host, int(port))
    for sid, xy in _STATIONS.items():
        body: dict = {"x": xy[0], "y": xy[1]}
        if _LONG:
            body["range_sigma"] = _RANGE_SIGMA
        await setup.request("PUT", f"/v1/stations/{sid}", body)
    setup.close()
    states = [VehicleState(f"veh-{i:04d}") for i in range(n)]
    seeded_in = await drive_history(base_url, states) if history else 0.0
    seeded_in += await seed(base_url, states, seed_s) if _LONG else 0.0
    return states, seeded_in


async def run_load(
    base_url: str,
    states: list[VehicleState],
    duration: float,
    warmup: float,
    read: str,
    ingest: str = "session",
) -> Stats:
    """The fleet's uploads, and its pose reads by ``read``: ``individual`` (one GET per vehicle
    per second), ``fleet`` (``GET /v1/poses`` once a second) or ``sse`` (one event stream)."""
    stats = Stats()
    n = len(states)
    host, port = base_url.rsplit("//", 1)[1].split(":")
    t0 = time.monotonic()
    t_end, t_measure = t0 + duration, t0 + warmup
    conns = [Connection(host, int(port)) for _ in range(2 * n)]
    tasks = [vehicle(conns[i], s, i, t0, t_end, t_measure, stats) for i, s in enumerate(states)]
    global _FLEET
    if ingest == "fleet":
        _FLEET = FleetSender([Connection(host, int(port)) for _ in range(4)], stats, t_measure)
        tasks.append(_FLEET.run(t_end))
    if read == "individual":
        tasks += [reader(conns[n + i], s, t_end, t_measure, stats) for i, s in enumerate(states)]
    elif read == "fleet":
        tasks.append(fleet_reader(conns[n], states, t_end, t_measure, stats))
    else:
        tasks.append(sse_reader((host, int(port)), states, t_end, t_measure, stats))
    await asyncio.gather(*tasks)
    for c in conns:
        c.close()
    return stats


_STATIONS: dict[str, tuple[float, float]] = {}
_FLEET: FleetSender | None = None  # --ingest fleet
FLEET_FLUSH_S = 0.25  # the fleet backend sends what it has collected this often
FLEET_ITEMS = 500  # items per fleet upload at most
_SESSION_BODY: dict = {}  # the sessions' options (--no-calibrate)
_LONG: list[simulation.StreetGridDrive] = []  # long-drive mode: one street-grid drive per seed
_RANGE_SIGMA = 0.3  # metres, the street-grid drives' range noise


def _start(cmd: list[str], env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.DEVNULL)


def wait_healthy(base: str, procs: list[subprocess.Popen], timeout_s: float = 60.0) -> None:
    """Until ``GET /healthz`` answers (raises when it does not in time or a process exits)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            httpx.get(base + "/healthz").raise_for_status()
            return
        except httpx.HTTPError:
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                raise
            time.sleep(0.2)


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(c) for c in text.split()]


def _tree_cpu(pid: int) -> float:
    return _cpu_seconds(pid) + sum(_tree_cpu(c) for c in _children(pid))


def bench(
    n: int,
    duration: float,
    warmup: float,
    workers: str,
    synchronous: str,
    api_workers: int,
    worker_threads: int = 1,
    worker_processes: int = 1,
    seed_s: float = 0.0,
    read: str = "individual",
    ingest: str = "session",
    history: bool = False,
    database_url: str | None = None,
    probe: Callable[[str], None] | None = None,
) -> dict:
    """One run (module docstring); ``database_url``: PostgreSQL instead of a temporary SQLite
    file; ``probe("start")`` and ``probe("end")`` are called around the load."""
    os.environ["BENCH_N"] = str(n)
    with tempfile.TemporaryDirectory(prefix="singlelink-bench-") as tmp:
        env = {
            **os.environ,
            "SINGLELINK_DATA_DIR": tmp,
            "SINGLELINK_SQLITE_SYNCHRONOUS": synchronous,
            "SINGLELINK_WORKER_THREADS": str(worker_threads) if workers == "inprocess" else "0",
            "SINGLELINK_WORKER_POLL_S": "0.2",
        }
        env.pop("DATABASE_URL", None)
        if database_url is not None:
            env["SINGLELINK_DATABASE_URL"] = database_url
        port = free_port()
        py = sys.executable
        procs = [
            _start(
                [
                    py,
                    "-m",
                    "singlelink.app.cli",
                    "serve",
                    "--port",
                    str(port),
                    "--log-level",
                    "warning",
                ]
                + ["--workers", str(api_workers)],
                env,
            )
        ]
        if workers == "process":
            cmd = [py, "-m", "singlelink.app.cli", "worker", "--threads", str(worker_threads)]
            cmd += ["--processes", str(worker_processes)]
            procs.append(_start(cmd, env))
        base = f"http://127.0.0.1:{port}"
        wait_healthy(base, procs)
        time.sleep(1.0)  # let uvicorn's worker processes come up
        states, seeded_in = asyncio.run(prepare(base, n, seed_s, history))
        print(f"{n} vehicles ready (seeded in {seeded_in:.0f} s)", file=sys.stderr, flush=True)
        load_before = os.getloadavg()[0]
        cpu0 = [_tree_cpu(p.pid) for p in procs]
        wall0, client0 = time.monotonic(), time.process_time()
        if probe is not None:
            probe("start")
        stats = asyncio.run(run_load(base, states, duration, warmup, read, ingest))
        if probe is not None:
            probe("end")
        wall = time.monotonic() - wall0
        client_cpu = (time.process_time() - client0) / wall
        cpu = [_tree_cpu(p.pid) - c for p, c in zip(procs, cpu0, strict=True)]
        for p in procs:
            p.terminate()
            p.wait(30)
    measured = duration - warmup
    pct = lambda a, q: float(np.percentile(a, q)) if a else float("nan")  # noqa: E731
    return {
        "vehicles": n,
        "workers": workers,
        "api_workers": api_workers,
        "worker_threads": worker_threads,
        "worker_processes": worker_processes,
        "synchronous": synchronous,
        "duration_s": duration,
        "ingest_per_s": stats.measurements / measured,
        "post_p50": pct(stats.post_ms, 50),
        "post_p99": pct(stats.post_ms, 99),
        "get_p50": pct(stats.get_ms, 50),
        "get_p99": pct(stats.get_ms, 99),
        "lag_p50": pct(stats.lag_s, 50),
        "lag_p99": pct(stats.lag_s, 99),
        "lag_max": max(stats.lag_s) if stats.lag_s else float("nan"),
        "seen_p50": pct(stats.seen_s, 50),
        "seen_p99": pct(stats.seen_s, 99),
        "behind_p99": pct(stats.behind_s, 99),
        "posts": len(stats.post_ms),
        "gets": len(stats.get_ms),
        "errors": stats.post_errors + stats.get_errors,
        "cpu_cores": [c / wall for c in cpu],
        "load_before": load_before,
        "client_cpu": client_cpu,
        "seed_s": seed_s,
        "seeded_in_s": seeded_in,
        "read": read,
        "ingest": ingest,
        "history": history,
        "calibrate": "options" not in _SESSION_BODY,
    }


def main() -> None:
    global _STATIONS
    parser = bench_parser(__doc__)
    parser.add_argument(
        "--vehicles", type=int, nargs="+", default=[10, 100], help="fleet sizes, one run each"
    )
    parser.add_argument(
        "--duration", type=float, default=60.0, help="seconds of load per run, warm-up included"
    )
    parser.add_argument("--warmup", type=float, default=20.0, help="seconds before measuring")
    parser.add_argument(
        "--workers",
        choices=["inprocess", "process"],
        default="inprocess",
        help="estimation in the API process or in `singlelink worker` processes",
    )
    parser.add_argument(
        "--synchronous", choices=["FULL", "NORMAL"], default="FULL", help="SQLite synchronous"
    )
    parser.add_argument("--api-workers", type=int, default=1, help="uvicorn worker processes")
    parser.add_argument("--worker-threads", type=int, default=1, help="estimation threads")
    parser.add_argument(
        "--worker-processes", type=int, default=1, help="sharded `singlelink worker` processes"
    )
    parser.add_argument(
        "--long-drive-s",
        type=float,
        default=0.0,
        help="0: short two-station drives back to back; else each vehicle's session is first "
        "seeded with this many seconds of a street-grid drive (10 Hz keyframes, 5 m/s, uploaded "
        "in 60 s batches and estimated) and the load goes on with that drive",
    )
    parser.add_argument(
        "--output",
        default=str(ROOT / "bench" / "results" / "service.md"),
        help="file for --write",
    )
    parser.add_argument(
        "--read",
        nargs="+",
        choices=["individual", "fleet", "sse"],
        default=["individual"],
        help="how the fleet backend reads poses, one run each: GET /v1/vehicles/{id}/pose per "
        "vehicle per second, GET /v1/poses once a second, or the /v1/events/poses stream",
    )
    parser.add_argument(
        "--no-calibrate",
        action="store_true",
        help="sessions with calibrate_noise off (the resolving solve without the noise "
        "calibration's restarts)",
    )
    parser.add_argument(
        "--ingest",
        choices=["session", "fleet"],
        default="session",
        help="how batches are sent: each vehicle POSTs its own to its session (session), or "
        "the fleet backend collects them and sends POST /v1/fleet/batches every "
        f"{FLEET_FLUSH_S:g} s (fleet)",
    )
    parser.add_argument(
        "--history",
        action="store_true",
        help="each vehicle first drives one earlier session (estimated before the load), so "
        "the measured sessions start from the noise levels the vehicle carries",
    )
    parser.add_argument("--append", action="store_true", help="add rows to an existing table")
    args = parser.parse_args()
    if args.no_calibrate:
        _SESSION_BODY["options"] = {"calibrate_noise": False}
    # the drives' N-frame geometry is fixed and their ranges are taken in N, so one world
    # placement of the two stations (seed 0's) is consistent with every drive
    if args.long_drive_s > 0:
        total = args.long_drive_s + args.duration + STAGGER_S + 5.0
        _LONG[:] = [
            simulation.street_grid_drive(total, seed, keyframe_hz=10.0, sigma=_RANGE_SIGMA)
            for seed in range(8)
        ]
        _STATIONS = _LONG[0].stations_w  # the same grid of stations for every seed
    else:
        _STATIONS = simulation.two_station_drive(0, step_m=0.2).stations_w
        _DRIVES[:] = [_drive_batches(seed) for seed in range(8)]
    rows = []
    runs = [(n, read) for n in args.vehicles for read in args.read]
    for n, read in progress(runs, desc="runs"):
        r = bench(
            n,
            args.duration,
            args.warmup,
            args.workers,
            args.synchronous,
            args.api_workers,
            args.worker_threads,
            args.worker_processes,
            args.long_drive_s,
            read,
            args.ingest,
            args.history,
        )
        print(r, flush=True)
        rows.append(r)
    write(rows, args)


HEADER = (
    "| vehicles | drive | pose reads | HTTP processes | estimation worker x threads "
    "| SQLite sync | ingest (meas./s) "
    "| POST p50 / p99 (ms) | GET p50 / p99 (ms) | estimate lag p50 / p99 / max (s) "
    "| seen by the reader p50 / p99 (s) "
    "| sender behind p99 (s) | errors | CPU cores: server, worker, load generator "
    "| machine load before |\n"
    "|---:|---|---|---:|---|---|---:|---|---|---|---|---:|---:|---|---:|\n"
)


def _row(r: dict) -> str:
    cpu = ", ".join(f"{c:.2f}" for c in r["cpu_cores"] + [r["client_cpu"]])
    procs = r.get("worker_processes", 1)
    workers = r["workers"] if procs == 1 else f"{procs} processes"
    seed_s = r.get("seed_s", 0.0)
    drive = f"{seed_s / 60:g} min in (seeded in {r['seeded_in_s']:.0f} s)" if seed_s else "short"
    drive += "" if r.get("calibrate", True) else ", calibration off"
    drive += ", fleet uploads" if r.get("ingest") == "fleet" else ""
    drive += (
        f", after one earlier drive each ({r['seeded_in_s']:.0f} s)" if r.get("history") else ""
    )
    reads = {"individual": "GET /pose each", "fleet": "GET /v1/poses", "sse": "SSE stream"}
    get = f"{r['get_p50']:.1f} / {r['get_p99']:.1f}" if r.get("read") != "sse" else "(events)"
    return (
        f"| {r['vehicles']} | {drive} | {reads[r.get('read', 'individual')]} "
        f"| {r['api_workers']} | {workers} x{r['worker_threads']} "
        f"| {r['synchronous']} "
        f"| {r['ingest_per_s']:.0f} "
        f"| {r['post_p50']:.1f} / {r['post_p99']:.1f} | {get} "
        f"| {r['lag_p50']:.2f} / {r['lag_p99']:.2f} / {r['lag_max']:.2f} "
        f"| {r.get('seen_p50', float('nan')):.2f} / {r.get('seen_p99', float('nan')):.2f} "
        f"| {r['behind_p99']:.2f} | {r['errors']} | {cpu} | {r['load_before']:.1f} |\n"
    )


def write(rows: list[dict], args: argparse.Namespace) -> None:
    out = Path(args.output)
    cmd = "python -m bench.service " + " ".join(sys.argv[1:])
    body = "".join(_row(r) for r in rows)
    if args.append and out.exists():
        text = out.read_text()
        marker = "<!-- rows -->\n"
        text = text.replace(marker, body + marker) if marker in text else text + body
        text += f"\nAlso: `{cmd}`\n"
    else:
        text = (
            "# Service load: N vehicles, 10 Hz keyframes + ranges in 1 s batches, poses read\n\n"
            f"Command: `{cmd}` (uvicorn on loopback, SQLite WAL; measured after a "
            f"{args.warmup:.0f} s ramp-up, over {args.duration - args.warmup:.0f} s; the load "
            "generator runs on the same 2 cores).\n\n" + HEADER + body + "<!-- rows -->\n"
        )
    write_result(out, text, args.write)


if __name__ == "__main__":
    main()
