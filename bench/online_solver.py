"""The fixed-lag smoother's iSAM2 step: Gauss-Newton against dogleg, Cholesky against QR, side by
side on the service's estimator.

``python -m bench.online_solver --write`` -> ``bench/results/online_solver.md``. Drives are the
integrity bench's fixed-lag family (``factors.simulation.street_grid_drive``, 300 s, seeds from
20,000, the heavy-tailed radio of ``bench.integrity``), fed in 1 s batches to an
``OnlineSession`` (``OnlineConfig(default_sigma=0.5)``) once per configuration of the smoother,
both in the same worker one after the other. After every batch with keyframes the current pose
(``summary()["current"]``, what ``GET /pose`` returns) is read and compared with the truth:

- **PL violations**: reads whose error exceeds their protection level at 1e-7 (the default) and
  at 1e-5; **95 % coverage**: reads inside their 95 % covariance ellipse;
- **error**: RMS and maximum over the reads, metres;
- **cost above LM**: at every 20th read, the window's cost at the smoother's estimate minus the
  cost Levenberg-Marquardt reaches on the same factors started there (0: the smoother is at
  the optimum);
- **per-update ms**: ``add`` and ``summary`` of one batch once the session is resolved (the
  fixed-lag smoother's updates; p50, p99), the configurations interleaved per drive.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from typing import Any

import numpy as np
from scipy import stats

from bench.cli import bench_parser, progress, write_result
from bench.integrity import SIM
from singlelink.factors import OnlineConfig, OnlineSession, simulation
from singlelink.factors.batching import online_batches
from singlelink.factors.fixed_lag import FixedLagConfig

RESULTS = os.path.join(os.path.dirname(__file__), "results")
DURATION_S = 300.0
FIRST_SEED = 20_000
LM_EVERY = 20
CHI2_2_95 = float(stats.chi2.ppf(0.95, 2))
PL_1E5_OVER_1E7 = float(np.sqrt(stats.chi2.isf(1e-5, 2) / stats.chi2.isf(1e-7, 2)))
#: FixedLagConfig overrides per row
CONFIGS: dict[str, dict[str, Any]] = {
    "Gauss-Newton, relinearise at 0.1, Cholesky": {
        "optimizer": "gauss_newton",
        "relinearize_threshold": 0.1,
        "factorization": "cholesky",
    },
    "dogleg, relinearise at 0.01, Cholesky": {"factorization": "cholesky"},
    "dogleg, relinearise at 0.01, QR (default)": {},
}


class _Session(OnlineSession):
    """An ``OnlineSession`` whose smoother has the ``smoother`` overrides of its config."""

    def __init__(self, stations: Any, config: OnlineConfig, smoother: dict[str, Any]):
        self._smoother = smoother
        super().__init__(stations, config)

    def _fixed_lag_config(self) -> FixedLagConfig:
        return replace(super()._fixed_lag_config(), **self._smoother)


def drive_run(seed: int, smoother: dict[str, Any]) -> dict[str, Any]:
    """One drive through one configuration: per-read error, PL, Mahalanobis² and timings."""
    d = simulation.street_grid_drive(DURATION_S, seed, **SIM)  # type: ignore[arg-type]
    session = _Session(d.stations_w, OnlineConfig(default_sigma=0.5), smoother)
    err, pl, m2, ms, excess = [], [], [], [], []
    for kfs, rng in online_batches(d.times, d.vo_n, d.range_rows):
        resolved = session.fusion is not None
        t0 = time.perf_counter()
        session.add(kfs, rng)
        summary = session.summary()
        if resolved:
            ms.append(1e3 * (time.perf_counter() - t0))
        cur = summary["current"]
        if not kfs or summary["status"] != "resolved" or cur.get("protection_level") is None:
            continue
        k = int(np.searchsorted(d.times, cur["t"]))
        e = np.asarray(cur["pose"][:2], dtype=float) - d.truth_w[k, :2]
        cov = np.asarray(cur["covariance"], dtype=float)[:2, :2]
        err.append(float(np.hypot(*e)))
        pl.append(float(cur["protection_level"]))
        m2.append(float(e @ np.linalg.solve(cov, e)))
        if len(err) % LM_EVERY == 0:
            assert session.fusion is not None
            excess.append(session.fusion.optimality_gap())
    return {"seed": seed, "err": err, "pl": pl, "m2": m2, "ms": ms, "excess": excess}


def seed_runs(seed: int) -> dict[str, dict[str, Any]]:
    """Every configuration on one drive, one after the other (side by side timings)."""
    return {name: drive_run(seed, cfg) for name, cfg in CONFIGS.items()}


def _row(name: str, runs: list[dict[str, Any]]) -> str:
    err = np.concatenate([r["err"] for r in runs])
    pl = np.concatenate([r["pl"] for r in runs])
    m2 = np.concatenate([r["m2"] for r in runs])
    ms = np.concatenate([r["ms"] for r in runs])
    exc = np.concatenate([r["excess"] for r in runs])
    v7, v5 = int(np.sum(err > pl)), int(np.sum(err > pl * PL_1E5_OVER_1E7))
    drives = sum(1 for r in runs if np.any(np.asarray(r["err"]) > np.asarray(r["pl"]) * 0.9))
    return (
        f"| {name} | {len(err)} | {v7} | {v5} | {np.max(err / pl):.2f} | {drives} "
        f"| {100 * np.mean(m2 <= CHI2_2_95):.1f} % | {np.sqrt(np.mean(err**2)):.2f} "
        f"| {np.max(err):.2f} | {np.median(exc):.2f} / {np.quantile(exc, 0.95):.2f} / "
        f"{np.max(exc):.2f} | {np.percentile(ms, 50):.2f} / {np.percentile(ms, 99):.2f} |"
    )


def report(results: list[dict[str, dict[str, Any]]], seconds: float) -> str:
    lines = [
        "# The fixed-lag smoother's iSAM2 step: Gauss-Newton against dogleg, Cholesky against QR",
        "",
        f"Produced by `python -m bench.online_solver --write` ({seconds / 60:.0f} min on 2 "
        f"cores). {len(results)} drives of {DURATION_S:.0f} s (seeds {FIRST_SEED}-"
        f"{FIRST_SEED + len(results) - 1}); what is run and measured: the module docstring of "
        "`bench/online_solver.py`.",
        "",
        "| smoother | reads | PL violations at 1e-7 | at 1e-5 | max error / PL (1e-7) "
        "| drives with a read above 0.9 PL | 95 % coverage | RMS error m | max error m "
        "| cost above LM median / p95 / max | per-update ms p50 / p99 |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    lines += [_row(name, [r[name] for r in results]) for name in CONFIGS]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = bench_parser(__doc__)
    parser.add_argument("--drives", type=int, default=100, help="simulated 300 s drives")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    seeds = range(FIRST_SEED, FIRST_SEED + args.drives)
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(progress(pool.map(seed_runs, seeds), total=args.drives))
    text = report(results, time.perf_counter() - t0)
    write_result(os.path.join(RESULTS, "online_solver.md"), text, args.write)


if __name__ == "__main__":
    main()
