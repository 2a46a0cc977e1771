"""Reproduce the paper's Table 1 (anchor detection in N, Eq. 7-12) and test the joint mode.

    python -m bench.table1 --write    # 500 runs, writes bench/results/table1.md + PNG

Part 1 is the paper's setting: a station at (20, -20) m in N, ranging sigma 1 m, VO error 1 % of
each translation as a random walk, 500 instances; the polar estimator (8 azimuth hypotheses,
Eq. 10-11) against the Cartesian one started from Thomas-Ros trilateration (ref. [13]), both with
the poses held at VO (Eq. 8), plus our joint mode. Part 2 compares the joint mode with the
fixed-pose Eq. 8 on a long contact window as the VO drift grows.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    # small dense problems: BLAS threads only contend with each other
    os.environ.setdefault(_var, "1")

import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from bench.cli import bench_parser, progress, write_result  # noqa: E402
from singlelink.factors import (  # noqa: E402
    anchor_crlb,
    estimate_anchor,
    se2,  # noqa: E402
    trilaterate,
)
from singlelink.factors import simulation as sim  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
STATION = np.array([20.0, -20.0])
SIGMA = 1.0
VO_FRACTION = 0.01
HEADING_SIGMA_PER_M = 1e-3
# Fig. 8-like: a gentle 40 m left curve (radius 80 m, 29 deg of turn) from the N origin
TRAJECTORY = {"kind": "arc", "length_m": 40.0, "radius_m": 80.0, "step_m": 1.0}
# part 2: a long contact window, a 109 m square drive around the station
SQUARE_WAYPOINTS = [(0, 0), (30, 0), (30, 30), (0, 30), (0, 5)]
SQUARE_STATION = np.array([15.0, 12.0])
SQUARE_SIGMA = 0.1

CONVERGENCE = (
    "a run has converged when the estimator returns status `ok` with its optimiser converged "
    "and the station error is below max(2 m, 3 x the largest standard deviation of the CRLB); "
    "`not_observable` answers count as not converged"
)


@dataclass
class Tally:
    """Per-method outcomes over the runs."""

    errors: list[np.ndarray] = field(default_factory=list)
    converged: list[bool] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)
    nees: list[float] = field(default_factory=list)
    seconds: float = 0.0

    def add(self, est, truth: np.ndarray, gate: float, seconds: float) -> None:
        self.seconds += seconds
        self.statuses.append(est.status)
        err = est.position - truth
        ok = est.status == "ok" and est.converged and float(np.linalg.norm(err)) < gate
        self.converged.append(ok)
        self.errors.append(err)
        if ok:
            self.nees.append(float(err @ np.linalg.solve(est.covariance, err)))

    def rate(self) -> float:
        return float(np.mean(self.converged))

    def rmse(self, converged_only: bool = True) -> np.ndarray:
        err = np.array(self.errors)
        mask = np.array(self.converged) if converged_only else np.all(np.isfinite(err), axis=1)
        if not mask.any():
            return np.full(2, np.nan)
        return np.sqrt(np.mean(err[mask] ** 2, axis=0))

    def count(self, status: str) -> int:
        return sum(s == status for s in self.statuses)


def table1(runs: int, seed: int) -> tuple[dict[str, Tally], dict[str, np.ndarray], dict]:
    truth = sim.trajectory(
        TRAJECTORY["kind"],
        TRAJECTORY["length_m"],
        TRAJECTORY["step_m"],
        radius_m=TRAJECTORY["radius_m"],
    )
    true_rel = se2.relative_motions(truth)
    vo_sig = sim.vo_sigmas_array(true_rel, VO_FRACTION, HEADING_SIGMA_PER_M)
    crlb = {
        "joint": anchor_crlb(truth, STATION, SIGMA, odometry_cov=vo_sig),
        "known": anchor_crlb(truth[:, :2], STATION, SIGMA),
    }
    gate = max(2.0, 3.0 * float(np.sqrt(np.linalg.eigvalsh(crlb["joint"]).max())))
    methods = {
        "polar (Eq. 8-11, 8 hypotheses)": {},
        "Cartesian (Eq. 7, trilateration start)": {"parameterization": "cartesian"},
        "polar, joint with VO (ours)": "joint",
    }
    tallies = {name: Tally() for name in methods}
    rng = np.random.default_rng(seed)
    coarse = {"three_point": [], "least_squares": []}
    example = {}
    for run in progress(range(runs), desc="Table 1 runs"):
        vo, rel, sig = sim.vo_drift(truth, VO_FRACTION, rng, HEADING_SIGMA_PER_M)
        _, rho = sim.ranges(truth, STATION, rng, sigma=SIGMA)
        for method in coarse:
            coarse[method].append(trilaterate(vo, rho, method=method) - STATION)  # type: ignore[arg-type]
        for name, kwargs in methods.items():
            extra = {"odometry": (rel, sig)} if kwargs == "joint" else kwargs
            t0 = time.perf_counter()
            est = estimate_anchor(vo, rho, SIGMA, **extra)  # type: ignore[arg-type]
            tallies[name].add(est, STATION, gate, time.perf_counter() - t0)
        if run == 0:
            example = {"truth": truth, "vo": vo}
    info = {
        "truth": truth,
        "gate": gate,
        "coarse": {k: np.sqrt(np.mean(np.square(v), axis=0)) for k, v in coarse.items()},
        "example": example,
    }
    return tallies, crlb, info


def drift_table(runs: int, seed: int, fractions: list[float]) -> list[dict]:
    truth = sim.from_waypoints(SQUARE_WAYPOINTS, 1.0, 6.0)
    rows = []
    for fraction in fractions:
        rng = np.random.default_rng(seed)
        sig_true = sim.vo_sigmas_array(se2.relative_motions(truth), fraction, HEADING_SIGMA_PER_M)
        crlb = anchor_crlb(truth, SQUARE_STATION, SQUARE_SIGMA, odometry_cov=sig_true)
        gate = max(2.0, 3.0 * float(np.sqrt(np.linalg.eigvalsh(crlb).max())))
        fixed, joint = Tally(), Tally()
        for _ in range(runs):
            vo, rel, sig = sim.vo_drift(truth, fraction, rng, HEADING_SIGMA_PER_M)
            _, rho = sim.ranges(truth, SQUARE_STATION, rng, sigma=SQUARE_SIGMA)
            t0 = time.perf_counter()
            est = estimate_anchor(vo, rho, SQUARE_SIGMA)
            fixed.add(est, SQUARE_STATION, gate, time.perf_counter() - t0)
            t0 = time.perf_counter()
            est = estimate_anchor(vo, rho, SQUARE_SIGMA, odometry=(rel, sig))
            joint.add(est, SQUARE_STATION, gate, time.perf_counter() - t0)
        rows.append({"fraction": fraction, "fixed": fixed, "joint": joint, "crlb": crlb})
    return rows


def outlier_table(runs: int, seed: int) -> dict[str, np.ndarray]:
    """RMSE (x, y) of the polar fixed-pose estimate with 10 % NLOS ranges (+5..+20 m)."""
    truth = sim.trajectory(
        TRAJECTORY["kind"],
        TRAJECTORY["length_m"],
        TRAJECTORY["step_m"],
        radius_m=TRAJECTORY["radius_m"],
    )
    rng = np.random.default_rng(seed)
    errors: dict[str, list[np.ndarray]] = {k: [] for k in ("clean", "none", "huber", "cauchy")}
    for _ in range(runs):
        vo, _, _ = sim.vo_drift(truth, VO_FRACTION, rng, HEADING_SIGMA_PER_M)
        draw = int(rng.integers(1 << 31))
        _, rho = sim.ranges(truth, STATION, draw, sigma=SIGMA)
        _, dirty = sim.ranges(truth, STATION, draw, sigma=SIGMA, outlier_fraction=0.1)
        errors["clean"].append(estimate_anchor(vo, rho, SIGMA).position - STATION)
        for kernel in ("none", "huber", "cauchy"):
            robust = None if kernel == "none" else kernel
            est = estimate_anchor(vo, dirty, SIGMA, robust=robust)
            errors[kernel].append(est.position - STATION)
    out = {}
    for name, errs in errors.items():
        e = np.array(errs)
        ok = np.all(np.isfinite(e), axis=1)
        out[name] = np.array([*np.sqrt(np.mean(e[ok] ** 2, axis=0)), runs - ok.sum()])
    return out


def _ellipse(cov: np.ndarray, center: np.ndarray, prob: float = 0.95) -> np.ndarray:
    k = np.sqrt(-2.0 * np.log(1.0 - prob))  # chi2 with 2 dof
    vals, vecs = np.linalg.eigh(cov)
    t = np.linspace(0.0, 2.0 * np.pi, 200)
    circle = np.stack([np.cos(t), np.sin(t)])
    return (center[:, None] + vecs @ (k * np.sqrt(vals)[:, None] * circle)).T


def plot(tallies: dict[str, Tally], crlb: dict[str, np.ndarray], info: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    truth, vo = info["example"]["truth"], info["example"]["vo"]
    ax = axes[0]
    ax.plot(truth[:, 0], truth[:, 1], "k-", label="trajectory (truth)")
    ax.plot(vo[:, 0], vo[:, 1], "b--", lw=1, label="VO (one run)")
    ax.plot(*STATION, "r^", ms=10, label="station")
    ax.plot(0, 0, "ko", ms=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x in N [m]")
    ax.set_ylabel("y in N [m]")
    ax.set_title("Table 1 setting (cf. Fig. 8)")
    ax.legend(loc="upper left", fontsize=8)
    ax = axes[1]
    name = "polar (Eq. 8-11, 8 hypotheses)"
    err = np.array(tallies[name].errors)
    err = err[np.array(tallies[name].converged)]
    cloud = STATION + err
    ax.plot(cloud[:, 0], cloud[:, 1], ".", ms=3, alpha=0.5, label=f"polar estimates ({len(err)})")
    sample = _ellipse(np.cov(err.T), STATION + err.mean(axis=0))
    bound = _ellipse(crlb["joint"], STATION)
    ax.plot(sample[:, 0], sample[:, 1], "b-", label="95 % ellipse of the estimates")
    ax.plot(bound[:, 0], bound[:, 1], "r--", label="95 % ellipse of the CRLB")
    ax.plot(*STATION, "r^", ms=10)
    ax.set_aspect("equal")
    ax.set_xlabel("x in N [m]")
    ax.set_ylabel("y in N [m]")
    ax.set_title("station estimates over the runs")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(v: np.ndarray) -> tuple[str, str]:
    return f"{v[0]:.3f}", f"{v[1]:.3f}"


def report(runs, seed, tallies, crlb, info, drift, drift_runs, outliers, command) -> str:
    sd = np.sqrt(np.diag(crlb["joint"]))
    sd_known = np.sqrt(np.diag(crlb["known"]))
    lines = [
        "# Table 1: station position in N (Eq. 7-12)",
        "",
        f"Produced by `{command}`.",
        "",
        "## Setting",
        "",
        f"- {runs} instances (seed {seed}); station at (20, -20) m in N; ranging sigma "
        f"{SIGMA} m at every keyframe; VO error {VO_FRACTION:.0%} of each translation (x and y) "
        f"plus {HEADING_SIGMA_PER_M} rad/m in heading, as a random walk re-integrated from "
        "the first pose (`factors.simulation.vo_drift`).",
        "- Trajectory (Fig. 8 is not reproducible from the paper's text; this is our stand-in): "
        "a gentle left curve of 40 m from the N origin, radius 80 m (29 deg of turn), one "
        "keyframe per metre (41 keyframes); the station is 22-28 m away, to the right.",
        f"- Convergence rate: {CONVERGENCE}; gate here {info['gate']:.2f} m.",
        '- RMSE over the converged runs ("all": over every run that returned a position).',
        "- CRLB: the bound of this geometry at the truth with the VO noise modelled (poses "
        f"tied by odometry): std x {sd[0]:.3f} m, y {sd[1]:.3f} m; with the poses known exactly "
        f"{sd_known[0]:.3f} / {sd_known[1]:.3f} m. It is the same for every run (the geometry "
        "is fixed), so the mean CRLB is this one.",
        "- NEES: mean over the converged runs of `e^T P^-1 e` with the estimator's own "
        "covariance `P` (honest: 2).",
        "",
        "## Results",
        "",
        "| method | convergence | RMSE x [m] | RMSE y [m] | RMSE/CRLB x, y | RMSE all x, y [m] "
        "| not_observable | NEES | time / solve [ms] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, t in tallies.items():
        rx, ry = _fmt(t.rmse())
        ax_, ay_ = _fmt(t.rmse(converged_only=False))
        ratio = t.rmse() / sd
        lines.append(
            f"| {name} | {t.rate():.1%} | {rx} | {ry} | {ratio[0]:.2f}, {ratio[1]:.2f} "
            f"| {ax_}, {ay_} | {t.count('not_observable')} | {np.mean(t.nees):.2f} "
            f"| {1e3 * t.seconds / runs:.1f} |"
        )
    lines += [
        "| paper, polar | 94 % | 0.7188 | 0.2258 | | | | | |",
        "| paper, Cartesian | 0 % | 44.6757 | 16.1089 | | | | | |",
        "",
        f"Mean CRLB std: x {sd[0]:.3f} m, y {sd[1]:.3f} m. Coarse trilateration alone "
        "(before any iteration), RMSE x, y: three-point (Thomas-Ros) "
        f"{info['coarse']['three_point'][0]:.2f}, {info['coarse']['three_point'][1]:.2f} m; "
        "least squares over all ranges "
        f"{info['coarse']['least_squares'][0]:.2f}, {info['coarse']['least_squares'][1]:.2f} m.",
        "",
        "Run time: the fixed-pose modes are the vectorised numpy LM over all hypotheses at once "
        f"({runs} solves in {tallies['polar (Eq. 8-11, 8 hypotheses)'].seconds:.1f} s); the "
        "joint mode refines the two best fixed-pose minima in a GTSAM graph "
        "(`PolarAnchorFactor` + `PlanarOdometryFactor`, `factors.optimize`) and takes its "
        "marginals.",
        "",
        "![Table 1 setting](table1.png)",
        "",
        "## Joint mode versus fixed poses as VO drift grows",
        "",
        f"{drift_runs} runs per row (seed {seed}); the 109 m square drive "
        f"{SQUARE_WAYPOINTS} (corners rounded, radius 6 m), one keyframe per metre, a "
        f"station at ({SQUARE_STATION[0]:g}, {SQUARE_STATION[1]:g}) m heard all along "
        f"(4-20 m), ranging sigma {SQUARE_SIGMA} m. The fixed-pose mode holds the poses at VO "
        "(Eq. 8); the joint mode makes them variables tied by the VO factors. RMSE over "
        "converged runs.",
        "",
        "| VO error | fixed RMSE x, y [m] | joint RMSE x, y [m] | CRLB std x, y [m] "
        "| fixed NEES | joint NEES | fixed / joint conv. |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in drift:
        f, j = row["fixed"], row["joint"]
        c = np.sqrt(np.diag(row["crlb"]))
        lines.append(
            f"| {row['fraction']:.1%} | {f.rmse()[0]:.3f}, {f.rmse()[1]:.3f} "
            f"| {j.rmse()[0]:.3f}, {j.rmse()[1]:.3f} | {c[0]:.3f}, {c[1]:.3f} "
            f"| {np.mean(f.nees):.1f} | {np.mean(j.nees):.2f} | {f.rate():.0%} / {j.rate():.0%} |"
        )
    lines += [
        "",
        "## NLOS outliers",
        "",
        f"{outliers['runs']:.0f} runs of the Table 1 setting, the same noise with and without "
        "10 % of the ranges given +5..+20 m (uniform); polar, fixed poses. RMSE over the runs "
        "that returned a position.",
        "",
        "| ranges, kernel | RMSE x [m] | RMSE y [m] | runs without a position |",
        "|---|---|---|---|",
    ]
    for name, label in (
        ("clean", "clean, none"),
        ("none", "10 % outliers, none"),
        ("huber", "10 % outliers, Huber (k = 1.345)"),
        ("cauchy", "10 % outliers, Cauchy (k = 2.385)"),
    ):
        v = outliers[name]
        lines.append(f"| {label} | {v[0]:.3f} | {v[1]:.3f} | {v[2]:.0f} |")
    polar = tallies["polar (Eq. 8-11, 8 hypotheses)"]
    ratio = polar.rmse() / sd
    check = {True: "met", False: "**missed**"}
    lines += ["", "## Targets", ""]
    lines.append(
        f"- polar convergence >= 99.8 %: {polar.rate():.1%}, {check[polar.rate() >= 0.998]}."
    )
    lines.append(
        f"- polar RMSE <= 1.3 x CRLB std: {ratio[0]:.2f}, {ratio[1]:.2f} x, "
        f"{check[bool(np.all(ratio <= 1.3))]}."
    )
    for name, t in tallies.items():
        nees = float(np.mean(t.nees))
        lines.append(
            f"- NEES within 20 % of 2 ({name}): {nees:.2f}, {check[abs(nees - 2.0) <= 0.4]}."
        )
    beats = all(
        np.linalg.norm(r["joint"].rmse()) < np.linalg.norm(r["fixed"].rmse())
        for r in drift
        if r["fraction"] >= 0.02
    )
    lines.append(f"- joint beats fixed-pose RMSE at VO drift >= 2 %: {check[beats]}.")
    clean = float(np.linalg.norm(outliers["clean"][:2]))
    for kernel in ("huber", "cauchy"):
        factor = float(np.linalg.norm(outliers[kernel][:2])) / clean
        lines.append(
            f"- 10 % NLOS outliers, {kernel} within 2x the clean RMSE: {factor:.2f}x, "
            f"{check[factor <= 2.0]}."
        )
    lines += [
        "",
        "The fixed-pose NEES sits above 2 because Eq. 8 treats the VO positions as exact: "
        "their drift is real error its covariance does not contain (in part 2, where the drift "
        "dominates, the fixed-pose NEES is far above 2); the joint mode models it.",
        "",
        "The paper's Cartesian failure (0 %, RMSE 45 / 16 m) is not reproduced: LM started at "
        "the three-point trilateration reaches the right minimum in most runs here. The "
        "paper's Cartesian RMSE is the size of the coarse trilateration error itself (above), "
        "which suggests its Cartesian iterations did not improve on the start; the trajectory "
        "of Fig. 8 is also unknown. The polar estimator's advantage shows as the share of runs "
        "where the Cartesian start falls into the wrong basin.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = bench_parser(__doc__)
    parser.add_argument("--runs", type=int, default=500, help="runs of part 1 (Table 1)")
    parser.add_argument(
        "--drift-runs", type=int, default=200, help="runs per row of part 2 and the outliers"
    )
    parser.add_argument("--seed", type=int, default=1, help="random seed")
    parser.add_argument(
        "--out", type=Path, default=RESULTS, help="directory for table1.md and .png with --write"
    )
    args = parser.parse_args(argv)
    command = "python -m bench.table1" + "".join(
        f" {a}" for a in (argv if argv is not None else sys.argv[1:])
    )
    t0 = time.perf_counter()
    tallies, crlb, info = table1(args.runs, args.seed)
    drift = drift_table(args.drift_runs, args.seed, [0.005, 0.01, 0.02, 0.05])
    outliers: dict = outlier_table(args.drift_runs, args.seed)
    outliers["runs"] = args.drift_runs
    if args.write:
        args.out.mkdir(parents=True, exist_ok=True)
        plot(tallies, crlb, info, args.out / "table1.png")
    text = report(
        args.runs, args.seed, tallies, crlb, info, drift, args.drift_runs, outliers, command
    )
    text += f"\nTotal wall time {time.perf_counter() - t0:.0f} s on a shared 2-core machine.\n"
    write_result(args.out / "table1.md", text, args.write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
