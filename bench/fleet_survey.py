"""The fleet surveys its stations: unsurveyed and mis-surveyed stations located, and their
radios calibrated, by the sessions that hear them (``factors.station_survey.StationMap``).

Every session is solved with ``factors.solve_session`` and the library defaults (nothing about
the noise given) on the stations the map takes as known (exact surveys, and stations the fleet
located to a largest sigma of 0.5 m), their ranges corrected by the radio of every station the
fleet calibrated (exact surveys included); its ranges to every station it heard are evidence,
and the map is surveyed again after each session. The reference is the same sessions solved
with every station surveyed exactly and no radio calibrated (the paper's assumption).

- Plaza1 (real): the drive split into ``--segments`` successive sessions (single link at
  ``--radius``), two of the four beacons unsurveyed. After each segment: each unsurveyed
  beacon's status, error against its true coordinates and largest sigma; each segment's ATE
  beside the reference's, and beside that of the segments with every beacon surveyed and
  their radios calibrated by the fleet. The range offset and scale found for each, beside a
  fit against GT.
- Simulated fleets: ``--vehicles`` vehicles, 10 min each on the 8 x 8-block street grid
  (``factors.simulation.street_grid_drive``, 81 stations at the corners, range sigma 0.3 m),
  every station's radio with its own offset (uniform +-0.5 m) and scale error (0-4 %).
  (a) half the stations unsurveyed (fixed seed); (b) every station surveyed, 20 of them
  roughly (stated sigma 0.5 m), 10 of those with survey errors of 2-5 m injected; (c) every
  station surveyed exactly. Reported: the error of the stations the fleet located by the
  number of sessions that heard them, the offsets and scales recovered, the ATE of the last
  third of the vehicles against the reference (in (a) also with the surveyed stations' radios
  left uncalibrated), and the stations flagged.

    python -m bench.fleet_survey [--vehicles 24] [--segments 4] [--radius 30] [--write]
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bench.cli import bench_parser, progress, write_result
from singlelink.factors import simulation, solve_session
from singlelink.factors.datasets.plaza import PlazaData, load_plaza, single_link_mask
from singlelink.factors.station_survey import StationMap, StationSurvey
from singlelink.factors.trajectory import ate

RESULTS = Path(__file__).resolve().parent / "results" / "fleet_survey.md"
PLAZA_UNSURVEYED = (2, 3)  # positions in the sorted beacon ids
GRID_DURATION_S = 600.0
ROUGH_SIGMA = 0.5  # metres: the sigma a rough survey states
CHI2_2_95 = 5.991464547107979  # chi2.ppf(0.95, 2)


def _largest_sigma(cov: np.ndarray) -> float:
    return float(np.sqrt(np.linalg.eigvalsh(cov)[-1])) if np.all(np.isfinite(cov)) else np.nan


def _solve(times, poses, rows, stations):
    res = solve_session(times, poses, rows, stations, covariances=True)
    return res


def _ate(res, truth_xy) -> float:
    return ate(res.world_poses[:, :2], truth_xy) if res.status == "resolved" else float("nan")


# ---------------------------------------------------------------------------------------------
# Plaza1


def _beacon_model(data: PlazaData, beacon: int) -> tuple[float, float]:
    """(offset m, scale) of one beacon's ranges fitted against GT (least squares, 3-sigma
    trimmed, as ``factors.datasets.plaza.range_error_model`` does for all of them)."""
    m = data.range_beacons == beacon
    d = np.hypot(*(data.gt_at(data.range_times[m]) - data.beacons[beacon]).T)
    err = data.ranges[m] - d
    keep = np.ones(len(d), dtype=bool)
    for _ in range(4):
        scale, offset = np.polyfit(d[keep], err[keep], 1)
        res = err - (scale * d + offset)
        sigma = 1.4826 * np.median(np.abs(res[keep] - np.median(res[keep])))
        keep = np.abs(res) < 3.0 * sigma
    return float(offset), float(scale)


def plaza(segments: int, radius: float) -> list[str]:
    data = load_plaza("Plaza1")
    ids = sorted(data.beacons)
    unsurveyed = [ids[i] for i in PLAZA_UNSURVEYED]
    surveys = {b: StationSurvey(data.beacons[b]) for b in ids if b not in unsurveyed}
    fleet = StationMap(surveys)
    every = StationMap({b: StationSurvey(data.beacons[b]) for b in ids})  # radios calibrated
    edges = np.linspace(0, len(data.times), segments + 1).astype(int)
    lines = [
        f"### Plaza1, R = {radius:g} m, {segments} segments, beacons {unsurveyed} unsurveyed",
        "",
        "| segment | poses | stations known | ATE m (fleet map) | ATE m (all surveyed) | "
        "ATE m (all surveyed, radios calibrated by the fleet) | "
        + " | ".join(f"beacon {b}: status, error m, sigma m" for b in unsurveyed)
        + " |",
        "|---|---:|---|---:|---:|---:|" + "---|" * len(unsurveyed),
    ]
    for i in progress(range(segments), desc="Plaza1 segments"):
        seg = data.segment(edges[i], edges[i + 1])
        rows = seg.range_rows(single_link_mask(seg, radius))
        known = fleet.known()
        res = _solve(seg.times, seg.dead_reckoning(), fleet.session_ranges(rows), known)
        ref = _solve(seg.times, seg.dead_reckoning(), rows, data.beacons)
        cal = _solve(seg.times, seg.dead_reckoning(), every.session_ranges(rows), every.known())
        fleet.add_session(f"segment {i + 1}", seg.times, res, rows)
        every.add_session(f"segment {i + 1}", seg.times, cal, rows)
        every.update()
        est = fleet.update()
        cells = []
        for b in unsurveyed:
            e = est.get(b)
            if e is None:
                cells.append("not heard")
                continue
            err = np.linalg.norm(e.fleet_position_w - data.beacons[b])
            cells.append(f"{e.status}, {err:.2f}, {_largest_sigma(e.fleet_covariance_w):.2f}")
        lines.append(
            f"| {i + 1} | {len(seg.times)} | {sorted(known)} | {_ate(res, seg.gt_xy):.3f} | "
            f"{_ate(ref, seg.gt_xy):.3f} | {_ate(cal, seg.gt_xy):.3f} | " + " | ".join(cells) + " |"
        )
    lines += [
        "",
        "| beacon | offset m found (GT fit) | scale found (GT fit) | sessions | ranges |",
        "|---|---|---|---:|---:|",
    ]
    for b in unsurveyed:
        e = fleet.estimates.get(b)
        if e is None or e.status != "ok":
            lines.append(f"| {b} | - | - | - | - |")
            continue
        off, sc = _beacon_model(data, b)
        lines.append(
            f"| {b} | {e.offset:+.2f} +- {e.offset_sigma:.2f} ({off:+.2f}) | "
            f"{e.scale:+.3f} +- {e.scale_sigma:.3f} ({sc:+.3f}) | {e.sessions} | {e.ranges} |"
        )
    return lines


# ---------------------------------------------------------------------------------------------
# simulated fleets


def _radios(ids: list[str], seed: int) -> dict[str, tuple[float, float]]:
    gen = np.random.default_rng(seed)
    return {s: (float(gen.uniform(-0.5, 0.5)), float(gen.uniform(0.0, 0.04))) for s in ids}


def _fleet_drives(n: int, radios: dict[str, tuple[float, float]]):
    """``n`` street-grid drives (seeds 100..), each range given its station's offset and scale
    (applied to the true distance at the range's keyframe)."""
    out = []
    for v in range(n):
        d = simulation.street_grid_drive(GRID_DURATION_S, 100 + v, sigma=0.3)
        rows = []
        for t, sid, r in d.range_rows:
            k = int(round(t * 2.0))  # 2 Hz keyframes, one range each
            dist = float(np.hypot(*(d.truth_w[k, :2] - d.stations_w[sid])))
            off, sc = radios[sid]
            rows.append((t, sid, max(r + off + sc * dist, 0.0)))  # a radio reads >= 0
        out.append((d, rows))
    return out


def _run_fleet(drives, surveys, max_sigma: float = 0.5, calibrate_surveyed: bool = True):
    """Each vehicle in turn through a :class:`StationMap`; per vehicle its ATE, status and
    radio model (the session's shared bias and scale)."""
    fleet = StationMap(surveys, max_sigma=max_sigma, calibrate_surveyed=calibrate_surveyed)
    records = []
    for v, (d, rows) in enumerate(progress(drives, desc="vehicles")):
        res = _solve(d.times, d.vo_n, fleet.session_ranges(rows), fleet.known())
        fleet.add_session(v, d.times, res, rows)
        fleet.update()
        records.append(
            {
                "ate": _ate(res, d.truth_w[:, :2]),
                "status": res.status,
                "bias": float(res.bias.get("shared", 0.0)),
                "scale": float(res.scale),
            }
        )
    return fleet, records


def _errors_by_sessions(fleet: StationMap, stations_w, which: set[str]) -> list[str]:
    rows = {}
    for sid, e in fleet.estimates.items():
        if sid not in which or e.status != "ok":
            continue
        err = float(np.linalg.norm(e.fleet_position_w - stations_w[sid]))
        rows.setdefault(min(e.sessions, 4), []).append((err, _largest_sigma(e.fleet_covariance_w)))
    out = [
        "| sessions | stations located | error m median / max | largest sigma m median |",
        "|---|---:|---|---:|",
    ]
    for n in sorted(rows):
        errs = np.array(rows[n])
        label = f"{n}" if n < 4 else ">= 4"
        out.append(
            f"| {label} | {len(errs)} | {np.median(errs[:, 0]):.2f} / "
            f"{errs[:, 0].max():.2f} | {np.median(errs[:, 1]):.2f} |"
        )
    return out


def _coverage(fleet: StationMap, stations_w, which: set[str]) -> str:
    """How often the located stations' 95 % ellipses hold the truth."""
    d2 = []
    for sid, e in fleet.estimates.items():
        if sid in which and e.status == "ok":
            err = e.fleet_position_w - stations_w[sid]
            d2.append(float(err @ np.linalg.solve(e.fleet_covariance_w, err)))
    inside = int(np.sum(np.array(d2) <= CHI2_2_95))
    return (
        f"The fleet's 95 % ellipse holds the truth for {inside} of the {len(d2)} located "
        f"stations ({inside / max(len(d2), 1):.0%})"
    )


def _radio_recovery(fleet: StationMap, radios, which: set[str], records) -> str:
    """A station's offset and scale are its own, on top of the vehicles' radio (each session's
    shared bias and scale, removed from the evidence): compared with what was injected less
    the sessions' mean radio model."""
    ok = [r for r in records if r["status"] == "resolved"]
    bias = float(np.mean([r["bias"] for r in ok]))
    scale = float(np.mean([r["scale"] for r in ok]))
    off, sc, n = [], [], 0
    for sid, e in fleet.estimates.items():
        if sid in which and e.status == "ok":
            n += 1
            off.append((e.offset + bias - radios[sid][0]) / e.offset_sigma)
            sc.append((e.scale + scale - radios[sid][1]) / e.scale_sigma)
    if not n:
        return "no station located"
    o, s = np.abs(off), np.abs(sc)
    return (
        f"The sessions' radio (shared bias and scale, mean over the vehicles): {bias:+.2f} m, "
        f"{scale:+.2%}. Each located station's own offset and scale plus that, against what "
        f"was injected, in their own sigmas over {n} stations: offset median "
        f"{np.median(o):.2f} (within 2 sigma: {np.mean(o < 2):.0%}), scale median "
        f"{np.median(s):.2f} (within 2 sigma: {np.mean(s < 2):.0%})"
    )


def _ate_line(records, reference, label: str = "") -> str:
    third = len(records) // 3
    later = [r["ate"] for r in records[-third:]]
    ref = reference[-third:]
    ok = [i for i, a in enumerate(later) if np.isfinite(a) and np.isfinite(ref[i])]
    ratio = np.mean([later[i] for i in ok]) / np.mean([ref[i] for i in ok]) if ok else np.nan
    return (
        f"ATE of the last {third} vehicles{label}: {np.mean([later[i] for i in ok]):.3f} m "
        f"against {np.mean([ref[i] for i in ok]):.3f} m all surveyed (ratio {ratio:.2f}; "
        f"{len(ok)} of {third} resolved in both)"
    )


def simulated(vehicles: int) -> list[str]:
    probe = simulation.street_grid_drive(1.0, 0)
    stations_w = {k: np.asarray(v, float) for k, v in probe.stations_w.items()}
    ids = sorted(stations_w)
    radios = _radios(ids, 1)
    drives = _fleet_drives(vehicles, radios)
    reference = [
        _ate(_solve(d.times, d.vo_n, rows, stations_w), d.truth_w[:, :2])
        for d, rows in progress(drives, desc="reference")
    ]
    gen = np.random.default_rng(2)
    lines = []
    # (a) half the stations unsurveyed
    unsurveyed = set(gen.choice(ids, len(ids) // 2, replace=False).tolist())
    surveys = {s: StationSurvey(stations_w[s]) for s in ids if s not in unsurveyed}
    fleet, records = _run_fleet(drives, surveys)
    _, uncalibrated = _run_fleet(drives, surveys, calibrate_surveyed=False)
    located = sum(
        fleet.estimates.get(s) is not None and fleet.estimates[s].status == "ok" for s in unsurveyed
    )
    heard = len({s for s in unsurveyed if s in fleet.estimates})
    lines += [
        f"### (a) {len(unsurveyed)} of {len(ids)} stations unsurveyed, {vehicles} vehicles",
        "",
        f"Heard: {heard} unsurveyed stations; located (ok): {located}.",
        "",
        *_errors_by_sessions(fleet, stations_w, unsurveyed),
        "",
        _coverage(fleet, stations_w, unsurveyed) + ".",
        "",
        _radio_recovery(fleet, radios, unsurveyed, records) + ".",
        "",
        _ate_line(records, reference)
        + "; "
        + _ate_line(uncalibrated, reference, ", the surveyed stations' radios not calibrated")
        + ".",
        "",
    ]
    # (b) rough surveys, some of them wrong by 2-5 m
    rough = gen.choice(ids, 20, replace=False).tolist()
    wrong: dict[str, float] = {}
    surveys = {}
    for s in ids:
        if s not in rough:
            surveys[s] = StationSurvey(stations_w[s])
            continue
        if rough.index(s) < 10:
            angle, size = gen.uniform(0, 2 * np.pi), gen.uniform(2.0, 5.0)
            off = size * np.array([np.cos(angle), np.sin(angle)])
            wrong[s] = float(size)
        else:
            off = gen.normal(0.0, ROUGH_SIGMA, 2)
        surveys[s] = StationSurvey(stations_w[s] + off, ROUGH_SIGMA**2 * np.eye(2))
    fleet, records = _run_fleet(drives, surveys)
    lines += [
        f"### (b) 20 stations surveyed roughly (stated sigma {ROUGH_SIGMA:g} m), 10 of them "
        "2-5 m off",
        "",
        "| station | survey error m | fleet status | sessions | fleet error m | largest sigma m "
        "| survey d2 | flagged | sessions use |",
        "|---|---:|---|---:|---:|---:|---:|---|---|",
    ]
    for s in sorted(rough, key=lambda s: -wrong.get(s, 0.0)):
        e = fleet.estimates.get(s)
        err = float(np.linalg.norm(surveys[s].position_w - stations_w[s]))
        if e is None:
            lines.append(f"| {s} | {err:.2f} | not heard | 0 | - | - | - | - | - |")
            continue
        ok = e.status == "ok"
        fleet_err = f"{np.linalg.norm(e.fleet_position_w - stations_w[s]):.2f}" if ok else "-"
        sig = f"{_largest_sigma(e.fleet_covariance_w):.2f}" if ok else "-"
        d2 = f"{e.survey_d2:.1f}" if ok else "-"
        use = e.source if s in fleet.known() else "not used"
        lines.append(
            f"| {s} | {err:.2f} | {e.status} | {e.sessions} | {fleet_err} | {sig} | {d2} | "
            f"{'yes' if e.flagged else 'no'} | {use} |"
        )
    lines += ["", _ate_line(records, reference) + ".", ""]
    # (c) every station surveyed exactly: the fleet calibrates their radios
    _, records = _run_fleet(drives, {s: StationSurvey(stations_w[s]) for s in ids})
    lines += [
        "### (c) every station surveyed exactly, the fleet calibrating their radios",
        "",
        _ate_line(records, reference) + ".",
        "",
    ]
    return lines


def main(argv: list[str] | None = None) -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--vehicles", type=int, default=24, help="simulated fleet size")
    ap.add_argument("--segments", type=int, default=4, help="Plaza1 split into this many")
    ap.add_argument("--radius", type=float, default=30.0, help="Plaza single-link radius, m")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    body = plaza(args.segments, args.radius) + [""] + simulated(args.vehicles)
    head = [
        "# Fleet survey: stations located and calibrated by the sessions that hear them",
        "",
        "Produced by `python -m bench.fleet_survey --write` "
        f"({(time.perf_counter() - t0) / 60:.0f} min on 2 cores). "
        + " ".join(__doc__.split("\n\n")[1].split()),
        "",
    ]
    write_result(RESULTS, "\n".join(head + body) + "\n", args.write)


if __name__ == "__main__":
    main()
