"""Per-update cost of the service's estimator against the number of stations the tenant has.

The worker hands every log entry the tenant's station map (``stations_of``); the estimator
copies it (``OnlineSession.set_stations``, O(stations)) only when it is a new map object, and the
worker re-reads the map only when the tenant's station table changed. This measures the
estimator's per-entry cost on the 10 min street-grid drive with the grid's 81 stations plus N
unused far-away ones.

    python -m bench.station_count --write    # N = 0, 1,000, 10,000

A second table times what the worker does with the station table on SQLite: the check that it
has not changed (``storage.station_version``, once per tenant per pass) and a full re-read
(``storage.tenant_stations`` and ``stations_of``, only after a change), also with a fleet
estimate of every station (``storage.tenant_station_estimates``: the map is re-read after each
survey pass that stores an estimate).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from bench.cli import bench_parser, progress, write_result
from singlelink.app import storage
from singlelink.app.db import Database
from singlelink.app.estimation import Entry, SessionEstimator, stations_of
from singlelink.app.station_map import estimate_json
from singlelink.factors import StationObservations, simulation, survey_station

ROOT = Path(__file__).resolve().parents[1]


def run(extra: int, drive: simulation.StreetGridDrive) -> tuple[float, float]:
    """(p50, p99) ms of fold + output over the resolved updates, with ``extra`` stations."""
    stations = dict(drive.stations_w)
    stations.update({f"far-{i}": (1e6 + i, 1e6) for i in range(extra)})
    est = SessionEstimator({}, 0.3)
    rows = sorted(drive.range_rows)
    times, j, took = drive.times, 0, []
    for seq, lo in enumerate(range(int(times[-1]) + 1), start=1):
        sel = np.flatnonzero((times >= lo) & (times < lo + 1))
        batch = []
        while j < len(rows) and rows[j][0] < lo + 1:
            batch.append((*rows[j], None))
            j += 1
        kfs = [(float(times[i]), *map(float, drive.vo_n[i]), None) for i in sel]
        started = time.perf_counter()
        est.fold(Entry(seq, kfs, batch), stations, {})
        out = est.output()
        if out.status == "resolved":
            took.append(1000.0 * (time.perf_counter() - started))
    return float(np.percentile(took, 50)), float(np.percentile(took, 99))


def _estimate_json() -> str:
    """One station's fleet estimate as the survey job stores it (a located station)."""
    rng = np.random.default_rng(0)
    station, obs = np.array([20.0, -10.0]), []
    for k in range(4):
        along = np.linspace(-25.0, 25.0, 40)
        xy = (
            station
            + np.where(
                along[:, None] < 0,
                np.column_stack([along, 0 * along]),
                np.column_stack([0 * along, along]),
            )
            - 6.0 * (k + 1)
        )
        rho = np.hypot(*(xy - station).T) + rng.normal(0.0, 0.3, 40)
        obs.append(StationObservations("s", k, xy, 0.04 * np.eye(2), rho, np.full(40, 0.3)))
    return estimate_json(survey_station(obs))


def table_costs(count: int, repeats: int = 50) -> tuple[float, float, float]:
    """(check, re-read, re-read with every station's fleet estimate) median ms on a SQLite
    file holding ``count`` stations of one tenant."""
    with tempfile.TemporaryDirectory(prefix="singlelink-stations-") as tmp:
        db = Database(f"sqlite:///{tmp}/s.db")
        db.migrate()
        with db.write() as s:
            for i in range(count):
                storage.put_station(s, "t", f"s{i}", {"x": float(i), "y": 0.0})
        check, read = [], []
        for _ in range(repeats):
            with db.read() as s:
                started = time.perf_counter()
                storage.station_version(s, "t")
                check.append(time.perf_counter() - started)
                started = time.perf_counter()
                stations_of(storage.tenant_stations(s, "t"))
                read.append(time.perf_counter() - started)
        text = _estimate_json()
        with db.write() as s:  # every station estimated by the fleet, as the survey job does
            s.execute(
                storage._STATION_ESTIMATES.insert(),
                [
                    {"tenant": "t", "station_id": f"s{i}", "version": 1, "estimate_json": text,
                     "computed_at": 0.0}
                    for i in range(count)
                ],
            )  # fmt: skip
        full = []
        for _ in range(max(repeats // 5, 3)):
            with db.read() as s:
                started = time.perf_counter()
                stations_of(
                    storage.tenant_stations(s, "t"), storage.tenant_station_estimates(s, "t")
                )
                full.append(time.perf_counter() - started)
        db.dispose()
    return tuple(1000.0 * float(np.median(x)) for x in (check, read, full))  # type: ignore[return-value]


def main(argv: list[str] | None = None) -> None:
    parser = bench_parser(__doc__)
    parser.add_argument(
        "--extra", type=int, nargs="+", default=[0, 1000, 10000], help="unused stations added"
    )
    parser.add_argument(
        "--output",
        default=str(ROOT / "bench" / "results" / "station_count.md"),
        help="file for --write",
    )
    args = parser.parse_args(argv)
    drive = simulation.street_grid_drive(600.0, 0)
    lines = [
        "# Per-update cost against the tenant's station count\n\n",
        "Command: `python -m bench.station_count` (10 min street-grid drive, 2 Hz, fold + "
        "output per 1 s entry once resolved; the grid's 81 stations plus unused ones).\n\n",
        "| stations in the tenant | p50 ms | p99 ms |\n|---:|---:|---:|\n",
    ]
    for extra in progress(args.extra, desc="station counts"):
        p50, p99 = run(extra, drive)
        lines.append(f"| {81 + extra} | {p50:.2f} | {p99:.1f} |\n")
        print(lines[-1], end="", flush=True)
    lines += [
        "\nThe worker's station-table work on SQLite (median of 50; the check runs once per "
        "tenant per pass, the re-read only after the table changed):\n\n",
        "| stations in the tenant | check ms | re-read ms | re-read with the fleet's estimates ms "
        "|\n|---:|---:|---:|---:|\n",
    ]
    for extra in args.extra:
        check, read, full = table_costs(81 + extra)
        lines.append(f"| {81 + extra} | {check:.3f} | {read:.2f} | {full:.1f} |\n")
        print(lines[-1], end="", flush=True)
    write_result(args.output, "".join(lines), args.write)


if __name__ == "__main__":
    main()
