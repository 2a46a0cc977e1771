"""What the pose event poll costs against the sessions each vehicle has had.

The event streams' poller reads the estimates stored since the last event it saw
(``storage.pose_events``); each is an event only when its session is its vehicle's newest (an
index seek on ``ix_sessions_vehicle`` per estimate read). On a SQLite file with 20 vehicles of
1 to 1,000 sessions each (every session estimated once), this times one poll of the newest 100
estimates (median of 50), beside the estimates a poll returns.

    python -m bench.event_poll [--sessions 1,100,1000] [--write]
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from bench.cli import bench_parser, progress, write_result
from singlelink.app import storage
from singlelink.app.db import Database

RESULTS = Path(__file__).resolve().parent / "results" / "event_poll.md"
VEHICLES = 20
NEWEST = 100  # estimates a poll reads


def poll_ms(sessions: int, repeats: int = 50) -> tuple[float, int]:
    """(median ms of one poll of the newest ``NEWEST`` estimates, events it returns)."""
    with tempfile.TemporaryDirectory(prefix="singlelink-events-") as tmp:
        db = Database(f"sqlite:///{tmp}/e.db")
        db.migrate()
        for k in range(sessions):  # oldest first: each vehicle's last session is its newest
            with db.write(durable=False) as s:
                ids = []
                for v in range(VEHICLES):
                    storage.create_session(s, "t", f"v{v}", f"v{v}-s{k}", None, None, None, {})
                    ids.append(storage.session_key("t", f"v{v}-s{k}"))
                for sid in ids:
                    storage.store_estimate(s, sid, 1, "no_fix", "{}", 1.0)
                storage.stamp_events(s, ids)
        with db.read() as s:
            after = storage.last_event(s) - NEWEST
        times, found = [], 0
        for _ in range(repeats):
            with db.read() as s:
                started = time.perf_counter()
                found = len(storage.pose_events(s, after, 1000))
                times.append(time.perf_counter() - started)
        db.dispose()
    return 1000.0 * float(np.median(times)), found


def main(argv: list[str] | None = None) -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--sessions", default="1,100,1000", help="sessions per vehicle")
    args = ap.parse_args(argv)
    lines = [
        "# Pose event poll against the sessions per vehicle",
        "",
        "Produced by `python -m bench.event_poll --write`. " + __doc__.split("\n\n")[1].strip(),
        "",
        f"| sessions per vehicle | sessions | poll of {NEWEST} estimates ms | events |",
        "|---:|---:|---:|---:|",
    ]
    for n in progress([int(x) for x in args.sessions.split(",")], desc="sessions"):
        ms, found = poll_ms(n)
        lines.append(f"| {n} | {n * VEHICLES} | {ms:.2f} | {found} |")
        print(lines[-1], flush=True)
    write_result(RESULTS, "\n".join(lines) + "\n", args.write)


if __name__ == "__main__":
    main()
