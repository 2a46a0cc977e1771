"""Fig. 10 of the paper: 500 runs of the two-station single-link drive.

Scenario (``factors.simulation.two_station_drive``): two stations with 10 m coverage, no overlap,
a dead zone between them, ranging sigma 0.5 % of the range, VO 1 % of the translation, a random
unknown ``T_NW`` per run. Per keyframe, over the runs: RMSE of our world position, of VO alone in
N, and of ours expressed in N (the fused world trajectory mapped into N by our estimated
``T_NW``: the trajectory error without the frame error). Covariance honesty: the share of
(run, keyframe) pairs whose true world position lies inside our 95 % error ellipse.

    python -m bench.fig10 [runs] [--write]
"""

from __future__ import annotations

import os
import time

import numpy as np
from scipy import stats

from bench.cli import bench_parser, progress, save_figure, write_result
from singlelink.factors import simulation, solve_session

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def run(runs: int, seed0: int = 0) -> dict:
    world, vo, nav, inside, statuses, consistent, pls_ok = [], [], [], [], [], [], []
    k95 = stats.chi2.ppf(0.95, 2)
    times = None
    for i in progress(range(runs), desc="runs"):
        d = simulation.two_station_drive(seed0 + i)
        times = d.times
        res = solve_session(
            d.times, d.vo_n, d.range_rows, d.stations_w, sigma_range=0.0, sigma_fraction=0.005
        )
        statuses.append(res.status)
        vo.append(np.hypot(*(d.vo_n[:, :2] - d.truth_n[:, :2]).T))
        if res.status != "resolved":
            continue
        e = res.world_poses[:, :2] - d.truth_w[:, :2]
        world.append(np.hypot(*e.T))
        nav.append(np.hypot(*(res.nav_poses[:, :2] - d.truth_n[:, :2]).T))
        c = res.world_covariances[:, :2, :2]
        m2 = np.einsum("ki,kij,kj->k", e, np.linalg.inv(c), e)
        inside.append(m2 <= k95)
        assert res.integrity is not None
        consistent.append(res.integrity.consistent)
        pls_ok.append(np.all(np.hypot(*e.T) <= res.integrity.protection_levels))
    rms = lambda a: np.sqrt(np.mean(np.array(a) ** 2, axis=0))  # noqa: E731
    return {
        "times": times,
        "world": rms(world),
        "vo": rms(vo),
        "nav": rms(nav),
        "inside95": float(np.mean(inside)),
        "resolved": statuses.count("resolved"),
        "runs": runs,
        "consistent": float(np.mean(consistent)),
        "pl_bounds": float(np.mean(pls_ok)),
        "world_all": float(np.sqrt(np.mean(np.array(world) ** 2))),
    }


def main(argv: list[str] | None = None) -> None:
    parser = bench_parser(__doc__)
    parser.add_argument("runs", type=int, nargs="?", default=500, help="drives simulated")
    args = parser.parse_args(argv)
    runs = args.runs
    t0 = time.perf_counter()
    r = run(runs)
    secs = time.perf_counter() - t0
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(r["times"], r["vo"], color="tab:blue", label="VO only, in N")
    ax.plot(r["times"], r["nav"], color="tab:red", label="ours, in N")
    ax.plot(r["times"], r["world"], color="gold", lw=2, label="ours, in W (global)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position RMSE [m]")
    ax.set_title(f"Fig. 10 reproduction: {runs} runs, 10 m coverage, ranging 0.5 %, VO 1 %")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, os.path.join(RESULTS, "fig10.png"), args.write, dpi=120)
    t = r["times"]
    picks = np.unique(np.linspace(0, len(t) - 1, 9).round().astype(int))
    lines = [
        "# Fig. 10: two-station single-link drive",
        "",
        f"Produced by `python -m bench.fig10 {runs}` ({secs:.0f} s).",
        "",
        "Scenario: `factors.simulation.two_station_drive` (10 m coverage, no overlap, dead zone,",
        "ranging sigma 0.5 % of range, VO 1 % random walk, unknown T_NW drawn per run), solved by",
        "`factors.solve_session(..., sigma_fraction=0.005)` (batch LM, shared bias estimated,",
        "Huber). RMSE over runs per keyframe. *Ours in N* is our world trajectory mapped into N",
        "by our own estimated T_NW. It tracks the VO curve, unlike the paper's red curve:",
        "T_NW is fitted to anchors located in the *drifting* VO frame, so mapping the",
        "(accurate) world trajectory back into N re-imports that drift; the world curve is",
        "the one that matters.",
        "",
        f"- resolved: {r['resolved']} / {runs}",
        f"- world RMSE over the whole drive (all keyframes, all runs): {r['world_all']:.3f} m; "
        f"worst keyframe: {r['world'].max():.3f} m (target <= 0.2 m; paper 0.1-0.3 m)",
        f"- covariance honesty: truth inside the 95 % ellipse {100 * r['inside95']:.1f} % "
        "(target 93-97 %)",
        f"- integrity: consistent in {100 * r['consistent']:.1f} % of runs (fault-free data: "
        "the false-alarm rate of the tests); the fault-free protection level (risk 1e-7) "
        f"bounded every keyframe's error in {100 * r['pl_bounds']:.1f} % of runs",
        "",
        "| t s | VO only in N m | ours in N m | ours in W m |",
        "|---|---|---|---|",
    ]
    for k in picks:
        lines.append(f"| {t[k]:.1f} | {r['vo'][k]:.3f} | {r['nav'][k]:.3f} | {r['world'][k]:.3f} |")
    write_result(os.path.join(RESULTS, "fig10.md"), "\n".join(lines) + "\n", args.write)


if __name__ == "__main__":
    main()
