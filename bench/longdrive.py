"""Long drives (10 min to 8 h): per-update cost, memory, restart, whole-drive solve, service lag.

Street-grid drives through the service's estimator, a late batch, and the service itself.
Writes ``bench/results/longdrive.md`` (and the figures as ``.json`` beside it).

    python -m bench.longdrive --write                          # 10 min, 1 h, 4 h, 8 h
    python -m bench.longdrive --durations 600,3600 --skip-http # quick, printed only

Every drive is ``factors.simulation.street_grid_drive``: 5 m/s, 2 Hz keyframes, an 8 x 8 grid of
100 m blocks with a station at every intersection, 30 m coverage (dead zones between
intersections), range sigma 0.3 m, VO 1 %. Parts:

1. The drive fed to one ``app.estimation.SessionEstimator`` as 1 s log entries; each update is
   what the worker does per pass: ``fold`` the entry, ``output()``, ``app.worker._texts`` (the
   JSON it stores). Per-update time over the first 10 min after resolution and over the last
   10 min; rows written per update; ATE of the stored trajectory (the rows of every output,
   keyed by time). A separate pass under ``tracemalloc`` gives the memory the estimator holds.
2. Restart from the last checkpoint (JSON round trip, as stored): ``from_checkpoint``, fold the
   entries after it, ``output()``; its final pose against the uninterrupted run's.
3. ``factors.solve_session`` on the whole 1 h and 4 h drives with each initialisation and
   started at the truth.
4. A late entry on the 1 h drive: the entry of the second at 80 % of the drive arrives 10
   entries late.
5. Over HTTP (uvicorn and its in-process worker on SQLite, loopback): one vehicle's 1 h drive in
   1 s batches; the lag from a batch's acknowledgement to the stored estimate reflecting it, at
   minute 5 and at minute 55.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import datetime
import gc
import importlib.metadata
import json
import os
import platform
import sqlite3
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

from bench.cli import bench_parser, progress, write_result
from bench.service import Connection, _start, _tree_cpu, wait_healthy
from singlelink.app import models, replay, storage
from singlelink.app.db import Database
from singlelink.app.estimation import Entry, SessionEstimator
from singlelink.app.server import free_port
from singlelink.app.worker import _texts
from singlelink.factors import simulation, solve_session
from singlelink.factors.incremental import IncrementalSmoother
from singlelink.factors.jsonsafe import jsonable
from singlelink.factors.trajectory import ate_statistics

ROOT = Path(__file__).resolve().parents[1]

SIGMA = 0.3  # range sigma of the drives and of the estimator, metres
WINDOW_S = 600.0  # the 10 min windows the per-update figures are taken over
MEMORY_CYCLE = 30  # updates over which a memory reading takes the largest (two hops)
TENANT = "default"  # the tenant of a server without keys
ROUNDS = 3  # alternated re-timings of the reference and each drive's last 10 min
LATE_AT = 0.8  # the late entry's second, as a fraction of the drive
LATE_BY = 10  # ... arrives this many entries late
AROUND = 10  # updates either side of the late one
INITS = ("coarse", "chained", "auto", "truth")
SOLVE_DURATIONS = (3600.0, 14400.0)
LATE_DURATION = 3600.0

# targets
GROWTH_MAX = 1.3  # p50 and p99 per update, longest drive vs the 10 min drive
P99_MAX_MS = 50.0
MEMORY_GROWTH_MAX = 1.2
RESTART_MAX_S = 2.0
INIT_RATIO_MAX = 1.2  # ATE auto / truth-initialised
LATE_MAX_MS = 200.0
LATE_ATE_MAX = 0.05  # relative to the in-order run
LAG_RATIO_MAX = 1.3  # minute 55 vs minute 5

KEY = "singlelink-dev-key"


# ------------------------------------------------------------------ drives


def drive_of(duration: float, seed: int) -> simulation.StreetGridDrive:
    return simulation.street_grid_drive(
        duration,
        seed,
        speed_mps=5.0,
        keyframe_hz=2.0,
        block_m=100.0,
        blocks=8,
        coverage_radius=30.0,
        sigma=SIGMA,
        vo_fraction=0.01,
    )


def entries_of(drive: simulation.StreetGridDrive) -> list[Entry]:
    """One entry per second of the drive (seq 1, 2, ...): that second's keyframes and ranges."""
    n = int(np.floor(drive.times[-1])) + 1
    entries = [Entry(w + 1) for w in range(n)]
    for t, p in zip(drive.times, drive.vo_n, strict=True):
        entries[int(t)].keyframes.append((float(t), float(p[0]), float(p[1]), float(p[2]), None))
    for t, sid, r in drive.range_rows:
        entries[int(t)].ranges.append((float(t), str(sid), float(r), None))
    return entries


def label(duration: float) -> str:
    if duration % 3600 == 0:
        return f"{duration / 3600:g} h"
    if duration % 60 == 0:
        return f"{duration / 60:g} min"
    return f"{duration:g} s"


def ate(traj: dict[float, np.ndarray | None], drive: simulation.StreetGridDrive) -> dict:
    """RMS and max position error of the stored trajectory's world poses vs the truth."""
    have = [(t, xy) for t, xy in traj.items() if xy is not None]
    times = np.array([t for t, _ in have], dtype=float)
    xy = np.array([p for _, p in have], dtype=float).reshape(-1, 2)
    stats = ate_statistics(times, xy, drive.times, drive.truth_w, max_dt=1e-9)
    nan = float("nan")
    return {
        "ate": nan if stats["rmse"] is None else stats["rmse"],
        "max": nan if stats["max"] is None else stats["max"],
        "with_world": stats["n"],
    }


def stats_ms(values: np.ndarray) -> dict:
    if not len(values):
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    return {
        "p50": float(np.percentile(values, 50)),
        "p99": float(np.percentile(values, 99)),
        "max": float(values.max()),
        "n": len(values),
    }


def load() -> float:
    return os.getloadavg()[0]


# ------------------------------------------------------------------ 1. per-update cost


def feed(entries: list[Entry], drive: simulation.StreetGridDrive) -> dict:
    """Fold ``entries`` (in list order) into one estimator, timing each worker pass."""
    estimator = SessionEstimator({}, SIGMA)
    ms = np.zeros(len(entries))
    parts = np.zeros((len(entries), 3))  # fold, output(), _texts
    rows = np.zeros(len(entries), dtype=int)
    resolved = np.zeros(len(entries), dtype=bool)
    traj: dict[float, np.ndarray | None] = {}
    checkpoint: tuple[int, str] | None = None
    first_checkpoint: tuple[int, str] | None = None  # the first after resolution
    window_checkpoint: tuple[int, str] | None = None  # the last before the last 10 min
    out = None
    full_gc: list[tuple[int, float]] = []  # (update, ms) of the process's full collections
    gc_started = [0.0]

    def on_gc(phase: str, info: dict) -> None:
        if info["generation"] == 2:
            if phase == "start":
                gc_started[0] = time.perf_counter()
            else:
                full_gc.append((i, 1000.0 * (time.perf_counter() - gc_started[0])))

    gc.callbacks.append(on_gc)
    for i, entry in enumerate(entries):
        started = time.perf_counter()
        estimator.fold(entry, drive.stations_w, {})
        folded = time.perf_counter()
        out = estimator.output()
        produced = time.perf_counter()
        texts = _texts(out)
        done = time.perf_counter()
        ms[i] = 1000.0 * (done - started)
        parts[i] = 1000.0 * np.array([folded - started, produced - folded, done - produced])
        rows[i] = len(out.rows)
        resolved[i] = out.status == "resolved"
        for t, w, _, _ in out.rows:
            traj[float(t)] = None if w is None else np.array(w[:2], dtype=float)
        if texts[2] is not None:
            checkpoint = texts[2]
            first_checkpoint = first_checkpoint or checkpoint
            if checkpoint[0] <= len(entries) - WINDOW_S:
                window_checkpoint = checkpoint
    gc.callbacks.remove(on_gc)
    assert out is not None
    return {
        "parts": parts,
        "summary_chars": len(texts[0]),
        "full_gc": full_gc,
        "ms": ms,
        "rows": rows,
        "resolved": resolved,
        "traj": traj,
        "checkpoint": checkpoint,
        "first_checkpoint": first_checkpoint,
        "window_checkpoint": window_checkpoint,
        "summary": out.summary,
        "estimator": estimator,
    }


def resume_and_time(
    entries: list[Entry], checkpoint: tuple[int, str], drive: simulation.StreetGridDrive
) -> np.ndarray:
    """Per-update ms of the worker passes over the entries after ``checkpoint``, resumed from
    it (the same state as the uninterrupted run's)."""
    seq, text = checkpoint
    estimator = SessionEstimator.from_checkpoint(
        {}, SIGMA, seq, json.loads(text), drive.stations_w, {}
    )
    ms = []
    for entry in entries[seq:]:  # entry i has seq i + 1
        started = time.perf_counter()
        estimator.fold(entry, drive.stations_w, {})
        _texts(estimator.output())
        ms.append(1000.0 * (time.perf_counter() - started))
    return np.array(ms)


def relinearised_per_update(
    entries: list[Entry], checkpoint: tuple[int, str], drive: simulation.StreetGridDrive, last: int
) -> float:
    """Mean number of variables iSAM2 relinearised per update over the last ``last`` entries
    after ``checkpoint`` (an untimed replay): how much work the route's data asks for."""
    seq, text = checkpoint
    estimator = SessionEstimator.from_checkpoint(
        {}, SIGMA, seq, json.loads(text), drive.stations_w, {}
    )
    counts: list[int] = []
    original = IncrementalSmoother.update

    def counting(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        result = original(self, *args, **kwargs)
        counts.append(result.getVariablesRelinearized())
        return result

    todo = entries[seq:]
    IncrementalSmoother.update = counting  # type: ignore[method-assign]
    try:
        for i, entry in enumerate(todo):
            if i == len(todo) - last:
                counts.clear()
            estimator.fold(entry, drive.stations_w, {})
    finally:
        IncrementalSmoother.update = original  # type: ignore[method-assign]
    return float(sum(counts)) / max(1, min(last, len(todo)))


def interleaved(ref: tuple, entries: list[Entry], drive: simulation.StreetGridDrive, run: dict):
    """The reference drive's updates after resolution and this drive's last 10 min, each
    replayed from a checkpoint, alternately ``ROUNDS`` times: the host's speed drifts by tens
    of percent over minutes, which a comparison of passes run minutes apart cannot tell from a
    change in the work."""
    ref_entries, ref_checkpoint, ref_drive = ref
    if ref_checkpoint is None or run["window_checkpoint"] is None:
        return None
    a, b = [], []
    for _ in range(ROUNDS):
        a.append(stats_ms(resume_and_time(ref_entries, ref_checkpoint, ref_drive)))
        b.append(
            stats_ms(resume_and_time(entries, run["window_checkpoint"], drive)[-int(WINDOW_S) :])
        )
    med = lambda rs, k: float(np.median([r[k] for r in rs]))  # noqa: E731
    n_ref = len(ref_entries) - ref_checkpoint[0]
    return {
        "relinearised": relinearised_per_update(
            entries, run["window_checkpoint"], drive, int(WINDOW_S)
        ),
        "ref_relinearised": relinearised_per_update(ref_entries, ref_checkpoint, ref_drive, n_ref),
        "rounds": ROUNDS,
        "ref_p50": med(a, "p50"),
        "ref_p99": med(a, "p99"),
        "p50": med(b, "p50"),
        "p99": med(b, "p99"),
        "ref_p50_range": [min(r["p50"] for r in a), max(r["p50"] for r in a)],
        "p50_range": [min(r["p50"] for r in b), max(r["p50"] for r in b)],
    }


def per_update(duration: float, drive: simulation.StreetGridDrive, run: dict) -> dict:
    ms, resolved = run["ms"], run["resolved"]
    n = len(ms)
    first = int(np.argmax(resolved)) if resolved.any() else n
    window = int(WINDOW_S)
    after = slice(first + 1, min(n, first + 1 + window))
    last = slice(max(first + 1, n - window), n)
    bins = [
        {"from_s": lo, **stats_ms(ms[max(lo, first + 1) : lo + window])}
        for lo in range(0, n, window)
    ]
    in_gc = np.zeros(n, dtype=bool)
    in_gc[[i for i, _ in run["full_gc"]]] = True
    tail = ms[last][~in_gc[last]]
    return {
        "duration_s": duration,
        "full_gc_n": len(run["full_gc"]),
        "full_gc_max_ms": max((g for _, g in run["full_gc"]), default=float("nan")),
        "last_10min_max_without_full_gc": float(tail.max()) if len(tail) else float("nan"),
        "keyframes": len(drive.times),
        "ranges": len(drive.range_rows),
        "resolved_at_s": float(first) if first < n else None,
        "resolving_ms": float(ms[first]) if first < n else None,
        "after_resolution": stats_ms(ms[after]),
        "last_10min": stats_ms(ms[last]),
        "max_ms": float(ms.max()),
        "total_s": float(ms.sum() / 1000.0),
        "rows_per_update": float(run["rows"][last].mean()) if n > first + 1 else float("nan"),
        "rows_per_update_all": float(run["rows"].mean()),
        "last_10min_p50_fold_output_texts": np.median(run["parts"][last], axis=0).tolist(),
        "after_resolution_p50_fold_output_texts": np.median(run["parts"][after], axis=0).tolist(),
        "stations_in_summary": len(run["summary"].get("anchors", [])),
        "summary_kib": run["summary_chars"] / 1024.0,
        **ate(run["traj"], drive),
        "ignored": run["summary"].get("ignored"),
        "bins_10min": bins,
    }


def memory_pass(entries: list[Entry], drive: simulation.StreetGridDrive) -> dict:
    """The same worker passes under tracemalloc: the memory the estimator holds (Python and
    numpy allocations; GTSAM's C++ heap is not traced) and the peak during the drive.

    The held state swings with the smoother's window (30 s of keyframes plus up to one hop
    before each marginalisation), so each reading is the largest traced memory, after
    ``gc.collect()``, over the ``MEMORY_CYCLE`` updates ending at 10 min, 1 h, 4 h and the end.
    """
    n = len(entries)
    marks = sorted({m for m in (600, 3600, 14400) if m < n} | {n})
    at: dict[int, float] = {}
    windows: list[int] = []
    gc.collect()
    started = time.perf_counter()
    tracemalloc.start()
    try:
        estimator = SessionEstimator({}, SIGMA)
        for entry in entries:
            estimator.fold(entry, drive.stations_w, {})
            _texts(estimator.output())
            mark = next((m for m in marks if m - MEMORY_CYCLE < entry.seq <= m), None)
            if mark is not None:
                gc.collect()
                at[mark] = max(at.get(mark, 0.0), tracemalloc.get_traced_memory()[0])
                if mark == n and estimator.online is not None and estimator.online.fusion:
                    windows.append(len(estimator.online.fusion.window))
        peak = tracemalloc.get_traced_memory()[1]
        del estimator
        gc.collect()
        residue = tracemalloc.get_traced_memory()[0]  # caches outside the estimator
    finally:
        tracemalloc.stop()
    return {
        "held_kib": (at[n] - residue) / 1024.0,
        "traced_kib": at[n] / 1024.0,
        "peak_kib": peak / 1024.0,
        "during_kib": {label(float(m)): at[m] / 1024.0 for m in marks if m < n},
        "window_keyframes": [min(windows, default=0), max(windows, default=0)],
        "wall_s": time.perf_counter() - started,
    }


# ------------------------------------------------------------------ 2. restart


def restart(entries: list[Entry], drive: simulation.StreetGridDrive, run: dict) -> dict:
    if run["checkpoint"] is None:
        return {"checkpoint_seq": None}
    seq, text = run["checkpoint"]
    after = [e for e in entries if e.seq > seq]
    started = time.perf_counter()
    state = json.loads(text)
    estimator = SessionEstimator.from_checkpoint({}, SIGMA, seq, state, drive.stations_w, {})
    for entry in after:
        estimator.fold(entry, drive.stations_w, {})
    out = estimator.output()
    took = time.perf_counter() - started
    a = np.array(out.summary["current"]["pose"], dtype=float)
    b = np.array(run["summary"]["current"]["pose"], dtype=float)
    return {
        "checkpoint_seq": seq,
        "refolded": len(after),
        "checkpoint_kib": len(text) / 1024.0,
        "restart_s": took,
        "pose_diff": float(np.max(np.abs(a - b))),
    }


# ------------------------------------------------------------------ 3. whole-drive solve


def whole_drive(drive: simulation.StreetGridDrive) -> list[dict]:
    rows = [(t, sid, r, SIGMA) for t, sid, r in drive.range_rows]
    out = []
    for init in INITS:
        kwargs: dict[str, Any] = (
            {"initial_poses_w": drive.truth_w} if init == "truth" else {"initialization": init}
        )
        started = time.perf_counter()
        res = solve_session(
            drive.times, drive.vo_n, rows, drive.stations_w, covariances=False, **kwargs
        )
        took = time.perf_counter() - started
        nan = {"rmse": float("nan"), "max": float("nan")}
        stats = (
            ate_statistics(drive.times, res.world_poses, drive.times, drive.truth_w)
            if res.status == "resolved"
            else nan
        )
        out.append(
            {
                "init": init,
                "status": res.status,
                "ate": stats["rmse"],
                "max": stats["max"],
                "wall_s": took,
            }
        )
        print(f"  solve_session {init}: {out[-1]}", flush=True)
    return out


# ------------------------------------------------------------------ 4. late entry


def late_batch(entries: list[Entry], drive: simulation.StreetGridDrive, in_order: dict) -> dict:
    late = int(LATE_AT * drive.meta["duration_s"])
    order = [w for w in range(len(entries)) if w != late]
    order.insert(order.index(late + LATE_BY) + 1, late)
    arrived = [dataclasses.replace(entries[w], seq=i + 1) for i, w in enumerate(order)]
    run = feed(arrived, drive)
    p = order.index(late)
    around = slice(p - AROUND, p + AROUND + 1)
    ref = slice(late - AROUND, late + AROUND + 1)
    late_ate, ref_ate = ate(run["traj"], drive), ate(in_order["traj"], drive)
    return {
        "late_second": late,
        "arrived_after": late + LATE_BY,
        "late_ms": float(run["ms"][p]),
        "around_max_ms": float(run["ms"][around].max()),
        "in_order_around_max_ms": float(in_order["ms"][ref].max()),
        "ate": late_ate["ate"],
        "max": late_ate["max"],
        "in_order_ate": ref_ate["ate"],
        "ate_change": late_ate["ate"] / ref_ate["ate"] - 1.0,
        "ignored": run["summary"].get("ignored"),
        "in_order_ignored": in_order["summary"].get("ignored"),
    }


# ------------------------------------------------------------------ 5. HTTP


def log_read_ms(db: Database, session: str, log_seq: int, reps: int = 20) -> float:
    """Median time of the worker's read of a session's newest two log entries
    (``storage.load_log(after_seq=log_seq - 2)``, what a pass does for a cached session)."""
    took = []
    with db.read() as s:
        key = storage.get_session(s, TENANT, session).session_id  # the client id's key
        for _ in range(reps):
            started = time.perf_counter()
            storage.load_log(s, key, after_seq=max(0, log_seq - 2))
            took.append(1000.0 * (time.perf_counter() - started))
    return float(np.median(took))


def query_plan(path: Path) -> list[str]:
    """SQLite's plan for the worker's log read of keyframes and ranges."""
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        plans = []
        for model in (models.Keyframe, models.Range):
            sql = str(storage._LOG_ROWS[model])
            rows = con.execute("EXPLAIN QUERY PLAN " + sql, {"sid": "", "after": 0, "upto": 0})
            plans += [str(r[-1]) for r in rows]
        return plans
    finally:
        con.close()


async def _upload(
    base: str, db: Database, drive: simulation.StreetGridDrive, args: argparse.Namespace
) -> dict:
    host, port = base.rsplit("//", 1)[1].split(":")
    conn = Connection(host, int(port))
    for sid, xy in drive.stations_w.items():
        await conn.request("PUT", f"/v1/stations/{sid}", {"x": xy[0], "y": xy[1]})
    _, created = await conn.request("POST", "/v1/vehicles/veh-long/sessions", {})
    session = created["session_id"]
    rows = [(t, sid, r, SIGMA) for t, sid, r in drive.range_rows]
    batches = list(replay.batches(drive.times, drive.vo_n, rows, 1.0))
    duration = drive.meta["duration_s"]
    windows = {"minute 5": 300.0, f"minute {(duration - 300) / 60:g}": duration - 300.0}
    measured: dict[str, list[dict]] = {name: [] for name in windows}
    log_read: dict[str, float] = {}
    poll = args.poll_ms / 1000.0
    post_ms: list[float] = []
    pauses: list[int] = []  # drive seconds at which the client waited for the server
    paused_s, known, last_seq, checks = 0.0, 0, 0, 0

    async def estimate() -> dict:
        return (await conn.request("GET", f"/v1/sessions/{session}/estimate"))[1]

    t_start = time.monotonic()
    t0 = t_start  # the schedule: window w is due at t0 + w / rtf
    for b in batches:
        w = int(b.body["batch_id"][2:])
        name = next(
            (
                k
                for k, s in windows.items()
                if s <= w and len(measured[k]) < args.lag_batches and w < s + 600
            ),
            None,
        )
        if name is not None and not measured[name]:
            while (await estimate())["log_seq"] < last_seq:  # start from a caught-up server
                await asyncio.sleep(poll)
            log_read[name] = log_read_ms(db, session, last_seq)
        delay = t0 + w / args.rtf - time.monotonic()
        if delay > 0 and name is None:
            await asyncio.sleep(delay)
        sent = time.perf_counter()
        _, ack = await conn.request("POST", f"/v1/sessions/{session}/{b.path}", b.body)
        acked, acked_wall = time.perf_counter(), time.time()
        post_ms.append(1000.0 * (acked - sent))
        last_seq = ack["log_seq"]
        if name is not None:
            while True:
                est = await estimate()
                if est["log_seq"] >= last_seq:
                    break
                await asyncio.sleep(poll)
            seen = time.perf_counter()
            measured[name].append(
                {
                    "poll_ms": 1000.0 * (seen - acked),
                    "stored_ms": 1000.0 * max(0.0, est["computed_at"] - acked_wall),
                    "solve_ms": est["solve_ms"],
                }
            )
            known = est["log_seq"]
            t0 = time.monotonic() - w / args.rtf  # the schedule resumes from here
        elif last_seq - known > args.ahead:  # maybe too far ahead: look
            checks += 1
            known = (await estimate())["log_seq"]
            if last_seq - known > args.ahead:  # the server is behind: wait for it
                pauses.append(w)
                pause_from = time.monotonic()
                while last_seq - known > args.ahead // 2:
                    await asyncio.sleep(poll)
                    known = (await estimate())["log_seq"]
                paused_s += time.monotonic() - pause_from
                t0 += time.monotonic() - pause_from
    upload_s = time.monotonic() - t_start
    while (final := await estimate())["log_seq"] < last_seq:
        await asyncio.sleep(poll)
    conn.close()
    return {
        "session_id": session,
        "batches": len(batches),
        "upload_s": upload_s,
        "effective_rtf": duration / upload_s,
        "pauses": len(pauses),
        "pause_at_s": pauses,
        "backlog_checks": checks,
        "paused_s": paused_s,
        "post_p50": float(np.percentile(post_ms, 50)),
        "post_p99": float(np.percentile(post_ms, 99)),
        "final_status": final["status"],
        "log_seq": final["log_seq"],
        "windows": {
            name: {
                "from_s": windows[name],
                "n": len(v),
                "poll_p50": float(np.percentile([x["poll_ms"] for x in v], 50)),
                "poll_max": float(max(x["poll_ms"] for x in v)),
                "stored_p50": float(np.percentile([x["stored_ms"] for x in v], 50)),
                "stored_max": float(max(x["stored_ms"] for x in v)),
                "solve_ms_mean": float(np.mean([x["solve_ms"] or 0.0 for x in v])),
                "log_read_ms": log_read.get(name),
            }
            for name, v in measured.items()
        },
    }


def http_lag(drive: simulation.StreetGridDrive, args: argparse.Namespace) -> dict:
    with tempfile.TemporaryDirectory(prefix="singlelink-longdrive-") as tmp:
        env = {
            **os.environ,
            "SINGLELINK_DATA_DIR": tmp,
            "SINGLELINK_WORKER_THREADS": "1",
            "SINGLELINK_WORKER_POLL_S": "0.2",
            "SINGLELINK_DEFAULT_RANGE_SIGMA": str(SIGMA),
        }
        env.pop("DATABASE_URL", None)
        env.pop("SINGLELINK_DATABASE_URL", None)
        port = free_port()
        cmd = [sys.executable, "-m", "singlelink.app.cli", "serve", "--port", str(port)]
        proc = _start(cmd + ["--log-level", "warning", "--workers", "1"], env)
        try:
            base = f"http://127.0.0.1:{port}"
            wait_healthy(base, [proc])
            db = Database(f"sqlite:///{(Path(tmp) / 'singlelink.db').as_posix()}")
            try:
                cpu0, wall0 = _tree_cpu(proc.pid), time.monotonic()
                out = asyncio.run(_upload(base, db, drive, args))
                out["server_cpu_cores"] = (_tree_cpu(proc.pid) - cpu0) / (time.monotonic() - wall0)
                out["log_read_end_ms"] = log_read_ms(db, out["session_id"], out["log_seq"])
                out["query_plan"] = query_plan(Path(tmp) / "singlelink.db")
            finally:
                db.dispose()
        finally:
            proc.terminate()
            proc.wait(30)
    return out


# ------------------------------------------------------------------ report


def verdict(ok: bool | None) -> str:
    if ok is None:
        return "n/a"
    return "met" if ok else "**missed**"


def _f(x: float | None, fmt: str = ".2f") -> str:
    return "n/a" if x is None or not np.isfinite(x) else format(x, fmt)


def _x(ratio: float) -> str:
    return "n/a" if not np.isfinite(ratio) else f"{ratio:.2f}x"


def _ignored(d: dict | None) -> str:
    return "n/a" if not d else f"{d.get('keyframes', 0)} keyframes, {d.get('ranges', 0)} ranges"


def write(results: dict, args: argparse.Namespace) -> None:
    out = Path(args.output)
    lines = [
        "# Long drives: per-update cost, memory, restart, whole-drive solve, late batch, "
        "service lag",
        "",
        "Street-grid drives (`factors.simulation.street_grid_drive`, seed "
        f"{args.seed}): 5 m/s, keyframes at",
        "2 Hz, an 8 x 8 grid of 100 m blocks with a station at every intersection (81), 30 m",
        "coverage (dead zones between intersections), range sigma 0.3 m, VO 1 %. The estimator",
        "is the service's (`app.estimation.SessionEstimator`, default options: fixed-lag",
        "smoothing over 30 s once resolved), fed 1 s log entries; one update is what the",
        "worker does per pass: fold the entry, `output()`, serialise what it stores",
        "(`app.worker._texts`).",
        "",
        f"Command: `{results['command']}` ({results['date']}; {results['machine']}).",
        "",
    ]
    ref = results.get("reference")
    # part 1
    lines += [
        "## 1. Per-update cost, stored trajectory, memory",
        "",
        "Per-update times in ms over the first 10 min after the resolving update (excluded)"
        " and over",
        "the last 10 min of the drive (for the 10 min drive both are what follows resolution).",
        f"Growth = last 10 min p50, p99 / those of the {label(ref) if ref else 'n/a'} drive."
        f" Targets: p99 <= {P99_MAX_MS:g} ms; growth <= {GROWTH_MAX}x at the longest drive.",
        "Full GCs: the interpreter's generation-2 collections that fell inside an update (the",
        "benchmark process's whole heap is scanned, whatever the estimator holds).",
        "ATE over every keyframe with a stored world pose, metres, no alignment.",
        "",
        "| drive | keyframes / ranges | resolved at s (resolving update ms) "
        "| after resolution p50 / p99 / max ms | last 10 min p50 / p99 / max ms "
        "| growth p50, p99 | target | full GCs in the drive (longest ms) | rows / update "
        "| ATE m | max error m | keyframes with world pose |",
        "|---|---|---|---|---|---|---|---|---:|---:|---:|---|",
    ]
    parts = results["per_update"]
    base = next((p for p in parts if p["duration_s"] == ref), None)
    longest = max(p["duration_s"] for p in parts) if parts else None
    for p in parts:
        a, z = p["after_resolution"], p["last_10min"]
        g50 = z["p50"] / base["last_10min"]["p50"] if base else float("nan")
        g99 = z["p99"] / base["last_10min"]["p99"] if base else float("nan")
        ok = bool(z["p99"] <= P99_MAX_MS)
        if p["duration_s"] == longest and base is not None and p is not base:
            ok = ok and g50 <= GROWTH_MAX and g99 <= GROWTH_MAX
        lines.append(
            f"| {label(p['duration_s'])} | {p['keyframes']} / {p['ranges']} "
            f"| {_f(p['resolved_at_s'], '.0f')} ({_f(p['resolving_ms'], '.0f')}) "
            f"| {_f(a['p50'])} / {_f(a['p99'], '.1f')} / {_f(a['max'], '.1f')} "
            f"| {_f(z['p50'])} / {_f(z['p99'], '.1f')} / {_f(z['max'], '.1f')} "
            f"| {_x(g50)}, {_x(g99)} | {verdict(ok)} "
            f"| {p['full_gc_n']} ({_f(p['full_gc_max_ms'], '.0f')}) "
            f"| {_f(p['rows_per_update'], '.1f')} "
            f"| {_f(p['ate'], '.3f')} | {_f(p['max'], '.2f')} "
            f"| {p['with_world']} / {p['keyframes']} |"
        )
    timed = [p for p in parts if p.get("interleaved")]
    if timed:
        lines += [
            "",
            "Re-timed, interleaved: the same updates replayed from checkpoints (the state is the",
            "uninterrupted run's), the reference drive's after resolution and each drive's last",
            f"10 min alternately, {ROUNDS} rounds, medians. On this machine the speed of the same",
            "work drifts by tens of percent over minutes, so passes run minutes apart (the table",
            "above) mix that drift into the growth; alternating the two within seconds does not.",
            "",
            "| drive | last 10 min p50 / p99 ms | reference p50 / p99 ms, same rounds "
            "| growth p50, p99 | target | p50 over the rounds: drive; reference "
            "| variables relinearised per update: drive; reference |",
            "|---|---|---|---|---|---|---|",
        ]
        for p in timed:
            r = p["interleaved"]
            g50, g99 = r["p50"] / r["ref_p50"], r["p99"] / r["ref_p99"]
            ok = bool(r["p99"] <= P99_MAX_MS)
            if p["duration_s"] == longest:
                ok = ok and g50 <= GROWTH_MAX and g99 <= GROWTH_MAX
            lines.append(
                f"| {label(p['duration_s'])} | {r['p50']:.2f} / {r['p99']:.1f} "
                f"| {r['ref_p50']:.2f} / {r['ref_p99']:.1f} | {_x(g50)}, {_x(g99)} "
                f"| {verdict(ok)} | {r['p50_range'][0]:.2f}-{r['p50_range'][1]:.2f}; "
                f"{r['ref_p50_range'][0]:.2f}-{r['ref_p50_range'][1]:.2f} "
                f"| {r.get('relinearised', float('nan')):.1f}; "
                f"{r.get('ref_relinearised', float('nan')):.1f} |"
            )
    lines += [
        "",
        "Where the last 10 min's update goes (p50 of each step, ms), and what the stored summary",
        "holds at the end (one anchor entry per station heard so far: O(stations), not O(drive)):",
        "",
        "| drive | fold | output() | _texts | stations in the summary | summary JSON KiB |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for p in parts:
        f, o, t = p["last_10min_p50_fold_output_texts"]
        lines.append(
            f"| {label(p['duration_s'])} | {f:.2f} | {o:.2f} | {t:.2f} "
            f"| {p['stations_in_summary']} | {p['summary_kib']:.1f} |"
        )
    mem = results["memory"]
    if mem:
        mbase = mem.get(str(ref)) if ref else None
        lines += [
            "",
            "Memory, a separate pass under `tracemalloc` (which slows it down). Traced: the traced",
            "memory after `gc.collect()`, the largest over the "
            f"{MEMORY_CYCLE} updates up to 10 min, 1 h, 4 h and the end",
            "of the drive (the held state swings with the smoother's window, 30 s plus up to one",
            "15 s hop before each marginalisation). Held: the end's figure minus what stays traced",
            "once the estimator is deleted (module caches). `tracemalloc` sees Python and numpy",
            "allocations, not GTSAM's C++ heap (whose state is the window's graph, rebuilt at",
            "every marginalisation; the window's keyframes over the last updates are given).",
            f"Target: longest drive <= {MEMORY_GROWTH_MAX}x the "
            f"{label(ref) if ref else 'n/a'} drive (held) and <= {MEMORY_GROWTH_MAX}x its own",
            "10 min figure (traced).",
            "",
            f"| drive | held at end KiB | vs {label(ref) if ref else 'reference'} drive "
            "| traced during the drive KiB | end / 10 min (traced) | target "
            "| traced peak KiB | window keyframes | pass wall s |",
            "|---|---:|---:|---|---:|---|---:|---:|---:|",
        ]
        mlongest = max(float(k) for k in mem)
        for key, m in mem.items():
            ratio = m["held_kib"] / mbase["held_kib"] if mbase else float("nan")
            marks = {**m["during_kib"], "end": m["traced_kib"]}
            own = m["traced_kib"] / marks["10 min"] if "10 min" in marks else float("nan")
            ok = None
            if float(key) == mlongest and mbase is not None and m is not mbase:
                ok = ratio <= MEMORY_GROWTH_MAX and bool(own <= MEMORY_GROWTH_MAX)
            during = ", ".join(f"{k}: {v:.0f}" for k, v in marks.items())
            wmin, wmax = m["window_keyframes"]
            lines.append(
                f"| {label(float(key))} | {m['held_kib']:.0f} | {_x(ratio)} | {during} "
                f"| {_x(own)} | {verdict(ok)} | {m['peak_kib']:.0f} "
                f"| {wmin}-{wmax} | {m['wall_s']:.0f} |"
            )
    # part 2
    lines += [
        "",
        "## 2. Restart from the last checkpoint",
        "",
        "At the end of each drive: the last checkpoint the outputs produced, through JSON text as",
        "stored; timed: `json.loads`, `SessionEstimator.from_checkpoint`, folding the entries "
        "after",
        "its sequence number, `output()`. Pose difference: max abs difference of the final",
        "`summary.current.pose` (x, y m, phi rad) from the uninterrupted run's.",
        f"Target: <= {RESTART_MAX_S:g} s at the longest drive.",
        "",
        "| drive | checkpoint at entry | entries refolded | checkpoint KiB | restart ms "
        "| max abs pose difference | target |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for key, r in results["restart"].items():
        if r.get("checkpoint_seq") is None:
            lines.append(f"| {label(float(key))} | none | - | - | - | - | n/a |")
            continue
        lines.append(
            f"| {label(float(key))} | {r['checkpoint_seq']} | {r['refolded']} "
            f"| {r['checkpoint_kib']:.1f} | {1000.0 * r['restart_s']:.1f} "
            f"| {r['pose_diff']:.2e} | {verdict(r['restart_s'] <= RESTART_MAX_S)} |"
        )
    # part 3
    lines += [
        "",
        "## 3. Whole-drive `solve_session`",
        "",
        "`factors.solve_session(times, vo_n, rows with sigma 0.3, stations_w, covariances=False)`",
        "with `initialization` coarse, chained, auto (the default) and started at the truth",
        f"(`initial_poses_w=truth_w`). Target: ATE auto / truth <= {INIT_RATIO_MAX}.",
        "",
        "| drive | initialisation | status | ATE m | max error m | wall s | auto / truth "
        "| target |",
        "|---|---|---|---:|---:|---:|---:|---|",
    ]
    for key, runs in results["solve"].items():
        by = {r["init"]: r for r in runs}
        ratio = by["auto"]["ate"] / by["truth"]["ate"]
        for r in runs:
            is_auto = r["init"] == "auto"
            lines.append(
                f"| {label(float(key))} | {r['init']} | {r['status']} | {_f(r['ate'], '.3f')} "
                f"| {_f(r['max'])} | {r['wall_s']:.1f} "
                f"| {_f(ratio) if is_auto else ''} "
                f"| {verdict(ratio <= INIT_RATIO_MAX) if is_auto else ''} |"
            )
    # part 4
    lb = results.get("late")
    lines += ["", "## 4. A late entry", ""]
    if lb:
        lines += [
            f"The {label(LATE_DURATION)} drive fed as in part 1, but the entry of second "
            f"{lb['late_second']} (80 % of the",
            f"drive) arrives after that of second {lb['arrived_after']} ({LATE_BY} entries late;"
            " sequence numbers",
            f"follow arrival). Around: the {2 * AROUND + 1} updates from {AROUND} before to "
            f"{AROUND} after the late one.",
            f"Targets: max <= {LATE_MAX_MS:g} ms; stored trajectory ATE within "
            f"{100 * LATE_ATE_MAX:g} % of the in-order run.",
            "",
            "| late update ms | max around ms (in order: same seconds) | target "
            "| ATE m late / in order | change | target | ignored (late run) "
            "| ignored (in order) |",
            "|---:|---|---|---|---:|---|---|---|",
            f"| {lb['late_ms']:.1f} | {lb['around_max_ms']:.1f} "
            f"({lb['in_order_around_max_ms']:.1f}) "
            f"| {verdict(lb['around_max_ms'] <= LATE_MAX_MS)} "
            f"| {lb['ate']:.4f} / {lb['in_order_ate']:.4f} | {100 * lb['ate_change']:+.2f} % "
            f"| {verdict(abs(lb['ate_change']) <= LATE_ATE_MAX)} | {_ignored(lb['ignored'])} "
            f"| {_ignored(lb['in_order_ignored'])} |",
        ]
    else:
        lines.append(f"Not run: the {label(LATE_DURATION)} drive is not in `--durations`.")
    # part 5
    h = results.get("http")
    lines += ["", "## 5. Estimate lag through the service", ""]
    if h:
        names = list(h["windows"])
        w0, w1 = h["windows"][names[0]], h["windows"][names[1]]
        ratio_poll = w1["poll_p50"] / w0["poll_p50"]
        ratio_stored = w1["stored_p50"] / w0["stored_p50"] if w0["stored_p50"] > 0 else np.nan
        lines += [
            "`singlelink serve` (uvicorn, one process with its in-process worker, SQLite WAL,",
            "synchronous FULL, in a temporary directory) on loopback; one vehicle uploads its",
            f"{label(h['duration_s'])} drive as 1 s batches (keyframes, then ranges) on one"
            f" keep-alive connection,",
            f"paced at {args.rtf:g}x real time and pausing whenever more than {args.ahead}"
            " batches are ahead of",
            "the stored estimate's `log_seq`. For the first "
            f"{args.lag_batches} batches from each window's start the",
            "client waits for the estimate: `poll` is from the POST's acknowledgement to the"
            " first GET",
            f"`/v1/sessions/{{id}}/estimate` (every {args.poll_ms:g} ms) whose `log_seq` covers"
            " the batch; `stored`",
            "is from the acknowledgement to that estimate's `computed_at` (same clock: the server"
            " is",
            "local), i.e. without the polling's granularity. Before each window the server has"
            " caught up.",
            f"Target: minute-55 p50 / minute-5 p50 <= {LAG_RATIO_MAX}.",
            "",
            "| window | batches | poll p50 / max ms | stored p50 / max ms "
            "| worker solve_ms mean | worker log read ms |",
            "|---|---:|---|---|---:|---:|",
        ]
        for name in names:
            w = h["windows"][name]
            lines.append(
                f"| {name} (from t = {w['from_s']:.0f} s) | {w['n']} "
                f"| {w['poll_p50']:.1f} / {w['poll_max']:.1f} "
                f"| {w['stored_p50']:.1f} / {w['stored_max']:.1f} | {w['solve_ms_mean']:.1f} "
                f"| {_f(w.get('log_read_ms'))} |"
            )
        lines += [
            "",
            f"Ratio {names[1]} / {names[0]}, p50: poll {ratio_poll:.2f} "
            f"({verdict(ratio_poll <= LAG_RATIO_MAX)}), stored {_f(ratio_stored)} "
            f"({verdict(bool(ratio_stored <= LAG_RATIO_MAX))}); max: poll "
            f"{w1['poll_max'] / w0['poll_max']:.2f}, stored "
            f"{_f(w1['stored_max'] / w0['stored_max'] if w0['stored_max'] else np.nan)}.",
            "",
            f"Load: {h['batches']} batches in {h['upload_s']:.0f} s (the waits of the measured "
            f"windows included), effective {h['effective_rtf']:.1f}x real time; of "
            f"{h['backlog_checks']} looks at the backlog, {h['pauses']} found the stored estimate "
            f"more than {args.ahead} batches behind (waited {h['paused_s']:.1f} s); POST p50 / "
            f"p99 {h['post_p50']:.1f} / {h['post_p99']:.1f} ms; the server process used "
            f"{h['server_cpu_cores']:.2f} of a core over the run (one process: its requests and "
            "its worker share one interpreter lock, so 1.0 would be saturated); "
            f"final status {h['final_status']}.",
            "",
            "Worker log read: `storage.load_log` of the session's newest two entries (what a",
            "worker pass reads for a session whose estimator it holds), timed by the client on the",
            "server's database file once the server has caught up, median of 20: "
            + ", ".join(f"{n} {_f(h['windows'][n].get('log_read_ms'))} ms" for n in names)
            + f", end of the drive {_f(h.get('log_read_end_ms'))} ms. SQLite's plan for the "
            "keyframes and ranges reads: "
            + "; ".join(f"`{q}`" for q in h.get("query_plan", []))
            + ".",
        ]
    else:
        lines.append("Not run (`--skip-http`).")
    lines += ["", "## Notes", ""]
    lines += [f"- {n}" for n in results["notes"]]
    write_result(out, "\n".join(lines) + "\n", args.write)
    js = json.dumps(jsonable(results), indent=1) + "\n"
    write_result(out.with_suffix(".json"), js, args.write, echo=False)


def analysis(results: dict, args: argparse.Namespace) -> list[str]:
    """Notes computed from the figures (what moved, and where)."""
    notes = []
    parts = results["per_update"]
    ref = next((p for p in parts if p["duration_s"] == results["reference"]), None)
    top = parts[-1] if parts else None
    if top is not None and ref is not None and top is not ref:
        a, z = top["after_resolution"]["p50"], top["last_10min"]["p50"]
        fa, oa, ta = top["after_resolution_p50_fold_output_texts"]
        fz, oz, tz = top["last_10min_p50_fold_output_texts"]
        fr, orr, tr = ref["last_10min_p50_fold_output_texts"]
        notes.append(
            f"Per-update cost by step: within the {label(top['duration_s'])} drive's single pass "
            f"the p50 goes from {a:.2f} ms (first 10 min after resolution) to {z:.2f} ms (last "
            f"10 min); fold {fa:.2f} -> {fz:.2f}, output() {oa:.2f} -> {oz:.2f}, _texts "
            f"{ta:.2f} -> {tz:.2f} (the {label(ref['duration_s'])} drive: fold {fr:.2f}, "
            f"output() {orr:.2f}, _texts {tr:.2f}). output() and _texts build and serialise the "
            "summary, whose anchor list has one entry per station heard "
            f"({ref['stations_in_summary']} after {label(ref['duration_s'])}, "
            f"{top['stations_in_summary']} at the end): they grow with the area covered, up to "
            "the grid's 81 stations, not with the drive's length."
        )
        r = top.get("interleaved")
        if r:
            notes.append(
                f"Host drift: the {label(ref['duration_s'])} drive's p50 was "
                f"{ref['last_10min']['p50']:.2f} ms in its own pass and "
                f"{r['ref_p50_range'][0]:.2f}-{r['ref_p50_range'][1]:.2f} ms when re-timed "
                f"beside the {label(top['duration_s'])} drive; the latter's last 10 min: "
                f"{top['last_10min']['p50']:.2f} ms in its pass, "
                f"{r['p50_range'][0]:.2f}-{r['p50_range'][1]:.2f} ms re-timed."
            )
            if "relinearised" in r:
                notes.append(
                    f"Route: iSAM2 relinearised {r['relinearised']:.1f} variables per update in "
                    f"the {label(top['duration_s'])} drive's last 10 min and "
                    f"{r['ref_relinearised']:.1f} in the {label(ref['duration_s'])} drive's "
                    "updates after resolution: the relinearisations follow the data (how far "
                    "the range corrections move the window's poses after each dead zone), "
                    "not the drive's length; the per-update time follows them."
                )
    with_gc = [p for p in parts if p["full_gc_n"]]
    if with_gc:
        notes.append(
            "Max figures: "
            + "; ".join(
                f"{label(p['duration_s'])}: {p['full_gc_n']} full GC(s), longest "
                f"{p['full_gc_max_ms']:.0f} ms"
                for p in with_gc
            )
            + ". These are the interpreter's generation-2 collections of the whole process heap"
            " (here the benchmark's, which holds the drive's entries; a worker's heap differs),"
            " not estimator work. The max columns cover only the two 10 min windows."
        )
    for key, runs in results["solve"].items():
        by = {r["init"]: r for r in runs}
        if by["truth"]["ate"] > min(r["ate"] for r in runs):
            best = min(runs, key=lambda r: r["ate"])
            notes.append(
                f"{label(float(key))} solve: started at the truth, LM ends at ATE "
                f"{by['truth']['ate']:.3f} m, not the lowest ({best['init']}: "
                f"{best['ate']:.3f} m): with noisy data the cost's minimum is not the truth, and "
                "LM started there ends at another nearby stationary point; a ratio auto / truth "
                "below 1 means auto did at least as well as that start."
            )
    h = results.get("http")
    if h:
        notes.append(
            f"HTTP: the poll figures are mostly the {args.poll_ms:g} ms poll period (the first "
            "GET right after the acknowledgement usually precedes the worker's store); the "
            "stored figures, on the server's `computed_at`, show the work itself."
        )
    return notes


# ------------------------------------------------------------------ main


def main() -> None:
    parser = bench_parser(__doc__)
    parser.add_argument(
        "--durations",
        default="600,3600,14400,28800",
        help="drive lengths, seconds, comma-separated (default %(default)s): parts 1 and 2 on "
        "each, part 3 on the 1 h and 4 h drives, part 4 on the 1 h drive, when present",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="simulation seed of every drive (default %(default)s)"
    )
    parser.add_argument(
        "--memory-durations",
        default=None,
        help="durations to run the (slow) tracemalloc pass on, comma-separated (default: the "
        "10 min and the longest drive; the latter also records 10 min, 1 h and 4 h)",
    )
    parser.add_argument("--skip-http", action="store_true", help="skip part 5 (the service)")
    parser.add_argument(
        "--http-duration",
        type=float,
        default=3600.0,
        help="drive length over HTTP, s (default %(default)s)",
    )
    parser.add_argument(
        "--rtf",
        type=float,
        default=20.0,
        help="HTTP upload pace, x real time (default %(default)s)",
    )
    parser.add_argument(
        "--ahead",
        type=int,
        default=20,
        help="HTTP: pause while more batches than this are ahead of the stored estimate "
        "(default %(default)s)",
    )
    parser.add_argument(
        "--lag-batches",
        type=int,
        default=30,
        help="HTTP: batches measured per window (default %(default)s)",
    )
    parser.add_argument(
        "--poll-ms",
        type=float,
        default=20.0,
        help="HTTP: estimate poll period, ms (default %(default)s)",
    )
    parser.add_argument(
        "--output",
        default=None,
        help="markdown file for --write (default bench/results/longdrive.md); the figures go "
        "to the same name with .json",
    )
    args = parser.parse_args()
    args.output = args.output or str(ROOT / "bench" / "results" / "longdrive.md")
    durations = sorted({float(d) for d in args.durations.split(",") if d.strip()})
    if not durations:
        parser.error("--durations: give at least one")
    reference = 600.0 if 600.0 in durations else durations[0]
    if args.memory_durations is None:
        mem_durations = sorted({reference, durations[-1]})
    else:
        mem_durations = sorted({float(d) for d in args.memory_durations.split(",") if d.strip()})
    results: dict[str, Any] = {
        "command": " ".join(["python -m bench.longdrive", *sys.argv[1:]]),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d"),
        "machine": f"{os.cpu_count()} cores, Python {platform.python_version()}, "
        f"GTSAM {importlib.metadata.version('gtsam')}, one benchmark at a time",
        "reference": reference,
        "per_update": [],
        "memory": {},
        "restart": {},
        "solve": {},
        "late": None,
        "http": None,
        "load": {},
        "notes": [],
    }
    ref: tuple | None = None
    for duration in progress([reference] + [d for d in durations if d != reference], desc="drives"):
        drive = drive_of(duration, args.seed)
        entries = entries_of(drive)
        results["load"][f"timing {label(duration)}"] = load()
        run = feed(entries, drive)
        part = per_update(duration, drive, run)
        if ref is None:
            ref = (entries, run["first_checkpoint"], drive)
        else:
            results["load"][f"re-timing {label(duration)}"] = load()
            part["interleaved"] = interleaved(ref, entries, drive, run)
        results["per_update"].append(part)
        results["per_update"].sort(key=lambda p: p["duration_s"])
        print(label(duration), {k: v for k, v in part.items() if k != "bins_10min"}, flush=True)
        results["restart"][str(duration)] = restart(entries, drive, run)
        print("  restart", results["restart"][str(duration)], flush=True)
        if duration == LATE_DURATION:
            results["late"] = late_batch(entries, drive, run)
            print("  late", results["late"], flush=True)
        del run
        gc.collect()
        if duration in SOLVE_DURATIONS:
            results["load"][f"solve {label(duration)}"] = load()
            results["solve"][str(duration)] = whole_drive(drive)
        if duration in mem_durations:
            results["load"][f"memory {label(duration)}"] = load()
            results["memory"][str(duration)] = memory_pass(entries, drive)
            print("  memory", results["memory"][str(duration)], flush=True)
    if not args.skip_http:
        drive = drive_of(args.http_duration, args.seed)
        results["load"]["http"] = load()
        results["http"] = {"duration_s": args.http_duration, **http_lag(drive, args)}
        print("http", results["http"], flush=True)
    notes = results["notes"]
    skipped = [label(d) for d in (3600.0, 14400.0, 28800.0) if d not in durations]
    if skipped:
        notes.append(f"Not run: the {', '.join(skipped)} drive(s) (not in `--durations`).")
    no_mem = [label(d) for d in durations if d not in mem_durations]
    if no_mem:
        marks = [label(m) for m in (600.0, 3600.0, 14400.0) if m < mem_durations[-1]]
        notes.append(
            f"Memory pass not run separately on the {', '.join(no_mem)} drive(s) (tracemalloc "
            "slows a pass several times)"
            + (
                f"; the pass on the {label(mem_durations[-1])} drive records its own "
                f"{', '.join(marks[:-1])} and {marks[-1]}."
                if len(marks) > 1
                else "."
            )
        )
    if args.skip_http:
        notes.append("Part 5 (HTTP) not run (`--skip-http`).")
    notes += analysis(results, args)
    notes.append(
        "Load average (1 min) at the start of each pass: "
        + ", ".join(f"{k} {v:.2f}" for k, v in results["load"].items())
        + " (the benchmark's own process counts about 1)."
    )
    write(results, args)


if __name__ == "__main__":
    main()
