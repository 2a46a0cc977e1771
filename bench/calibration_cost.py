"""What noise calibration costs a whole-drive solve, by drive length.

``factors.solve_session`` on street-grid drives (``factors.simulation.street_grid_drive``, seed 0,
2 Hz keyframes, range sigma 0.3 m given as 1.0 m) with ``calibrate_noise`` on and off, run
alternately (the host's speed drifts), ``covariances=False``, coarse start. Reports wall time,
the ratio on / off, the solves calibration took, the range sigma found and ATE; and the
service's resolving solve of a 40 s two-station drive. Writes
``bench/results/calibration_cost.md``.

    python -m bench.calibration_cost [--durations 600,1800,3600,7200] [--write]
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bench.cli import bench_parser, progress, write_result
from singlelink.factors import simulation, solve_session

RESULTS = Path(__file__).resolve().parent / "results" / "calibration_cost.md"


def _solve(drive: simulation.StreetGridDrive, calibrate: bool) -> tuple[float, object]:
    t0 = time.perf_counter()
    res = solve_session(
        drive.times, drive.vo_n, drive.range_rows, drive.stations_w, sigma_range=1.0,
        covariances=False, initialization="coarse", calibrate_noise=calibrate,
    )  # fmt: skip
    return time.perf_counter() - t0, res


def _short_drive(repeats: int = 5) -> list[str]:
    """The service's resolving solve on a 40 s two-station drive (``two_station_drive``, seeds
    0-2, ranges with their own sigmas, covariances off as the fixed-lag sessions solve): off,
    on (a vehicle's first session) and on with the levels carried from an earlier drive of the
    same vehicle (seed + 10's calibration: its second and later sessions), alternated, the
    fastest of ``repeats`` each."""
    out = [
        "The resolving solve of a service session (a 40 s two-station drive, "
        "`simulation.two_station_drive(seed, step_m=0.2)`, the ranges' own sigmas, "
        "`covariances=False`; off, on, and on with the noise levels carried from an earlier "
        "drive of the vehicle, seed + 10's calibration, as its second and later sessions "
        "start; alternated, the fastest of 5):",
        "",
        "| seed | keyframes / ranges | off s | on s (first session) | on / off "
        "| carried s (later sessions) | carried / off | solves (VO starts) | carried kept |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for seed in range(3):
        d = simulation.two_station_drive(seed, step_m=0.2)
        rows = [(*r, g) for r, g in zip(d.range_rows, d.range_sigmas, strict=True)]
        earlier = simulation.two_station_drive(seed + 10, step_m=0.2)
        calibrated = solve_session(
            earlier.times, earlier.vo_n,
            [(*r, g) for r, g in zip(earlier.range_rows, earlier.range_sigmas, strict=True)],
            earlier.stations_w, sigma_range=1.0, covariances=False,
        ).noise  # fmt: skip
        assert calibrated is not None
        modes = {"off": (False, None), "on": (True, None), "carried": (True, calibrated.levels())}
        best = dict.fromkeys(modes, np.inf)
        results = {}
        for _ in range(repeats):
            for mode, (calibrate, levels) in modes.items():
                t0 = time.perf_counter()
                results[mode] = solve_session(
                    d.times, d.vo_n, rows, d.stations_w, sigma_range=1.0, covariances=False,
                    calibrate_noise=calibrate, noise_levels=levels,
                )  # fmt: skip
                best[mode] = min(best[mode], time.perf_counter() - t0)
        n, kept = results["on"].noise, results["carried"].noise
        out.append(
            f"| {seed} | {len(d.times)} / {len(rows)} | {best['off']:.3f} | {best['on']:.3f} "
            f"| {best['on'] / best['off']:.2f} | {best['carried']:.3f} "
            f"| {best['carried'] / best['off']:.2f} "
            f"| {f'{n.iterations} ({n.starts})' if n else 'n/a'} "
            f"| {'yes' if kept is not None and kept.carried else 'no'} |"
        )
        print(out[-1], flush=True)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--durations", default="600,1800,3600,7200", help="drive lengths, s")
    args = ap.parse_args(argv)
    lines = [
        "# Noise calibration: cost of a whole-drive solve by drive length",
        "",
        "Produced by `python -m bench.calibration_cost`. " + __doc__.split("\n\n")[1].strip(),
        "",
        "| drive | keyframes / ranges | off s | on s | on / off | on / off per keyframe vs "
        "the shortest | solves (VO starts) | range sigma found m (true 0.3) | VO sigma factor "
        "found (true 1) | ATE m on / off |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    base = None
    for dur in progress([float(d) for d in args.durations.split(",")], desc="drives"):
        drive = simulation.street_grid_drive(dur, 0, sigma=0.3)
        t_off, off = _solve(drive, False)
        t_on, on = _solve(drive, True)
        t_off = min(t_off, _solve(drive, False)[0])  # alternated, the faster of two
        t_on = min(t_on, _solve(drive, True)[0])
        per_kf = t_on / len(drive.times)
        base = base or per_kf
        ate = [
            float(np.sqrt(np.mean(np.sum((r.world_poses[:, :2] - drive.truth_w[:, :2]) ** 2, 1))))
            for r in (on, off)
        ]
        n = on.noise
        lines.append(
            f"| {dur / 60:g} min | {len(drive.times)} / {len(drive.range_rows)} | {t_off:.1f} "
            f"| {t_on:.1f} | {t_on / t_off:.2f} | {per_kf / base:.2f} | "
            f"{f'{n.iterations} ({n.starts})' if n else 'n/a'} "
            f"| {n.range_sigma if n else float('nan'):.3f} "
            f"| {n.vo_sigma_scale if n else float('nan'):.2f} | {ate[0]:.3f} / {ate[1]:.3f} |"
        )
        print(lines[-1], flush=True)
    lines += ["", *_short_drive()]
    lines += [
        "",
        "The calibration's own work per solve is one sparse factorisation and solves for the "
        "leverages (exact up to 2,048 Jacobian rows per group, a 64-probe Hutchinson estimate "
        "beyond), O(drive); the column 'per keyframe vs the shortest' says whether the whole "
        "calibrated solve stays linear in the drive (1.0 = linear). Solves: over every VO "
        "level the calibration started from (1x, then 10x and 100x looser while the restricted "
        "likelihood rises).",
        "",
    ]
    write_result(RESULTS, "\n".join(lines), args.write)


if __name__ == "__main__":
    main()
