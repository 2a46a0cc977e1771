"""What the fleet station survey costs, by drive length and by the number of sessions.

Per session (the worker's survey job, once a session is quiet): ``factors.solve_session`` with
world covariances, then ``factors.session_observations`` of every station it heard (those it
used measured by a downdate of the solve, local to where each was heard), on street-grid
drives of 10 min to 2 h (``factors.simulation.street_grid_drive``, seed 0, range sigma 0.3 m).
Per station (the re-estimation): ``factors.survey_station`` over 10 to 100 sessions' evidence
of one station, 200 ranges each, unsurveyed (located from 8 starts) and surveyed exactly
(checked from the survey, its radio found with the position held). Writes
``bench/results/survey_cost.md``.

    python -m bench.survey_cost [--durations 600,1800,3600,7200] [--write]
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bench.cli import bench_parser, progress, write_result
from singlelink.factors import simulation, solve_session
from singlelink.factors.station_survey import (
    StationObservations,
    StationSurvey,
    session_observations,
    survey_station,
)

RESULTS = Path(__file__).resolve().parent / "results" / "survey_cost.md"


def _per_session(duration: float) -> str:
    d = simulation.street_grid_drive(duration, 0, sigma=0.3)
    t0 = time.perf_counter()
    res = solve_session(d.times, d.vo_n, d.range_rows, d.stations_w, covariances=True)
    t1 = time.perf_counter()
    obs = session_observations("s", d.times, res, d.range_rows)
    t2 = time.perf_counter()
    per_kf = (t2 - t1) / len(d.times) * 1e3
    return (
        f"| {duration / 60:g} min | {len(d.times)} | {len(obs)} | {t1 - t0:.1f} | "
        f"{t2 - t1:.2f} | {per_kf:.3f} |"
    )


def _per_station(sessions: int) -> str:
    rng = np.random.default_rng(0)
    station = np.array([20.0, -10.0])
    obs = []
    for s in range(sessions):
        s_ = np.linspace(-25.0, 25.0, 200)
        xy = np.where(s_[:, None] < 0, np.column_stack([s_, 0 * s_]), np.column_stack([0 * s_, s_]))
        xy = station + xy - 6.0
        rho = np.hypot(*(xy - station).T) + rng.normal(0.0, 0.3, 200)
        obs.append(StationObservations("st", s, xy, 0.04 * np.eye(2), rho, np.full(200, 0.3)))
    t0 = time.perf_counter()
    est = survey_station(obs)
    t1 = time.perf_counter()
    exact = survey_station(obs, StationSurvey(station))
    t2 = time.perf_counter()
    return (
        f"| {sessions} | {sessions * 200} | {est.status} | {(t1 - t0) * 1e3:.0f} | "
        f"{(t1 - t0) / sessions * 1e3:.2f} | {exact.calibrated} | {(t2 - t1) * 1e3:.0f} |"
    )


def main(argv: list[str] | None = None) -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--durations", default="600,1800,3600,7200", help="drive lengths, s")
    args = ap.parse_args(argv)
    lines = [
        "# Fleet station survey: cost by drive length and by sessions",
        "",
        "Produced by `python -m bench.survey_cost --write`. " + __doc__.split("\n\n")[1].strip(),
        "",
        "| drive | keyframes | stations measured | solve with covariances s | evidence s | "
        "evidence ms per keyframe |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for dur in progress([float(x) for x in args.durations.split(",")], desc="drives"):
        lines.append(_per_session(dur))
        print(lines[-1], flush=True)
    lines += [
        "",
        "| sessions | ranges | status | survey_station ms | ms per session | "
        "exact survey: calibrated | its survey_station ms |",
        "|---:|---:|---|---:|---:|---|---:|",
    ]
    for n in (10, 30, 100):
        lines.append(_per_station(n))
        print(lines[-1], flush=True)
    write_result(RESULTS, "\n".join(lines) + "\n", args.write)


if __name__ == "__main__":
    main()
