"""What the integrity checks cost, and how it grows with the drive.

- **online**: the per-station range innovation tests of the fixed-lag session
  (``OnlineConfig.monitor_risk``), per update (add one 1 s batch, then read the summary as
  ``GET /pose`` does), with and without them, the two sessions interleaved batch by batch in
  one run on a 10 Hz street-grid drive;
- **whole drive**: the share of ``solve_session`` spent in the GLR fault tests
  (``factors.fault_detection``), by drive length.

    python -m bench.integrity_cost [--write]
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

import singlelink.factors.session as session_module
from bench.cli import bench_parser, progress, write_result
from singlelink.factors import (
    OnlineConfig,
    OnlineSession,
    fault_detection,
    simulation,
    solve_session,
)
from singlelink.factors.batching import online_batches

RESULTS = os.path.join(os.path.dirname(__file__), "results")
ONLINE_S = 1200.0
WARMUP_BATCHES = 300
SEGMENT_BATCHES = 300  # the early and late 5 min compared for growth
WHOLE_DRIVE_S = (600.0, 1800.0, 3600.0)


def online() -> dict[str, Any]:
    """Per-update ms, p50 and p99 after the warm-up, with the tests on and off."""
    d = simulation.street_grid_drive(ONLINE_S, 7, keyframe_hz=10.0)
    sessions = {
        risk: OnlineSession(d.stations_w, OnlineConfig(default_sigma=0.3, monitor_risk=risk))
        for risk in (None, 1e-5)
    }
    ms: dict[Any, list[float]] = {k: [] for k in sessions}
    for batch in progress(online_batches(d.times, d.vo_n, d.range_rows), desc="online batches"):
        for risk, s in sessions.items():
            t0 = time.perf_counter()
            s.add(*batch)
            s.summary()
            ms[risk].append(1e3 * (time.perf_counter() - t0))
    out = {}
    for risk, v in ms.items():
        a = np.array(v[WARMUP_BATCHES:])
        alarms = (sessions[risk].summary().get("integrity") or {}).get("alarm_count")
        out["on" if risk else "off"] = (np.percentile(a, 50), np.percentile(a, 99), alarms)
    # growth with the drive: the on/off p50 ratio early (after the warm-up) and at the end
    early = slice(WARMUP_BATCHES, WARMUP_BATCHES + SEGMENT_BATCHES)
    late = slice(-SEGMENT_BATCHES, None)
    out["growth"] = tuple(
        float(np.median(ms[1e-5][seg]) / np.median(ms[None][seg])) for seg in (early, late)
    )
    return out


Row = tuple[float, int, float, float, int, float]


def whole_drive() -> list[Row]:
    """(drive s, keyframes, solve s, fault tests s, tests, the GLRs one at a time s) per drive
    length; the last re-solves the drive's hypotheses with ``glr`` one by one (one sparse solve
    each), beside ``glr_all``'s batched solves in the same process."""
    spent: dict[str, Any] = {}
    timed_tests, run_tests = fault_detection.fusion_fault_tests, fault_detection.run_tests

    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        out = timed_tests(*args, **kwargs)
        spent["s"], spent["n"] = time.perf_counter() - t0, len(out)
        return out

    def kept(system: Any, hypotheses: Any, false_alarm: float) -> Any:
        spent["system"], spent["hypotheses"] = system, list(hypotheses)
        return run_tests(system, hypotheses, false_alarm)

    session_module.fusion_fault_tests = timed  # type: ignore[assignment]
    fault_detection.run_tests = kept  # type: ignore[assignment]
    rows = []
    try:
        for dur in progress(WHOLE_DRIVE_S, desc="whole drives"):
            d = simulation.street_grid_drive(dur, 1)
            t0 = time.perf_counter()
            solve_session(d.times, d.vo_n, d.range_rows, d.stations_w, covariances=False)
            solve_s = time.perf_counter() - t0
            system, hyps = spent["system"], spent["hypotheses"]
            t0 = time.perf_counter()
            for h in hyps:
                fault_detection.glr(system, h)
            rows.append(
                (dur, len(d.times), solve_s, spent["s"], spent["n"], time.perf_counter() - t0)
            )
    finally:
        session_module.fusion_fault_tests = timed_tests  # type: ignore[assignment]
        fault_detection.run_tests = run_tests  # type: ignore[assignment]
    return rows


def report(on_off: dict[str, Any], whole: list[Row]) -> str:
    (p50_off, p99_off, _), (p50_on, p99_on, alarms) = on_off["off"], on_off["on"]
    lines = [
        "# What the integrity checks cost",
        "",
        "Produced by `python -m bench.integrity_cost --write`.",
        "",
        f"## Fixed-lag session, {ONLINE_S / 60:.0f} min street grid at 10 Hz, 1 s batches "
        f"(after {WARMUP_BATCHES} batches), interleaved",
        "",
        "| range innovation tests | per update p50 ms | p99 ms | alarms |",
        "|---|---|---|---|",
        f"| off | {p50_off:.2f} | {p99_off:.2f} | - |",
        f"| on (risk 1e-5) | {p50_on:.2f} | {p99_on:.2f} | {alarms} |",
        f"| on / off | {p50_on / p50_off:.2f} | {p99_on / p99_off:.2f} | |",
        "",
        f"On / off p50 over minutes 5-10: {on_off['growth'][0]:.2f}; over the last 5 min: "
        f"{on_off['growth'][1]:.2f} (the tests' state is O(stations heard), their work per "
        "update O(its ranges)).",
        "",
        "## Whole-drive solve (2 Hz street grid): the GLR fault tests' share",
        "",
        "| drive min | keyframes | solve s | fault tests s | share | tests | ms each "
        "| GLRs one at a time s | batched / one at a time |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for dur, k, solve_s, glr_s, n, single_s in whole:
        lines.append(
            f"| {dur / 60:.0f} | {k} | {solve_s:.1f} | {glr_s:.2f} | "
            f"{100 * glr_s / solve_s:.1f} % | {n} | {1e3 * glr_s / max(n, 1):.1f} "
            f"| {single_s:.2f} | {glr_s / single_s:.2f} |"
        )
    lines += [
        "",
        "Each hypothesis costs a column or two of a sparse solve with the solution's",
        "factorisation, O(unknowns) each (`glr_all` solves `SOLVE_COLUMNS` = "
        f"{fault_detection.SOLVE_COLUMNS} at a time; the fault tests' time",
        "includes building the hypotheses), and the hypotheses grow with the stations heard",
        "and the 200 m VO stretches: the fault tests grow as drive x hypotheses, faster than",
        "the solve.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    args = bench_parser(__doc__).parse_args(argv)
    text = report(online(), whole_drive())
    write_result(os.path.join(RESULTS, "integrity_cost.md"), text, args.write)


if __name__ == "__main__":
    main()
