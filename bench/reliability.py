"""Faults under load: kills of the API and of a worker during a 20-vehicle replay, and the
server's memory under concurrent maximal image uploads and image bombs.

    python -m bench.reliability --write        # writes bench/results/reliability.md
    python -m bench.reliability --vehicles 10 --duration 40

Each part runs real processes on loopback (``singlelink serve``, ``singlelink worker
--processes 2``) on a temporary SQLite file:

1. **Worker kill.** 20 vehicles upload two-station drives in 1 s batches (keyframes, then
   ranges) and a poller reads each session's ``estimated_seq`` every 0.2 s. Half-way, one shard
   process of the worker is killed with SIGKILL (the supervisor restarts it). Estimate lag (a
   batch's acknowledgement to the first poll that sees it estimated) before and after the kill.
2. **API kill.** The same load; the HTTP process is killed with SIGKILL half-way and started
   again on the same file; senders retry unacknowledged batches. Afterwards every acknowledged
   batch is looked up (``GET .../batches/{id}``): acknowledged batches lost.
   **PostgreSQL kill**: the same on a throwaway PostgreSQL cluster whose postmaster is killed
   with SIGKILL half-way and started again 3 s later.
3. **Images.** 20 clients post at once a pair of the largest images the limits allow (random
   pixels, PNG, just under ``SINGLELINK_MAX_IMAGE_BYTES``), then 20 post a pair of 30000 x 30000
   PNG bombs: the server process's peak resident memory (``VmHWM``) after each.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from bench.cli import bench_parser, progress, write_result
from bench.service import KEY, _children, wait_healthy
from singlelink.app import replay
from singlelink.app.server import free_port
from singlelink.factors import simulation

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "results" / "reliability.md"
LOST_MAX = 0
LAG_AFTER_KILL_P99_MAX_S = 5.0
MEMORY_MAX_MB = 1024.0
POLL_S = 0.2


@dataclass
class Ledger:
    """What the senders were told and what the poller saw (thread-safe by one lock)."""

    acked: list[tuple[str, str, int, float]] = field(default_factory=list)  # sid, batch, seq, t
    seen: dict[tuple[str, int], float] = field(default_factory=dict)  # (sid, seq) -> t estimated
    errors: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


class Service:
    """``singlelink serve`` (no in-process workers) and ``singlelink worker --processes 2``."""

    def __init__(self, data_dir: str, database_url: str | None = None) -> None:
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.env = {
            **os.environ,
            "SINGLELINK_DATA_DIR": data_dir,
            "SINGLELINK_WORKER_THREADS": "0",
            "SINGLELINK_WORKER_POLL_S": "0.2",
        }
        self.env.pop("DATABASE_URL", None)
        if database_url is not None:
            self.env["SINGLELINK_DATABASE_URL"] = database_url
        self.api = self.start_api()
        worker = [sys.executable, "-m", "singlelink.app.cli", "worker", "--processes", "2"]
        self.worker = subprocess.Popen(worker, env=self.env, cwd=ROOT, stderr=subprocess.DEVNULL)
        wait_healthy(self.base, [self.api, self.worker])
        # the drives' N geometry is fixed: seed 0's station placement fits every seed's ranges
        with httpx.Client(base_url=self.base, headers=KEY, timeout=30.0) as http:
            for sid, (x, y) in simulation.two_station_drive(0, step_m=0.2).stations_w.items():
                http.put(f"/v1/stations/{sid}", json={"x": x, "y": y}).raise_for_status()

    def start_api(self) -> subprocess.Popen:
        cmd = [sys.executable, "-m", "singlelink.app.cli", "serve", "--port", str(self.port)]
        cmd += ["--log-level", "warning"]
        return subprocess.Popen(cmd, env=self.env, cwd=ROOT, stderr=subprocess.DEVNULL)

    def stop(self) -> None:
        for p in (self.api, self.worker):
            if p.poll() is None:
                p.terminate()
                p.wait(60)


def _send(base: str, vehicle: int, stop: threading.Event, ledger: Ledger) -> None:
    """One vehicle: a two-station drive in 1 s windows, each batch retried until acknowledged."""
    drive = simulation.two_station_drive(vehicle % 8, step_m=0.2)
    rows = [(t, s, r, g) for (t, s, r), g in zip(drive.range_rows, drive.range_sigmas, strict=True)]
    batches = list(replay.batches(drive.times, drive.vo_n, rows, 1.0))
    with httpx.Client(base_url=base, headers=KEY, timeout=30.0) as http:
        sid = _retry(lambda: http.post(f"/v1/vehicles/v{vehicle}/sessions", json={}), stop)
        if sid is None:
            return
        session = sid.json()["session_id"]
        tick = time.monotonic() + np.random.default_rng(vehicle).uniform(0.0, 1.0)
        last = None
        for b in batches:
            window = b.body["batch_id"][2:]
            if window != last:
                tick += 1.0
                time.sleep(max(0.0, tick - time.monotonic()))
                last = window
            r = _retry(lambda b=b: http.post(f"/v1/sessions/{session}/{b.path}", json=b.body), stop)
            if r is None:
                return
            with ledger.lock:
                ledger.acked.append((session, b.body["batch_id"], r.json()["log_seq"], time.time()))


def _retry(call, stop: threading.Event) -> httpx.Response | None:
    """``call()`` until it answers 2xx (the service may be restarting), or None once stopped."""
    while not stop.is_set():
        try:
            r = call()
            if r.status_code < 300:
                return r
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    return None


def _poll(base: str, stop: threading.Event, ledger: Ledger) -> None:
    """Every POLL_S: each session's estimated_seq; note when each acknowledged entry is in it."""
    with httpx.Client(base_url=base, headers=KEY, timeout=10.0) as http:
        while not stop.wait(POLL_S):
            with ledger.lock:
                sessions = sorted({a[0] for a in ledger.acked})
            for sid in sessions:
                try:
                    r = http.get(f"/v1/sessions/{sid}")
                    head = r.json() if r.status_code == 200 else None
                except (httpx.HTTPError, ValueError):
                    head = None
                if head is None:  # the service or its database is down: look again later
                    ledger.errors += 1
                    continue
                now = time.time()
                with ledger.lock:
                    for s, _, seq, _ in ledger.acked:
                        if s == sid and seq <= head["estimated_seq"]:
                            ledger.seen.setdefault((s, seq), now)


def _load(service: Service, vehicles: int, duration: float, fault) -> Ledger:
    """Run the load for ``duration`` s; ``fault()`` at half-time."""
    ledger, stop = Ledger(), threading.Event()
    threads = [
        threading.Thread(target=_send, args=(service.base, i, stop, ledger))
        for i in range(vehicles)
    ]
    threads.append(threading.Thread(target=_poll, args=(service.base, stop, ledger)))
    for t in threads:
        t.start()
    time.sleep(duration / 2)
    fault_at = time.time()
    fault()
    time.sleep(duration / 2)
    stop.set()
    for t in threads:
        t.join(60)
    ledger.fault_at = fault_at  # type: ignore[attr-defined]
    return ledger


def _lags(ledger: Ledger, after: bool) -> np.ndarray:
    """Lags (s) of the entries acknowledged before or after the fault (unseen: to the end)."""
    end = max(ledger.seen.values(), default=time.time())
    fault_at = ledger.fault_at  # type: ignore[attr-defined]
    out = [
        ledger.seen.get((sid, seq), end) - t
        for sid, _, seq, t in ledger.acked
        if (t >= fault_at) == after
    ]
    return np.maximum(np.asarray(out, dtype=float), 0.0)


def worker_kill(vehicles: int, duration: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="singlelink-rel-") as tmp:
        service = Service(tmp)
        killed: list[int] = []

        def fault() -> None:
            shards = _children(service.worker.pid)
            killed.append(shards[0])
            os.kill(shards[0], signal.SIGKILL)

        try:
            ledger = _load(service, vehicles, duration, fault)
            time.sleep(3.0)
        finally:
            service.stop()
    before, after = _lags(ledger, False), _lags(ledger, True)
    return {
        "killed": len(killed),
        "acked": len(ledger.acked),
        "lag_before": _pct(before),
        "lag_after": _pct(after),
        "unseen": len(ledger.acked) - len(ledger.seen),
    }


def _lost(service: Service, ledger: Ledger) -> int:
    """Acknowledged batches the service no longer has (or has under another log entry)."""
    lost = 0
    with httpx.Client(base_url=service.base, headers=KEY, timeout=30.0) as http:
        for sid, batch, seq, _ in ledger.acked:
            r = http.get(f"/v1/sessions/{sid}/batches/{batch}")
            lost += r.status_code != 200 or r.json()["log_seq"] != seq
    return lost


def api_kill(vehicles: int, duration: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="singlelink-rel-") as tmp:
        service = Service(tmp)
        down_s: list[float] = []

        def fault() -> None:
            t0 = time.monotonic()
            for pid in _children(service.api.pid) + [service.api.pid]:
                os.kill(pid, signal.SIGKILL)
            service.api.wait(30)
            service.api = service.start_api()
            wait_healthy(service.base, [service.api])
            down_s.append(time.monotonic() - t0)

        try:
            ledger = _load(service, vehicles, duration, fault)
            lost = _lost(service, ledger)
        finally:
            service.stop()
    return {"acked": len(ledger.acked), "lost": lost, "down_s": down_s[0] if down_s else None}


def postgres_kill(vehicles: int, duration: float, outage_s: float = 3.0) -> dict:
    """The load on PostgreSQL; half-way the postmaster is killed (SIGKILL) and started again
    ``outage_s`` later. Acknowledged batches lost, and how the service answered meanwhile."""
    import psycopg

    from tests.pg_cluster import PgCluster

    cluster = PgCluster()
    cluster.start()
    with psycopg.connect(f"{cluster.url}/postgres", autocommit=True) as conn:
        conn.execute('CREATE DATABASE "reliability"')
    try:
        with tempfile.TemporaryDirectory(prefix="singlelink-rel-") as tmp:
            service = Service(tmp, f"{cluster.url}/reliability")

            def fault() -> None:
                cluster.kill()
                time.sleep(outage_s)
                cluster.start()

            try:
                ledger = _load(service, vehicles, duration, fault)
                lost = _lost(service, ledger)
                alive = service.api.poll() is None and service.worker.poll() is None
            finally:
                service.stop()
    finally:
        cluster.remove()
    after = _lags(ledger, True)
    unseen = len(ledger.acked) - len(ledger.seen)
    return {
        "acked": len(ledger.acked),
        "lost": lost,
        "alive": alive,
        "lag_after": _pct(after),
        "unseen": unseen,
        "poll_errors": ledger.errors,
    }


def _png(width: int, height: int, rng: np.random.Generator | None) -> bytes:
    """A grey PNG: random pixels (incompressible) or, without ``rng``, only its header and one
    IDAT chunk of a constant image (a bomb: a few kB that decode to width x height bytes)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)

    header = chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
    if rng is None:
        rows = zlib.compress(b"\0" * (width + 1) * min(height, 64), 9)
    else:
        pixels = rng.integers(0, 256, (height, width), dtype=np.uint8)
        raw = b"".join(b"\0" + pixels[i].tobytes() for i in range(height))
        rows = zlib.compress(raw, 1)
    return b"\x89PNG\r\n\x1a\n" + header + chunk(b"IDAT", rows) + chunk(b"IEND", b"")


def _hwm_mb(pid: int) -> float:
    """Peak resident memory of a process tree (VmHWM), MB."""
    total = 0.0
    for p in [pid, *_children(pid)]:
        for line in Path(f"/proc/{p}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                total += float(line.split()[1]) / 1024.0
    return total


def images(clients: int) -> dict:
    side = 1900  # random grey pixels: 1900 x 1900 PNG is ~3.6 MB, under the 4 MB default
    rng = np.random.default_rng(0)
    big = _png(side, side, rng)
    bomb = _png(30000, 30000, None)
    rig = {"fx": 1000, "fy": 1000, "cx": side / 2, "cy": side / 2, "baseline": 0.5}
    rig |= {"width": side, "height": side}
    out: dict = {"image_bytes": len(big), "bomb_bytes": len(bomb)}
    with tempfile.TemporaryDirectory(prefix="singlelink-rel-") as tmp:
        service = Service(tmp)
        try:
            out["idle_mb"] = _hwm_mb(service.api.pid)
            with httpx.Client(base_url=service.base, headers=KEY, timeout=120.0) as http:
                sid = http.post("/v1/vehicles/cam/sessions", json={"rig": rig}).json()["session_id"]

            def post(args: tuple[int, bytes]) -> int:
                i, data = args
                files = [("left", ("l.png", data, "image/png"))]
                files.append(("right", ("r.png", data, "image/png")))
                form = {"batch_id": f"b{i}-{len(data)}", "t": str(float(i))}
                with httpx.Client(base_url=service.base, headers=KEY, timeout=120.0) as h:
                    path = f"/v1/sessions/{sid}/keyframes/images"
                    return h.post(path, data=form, files=files).status_code

            with ThreadPoolExecutor(clients) as pool:
                codes = list(pool.map(post, [(i, big) for i in range(clients)]))
            out["big_codes"] = sorted(set(codes))
            out["big_mb"] = _hwm_mb(service.api.pid)
            with ThreadPoolExecutor(clients) as pool:
                codes = list(pool.map(post, [(100 + i, bomb) for i in range(clients)]))
            out["bomb_codes"] = sorted(set(codes))
            out["bomb_mb"] = _hwm_mb(service.api.pid)
        finally:
            service.stop()
    return out


def _pct(a: np.ndarray) -> dict:
    if not len(a):
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    q = np.percentile(a, [50, 99])
    return {"p50": float(q[0]), "p99": float(q[1]), "max": float(a.max()), "n": int(len(a))}


def _verdict(ok: bool) -> str:
    return "met" if ok else "**missed**"


def write(w: dict, a: dict, p: dict, m: dict, args: argparse.Namespace) -> str:
    date = datetime.date.today().isoformat()
    lag_ok = w["lag_after"]["p99"] <= LAG_AFTER_KILL_P99_MAX_S
    mem = max(m["big_mb"], m["bomb_mb"])
    lines = [
        "# Reliability: kills under load, image uploads",
        "",
        f"`python -m bench.reliability --vehicles {args.vehicles} --duration {args.duration:g}`"
        f" ({date}, Python {platform.python_version()}, SQLite WAL, `singlelink serve` and "
        "`singlelink worker --processes 2` as separate processes on loopback; see the module "
        "docstring for the method). Lags are from a batch's acknowledgement to the first poll "
        f"(every {POLL_S} s) that sees it in the stored estimate.",
        "",
        "| what | target | measured | |",
        "|---|---|---|---|",
        f"| acknowledged batches lost, API killed (SIGKILL) and restarted | {LOST_MAX} "
        f"| {a['lost']} of {a['acked']} (API down {a['down_s']:.1f} s) "
        f"| {_verdict(a['lost'] <= LOST_MAX)} |",
        f"| acknowledged batches lost, PostgreSQL killed (SIGKILL), back after 3 s | {LOST_MAX} "
        f"| {p['lost']} of {p['acked']}; API and workers still running: {p['alive']}; lag p99 "
        f"of the batches acknowledged after the kill {p['lag_after']['p99']:.2f} s (max "
        f"{p['lag_after']['max']:.2f} s; {p['unseen']} never seen estimated) "
        f"| {_verdict(p['lost'] <= LOST_MAX)} |",
        f"| estimate lag p99 after a worker shard is killed (SIGKILL) "
        f"| <= {LAG_AFTER_KILL_P99_MAX_S:g} s | {w['lag_after']['p99']:.2f} s "
        f"(max {w['lag_after']['max']:.2f} s; before the kill p99 {w['lag_before']['p99']:.2f} s) "
        f"| {_verdict(lag_ok)} |",
        f"| server peak memory, {args.clients} concurrent pairs of the largest allowed images "
        f"({m['image_bytes'] / 1e6:.1f} MB PNG each) | <= {MEMORY_MAX_MB:g} MB "
        f"| {m['big_mb']:.0f} MB (idle {m['idle_mb']:.0f} MB; answers {m['big_codes']}) "
        f"| {_verdict(m['big_mb'] <= MEMORY_MAX_MB)} |",
        f"| ... then {args.clients} concurrent pairs of 30000 x 30000 PNG bombs "
        f"({m['bomb_bytes'] / 1e3:.0f} kB each) | <= {MEMORY_MAX_MB:g} MB | {m['bomb_mb']:.0f} MB "
        f"(answers {m['bomb_codes']}) | {_verdict(mem <= MEMORY_MAX_MB)} |",
        "",
        f"Worker kill: {w['acked']} batches acknowledged, {w['unseen']} never seen estimated "
        f"before the end; lag p50 before / after the kill {w['lag_before']['p50']:.2f} / "
        f"{w['lag_after']['p50']:.2f} s. The killed shard's sessions are taken over by the "
        "other process once its heartbeat is 3 s old, and the supervisor restarts it.",
        "",
        "PostgreSQL kill: the same load on a throwaway PostgreSQL cluster (`tests/pg_cluster.py`)"
        "; while it is down the API answers 503 with Retry-After and the senders retry.",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = bench_parser(__doc__)
    parser.add_argument("--vehicles", type=int, default=20, help="vehicles replaying drives")
    parser.add_argument("--duration", type=float, default=40.0, help="seconds of load per kill")
    parser.add_argument("--clients", type=int, default=20, help="concurrent image uploads")
    parser.add_argument("--output", default=str(OUT), help="the results file, for --write")
    args = parser.parse_args()
    parts = {
        "worker kill": lambda: worker_kill(args.vehicles, args.duration),
        "api kill": lambda: api_kill(args.vehicles, args.duration),
        "postgresql kill": lambda: postgres_kill(args.vehicles, args.duration),
        "images": lambda: images(args.clients),
    }
    got = []
    for name, part in progress(parts.items(), desc="parts", total=len(parts)):
        print(f"{name} ...", flush=True)
        got.append(part())
        print(got[-1], flush=True)
    w, a, p, m = got
    write_result(args.output, write(w, a, p, m, args), args.write)


if __name__ == "__main__":
    main()
