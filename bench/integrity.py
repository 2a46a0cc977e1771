"""Integrity of ``solve_session`` with the library's defaults: protection levels, ellipses,
alarms on nominal drives, and the detection of injected faults, on Plaza and in simulation.

What is measured, per pose pooled over drives:

- **PL violations**: poses whose horizontal error exceeds their protection level, at the
  default integrity risk 1e-7 and at 1e-5 (``factors.protection_levels``);
- **95 % ellipse coverage**: poses whose error lies inside their 95 % covariance ellipse (of
  ``accuracy_covariances``, linearised at the estimate; the protection levels are computed from
  ``world_covariances``, linearised at the fold's 1e-7 bound where the route crosses a station);
- **alarm rate**: nominal drives with any alarm (``integrity.consistent`` False);
- **detection**: faulted drives with an alarm, the share whose strongest fired test names the
  injected fault, and the time from the fault's onset to the first alarm (the drive solved
  again up to onset + 2, 5, 10, 20, 40, 80 s; no alarm is possible before the session is
  resolved, i.e. before two stations have been located);
- **anchor misleading "ok"**: ``bench.anchor_integrity`` on near-straight drives.

Simulated drives: ``factors.simulation.street_grid_drive`` (120 s at 5 m/s, 2 keyframes/s,
stations every 100 m with 30 m coverage), a heavy-tailed radio (0.3 m sigma, 0.3 m bias, 5 %
scale error, 3 % NLOS outliers of +5-20 m), VO with 1 % drift; nothing about the noise is passed
to the solver. Faults (``factors.simulation.faults``), on the first station first heard after 30 s:
its coordinates wrong by 5 m in a random direction; its ranges 3 m long from its first range on
(NLOS); or the VO translations 5 % long for 20 s (100 m) from 40 s. Plaza: the real drives at
coverage radii 15-45 m, DR as VO with its sigmas per step (what a user of that odometry has),
faults per station heard at 20, 30 and 40 m (5 m coordinate error, 3 m NLOS step from a quarter
into the station's ranges) and a 5 % VO scale error over 300 m at 20 % and 50 % of the drive.
Each Plaza run is made twice: on the odometry as recorded, and with its backward steps signed
(``factors.datasets.plaza.with_backward_steps_signed``: the data set records the distance
unsigned, so a reversal is integrated forward; its sign is found from GT, 20 of Plaza1's 9,657
steps and 10 of Plaza2's 4,090).

    python -m bench.integrity [--sims 1000] [--fault-sims 200] [--write]
    python -m bench.integrity --plaza-only [--write]   # Plaza alone, to integrity_plaza.md
"""

from __future__ import annotations

import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from bench.cli import bench_parser, progress, write_result
from singlelink.factors import (
    OnlineConfig,
    OnlineSession,
    protection_levels,
    simulation,
    solve_session,
)
from singlelink.factors.batching import online_batches
from singlelink.factors.datasets.plaza import (
    PlazaData,
    load_plaza,
    single_link_mask,
    with_backward_steps_signed,
)
from singlelink.factors.fault_detection import DETECTION_POWER
from singlelink.factors.simulation import bias_station, displace_station, scale_vo
from singlelink.factors.trajectory import ate

RESULTS = os.path.join(os.path.dirname(__file__), "results")
RISKS = (1e-7, 1e-5)
CHI2_2_95 = 5.991464547107979  # chi2.ppf(0.95, 2)
SIM = {"sigma": 0.3, "bias": 0.3, "scale": 0.05, "outlier_fraction": 0.03}
SIM_DURATION_S = 120.0
FAULT_AFTER_S = 30.0
VO_FAULT = (40.0, 20.0, 0.05)  # onset s, duration s, scale
DELAYS_S = (2.0, 5.0, 10.0, 20.0, 40.0, 80.0)
PLAZA_RADII = (15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0)
PLAZA_FAULT_RADII = (20.0, 30.0, 40.0)
PLAZA_ODO_SIGMAS = np.array([0.02, 0.02, 0.002])
SIGNED = ", reversals signed"  # the label suffix of a run on with_backward_steps_signed
PLAZA_RUNS = tuple(n + v for n in ("Plaza1", "Plaza2") for v in ("", SIGNED))
FAULT_KINDS = ("station", "nlos", "vo_scale")
ONLINE_DURATION_S = 300.0
ONLINE_FAULT_AFTER_S = 150.0  # the session is resolved by then
_KIND_TEST = {"station": "station_position", "nlos": "station_bias", "vo_scale": "vo_scale"}
#: the injected size of each fault kind: metres, metres, a fraction of the translation
FAULT_SIZE = {"station": 5.0, "nlos": 3.0, "vo_scale": VO_FAULT[2]}


def pose_stats(result: Any, truth_xy: np.ndarray) -> dict[str, Any]:
    """Per-pose error against the protection levels and the 95 % ellipse of a resolved solve."""
    err_v = result.world_poses[:, :2] - truth_xy
    err = np.hypot(*err_v.T)
    cov = result.accuracy_covariances[:, :2, :2]
    m2 = np.einsum("ki,kij,kj->k", err_v, np.linalg.inv(cov), err_v)
    out: dict[str, Any] = {"poses": len(err), "inside95": int(np.sum(m2 <= CHI2_2_95))}
    for risk in RISKS:
        pl = protection_levels(result.world_covariances, risk)
        out[f"violations_{risk:g}"] = int(np.sum(err > pl))
        out[f"max_ratio_{risk:g}"] = float(np.max(err / pl))
    return out


def sim_drive(seed: int) -> simulation.StreetGridDrive:
    return simulation.street_grid_drive(SIM_DURATION_S, seed, **SIM)  # type: ignore[arg-type]


def sim_nominal(seed: int) -> dict[str, Any]:
    """One nominal simulated drive: status, alarm and :func:`pose_stats`."""
    d = sim_drive(seed)
    r = solve_session(d.times, d.vo_n, d.range_rows, d.stations_w)
    out: dict[str, Any] = {"seed": seed, "status": r.status}
    if r.status == "resolved" and r.integrity is not None:
        out |= {"alarm": not r.integrity.consistent} | pose_stats(r, d.truth_w[:, :2])
    return out


def _faulted(d: simulation.StreetGridDrive, kind: str, seed: int) -> tuple[Any, ...] | None:
    """``(poses_n, rows, stations, onset s, subject)`` of drive ``d`` with fault ``kind``."""
    if kind == "vo_scale":
        onset, length, scale = VO_FAULT
        k0 = int(np.searchsorted(d.times, onset))
        k1 = int(np.searchsorted(d.times, onset + length))
        return scale_vo(d.vo_n, scale, k0, k1), d.range_rows, d.stations_w, onset, (k0, k1)
    first: dict[str, float] = {}
    for t, sid, _ in d.range_rows:
        first.setdefault(sid, t)
    later = [s for s, t in first.items() if t >= FAULT_AFTER_S]
    counts = {s: sum(1 for r in d.range_rows if r[1] == s) for s in later}
    later = [s for s in later if counts[s] >= 6]
    if not later:
        return None
    sid = min(later, key=lambda s: first[s])
    if kind == "station":
        angle = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi)
        offset = FAULT_SIZE["station"] * np.array([np.cos(angle), np.sin(angle)])
        return d.vo_n, d.range_rows, displace_station(d.stations_w, sid, offset), first[sid], sid
    rows = bias_station(d.range_rows, sid, FAULT_SIZE["nlos"], first[sid])
    return d.vo_n, rows, d.stations_w, first[sid], sid


def _names_fault(report: Any, kind: str, subject: Any) -> bool:
    """Whether the strongest fired test (by statistic over threshold) is the injected fault."""
    fired = sorted(report.detected, key=lambda f: -f.statistic / f.threshold)
    if not fired or fired[0].kind != _KIND_TEST[kind]:
        return False
    if kind == "vo_scale":
        a, b = fired[0].keyframes
        return a < subject[1] and b > subject[0]
    return fired[0].subject == str(subject)


def _fault_mdb(report: Any, kind: str, subject: Any, onset_kf: int = 0) -> float:
    """The minimal detectable size (``FaultTest.mdb``) of the test that matches the injected
    fault best: the station's position test; of its bias tests, and of the VO-scale tests,
    the one whose keyframe span overlaps the fault's most (intersection over union; a bias
    fault runs from ``onset_kf`` to the station's last range, a VO fault over the keyframes
    ``subject``). Inf when no test of it is testable."""
    tests = [
        t
        for t in report.faults
        if t.kind == _KIND_TEST[kind] and (kind == "vo_scale" or t.subject == str(subject))
    ]
    if not tests:
        return float("inf")
    if kind == "station":
        return float(tests[0].mdb)
    span = subject if kind == "vo_scale" else (onset_kf, max(t.keyframes[1] for t in tests))
    return float(max(tests, key=lambda t: _overlap(t.keyframes, span)).mdb)


def _overlap(a: tuple[int, int], b: tuple[int, int]) -> float:
    """Intersection over union of two keyframe spans."""
    inter = max(0, min(a[1], b[1]) - max(a[0], b[0]))
    return inter / max(max(a[1], b[1]) - min(a[0], b[0]), 1)


def _detection(report: Any, kind: str, subject: Any, onset_kf: int = 0) -> dict[str, Any]:
    """Whether the injected fault raised an alarm, whether the strongest test names it, the
    MDB of its best-matching test and whether the injected size reaches it."""
    mdb = _fault_mdb(report, kind, subject, onset_kf)
    return {
        "detected": not report.consistent,
        "identified": _names_fault(report, kind, subject),
        "mdb": mdb,
        "detectable": FAULT_SIZE[kind] >= mdb,
    }


def _alarm_delay(d: Any, poses: np.ndarray, rows: list, stations: dict, onset: float) -> float:
    """Seconds from ``onset`` to the first prefix solve that raises an alarm (NaN: none)."""
    for delay in DELAYS_S:
        end = onset + delay
        if end > d.times[-1]:
            break
        k = int(np.searchsorted(d.times, end, side="right"))
        r = solve_session(
            d.times[:k], poses[:k], [x for x in rows if x[0] <= end], stations, covariances=False
        )
        if r.integrity is not None and not r.integrity.consistent:
            return delay
    return float("nan")


def sim_fault(seed: int, kind: str) -> dict[str, Any]:
    """One simulated drive with fault ``kind``: alarm, identified, time to alarm."""
    d = sim_drive(seed)
    spec = _faulted(d, kind, seed)
    if spec is None:
        return {"seed": seed, "kind": kind, "status": "no station after the onset"}
    poses, rows, stations, onset, subject = spec
    r = solve_session(d.times, poses, rows, stations, covariances=False)
    out: dict[str, Any] = {"seed": seed, "kind": kind, "status": r.status}
    if r.status != "resolved" or r.integrity is None:
        return out
    out |= _detection(r.integrity, kind, subject, int(np.searchsorted(d.times, onset)))
    detected = out["detected"]
    out["delay_s"] = _alarm_delay(d, poses, rows, stations, onset) if detected else float("nan")
    return out


def _plaza_solve(data: Any, rows: list, stations: dict, poses: np.ndarray, cov: bool) -> Any:
    sig = np.tile(PLAZA_ODO_SIGMAS, (len(data.motions), 1))
    return solve_session(data.times, poses, rows, stations, odometry_sigmas_n=sig, covariances=cov)


def plaza_run(label: str) -> PlazaData:
    """The data of a ``PLAZA_RUNS`` label."""
    d = load_plaza(label.removesuffix(SIGNED))
    return with_backward_steps_signed(d) if label.endswith(SIGNED) else d


def plaza_nominal(name: str, radius: float) -> dict[str, Any]:
    """One nominal Plaza run (``name`` a ``PLAZA_RUNS`` label): status, alarm, flags and
    :func:`pose_stats`."""
    d = plaza_run(name)
    r = _plaza_solve(
        d, d.range_rows(single_link_mask(d, radius)), d.beacons, d.dead_reckoning(), True
    )
    out: dict[str, Any] = {"data": name, "radius": radius, "status": r.status}
    if r.status == "resolved" and r.integrity is not None:
        out |= {
            "alarm": not r.integrity.consistent,
            "flags": list(r.integrity.flags),
            "ate": ate(r.world_poses, d.gt_xy),
        }
        out |= pose_stats(r, d.gt_xy)
    return out


def plaza_faults(name: str, radius: float) -> list[dict[str, Any]]:
    """Every injected fault of the module docstring on one Plaza run (a ``PLAZA_RUNS`` label)."""
    d = plaza_run(name)
    rows = d.range_rows(single_link_mask(d, radius))
    dr = d.dead_reckoning()
    rng = np.random.default_rng(int(radius))
    cases: list[tuple[str, Any, list, dict, np.ndarray, int]] = []
    for sid in sorted({int(r[1]) for r in rows}):
        angle = rng.uniform(0.0, 2.0 * np.pi)
        moved = displace_station(
            d.beacons, sid, FAULT_SIZE["station"] * np.array([np.cos(angle), np.sin(angle)])
        )
        cases.append(("station", sid, rows, moved, dr, 0))
        t = np.array([r[0] for r in rows if int(r[1]) == sid])
        onset = t.min() + 0.25 * (t.max() - t.min())
        k_on = int(np.searchsorted(d.times, onset))
        cases.append(
            ("nlos", sid, bias_station(rows, sid, FAULT_SIZE["nlos"], onset), d.beacons, dr, k_on)
        )
    travel = np.concatenate([[0.0], np.cumsum(np.abs(d.motions[:, 0]))])
    for at in (0.2, 0.5):
        k0 = int(np.searchsorted(travel, at * travel[-1]))
        k1 = int(np.searchsorted(travel, travel[k0] + 300.0))
        faulted = scale_vo(dr, FAULT_SIZE["vo_scale"], k0, k1)
        cases.append(("vo_scale", (k0, k1), rows, d.beacons, faulted, k0))
    out = []
    for kind, subject, case_rows, stations, poses, onset_kf in cases:
        r = _plaza_solve(d, case_rows, stations, poses, False)
        rec: dict[str, Any] = {"data": name, "radius": radius, "kind": kind, "status": r.status}
        if r.status == "resolved" and r.integrity is not None:
            rec |= _detection(r.integrity, kind, subject, onset_kf)
        out.append(rec)
    return out


def online_run(seed: int, kind: str) -> dict[str, Any]:
    """One fixed-lag session (``OnlineSession``, the service's estimator) on a simulated
    drive of ``ONLINE_DURATION_S``, nominal or with a station fault on the first station first
    heard after ``ONLINE_FAULT_AFTER_S`` (after resolution): alarm and time to alarm."""
    d = simulation.street_grid_drive(ONLINE_DURATION_S, seed, **SIM)  # type: ignore[arg-type]
    rows, stations, onset, sid = d.range_rows, d.stations_w, None, None
    if kind != "nominal":
        first: dict[str, float] = {}
        for t, s, _ in d.range_rows:
            first.setdefault(s, t)
        sid = min((s for s, t in first.items() if t >= ONLINE_FAULT_AFTER_S), key=first.get)
        onset = first[sid]
        if kind == "station":
            angle = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi)
            offset = FAULT_SIZE["station"] * np.array([np.cos(angle), np.sin(angle)])
            stations = displace_station(stations, sid, offset)
        else:
            rows = bias_station(rows, sid, FAULT_SIZE["nlos"], onset)
    session = OnlineSession(stations, OnlineConfig(default_sigma=0.5))
    alarm_t = None
    for kfs, rng in online_batches(d.times, d.vo_n, rows):
        session.add(kfs, rng)
        if kfs and alarm_t is None and session.summary()["current"].get("alarm"):
            alarm_t = kfs[-1][0]
    summary = session.summary()
    integ = summary.get("integrity") or {}
    events = integ.get("events", [])
    out: dict[str, Any] = {"seed": seed, "kind": kind, "status": summary["status"]}
    out["tested"] = int(integ.get("tested", 0))
    if kind == "nominal":
        out["alarm"] = bool(integ.get("alarm_count", 0))
        return out
    after = [e for e in events if onset is not None and e["last_t"] >= onset]
    out["detected"] = bool(after)
    out["identified"] = bool(after) and after[0]["station_id"] == sid
    out["delay_s"] = (
        float(alarm_t - onset) if alarm_t is not None and onset is not None else float("nan")
    )
    return out


def _sum(rows: list[dict[str, Any]], key: str) -> int:
    return int(sum(r.get(key, 0) for r in rows))


def _pose_table(label: str, rows: list[dict[str, Any]]) -> str:
    ok = [r for r in rows if "poses" in r]
    poses = _sum(ok, "poses")
    alarms = sum(1 for r in ok if r["alarm"])
    cells = [label, f"{len(ok)} / {len(rows)}", str(poses)]
    for risk in RISKS:
        worst = max((r[f"max_ratio_{risk:g}"] for r in ok), default=float("nan"))
        cells.append(f"{_sum(ok, f'violations_{risk:g}')} (max err/PL {worst:.2f})")
    cells += [
        f"{100.0 * _sum(ok, 'inside95') / max(poses, 1):.1f} %",
        f"{alarms} ({100.0 * alarms / max(len(ok), 1):.1f} %)",
        f"{ok[0]['ate']:.2f}" if len(ok) == 1 and "ate" in ok[0] else "-",
    ]
    return "| " + " | ".join(cells) + " |"


def _fault_table(label: str, rows: list[dict[str, Any]], per_radius: bool = True) -> str:
    ok = [r for r in rows if "detected" in r]
    det = [r for r in ok if r["detected"]]
    delays = np.array([r["delay_s"] for r in det if "delay_s" in r], dtype=float)
    timed = delays[np.isfinite(delays)]
    cells = [
        label,
        f"{len(ok)} / {len(rows)}",
        f"{len(det)} ({100.0 * len(det) / max(len(ok), 1):.1f} %)",
        f"{100.0 * sum(r['identified'] for r in ok) / max(len(ok), 1):.1f} %",
    ]
    if len(delays):
        cells.append(
            f"{np.median(timed):.0f} / {np.max(timed):.0f} s ({len(timed)} alarmed)"
            if len(timed)
            else "none within 80 s"
        )
    else:
        cells.append("-")
    if any("mdb" in r for r in rows):  # the whole-drive tests' (the fixed-lag ones have none)
        cells += _mdb_cells(ok)
    if per_radius:
        cells.append(_by_radius(ok))
    return "| " + " | ".join(cells) + " |"


def _mdb_cells(rows: list[dict[str, Any]]) -> list[str]:
    """Detected of the faults at least their tests' MDB; the MDB's median and maximum (inf:
    a fault no test can see)."""
    able = [r for r in rows if r.get("detectable")]
    mdb = np.array([r["mdb"] for r in rows if "mdb" in r], dtype=float)
    if not len(mdb):
        return ["-", "-"]
    hit = sum(r["detected"] for r in able)
    share = f" ({100.0 * hit / len(able):.1f} %)" if able else ""
    return [f"{hit} / {len(able)}{share}", f"{np.median(mdb):.3g} / {np.max(mdb):.3g}"]


def _by_radius(rows: list[dict[str, Any]]) -> str:
    """Detected / resolved per coverage radius, and how many of them reach their tests' MDB;
    ``-`` for runs without one (simulated)."""
    radii = sorted({r["radius"] for r in rows if "radius" in r})
    cells = []
    for rad in radii:
        at = [r for r in rows if r.get("radius") == rad]
        able = sum(bool(r.get("detectable")) for r in at)
        cells.append(f"{sum(r['detected'] for r in at)}/{len(at)} ({able} >= MDB)")
    return ", ".join(cells) or "-"


def _run(sims: int, fault_sims: int, online: int, workers: int, plaza: bool) -> dict[str, Any]:
    with ProcessPoolExecutor(workers) as pool:
        jobs = {
            **{
                f"online_{k}": [pool.submit(online_run, 20_000 + s, k) for s in range(online)]
                for k in ("nominal", "station", "nlos")
            },
            "nominal": [pool.submit(sim_nominal, s) for s in range(sims)],
            **{
                k: [pool.submit(sim_fault, 10_000 + s, k) for s in range(fault_sims)]
                for k in FAULT_KINDS
            },
        }
        if plaza:
            jobs["plaza"] = [
                pool.submit(plaza_nominal, n, r) for n in PLAZA_RUNS for r in PLAZA_RADII
            ]
            jobs["plaza_faults"] = [
                pool.submit(plaza_faults, n, r) for n in PLAZA_RUNS for r in PLAZA_FAULT_RADII
            ]
        out = {k: [j.result() for j in progress(v, desc=k)] for k, v in jobs.items()}
    if plaza:
        out["plaza_faults"] = [x for group in out["plaza_faults"] for x in group]
    return out


def _anchor_section(runs: int) -> list[str]:
    try:
        from bench.anchor_integrity import misleading_ok_rate
    except ImportError:  # pragma: no cover - the anchor study is a separate module
        return ["(bench.anchor_integrity not available)"]
    res = misleading_ok_rate(runs, seed=0)
    return [
        'Anchor misleading "ok" (`bench.anchor_integrity`, near-straight drives): '
        + ", ".join(f"{k} {v}" for k, v in res.items() if not isinstance(v, dict)),
    ]


def _online_lines(out: dict[str, Any]) -> list[str]:
    nominal = out.get("online_nominal", [])
    if not nominal:
        return []
    alarms = sum(r["alarm"] for r in nominal)
    tested = sum(r["tested"] for r in nominal)
    names = {"station": "station coordinates 5 m off", "nlos": "NLOS 3 m on one station"}
    return [
        "",
        f"## Fixed-lag sessions (the service's estimator), {ONLINE_DURATION_S:.0f} s drives, "
        f"faults after {ONLINE_FAULT_AFTER_S:.0f} s",
        "",
        f"Nominal: {alarms} of {len(nominal)} sessions with an alarm "
        f"({tested} per-station innovation tests in all).",
        "",
        "| fault | resolved / run | detected | first alarm names it | time to alarm median / max |",
        "|---|---|---|---|---|",
        *[
            _fault_table(names[k], out.get(f"online_{k}", []), per_radius=False)
            for k in ("station", "nlos")
        ],
    ]


MDB_NOTE = (
    "MDB: the minimal detectable size (`FaultTest.mdb`: the smallest fault, along its worst "
    "direction, that fires its test with probability "
    f"`DETECTION_POWER` = {DETECTION_POWER:g} at the Bonferroni threshold) of the test that "
    "matches the fault best (its position test for a station; of the bias and VO-scale tests, "
    "the one whose span overlaps the fault's most): metres for a station, a fraction for the "
    "VO scale. A fault below it is one the drive's geometry cannot be expected to show; of "
    f"those at or above it, at least {100 * DETECTION_POWER:g} % should be detected."
)


def report(out: dict[str, Any], anchor: list[str], seconds: float, command: str = "--write") -> str:
    head_p = (
        "| drives | resolved / run | poses | PL violations at 1e-7 | PL violations at 1e-5 "
        "| 95 % ellipse coverage | drives with an alarm | ATE m |"
    )
    head_f = (
        "| fault | resolved / run | detected | strongest test names it "
        "| time to alarm median / max | detected of those >= MDB | MDB median / max "
        "| detected per radius |"
    )
    lines = [
        "# Integrity: protection levels, ellipses, alarms and fault detection",
        "",
        f"Produced by `python -m bench.integrity {command}` ({seconds / 60:.0f} min on 2 cores). "
        "What is run and injected: the module docstring of `bench/integrity.py`. Targets "
        "(issue 13): PL violations 0 on Plaza, none in 1e5 simulated poses at 1e-5; 95 % "
        "ellipse coverage 93-97 %; alarms on nominal drives <= 5 %; detection >= 95 % for a 5 m "
        'station coordinate error and a 3 m NLOS bias; anchor misleading "ok" <= 0.1 %.',
        "",
        "## Nominal drives",
        "",
        head_p,
        "|" + "---|" * 8,
    ]
    if out.get("nominal"):
        lines.append(_pose_table(f"simulated, {SIM_DURATION_S:.0f} s", out["nominal"]))
    for name in PLAZA_RUNS:
        for r in [x for x in out.get("plaza", []) if x["data"] == name]:
            lines.append(_pose_table(f"{name}, R {r['radius']:.0f} m", [r]))
    lines += ["", "## Injected faults", "", MDB_NOTE, "", head_f, "|" + "---|" * 8]
    names = {
        "station": "station coordinates 5 m off",
        "nlos": "NLOS 3 m on one station",
        "vo_scale": "VO scale 5 %",
    }
    for kind in FAULT_KINDS:
        if out.get(kind):
            lines.append(_fault_table(f"simulated: {names[kind]}", out[kind]))
    for name in PLAZA_RUNS:
        for kind in FAULT_KINDS:
            rows = [
                x for x in out.get("plaza_faults", []) if x["data"] == name and x["kind"] == kind
            ]
            if rows:
                lines.append(_fault_table(f"{name} (R 20/30/40 m): {names[kind]}", rows))
    lines += _online_lines(out)
    flagged = [r for r in out.get("plaza", []) if r.get("alarm")]
    lines += [
        "",
        "Plaza nominal runs with an alarm: "
        + (
            "; ".join(f"{r['data']} R {r['radius']:.0f}: {' | '.join(r['flags'])}" for r in flagged)
            or "none"
        ),
        "",
        *anchor,
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = bench_parser(__doc__)
    parser.add_argument("--sims", type=int, default=1000, help="nominal simulated drives")
    parser.add_argument("--fault-sims", type=int, default=200, help="simulated drives per fault")
    parser.add_argument("--online-sims", type=int, default=100, help="fixed-lag sessions per case")
    parser.add_argument("--anchor-runs", type=int, default=10000, help="anchor Monte Carlo runs")
    parser.add_argument("--workers", type=int, default=2, help="processes")
    parser.add_argument("--no-plaza", action="store_true", help="skip the Plaza runs")
    parser.add_argument(
        "--plaza-only", action="store_true", help="only the Plaza runs, to integrity_plaza.md"
    )
    args = parser.parse_args(argv)
    if args.plaza_only:
        args.sims = args.fault_sims = args.online_sims = args.anchor_runs = 0
    t0 = time.perf_counter()
    out = _run(args.sims, args.fault_sims, args.online_sims, args.workers, not args.no_plaza)
    anchor = (
        _anchor_section(args.anchor_runs)
        if args.anchor_runs
        else ['Anchor misleading "ok": see [anchor_integrity.md](anchor_integrity.md).']
    )
    if args.plaza_only:
        anchor = ["Simulated drives and the anchor study: [integrity.md](integrity.md)."]
    command = "--plaza-only --write" if args.plaza_only else "--write"
    text = report(out, anchor, time.perf_counter() - t0, command)
    name = "integrity_plaza.md" if args.plaza_only else "integrity.md"
    write_result(os.path.join(RESULTS, name), text, args.write)


if __name__ == "__main__":
    sys.exit(main())
