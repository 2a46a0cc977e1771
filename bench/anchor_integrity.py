"""Misleading anchor answers on near-straight drives: status ``ok`` with the true station
outside the answer's own 99.9 % ellipse.

    python -m bench.anchor_integrity [--runs 10000] [--other-runs 2000] [--write]

Each run draws one contact window of a near-straight drive (:class:`Family`): a VO path of
10-60 m turning by at most 10 degrees in total (one constant-curvature arc), ranges every
0.1-1 s at 1-10 m/s, a station 5-40 m to either side of the line of motion, range sigma
0.3-1 m, and in half the runs an additive range bias of 0.5-3 m. The station is located with
:func:`factors.estimate_anchor` as a session that may face a biased radio calls it: Huber
kernel, bias estimated, every other option at its default. A run is **misleading** when the
answer is ``ok`` and the truth's squared Mahalanobis distance under the answer's covariance
exceeds ``chi2.ppf(0.999, 2) = 13.8``; it is classed ``mirror`` when the answer lies nearer the
station's mirror image across the line of motion than the station, else ``ellipse``.

Runs are seeded one by one (``default_rng((seed, run))``), so any run can be replayed alone
with :func:`near_straight_drive`. ``--write`` writes ``bench/results/anchor_integrity.md``.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    # small dense problems: BLAS threads only contend with each other
    os.environ.setdefault(_var, "1")

import re  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, replace  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402

from bench.cli import bench_parser, progress, write_result  # noqa: E402
from singlelink.factors import (  # noqa: E402
    AnchorEstimate,
    estimate_anchor,  # noqa: E402
)
from singlelink.factors import simulation as sim  # noqa: E402
from singlelink.factors.anchor import mirror_threshold  # noqa: E402
from singlelink.factors.session import ANCHOR_BIAS_PRIOR_SIGMA  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
ELLIPSE = 0.999  # the ellipse a true station must lie in
GATE = float(stats.chi2.ppf(ELLIPSE, 2))  # 13.8 (squared Mahalanobis distance, 2 dof)
PREVIOUS_CHI2 = 9.0  # the mirror threshold before it was derived from a stated risk


@dataclass(frozen=True)
class Family:
    """The drive family: each range is drawn uniformly in ``(low, high)``.

    Attributes:
        length_m: path length, metres.
        turn_deg: total heading change over the path, degrees, drawn in ``(-turn, turn)``.
        offset_m: station distance from the line of motion (the start heading), metres, to a
            random side; its along-track position is drawn in ``(-0.2, 1.2)`` path lengths.
        sigma_m: the range sigma the solver is told, metres.
        speed_mps, interval_s: vehicle speed (m/s) and range interval (s): one range every
            ``speed * interval`` metres (at most ``length / 8``, so at least 9 ranges).
        bias_share: share of the runs with a range bias; ``bias_m`` its size, metres.
        estimate_bias: passed to :func:`factors.estimate_anchor`.
        vo_fraction: VO random-walk error (share of each step) of the positions given to the
            solver; 0 gives it the true positions (the fixed-pose model's assumption).
        sigma_scale: the true range noise over the stated ``sigma_m`` (1: stated correctly).
        joint: solve in joint mode (the VO motions and their sigmas as odometry; needs
            ``vo_fraction > 0``) instead of with the positions held.
        bias_prior_sigma: zero-mean prior on the bias, metres (None: none), passed on.
    """

    length_m: tuple[float, float] = (10.0, 60.0)
    turn_deg: float = 10.0
    offset_m: tuple[float, float] = (5.0, 40.0)
    sigma_m: tuple[float, float] = (0.3, 1.0)
    speed_mps: tuple[float, float] = (1.0, 10.0)
    interval_s: tuple[float, float] = (0.1, 1.0)
    bias_share: float = 0.5
    bias_m: tuple[float, float] = (0.5, 3.0)
    estimate_bias: bool = True
    vo_fraction: float = 0.0
    sigma_scale: float = 1.0
    joint: bool = False
    bias_prior_sigma: float | None = None


NEAR_STRAIGHT = Family()


@dataclass(frozen=True)
class Drive:
    """One contact window: ``positions`` (M, 2) m in N as given to the solver, ``ranges``
    (M,) m, the stated ``sigma`` (m), the true ``station`` (2,) m in N, the range ``bias`` (m),
    the true ``track`` (M, 2) m in N, and with VO drift the ``odometry`` (relative motions
    (M-1, 3) m, m, rad and their sigmas)."""

    positions: np.ndarray
    ranges: np.ndarray
    sigma: float
    station: np.ndarray
    bias: float
    track: np.ndarray
    odometry: tuple[np.ndarray, np.ndarray] | None = None


def near_straight_drive(rng: np.random.Generator, family: Family = NEAR_STRAIGHT) -> Drive:
    """Draw one contact window of ``family`` (see :class:`Family`), in N (start at the origin,
    heading along +x)."""
    length = rng.uniform(*family.length_m)
    turn = np.radians(rng.uniform(-family.turn_deg, family.turn_deg))
    step = min(rng.uniform(*family.speed_mps) * rng.uniform(*family.interval_s), length / 8.0)
    truth = sim.from_segments([(length, turn / length)], step)
    side = rng.choice([-1.0, 1.0])
    station = np.array([rng.uniform(-0.2, 1.2) * length, side * rng.uniform(*family.offset_m)])
    sigma = rng.uniform(*family.sigma_m)
    bias = rng.uniform(*family.bias_m) if rng.random() < family.bias_share else 0.0
    _, rho = sim.ranges(truth, station, rng, sigma=sigma * family.sigma_scale, bias=bias)
    positions, odometry = truth[:, :2], None
    if family.vo_fraction > 0.0:
        vo, relative, vo_sigmas = sim.vo_drift(truth, family.vo_fraction, rng)
        positions, odometry = vo[:, :2], (relative, vo_sigmas)
    return Drive(positions, rho, float(sigma), station, float(bias), truth[:, :2], odometry)


def mirror_of(track: np.ndarray, station: np.ndarray) -> np.ndarray:
    """``station`` (2,) reflected across the principal line of ``track`` (M, 2), metres."""
    mean = track.mean(axis=0)
    direction = np.linalg.svd(track - mean, full_matrices=False)[2][0]
    v = station - mean
    return mean + 2.0 * direction * (v @ direction) - v


def outcome(est: AnchorEstimate, drive: Drive) -> str:
    """``not_ok``, ``good`` (truth inside the 99.9 % ellipse), or a misleading ``ok``:
    ``mirror`` (the answer is nearer the station's mirror image) or ``ellipse``."""
    if est.status != "ok":
        return "not_ok"
    err = est.position - drive.station
    m2 = float(err @ np.linalg.solve(est.covariance, err))
    if m2 <= GATE:
        return "good"
    mirror = mirror_of(drive.track, drive.station)
    nearer_mirror = np.linalg.norm(est.position - mirror) < np.linalg.norm(err)
    return "mirror" if nearer_mirror else "ellipse"


def _solve(drive: Drive, family: Family, ambiguity_chi2: float | None) -> AnchorEstimate:
    if family.joint and drive.odometry is None:
        raise ValueError("a joint-mode family needs VO drift (vo_fraction > 0)")
    return estimate_anchor(
        drive.positions,
        drive.ranges,
        drive.sigma,
        robust="huber",
        estimate_bias=family.estimate_bias,
        bias_prior_sigma=family.bias_prior_sigma,
        odometry=drive.odometry if family.joint else None,
        ambiguity_chi2=ambiguity_chi2,
    )


def _delta_chi2(est: AnchorEstimate) -> float:
    costs = np.sort(est.candidate_costs)
    return float(2.0 * (costs[1] - costs[0])) if len(costs) > 1 else float("inf")


def _tally(outcomes: list[str], threshold: float) -> dict[str, Any]:
    runs = len(outcomes)
    mis = sum(o in ("mirror", "ellipse") for o in outcomes)
    ok = mis + outcomes.count("good")
    upper = float(stats.beta.ppf(0.95, mis + 1, runs - mis)) if runs > mis else 1.0
    return {
        "runs": runs,
        "ok": ok,
        "not_observable": runs - ok,
        "misleading_ok": mis,
        "misleading_mirror": outcomes.count("mirror"),
        "misleading_ellipse": outcomes.count("ellipse"),
        "rate": mis / runs if runs else float("nan"),
        "rate_upper95": upper,
        "threshold": threshold,
    }


def misleading_ok_rate(
    runs: int, seed: int = 0, *, family: Family = NEAR_STRAIGHT
) -> dict[str, Any]:
    """Monte Carlo of misleading ``ok`` anchors over ``runs`` drives of ``family``.

    Returns the counts ``runs``, ``ok``, ``not_observable`` (every answer other than ``ok``),
    ``misleading_ok`` (split into ``misleading_mirror`` and ``misleading_ellipse``), ``rate``
    (misleading over runs), ``rate_upper95`` (its one-sided 95 % Clopper-Pearson bound),
    ``threshold`` (the mirror test's Delta chi2 at the default ``mirror_risk``), ``seconds``,
    and ``previous``: the same counts with the previous fixed threshold Delta chi2 = 9 (runs
    whose answer that threshold could change are solved again with it).
    """
    now, before = [], []
    t0 = time.perf_counter()
    for run in range(runs):
        drive = near_straight_drive(np.random.default_rng((seed, run)), family)
        est = _solve(drive, family, None)
        now.append(outcome(est, drive))
        if est.status != "ok" and _delta_chi2(est) >= PREVIOUS_CHI2:
            est = _solve(drive, family, PREVIOUS_CHI2)
        before.append(outcome(est, drive))
    out = _tally(now, mirror_threshold())
    out["seconds"] = time.perf_counter() - t0
    out["previous"] = _tally(before, PREVIOUS_CHI2)
    return out


# ---------------------------------------------------------------------------------------------
# the threshold at its worst geometry

WORST_TRACK = {"length_m": 40.0, "turn_deg": 6.0, "step_m": 1.0}
WORST_STATION = np.array([20.0, -15.0])


def _worst_case_setting(threshold: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The worst-case drive: positions (M, 2) m, exact ranges (M,) m, and the range sigma (m)
    at which the station's mirror image is ``threshold`` away in ``Delta chi2`` (noise-free,
    Gaussian cost, ``|d|^2 = T``): where the mirror's chance to win by ``T`` peaks."""
    length, turn = WORST_TRACK["length_m"], np.radians(WORST_TRACK["turn_deg"])
    track = sim.from_segments([(length, turn / length)], WORST_TRACK["step_m"])[:, :2]
    exact = np.hypot(*(track - WORST_STATION).T)
    est = estimate_anchor(track, exact, 1.0, ambiguity_chi2=0.0)
    return track, exact, float(np.sqrt(_delta_chi2(est) / threshold))


def worst_case_rate(runs: int, seed: int = 0, robust: str | None = None) -> dict[str, Any]:
    """Share of ``runs`` noise draws at the worst-case geometry (:func:`_worst_case_setting`)
    in which the answer is ``ok`` at the mirror image, under the derived threshold and the
    previous ``Delta chi2 = 9``, beside the Gaussian prediction ``Phi(-(T + |d|^2) / (2|d|))``.
    """
    threshold = mirror_threshold()
    track, exact, sigma = _worst_case_setting(threshold)
    mirror = mirror_of(track, WORST_STATION)
    wrong = {"now": 0, "previous": 0}
    for run in range(runs):
        rng = np.random.default_rng((seed, run))
        rho = exact + rng.normal(0.0, sigma, len(exact))
        est = estimate_anchor(track, rho, sigma, robust=robust, ambiguity_chi2=PREVIOUS_CHI2)
        if est.status != "ok":
            continue
        at_mirror = np.linalg.norm(est.position - mirror) < np.linalg.norm(
            est.position - WORST_STATION
        )
        wrong["previous"] += int(at_mirror)
        wrong["now"] += int(at_mirror and _delta_chi2(est) >= threshold)
    return {
        "runs": runs,
        "robust": robust or "gaussian",
        "sigma_m": sigma,
        "threshold": threshold,
        "mirror_ok": wrong["now"],
        "predicted": _predicted(threshold, threshold, robust),
        "previous_mirror_ok": wrong["previous"],
        "previous_predicted": _predicted(PREVIOUS_CHI2, threshold, robust),
    }


def _predicted(threshold: float, d2: float, robust: str | None) -> float:
    """``P(the mirror wins by > threshold)`` for a Gaussian ``Delta chi2`` of ``d2`` between
    the images: ``D ~ N(a d2, 4 b d2)`` with ``a = E[psi']``, ``b = E[psi^2]`` of the kernel
    (1 and 1 for the Gaussian; Huber k = 1.345: 0.821 and 0.710)."""
    a, b = 1.0, 1.0
    if robust == "huber":
        k = 1.345
        a = 2.0 * stats.norm.cdf(k) - 1.0
        b = a - 2.0 * k * stats.norm.pdf(k) + 2.0 * k * k * stats.norm.sf(k)
    return float(stats.norm.cdf(-(threshold + a * d2) / (2.0 * np.sqrt(b * d2))))


# ---------------------------------------------------------------------------------------------
# the report

ROWS: dict[str, Family] = {
    "bias estimated (the headline family)": NEAR_STRAIGHT,
    "bias estimated, radio without bias": replace(NEAR_STRAIGHT, bias_share=0.0),
    "session's call: bias estimated, 2 m prior": replace(
        NEAR_STRAIGHT, bias_prior_sigma=ANCHOR_BIAS_PRIOR_SIGMA
    ),
    "session's call, radio without bias": replace(
        NEAR_STRAIGHT, bias_share=0.0, bias_prior_sigma=ANCHOR_BIAS_PRIOR_SIGMA
    ),
    "bias not estimated, radio without bias": replace(
        NEAR_STRAIGHT, bias_share=0.0, estimate_bias=False
    ),
    "bias not estimated, half the radios biased": replace(NEAR_STRAIGHT, estimate_bias=False),
    "bias not estimated, no bias, true sigma 1.25x stated": replace(
        NEAR_STRAIGHT, bias_share=0.0, estimate_bias=False, sigma_scale=1.25
    ),
    "bias not estimated, no bias, VO drift 1 %": replace(
        NEAR_STRAIGHT, bias_share=0.0, estimate_bias=False, vo_fraction=0.01
    ),
    "same, joint mode (VO motions as odometry)": replace(
        NEAR_STRAIGHT, bias_share=0.0, estimate_bias=False, vo_fraction=0.01, joint=True
    ),
}

# The same drives (seed 0, the default run counts) with the solver before the mirror threshold
# was derived from a stated risk (commit 1a6d589: a fixed Delta chi2 = 9; a requested bias that
# could not be separated left out of the solution and out of the covariance; no test of the
# azimuth's bend): runs, ok, misleading at the mirror image, misleading inside-out ellipse.
BEFORE: dict[str, tuple[int, int, int, int]] = {
    "bias estimated (the headline family)": (10000, 811, 5, 398),
    "bias estimated, radio without bias": (2000, 158, 0, 0),
    "bias not estimated, radio without bias": (2000, 235, 0, 0),
    "bias not estimated, half the radios biased": (2000, 258, 14, 121),
    "bias not estimated, no bias, true sigma 1.25x stated": (2000, 221, 1, 2),
    "bias not estimated, no bias, VO drift 1 %": (2000, 234, 0, 6),
    "same, joint mode (VO motions as odometry)": (2000, 225, 0, 0),
}

FINDINGS = """\
## What made an `ok` misleading, and what changed

- **An unmodelled range bias** (almost all of the old misleading answers). With
  `estimate_bias=True` a bias the window cannot separate from `r` was left out and the answer
  kept the bias-free ellipse: every biased drive that came out `ok` was then off by about the
  bias, far outside an ellipse of centimetres to decimetres. The bias-free costs also preferred
  the mirror image when the fit absorbed a real bias. Now the covariance carries the bias's
  uncertainty (the bias model's covariance at the bias-free solution) and the mirror test is
  repeated with the bias free in both fits. On near-straight drives the bias trades almost
  perfectly against the curvature that tells the images apart, so with the bias unknown the
  mirror is rarely rejected: such windows now answer `not_observable`, which is the truth of
  it (the rows "bias estimated"). A caller that states no bias (`estimate_bias=False`) while
  the radio has one still gets misleading answers (the row "half the radios biased"): the
  window holds no evidence of the bias, so the call has to ask for it. The session's search
  now does, with a zero-mean 2 m prior on the bias (the rows "session's call"): the prior
  lets a window place a station whose bias it cannot separate, within an ellipse that
  carries the bias's uncertainty.
- **The mirror image preferred by the data** (a few per 10,000 near-straight drives). The
  threshold is now `z_(1-alpha)^2` (9.55 at alpha = 1e-3, from the Gaussian model of
  `D = 2 (cost_mirror - cost_station)`): at its worst geometry the mirror wins in about
  alpha of the runs, against 1.35e-3 with the old 9 (the worst-geometry table). The Huber
  costs the session uses stay below it (4.4e-4 in the worst case).
- **An ellipse that does not describe the region** (a station ahead of the drive, close to its
  line of motion: lateral std of metres at tens of metres, the region a curved band). Now
  withheld when the azimuth's `1 - alpha` arc bends out of the ellipse by more than half a
  radial std (`factors.anchor.azimuth_bend`).
- **Not the anchor's to fix here**: VO drift in the fixed-pose mode (its covariance treats the
  VO positions as exact; the joint mode, which models the VO noise, gives no misleading
  answer on the same drives) and a range sigma stated too small (the ellipse shrinks with it).
"""


def _row(label: str, runs: int, seed: int) -> tuple[str, dict[str, Any]]:
    return label, misleading_ok_rate(runs, seed, family=ROWS[label])


def _worst(robust: str | None, runs: int, seed: int) -> tuple[str, dict[str, Any]]:
    return robust or "gaussian", worst_case_rate(runs, seed, robust)


def _fmt_tally(t: dict[str, Any]) -> str:
    return (
        f"{t['ok']} | {t['misleading_ok']} ({t['misleading_mirror']} / "
        f"{t['misleading_ellipse']}) | {100 * t['rate']:.2f} % | {100 * t['rate_upper95']:.2f} %"
    )


def _fmt_before(label: str, runs: int, seed: int) -> str:
    held = BEFORE.get(label)
    if held is None or held[0] != runs or seed != 0:
        return " | "
    _, ok, mirror, ellipse = held
    return (
        f"{ok} | {mirror + ellipse} ({mirror} / {ellipse}), {100 * (mirror + ellipse) / runs:.2f} %"
    )


def _family_table(rows: dict[str, dict[str, Any]], seed: int) -> list[str]:
    lines = [
        "| drives | runs | ok | misleading (mirror / ellipse) | rate | 95 % bound "
        "| T = 9: ok | misleading | rate | 95 % bound | before: ok | misleading, rate |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, t in rows.items():
        lines.append(
            f"| {label} | {t['runs']} | {_fmt_tally(t)} | {_fmt_tally(t['previous'])} "
            f"| {_fmt_before(label, t['runs'], seed)} |"
        )
    return lines


def _worst_table(worst: dict[str, dict[str, Any]]) -> list[str]:
    lines = [
        "| cost | runs | mirror ok, T derived | predicted | mirror ok, T = 9 | predicted |",
        "|---|---|---|---|---|---|",
    ]
    for name, w in worst.items():
        lines.append(
            f"| {name} | {w['runs']} | {w['mirror_ok']} | {w['predicted'] * w['runs']:.1f} "
            f"| {w['previous_mirror_ok']} | {w['previous_predicted'] * w['runs']:.1f} |"
        )
    return lines


def report(
    rows: dict[str, dict[str, Any]], worst: dict[str, dict[str, Any]], command: str, seed: int
) -> str:
    """The Markdown report of the family rows and the worst-case check."""
    head = next(iter(rows.values()))
    sigma = next(iter(worst.values()))["sigma_m"]
    lines = [
        "# Misleading anchor answers on near-straight drives",
        "",
        f"Produced by `{command}` ({head['seconds']:.0f} s for the headline row).",
        "",
        re.sub(r":\w+:`", "`", " ".join(__doc__.split("\n\n")[2].split())),
        "",
        f"Mirror threshold `T = z_(1-alpha)^2 = {head['threshold']:.2f}` for the default "
        "`mirror_risk` alpha = 1e-3. Rate: misleading `ok` answers over all runs, with its "
        "one-sided 95 % Clopper-Pearson upper bound. `T = 9`: today's solver with the old "
        "fixed threshold given as `ambiguity_chi2`; before: the solver before this change on "
        'the same drives. The rows "bias not estimated" state `estimate_bias=False`, the '
        "session's call before it estimated the bias; the rows \"session's call\" are "
        "`factors.session._locate_station` today (Huber, fixed poses, the bias estimated "
        "with a zero-mean prior of `ANCHOR_BIAS_PRIOR_SIGMA` = 2 m).",
        "",
        *_family_table(rows, seed),
        "",
        "## The threshold at its worst geometry",
        "",
        f"A {WORST_TRACK['length_m']:g} m drive turning {WORST_TRACK['turn_deg']:g} degrees, "
        f"ranges every {WORST_TRACK['step_m']:g} m to a station at "
        f"({WORST_STATION[0]:g}, {WORST_STATION[1]:g}) m, range sigma {sigma:.3f} m: there the "
        "mirror image is `T` away (`|d|^2 = T`), where its chance to win by more than `T` "
        "peaks at alpha. Counted: `ok` answers at the mirror image, beside the prediction "
        "`Phi(-(T + a |d|^2) / (2 sqrt(b) |d|))` (Gaussian: a = b = 1; Huber: a = 0.821, "
        "b = 0.710); the counts are Poisson about it.",
        "",
        *_worst_table(worst),
        "",
        FINDINGS,
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from concurrent.futures import ProcessPoolExecutor

    parser = bench_parser(__doc__)
    parser.add_argument("--runs", type=int, default=10000, help="runs of the headline family")
    parser.add_argument("--other-runs", type=int, default=2000, help="runs of the other rows")
    parser.add_argument("--worst-runs", type=int, default=10000, help="runs at the worst geometry")
    parser.add_argument("--seed", type=int, default=0, help="run i: default_rng((seed, i))")
    parser.add_argument("--workers", type=int, default=2, help="processes")
    args = parser.parse_args(argv)
    command = "python -m bench.anchor_integrity" + "".join(
        f" {a}" for a in (argv if argv is not None else sys.argv[1:])
    )
    labels = list(ROWS)
    with ProcessPoolExecutor(args.workers) as pool:
        rows = [pool.submit(_row, labels[0], args.runs, args.seed)]
        rows += [pool.submit(_row, lb, args.other_runs, args.seed) for lb in labels[1:]]
        worst = [pool.submit(_worst, r, args.worst_runs, args.seed) for r in (None, "huber")]
        for job in progress(rows + worst, desc="rows"):
            job.result()
        text = report(
            dict(f.result() for f in rows), dict(f.result() for f in worst), command, args.seed
        )
    write_result(RESULTS / "anchor_integrity.md", text, args.write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
