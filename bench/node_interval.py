"""Per-update cost of the service's estimator at 10 Hz keyframes against the drive's length.

``python -m bench.node_interval --write`` -> ``bench/results/node_interval.md``. The street-grid
drive (5 m/s, 10 Hz keyframes, a station every 100 m) is fed as 1 s batches through
``app.estimation.SessionEstimator`` exactly as the worker folds them (fold, output, the JSON
texts), with the default ``node_interval_s`` (a pose variable every 0.5 s) and with 0 (a
variable per keyframe). For each drive length: the per-update time over the drive's last 300 s
(mean, p50, p99), the smoother's variables and keyframes in its window at the end, and the ATE of
the stored rows. The per-update figures should not grow with the drive's length.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bench.cli import bench_parser, progress, write_result
from singlelink.app import replay
from singlelink.app.estimation import Entry, SessionEstimator
from singlelink.app.worker import _texts
from singlelink.factors import simulation
from singlelink.factors.trajectory import ate

ROOT = Path(__file__).resolve().parents[1]
LAST_S = 300  # updates (1 s batches) at the end of the drive that are timed


def _entry(batch, seq: int) -> Entry:
    e = Entry(seq)
    for k in batch.body.get("keyframes", []):
        e.keyframes.append((k["t"], k["x"], k["y"], k["phi"], k.get("covariance")))
    for r in batch.body.get("ranges", []):
        e.ranges.append((r["t"], r["station_id"], r["range"], r.get("sigma")))
    return e


def run(duration_s: float, interval: float, seed: int = 3) -> dict:
    drive = simulation.street_grid_drive(duration_s, seed, keyframe_hz=10.0, sigma=0.3)
    stations = {k: tuple(map(float, v)) for k, v in drive.stations_w.items()}
    sigmas = {k: 0.3 for k in stations}
    est = SessionEstimator({"node_interval_s": interval}, 1.0)
    windows: dict[str, list] = {}
    for b in replay.batches(drive.times, drive.vo_n, drive.range_rows, 1.0):
        windows.setdefault(b.body["batch_id"][2:], []).append(b)
    stored: dict[float, np.ndarray] = {}
    times, seq = [], 0
    for win in windows.values():
        t0 = time.perf_counter()
        for b in win:
            seq += 1
            est.fold(_entry(b, seq), stations, sigmas)
        out = est.output()
        _texts(out)
        times.append(time.perf_counter() - t0)
        stored.update((r[0], r[1]) for r in out.rows if r[1] is not None)
    last = np.array(times[-LAST_S:]) * 1000.0
    fl = est.online.fusion
    assert fl is not None, "the drive did not resolve"
    tt = np.array(sorted(stored))
    poses = np.array([stored[t] for t in tt])
    return {
        "duration": duration_s,
        "interval": interval,
        "mean": float(np.mean(last)),
        "p50": float(np.percentile(last, 50)),
        "p99": float(np.percentile(last, 99)),
        "nodes": len(fl.window),
        "keyframes": len(fl.window_poses()[0]),
        "ate": ate(poses, drive.truth_w[np.searchsorted(drive.times, tt)]),
    }


def main(argv: list[str] | None = None) -> None:
    parser = bench_parser(__doc__)
    parser.add_argument(
        "--durations", type=float, nargs="+", default=[600.0, 3600.0], help="drive lengths, s"
    )
    parser.add_argument(
        "--output",
        default=str(ROOT / "bench" / "results" / "node_interval.md"),
        help="file for --write",
    )
    args = parser.parse_args(argv)
    rows = []
    # interleaved: the machine's speed drifts over minutes
    for d in progress(args.durations, desc="drives"):
        for interval in (0.5, 0.0):
            r = run(d, interval)
            print(r, flush=True)
            rows.append(r)
    lines = [
        "# Per-update cost at 10 Hz keyframes against the drive's length",
        "",
        f"`python -m bench.node_interval --durations {' '.join(f'{d:g}' for d in args.durations)}`"
        " (one core; see the module docstring).",
        "",
        "| drive (min) | node_interval_s | per-update mean / p50 / p99 over the last 300 s (ms) "
        "| window: variables / keyframes | ATE (m) |",
        "|---:|---:|---|---|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['duration'] / 60:g} | {r['interval']:g} "
            f"| {r['mean']:.2f} / {r['p50']:.2f} / {r['p99']:.2f} "
            f"| {r['nodes']} / {r['keyframes']} | {r['ate']:.3f} |"
        )
    write_result(args.output, "\n".join(lines) + "\n", args.write)


if __name__ == "__main__":
    main()
