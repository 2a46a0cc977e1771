"""PostgreSQL's cost per vehicle-second under the service's load, and the fleet one server
would carry from it.

Starts a throwaway PostgreSQL (``tests.pg_cluster``, with ``pg_stat_statements``), runs
``bench.service``'s load against it (fleet uploads, SSE reads, each vehicle after one earlier
drive, two HTTP processes and ``singlelink worker --processes 2``), and reads the server's own
counters before and after the load: statements and rows (``pg_stat_statements``), WAL records
and bytes (``pg_stat_wal``), commits (``pg_stat_database``). Writes
``bench/results/pg_cost.md`` with ``--write``.

    python -m bench.pg_cost --vehicles 200 --write
"""

from __future__ import annotations

from typing import Any

import psycopg

from bench import service
from bench.cli import bench_parser, write_result
from singlelink.factors import simulation
from tests.pg_cluster import PgCluster

_COUNTERS = {
    "statements": "SELECT coalesce(sum(calls), 0) FROM pg_stat_statements",
    "rows": "SELECT coalesce(sum(rows), 0) FROM pg_stat_statements",
    "wal_records": "SELECT wal_records FROM pg_stat_wal",
    "wal_bytes": "SELECT wal_bytes FROM pg_stat_wal",
    "commits": "SELECT sum(xact_commit) FROM pg_stat_database",
}


def counters(url: str) -> dict[str, float]:
    """The server's cumulative counters now."""
    with psycopg.connect(url, autocommit=True) as conn:
        return {k: float(conn.execute(q).fetchone()[0]) for k, q in _COUNTERS.items()}  # type: ignore[index]


def run(vehicles: int, duration: float, warmup: float) -> dict[str, Any]:
    cluster = PgCluster()
    cluster.start(
        extra="-c shared_preload_libraries=pg_stat_statements -c pg_stat_statements.track=all"
    )
    try:
        db = f"{cluster.url}/postgres"
        with psycopg.connect(db, autocommit=True) as conn:
            conn.execute("CREATE EXTENSION IF NOT EXISTS pg_stat_statements")
        seen: dict[str, dict[str, float]] = {}
        service._STATIONS = simulation.two_station_drive(0, step_m=0.2).stations_w
        service._DRIVES[:] = [service._drive_batches(seed) for seed in range(8)]
        result = service.bench(
            vehicles, duration, warmup, "process", "FULL", 2, 1, 2, 0.0, "sse", "fleet", True,
            database_url=db, probe=lambda when: seen.__setitem__(when, counters(db)),
        )  # fmt: skip
    finally:
        cluster.remove()
    spent = {k: seen["end"][k] - seen["start"][k] for k in _COUNTERS}
    # the vehicles start over the first STAGGER_S seconds of the load
    vehicle_s = vehicles * (duration - service.STAGGER_S / 2.0)
    return {"result": result, "per_vehicle_s": {k: v / vehicle_s for k, v in spent.items()}}


def main() -> None:
    parser = bench_parser(__doc__)
    parser.add_argument("--vehicles", type=int, default=200)
    parser.add_argument("--duration", type=float, default=90.0)
    parser.add_argument("--warmup", type=float, default=45.0)
    parser.add_argument("--output", default="bench/results/pg_cost.md")
    args = parser.parse_args()
    out = run(args.vehicles, args.duration, args.warmup)
    per = out["per_vehicle_s"]
    r = out["result"]
    lines = [
        "# PostgreSQL's cost per vehicle-second",
        "",
        f"Command: `python -m bench.pg_cost --vehicles {args.vehicles} --duration "
        f"{args.duration:g} --warmup {args.warmup:g}` (a throwaway PostgreSQL 15 on loopback, "
        "fsync off; the load of `bench.service --ingest fleet --history --read sse` with two "
        "HTTP processes and `singlelink worker --processes 2`; counters over the whole load).",
        "",
        "| per vehicle-second | statements | rows | WAL records | WAL bytes | commits |",
        "|---|---:|---:|---:|---:|---:|",
        f"| {args.vehicles} vehicles | {per['statements']:.1f} | {per['rows']:.1f} "
        f"| {per['wal_records']:.1f} | {per['wal_bytes']:.0f} | {per['commits']:.2f} |",
        "",
        f"Service under that load: estimate lag p50 / p99 {r['lag_p50']:.2f} / "
        f"{r['lag_p99']:.2f} s, CPU cores HTTP, worker "
        f"{r['cpu_cores'][0]:.2f}, {r['cpu_cores'][1]:.2f}.",
        "",
    ]
    write_result(args.output, "\n".join(lines), args.write)


if __name__ == "__main__":
    main()
