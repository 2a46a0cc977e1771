"""What the fold of ``factors.range_fold`` costs a whole-drive solve, by drive length.

``python -m bench.fold_cost --write`` -> ``bench/results/fold_cost.md``. Street-grid drives
(``factors.simulation.street_grid_drive``, seed 0, the integrity bench's heavy-tailed radio) of
each length, ``factors.fuse`` with covariances from the truth (so both runs solve the same
problem) with the fold and without it, side by side in each round (median of 3): the fold adds
one O(ranges) pass over the passes, one more factor graph for the marginals and, where it moves
a station, a second marginal solve at the estimate (``accuracy_covariances``; the service's
whole solves leave it out, ``accuracy=False``). Per keyframe the ratio should not grow with the
drive.
"""

from __future__ import annotations

import os
import time

import numpy as np

from bench.cli import bench_parser, write_result
from bench.integrity import SIM
from singlelink.factors import associate_ranges, fuse, simulation
from singlelink.factors.fusion import odometry_sigmas
from singlelink.factors.se2 import relative_motions

RESULTS = os.path.join(os.path.dirname(__file__), "results")
ROUNDS = 3


def timed(duration_s: float) -> dict[str, float]:
    """Median seconds of ``fuse`` with and without the fold on one drive, and the keyframes."""
    d = simulation.street_grid_drive(duration_s, 0, **SIM)  # type: ignore[arg-type]
    assoc = associate_ranges(d.times, d.vo_n, d.range_rows)
    motions = relative_motions(d.vo_n)
    sig = np.full(len(assoc.rows), SIM["sigma"])
    args = (d.truth_w, motions, odometry_sigmas(motions), assoc, d.stations_w, sig)
    variants = {"off": (False, False), "lean": (True, False), "on": (True, True)}
    out: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(ROUNDS):
        for name, (fold, accuracy) in variants.items():
            t0 = time.perf_counter()
            fuse(*args, estimate_scale=True, fold=fold, accuracy=accuracy)
            out[name].append(time.perf_counter() - t0)
    return {"keyframes": len(d.times), **{k: float(np.median(v)) for k, v in out.items()}}


def main(argv: list[str] | None = None) -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--durations", default="600,1800,3600,7200", help="drive lengths, s")
    args = ap.parse_args(argv)
    lines = [
        "# The fold's cost in a whole-drive solve, by drive length",
        "",
        "Produced by `python -m bench.fold_cost --write`. " + __doc__.split("\n\n")[1].strip(),
        "",
        "| drive | keyframes | fuse without the fold s | with it, no accuracy covariances s "
        "| ratio | with it and them s | ratio | with both, ms per keyframe |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for duration in (float(x) for x in args.durations.split(",")):
        r = timed(duration)
        lines.append(
            f"| {duration / 60:.0f} min | {r['keyframes']} | {r['off']:.2f} | {r['lean']:.2f} "
            f"| {r['lean'] / r['off']:.2f} | {r['on']:.2f} | {r['on'] / r['off']:.2f} "
            f"| {1e3 * r['on'] / r['keyframes']:.3f} |"
        )
        print(lines[-1], flush=True)
    write_result(os.path.join(RESULTS, "fold_cost.md"), "\n".join(lines) + "\n", args.write)


if __name__ == "__main__":
    main()
