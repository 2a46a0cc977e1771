"""The fixed-lag smoother with GTSAM's C++ range factors against our Python ones, side by side.

A resolved ``factors.OnlineSession`` on a 10 Hz street grid (``simulation.street_grid_drive``,
range sigma 0.3 m, noise levels carried so the resolving solve does not calibrate) is fed the
drive's first ``--seed-s`` seconds, then timed over the next ``--measure-s`` seconds in 1 s
batches, once with ``FixedLagConfig.native_ranges`` on (GTSAM's ``RangeFactorWithTransformBias2D``)
and once off (``SingleRangeFactor``), alternated ``--repeats`` times (the host's speed drifts).
Reports the time per batch, the ratio, and the largest difference of the stored trajectory rows
and of the current pose. Writes ``bench/results/native_ranges.md`` with ``--write``.

    python -m bench.native_ranges --write
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.cli import bench_parser, write_result
from singlelink.factors import OnlineConfig, OnlineSession, simulation
from singlelink.factors.online import feed

RESULTS = Path(__file__).resolve().parent / "results" / "native_ranges.md"


class _Session(OnlineSession):
    """An online session whose smoother uses native range factors or not."""

    native = True

    def _fixed_lag_config(self):  # type: ignore[no-untyped-def]
        return replace(super()._fixed_lag_config(), native_ranges=self.native)


def _run(drive: simulation.StreetGridDrive, native: bool, seed_s: float, measure_s: float):
    rows = [(t, s, r, 0.3) for (t, s, r) in drive.range_rows]
    session = _Session(drive.stations_w, OnlineConfig(noise_levels=(1.0, 1.0, 1.0)))
    session.native = native
    t = drive.times
    early, late = t < seed_s, (t >= seed_s) & (t < seed_s + measure_s)
    feed(session, t[early], drive.vo_n[early], [r for r in rows if r[0] < seed_s])
    session.drain_rows()
    assert session.status == "resolved", session.status
    rest = [r for r in rows if t[late][0] <= r[0] < seed_s + measure_s]
    started = time.perf_counter()
    feed(session, t[late], drive.vo_n[late], rest)
    took = time.perf_counter() - started
    batches = int(np.ceil(t[late][-1] - t[late][0]))
    stored = {r[0]: r[1] for r in session.drain_rows() if r[1] is not None}
    return took / batches, stored, np.asarray(session.summary()["current"]["pose"], float)


def main() -> None:
    parser = bench_parser(__doc__)
    parser.add_argument("--seed-s", type=float, default=150.0)
    parser.add_argument("--measure-s", type=float, default=150.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    drive = simulation.street_grid_drive(
        args.seed_s + args.measure_s + 5.0, 0, keyframe_hz=10.0, sigma=0.3
    )
    best = {True: np.inf, False: np.inf}
    out = {}
    for _ in range(args.repeats):
        for native in (False, True):
            per, stored, pose = _run(drive, native, args.seed_s, args.measure_s)
            best[native] = min(best[native], per)
            out[native] = (stored, pose)
    common = sorted(set(out[True][0]) & set(out[False][0]))
    rows_diff = max(np.abs(out[True][0][k] - out[False][0][k]).max() for k in common)
    pose_diff = float(np.abs(out[True][1] - out[False][1]).max())
    lines = [
        "# Fixed-lag smoother: GTSAM's C++ range factors against our Python ones",
        "",
        f"Command: `python -m bench.native_ranges --seed-s {args.seed_s:g} --measure-s "
        f"{args.measure_s:g} --repeats {args.repeats}` ("
        + " ".join(__doc__.split("\n\n")[1].split()[:60])
        + " ...)",
        "",
        "| range factors | ms per 1 s batch (fastest of the repeats) | ratio |",
        "|---|---:|---:|",
        f"| ours (`SingleRangeFactor`, Python callbacks) | {1000 * best[False]:.2f} | 1.00 |",
        f"| GTSAM's `RangeFactorWithTransformBias2D` | {1000 * best[True]:.2f} "
        f"| {best[True] / best[False]:.2f} |",
        "",
        f"Largest difference between the two: {rows_diff:.2e} (m, rad) over {len(common)} "
        f"stored trajectory rows; {pose_diff:.2e} in the current pose.",
        "",
    ]
    write_result(RESULTS, "\n".join(lines), args.write)


if __name__ == "__main__":
    main()
