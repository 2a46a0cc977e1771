"""Single-link positioning on the real Plaza1/Plaza2 ranging data.

For each data set and coverage radius R the single-link protocol selects the ranges; the
odometry (DR) stands in for VO; the start pose is unknown to our solver. Reported side by side:

- ours: ``factors.solve_session`` (anchors → T_NW → Eq. 17 fusion, a shared range bias and a
  shared range scale error estimated, Huber), world ATE; and the same with the bias alone (the
  range model before the scale error was found in this data), as an ablation;
- DR: dead reckoning from the true start position with the heading of the reference's first pose;
- reference: GTSAM's own batch LM with GTSAM's C++ ``RangeFactor2D`` to all four beacons (held
  fixed), ``BetweenFactorPose2`` odometry, Huber, the range bias removed (the GT median), the
  start position known (its heading found by a search over the ranges, never from GT heading);
  and the same with the ranges calibrated against GT (offset and scale removed,
  ``factors.datasets.plaza.range_error_model``), so that ours is also compared with a reference that
  knows the range model ours estimates.

ATE = sqrt(mean ||p_est - p_gt||^2) over all poses, in W, with NO alignment: the world frame is
known from the beacon coordinates. Every drive is run on its odometry as recorded and with its
backward steps signed (``bench.integrity.PLAZA_RUNS``; the data set records the DR distance
unsigned), for every method alike.

    python -m bench.plaza [--write]
"""

from __future__ import annotations

import os
import time
from typing import Any

import gtsam
import numpy as np

from bench.cli import bench_parser, progress, save_figure, write_result
from bench.integrity import PLAZA_RUNS, SIGNED, plaza_run
from singlelink.factors import solve_session
from singlelink.factors.datasets.plaza import (
    PlazaData,
    range_bias,
    range_error_model,
    single_link_mask,
)
from singlelink.factors.se2 import integrate
from singlelink.factors.trajectory import ate

RADII = (20.0, 30.0, 40.0)
# odometry sigmas per DR step (x m, y m, heading rad); the same for ours and the reference
ODO_SIGMAS = np.array([0.02, 0.02, 0.002])
# range sigmas, metres: the robust std of range - truth about the median bias (range_bias) on
# Plaza1, and about the fitted scale-and-offset model (range_error_model: 0.53 Plaza1, 0.56 Plaza2)
SIGMA_RANGE_BIAS = 1.2
SIGMA_RANGE = 0.55
HUBER_K = 1.345
RESULTS = os.path.join(os.path.dirname(__file__), "results")


def reference(
    data: PlazaData, rho: np.ndarray, sigma_range: float
) -> tuple[np.ndarray, np.ndarray]:
    """All-beacon batch LM with GTSAM's C++ factors on corrected ranges ``rho`` (M,) m with
    sigma ``sigma_range`` m, known start position; → (K, 2) positions, (K, 3) DR poses."""
    k_count = len(data.times)
    dr = integrate(data.motions)
    start = data.gt_xy[0]
    st = np.array([data.beacons[int(b)] for b in data.range_beacons])
    idx = np.clip(np.searchsorted(data.times, data.range_times), 0, k_count - 1)
    best, heading0 = np.inf, 0.0
    for h in np.linspace(-np.pi, np.pi, 180, endpoint=False):
        c, s = np.cos(h), np.sin(h)
        xy = dr[idx, :2] @ np.array([[c, s], [-s, c]]) + start
        cost = np.sum(np.minimum(np.abs(np.hypot(*(xy - st).T) - rho), 10.0))
        if cost < best:
            best, heading0 = cost, h
    init = integrate(data.motions, (start[0], start[1], heading0))
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    x = lambda k: gtsam.symbol("x", k)  # noqa: E731
    b = lambda j: gtsam.symbol("l", j)  # noqa: E731
    graph.add(
        gtsam.PriorFactorPose2(
            x(0),
            gtsam.Pose2(*init[0]),
            gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 10.0])),
        )
    )
    odo = gtsam.noiseModel.Diagonal.Sigmas(ODO_SIGMAS)
    for k, m in enumerate(data.motions):
        graph.add(gtsam.BetweenFactorPose2(x(k), x(k + 1), gtsam.Pose2(*m), odo))
    for k, p in enumerate(init):
        values.insert(x(k), gtsam.Pose2(*p))
    fixed = gtsam.noiseModel.Isotropic.Sigma(2, 1e-4)
    for j, xy in data.beacons.items():
        values.insert(b(j), gtsam.Point2(*xy))
        graph.add(gtsam.PriorFactorPoint2(b(j), gtsam.Point2(*xy), fixed))
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K),
        gtsam.noiseModel.Isotropic.Sigma(1, sigma_range),
    )
    for k, j, r in zip(idx, data.range_beacons, rho, strict=True):
        graph.add(gtsam.RangeFactor2D(x(int(k)), b(int(j)), float(r), noise))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    return np.array(
        [[result.atPose2(x(k)).x(), result.atPose2(x(k)).y()] for k in range(k_count)]
    ), init


#: What each run passes to ``solve_session`` besides the data: the figures tuned against GT
#: (the range sigma fitted to it, the scale on, no calibration: the previous release's
#: table), what a user has (the odometry's own sigmas, nothing about the radio), and nothing.
VARIANTS = {
    "tuned": {"sigma_range": SIGMA_RANGE, "estimate_scale": True, "calibrate_noise": False},
    "user": {},
    "defaults": {},
}


def ours(data: PlazaData, radius: float, variant: str):
    """``solve_session`` on the single-link ranges with the ``variant``'s arguments."""
    mask = single_link_mask(data, radius)
    kwargs = dict(VARIANTS[variant])
    if variant != "defaults":
        kwargs["odometry_sigmas_n"] = np.tile(ODO_SIGMAS, (len(data.motions), 1))
    t0 = time.perf_counter()
    res = solve_session(
        data.times,
        data.dead_reckoning(),
        data.range_rows(mask),
        data.beacons,
        covariances=False,
        **kwargs,
    )
    return res, int(mask.sum()), time.perf_counter() - t0


def main() -> None:
    args = bench_parser(__doc__).parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for name in progress(PLAZA_RUNS, desc="drives"):
        data = plaza_run(name)
        bias, _ = range_bias(data)
        model = range_error_model(data)
        ref_xy, dr_known = reference(data, data.ranges - bias, SIGMA_RANGE_BIAS)
        cal_xy, _ = reference(data, model.correct(data.ranges), SIGMA_RANGE)
        ate_ref = ate(ref_xy, data.gt_xy)
        ate_cal = ate(cal_xy, data.gt_xy)
        ate_dr = ate(dr_known, data.gt_xy)
        fig, axes = plt.subplots(1, len(RADII), figsize=(6 * len(RADII), 6))
        for ax, radius in zip(axes, RADII, strict=True):
            runs = {v: ours(data, radius, v) for v in VARIANTS}
            res, n_used, secs = runs["user"]
            ates = {
                v: ate(r.world_poses, data.gt_xy) if r.status == "resolved" else np.nan
                for v, (r, _, _) in runs.items()
            }
            ate_ours = ates["user"]
            noise = res.noise
            rows.append(
                {
                    "data": name,
                    "radius": radius,
                    "used": n_used,
                    "ranges": len(data.ranges),
                    "status": res.status,
                    "anchored": sum(a.status == "ok" for a in res.anchors.values()),
                    "ate": ates,
                    "dr": ate_dr,
                    "ref": ate_ref,
                    "cal": ate_cal,
                    "scale": 100.0 * res.scale,
                    "scale_gt": 100.0 * model.scale,
                    "bias": res.bias.get("shared", np.nan),
                    "offset_gt": model.offset,
                    "sigma": noise.range_sigma if noise else np.nan,
                    "sigma_gt": model.sigma,
                    "vo_scale": _vo_scales(noise),
                    "defaults_vo_scale": _vo_scales(runs["defaults"][0].noise),
                    "defaults_sigma": runs["defaults"][0].noise.range_sigma
                    if runs["defaults"][0].noise
                    else np.nan,
                    "consistent": res.integrity.consistent if res.integrity else None,
                    "secs": secs,
                }
            )
            print(rows[-1], flush=True)
            ax.plot(*data.gt_xy.T, "k-", lw=1.0, label="ground truth")
            ax.plot(*dr_known[:, :2].T, "-", color="tab:blue", lw=0.7, label="DR (known start)")
            ax.plot(*ref_xy.T, "-", color="tab:green", lw=0.7, label="all-beacon reference")
            ax.plot(*cal_xy.T, "--", color="tab:olive", lw=0.7, label="reference, calibrated")
            if res.status == "resolved":
                ax.plot(*res.world_poses[:, :2].T, "-", color="tab:red", lw=0.8, label="ours")
            for j, xy in data.beacons.items():
                ax.plot(*xy, "k^")
                ax.add_patch(plt.Circle(xy, radius, fill=False, ls=":", color="0.5"))
                ax.annotate(str(j), xy)
            ax.set_title(f"{name}, R = {radius:.0f} m: ours ATE {ate_ours:.2f} m ({res.status})")
            ax.set_aspect("equal")
            ax.legend(fontsize=7, loc="best")
        fig.tight_layout()
        if not name.endswith(SIGNED):
            save_figure(
                fig, os.path.join(RESULTS, f"plaza_{name.lower()}.png"), args.write, dpi=110
            )
        plt.close(fig)
    write_table(rows, args.write)


def _vo_scales(noise: Any) -> str:
    """``translation / heading`` VO sigma scales of a run's noise estimate, for the table."""
    if noise is None:
        return "-"
    return f"{noise.vo_sigma_scale:.2f} / {noise.vo_heading_scale:.2f}"


def write_table(rows: list, write: bool = False) -> None:
    lines = [
        "# Single-link positioning on Plaza1/Plaza2",
        "",
        "Produced by `python -m bench.plaza`.",
        "",
        "ATE = sqrt(mean over all poses of ||p_est - p_gt||^2), metres, in the world frame",
        "with **no alignment** (the beacon coordinates define W; nothing is fitted to GT).",
        "",
        "`factors.solve_session` on the single-link ranges only, DR as VO, start pose unknown,",
        "one shared range bias, Huber kernel, anchors located with the poses held fixed over",
        "each station's ranges, then the Eq. 17 smoother whose DR poses are variables. What it",
        "is given:",
        "",
        f"- **tuned**: range sigma {SIGMA_RANGE} m (fitted against GT), the range scale estimated",
        "  (`estimate_scale=True`), the odometry sigmas below, no noise calibration",
        "  (`calibrate_noise=False`): the previous release's figures.",
        "- **user**: the odometry sigmas below and nothing about the radio; everything else the",
        "  library's defaults: the range scale estimated when the data show it",
        '  (`estimate_scale="auto"`), the range and VO noise levels calibrated from the',
        "  residuals (`calibrate_noise=True`, `factors.noise_calibration`).",
        "- **defaults**: no sigmas at all (the VO model of 1 % of the distance).",
        "- **DR**: dead reckoning from the true start position with the heading of the reference's",
        "  search (never the GT heading).",
        "- **reference**: GTSAM `LevenbergMarquardtOptimizer`, C++ `RangeFactor2D` to all four",
        "  beacons (all ranges), `BetweenFactorPose2` DR, Huber, range bias removed (GT median),",
        f"  range sigma {SIGMA_RANGE_BIAS} m, known start position.",
        "- **reference, calibrated**: the same on ranges with the GT-fitted offset and scale",
        f"  removed (`factors.datasets.plaza.range_error_model`), range sigma {SIGMA_RANGE} m.",
        f"- odometry sigmas per step {ODO_SIGMAS.tolist()} (m, m, rad).",
        "",
        "Found by the user run, beside the GT fit (`range_error_model`: range - distance =",
        "offset + scale x distance, robust residual std): scale, bias (offset), range sigma; the",
        "VO sigma scales are the factors the calibration put on the given odometry sigmas'",
        "translation and heading (in brackets: on the VO model's, in the defaults run; a heading",
        "the data cannot observe keeps its given level, 1).",
        "",
        "| data | R m | ranges used | status | stations anchored | ATE tuned m | ATE user m "
        "| ATE defaults m | user / tuned | ATE DR m | ATE ref m | ATE ref calibrated m "
        "| user / ref | scale % (GT) | bias m (GT offset) | range sigma m (GT; defaults run) "
        "| VO sigma scale translation / heading (defaults run) | integrity ok | s |",
        "|---" * 19 + "|",
    ]
    for r in rows:
        a = r["ate"]
        lines.append(
            f"| {r['data']} | {r['radius']:.0f} | {r['used']} / {r['ranges']} | {r['status']} "
            f"| {r['anchored']} | {a['tuned']:.2f} | {a['user']:.2f} | {a['defaults']:.2f} "
            f"| {a['user'] / a['tuned']:.2f} | {r['dr']:.2f} | {r['ref']:.2f} | {r['cal']:.2f} "
            f"| {a['user'] / r['ref']:.2f} | {r['scale']:.2f} ({r['scale_gt']:.2f}) "
            f"| {r['bias']:.2f} ({r['offset_gt']:.2f}) | {r['sigma']:.2f} ({r['sigma_gt']:.2f}; "
            f"{r['defaults_sigma']:.2f}) | {r['vo_scale']} ({r['defaults_vo_scale']}) "
            f"| {r['consistent']} "
            f"| {r['secs']:.1f} |"
        )
    p1 = next((r for r in rows if r["data"] == "Plaza1" and r["radius"] == 30.0), None)
    lines += [
        "",
        "Targets: single-link ATE <= 1.0 m on Plaza1 at R = 30 m"
        + (f" ({p1['ate']['user']:.2f} m with the user's arguments)" if p1 else "")
        + ", <= 1.5x the all-beacon reference everywhere, and with what a user has within 1.15x "
        "of the tuned figures at every radius:",
        "",
    ]
    for odometry, picked in (
        ("as recorded", [r for r in rows if not r["data"].endswith(SIGNED)]),
        ("reversals signed", [r for r in rows if r["data"].endswith(SIGNED)]),
    ):
        if not picked:
            continue
        for variant in ("user", "defaults"):
            worst = max(r["ate"][variant] / r["ate"]["tuned"] for r in picked)
            verdict = "met" if worst <= 1.15 else "MISSED"
            lines.append(f"- {odometry}, {variant}: {verdict} (worst {worst:.2f}x)")
    lines += [
        "",
        "Plaza1 backs up at 5 places (20 of its 9,657 DR steps) and Plaza2 once, at its end (10",
        "steps); the data set's DR distance is never negative, so the odometry integrates each",
        "reversal forward (`factors.datasets.plaza.backward_steps`, found from GT's direction",
        "of motion). The one at 1406 s in Plaza1 is 0.68 m forward for 0.49 m back.",
        "",
        "The range error of both data sets is mostly a scale error, not an offset: fitted",
        "against GT, range - distance = offset + scale x distance with the values in the table",
        "(robust residual std 0.53 m Plaza1, 0.56 m Plaza2), which is why a median bias of",
        "about 2.8 m and a residual std of 1.2 m describe it badly.",
    ]
    write_result(os.path.join(RESULTS, "plaza.md"), "\n".join(lines) + "\n", write)


if __name__ == "__main__":
    main()
