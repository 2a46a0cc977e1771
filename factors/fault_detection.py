"""Fault detection on a fused solution: generalised likelihood-ratio (GLR) tests of named faults.

Each fault hypothesis adds a few parameters ``f`` to Eq. 17 along known directions: the whitened
errors become ``e + A dx + F f``, ``A`` the whitened (robustly reweighted) Jacobian of the
solution (:class:`factors.linear_system.WhitenedSystem`, ``b = -e``) and ``F`` the whitened
derivative of the errors with respect to the fault. The decrease of the chi-square when ``f`` is
estimated along with the trajectory is the GLR statistic

    T = u^T (F^T S F)^-1 u,    u = F^T S b,    S = I - A (A^T A)^-1 A^T,

which is chi-square with ``dim f`` degrees of freedom when there is no fault and the noise
levels are right (they are calibrated from the same residuals, :mod:`factors.noise_calibration`;
with the Huber kernel the reweighted residuals are lighter-tailed than Gaussian, which makes the
tests conservative on heavy-tailed ranges). ``f_hat = (F^T S F)^-1 u`` is the fault's size and
``(F^T S F)^-1`` its covariance. Every test of a solution runs at ``false_alarm / H`` for ``H``
hypotheses (Bonferroni), so a fault-free drive raises any alarm with probability at most
``false_alarm``.

The hypotheses, one set per station heard and per stretch of the drive:

- ``station_position`` (2 dof): the station is not where its world coordinates say, by
  ``f = (dx, dy)`` metres (a survey error, a moved station, a wrong id);
- ``station_bias`` (1 dof): the station's ranges read ``f`` metres long (NLOS, a miscalibrated
  transponder): over its whole contact window, and as a step, from each of ``BIAS_BREAKS`` of
  its ranges (in time order) to the end and from the start to it (the line of sight lost, or
  regained, part way). A step tested on the wrong rows is masked, because the biased ranges
  outside a test's window pull the solution towards them: in the solve of a 3 m bias from a
  fifth of a Plaza1 station's ranges on (100 of 126), the test of its second half, which the
  fault covers, finds 0.43 m (GLR 1.6 against a threshold of 16.9), the test of the rows it
  biases 2.5 m (GLR 38);
- ``vo_scale`` (1 dof): the VO's translations read ``(1 + f)`` times the motion, over
  stretches of ``VO_WINDOW_M`` metres of travel and over the whole drive.

Each test also says how large a fault it can see: its minimal detectable size (Baarda's
reliability), the smallest fault along the worst direction of its ``dof`` that raises ``T`` above
the threshold with probability ``DETECTION_POWER``,

    MDB = sqrt(lambda_0 lambda_max((F^T S F)^-1)),    P(chi2(dof, lambda_0) > threshold) = power,

so that a fault smaller than that is one the data cannot be expected to show (a station heard
for a few seconds cannot reveal a 5 m survey error), and a fault at or above it is missed with
probability at most ``1 - DETECTION_POWER``, as far as the linearisation at the solution, its
robust weights and the calibrated noise levels describe the drive.

A direction the solution already estimates (a station's own bias in ``per_station`` mode, a
station whose ranges alone fix the trajectory) leaves ``F^T S F`` singular: it is not testable,
and left out.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy import optimize, sparse, stats

from singlelink.factors.linear_system import WhitenedSystem

if TYPE_CHECKING:
    from singlelink.factors.association import RangeAssociation
    from singlelink.factors.fusion import FusionResult

FaultKind = Literal["station_position", "station_bias", "vo_scale"]
VO_WINDOW_M = 200.0  # the travel of one VO-scale test, metres
MIN_STATION_RANGES = 6  # a station with fewer ranges (or a part of its ranges) is not tested
#: where a station's bias-step hypotheses break its ranges, as shares of their count: a step
#: onset between two breaks is tested by the nearest, within 1/16 of the window
BIAS_BREAKS = tuple(i / 8 for i in range(1, 8))
#: ``F^T S F`` relative to ``F^T F`` below this: the solution already estimates the direction
TESTABLE = 1e-6
#: the probability with which a fault of its test's minimal detectable size fires the test
DETECTION_POWER = 0.95
#: right-hand sides per sparse solve of the tests: the solves batched, their memory bounded
SOLVE_COLUMNS = 64


@dataclass(frozen=True)
class FaultHypothesis:
    """A fault's whitened error directions: ``columns`` (len(rows), dof) on rows ``rows`` of the
    :class:`WhitenedSystem`; ``keyframes`` the span ``(first, last)`` it affects."""

    kind: FaultKind
    subject: str
    keyframes: tuple[int, int]
    rows: np.ndarray
    columns: np.ndarray


@dataclass(frozen=True)
class FaultTest:
    """The GLR test of one hypothesis: ``statistic`` against the chi-square ``threshold``
    with ``dof`` degrees of freedom; ``estimate`` the fault's size (metres for a station's
    position and bias, a fraction for the VO scale), ``sigma`` its 1-sigma and ``mdb`` the
    minimal detectable size, in the same unit (the norm of the smallest fault, along its
    worst direction, that fires the test with probability ``DETECTION_POWER``)."""

    kind: FaultKind
    subject: str
    keyframes: tuple[int, int]
    statistic: float
    dof: int
    threshold: float
    estimate: tuple[float, ...]
    sigma: tuple[float, ...]
    mdb: float

    @property
    def detected(self) -> bool:
        return self.statistic > self.threshold

    def describe(self) -> str:
        size = ", ".join(f"{v:+.3g}" for v in self.estimate)
        what = {
            "station_position": f"station {self.subject} is off its coordinates by ({size}) m",
            "station_bias": f"station {self.subject}'s ranges read {size} m long",
            "vo_scale": f"the VO scale is off by {size} over keyframes {self.subject}",
        }[self.kind]
        return f"{what} (GLR {self.statistic:.1f} > {self.threshold:.1f}, dof {self.dof})"

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "subject": self.subject,
            "keyframes": list(self.keyframes),
            "statistic": float(self.statistic),
            "dof": self.dof,
            "threshold": float(self.threshold),
            "estimate": [float(v) for v in self.estimate],
            "sigma": [float(v) for v in self.sigma],
            "mdb": float(self.mdb),
            "detected": self.detected,
        }


def glr(
    system: WhitenedSystem, hypothesis: FaultHypothesis
) -> tuple[float, np.ndarray, np.ndarray] | None:
    """``(T, f_hat, cov f_hat)`` of one hypothesis (module docstring), or None when the
    solution already estimates its direction."""
    return glr_all(system, [hypothesis])[0]


def glr_all(
    system: WhitenedSystem, hypotheses: Sequence[FaultHypothesis]
) -> list[tuple[float, np.ndarray, np.ndarray] | None]:
    """:func:`glr` of each hypothesis, their solves ``N^-1 A^T F`` batched ``SOLVE_COLUMNS``
    right-hand sides at a time; the rest is sparse, O(the hypothesis' rows) each."""
    if not hypotheses:
        return []
    f = sparse.hstack([_fault_matrix(system, h) for h in hypotheses], format="csc")
    g = sparse.csc_matrix(system.a.T @ f)  # A^T F
    w = system.solve(system.a.T @ system.b)  # N^-1 A^T b, ~0 at a converged solution
    u = np.asarray(f.T @ system.b - g.T @ w).ravel()  # F^T S b, every column
    edges = np.cumsum([0] + [h.columns.shape[1] for h in hypotheses])
    out: list[tuple[float, np.ndarray, np.ndarray] | None] = []
    for first, last in _chunks(edges, SOLVE_COLUMNS):
        lo, hi = edges[first], edges[last]
        gc = g[:, lo:hi]
        gnig = np.asarray(gc.T @ system.solve(gc.toarray()).reshape(system.unknowns, -1))
        for i in range(first, last):
            a, b = edges[i] - lo, edges[i + 1] - lo
            out.append(_glr_one(hypotheses[i].columns, gnig[a:b, a:b], u[lo + a : lo + b]))
    return out


def _fault_matrix(system: WhitenedSystem, hypothesis: FaultHypothesis) -> sparse.csc_matrix:
    """``F``: (rows of the system, dof) whitened fault directions of ``hypothesis``."""
    dof = hypothesis.columns.shape[1]
    rows = np.repeat(hypothesis.rows, dof)
    cols = np.tile(np.arange(dof), len(hypothesis.rows))
    shape = (len(system.b), dof)
    return sparse.csc_matrix((hypothesis.columns.ravel(), (rows, cols)), shape=shape)


def _chunks(edges: np.ndarray, width: int) -> list[tuple[int, int]]:
    """Runs ``[first, last)`` of whole hypotheses of about ``width`` columns (``edges``: the
    first column of each, and the total)."""
    out, first = [], 0
    for i in range(1, len(edges)):
        if edges[i] - edges[first] >= width or i == len(edges) - 1:
            out.append((first, i))
            first = i
    return out


def _glr_one(
    columns: np.ndarray, gnig: np.ndarray, u: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray] | None:
    """:func:`glr` of one hypothesis from its ``columns``, ``F^T A N^-1 A^T F`` and
    ``u = F^T S b``."""
    ftf = columns.T @ columns
    sfs = ftf - gnig  # F^T S F
    if np.min(np.linalg.eigvalsh(sfs)) <= TESTABLE * np.max(np.linalg.eigvalsh(ftf)):
        return None
    cov = np.linalg.inv(sfs)
    est = cov @ u
    return float(u @ est), est, cov


@lru_cache(maxsize=64)
def detectable_noncentrality(threshold: float, dof: int, power: float = DETECTION_POWER) -> float:
    """The noncentrality ``lambda_0`` at which a chi-square with ``dof`` degrees of freedom
    exceeds ``threshold`` with probability ``power`` (0 when the central one already does)."""
    if not 0.0 < power < 1.0:
        raise ValueError(f"power must be in (0, 1), got {power}")

    def missed(lam: float) -> float:  # P(T > threshold) - power at noncentrality lam
        fires = stats.ncx2.sf(threshold, dof, lam) if lam > 0.0 else stats.chi2.sf(threshold, dof)
        return float(fires) - power

    if missed(0.0) >= 0.0:
        return 0.0
    hi = (np.sqrt(threshold) + stats.norm.isf(1.0 - power) + 1.0) ** 2 + dof
    while missed(hi) < 0.0:
        hi *= 2.0
    return float(optimize.brentq(missed, 0.0, hi, xtol=1e-10, rtol=1e-12))


def minimal_detectable(cov: np.ndarray, threshold: float, power: float = DETECTION_POWER) -> float:
    """The minimal detectable size of a GLR test (module docstring): ``cov`` (dof, dof) the
    fault estimate's covariance ``(F^T S F)^-1``, ``threshold`` the test's chi-square bound."""
    cov = np.atleast_2d(np.asarray(cov, dtype=float))
    lam = detectable_noncentrality(float(threshold), cov.shape[0], power)
    return float(np.sqrt(lam * np.max(np.linalg.eigvalsh(cov))))


def run_tests(
    system: WhitenedSystem, hypotheses: Sequence[FaultHypothesis], false_alarm: float
) -> list[FaultTest]:
    """The GLR test of every testable hypothesis at ``false_alarm / H`` each."""
    solved = zip(hypotheses, glr_all(system, hypotheses), strict=True)
    kept = [(h, r) for h, r in solved if r is not None]
    each = false_alarm / max(len(kept), 1)
    out = []
    for h, (t, est, cov) in kept:
        dof = h.columns.shape[1]
        threshold = float(stats.chi2.isf(each, dof))
        out.append(
            FaultTest(
                h.kind, h.subject, h.keyframes, t, dof, threshold,
                tuple(float(v) for v in est), tuple(float(v) for v in np.sqrt(np.diag(cov))),
                minimal_detectable(cov, threshold),
            )
        )  # fmt: skip
    return out


def range_directions(
    positions_w: ArrayLike,
    stations_w: ArrayLike,
    sigmas: ArrayLike,
    normalised: ArrayLike,
    scale: float,
    huber_k: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The whitened derivatives of each range's error with respect to its station's world
    position ``(M, 2)`` and to an extra range bias ``(M,)``.

    Args:
        positions_w: (M, 2) the antenna at each range, metres in W (at the solution).
        stations_w: (M, 2) the station of each range, metres in W.
        sigmas: (M,) the range sigmas the solution used, metres.
        normalised: (M,) ``residual / sigma`` at the solution (no robust weighting).
        scale: the range scale error ``k`` of the solution.
        huber_k: the Huber threshold of the range kernel (GTSAM's reweighting
            ``sqrt(w) = sqrt(min(1, k / |z|))``), or None without one.
    """
    d = np.asarray(positions_w, dtype=float) - np.asarray(stations_w, dtype=float)
    u = d / np.maximum(np.hypot(*d.T), 1e-9)[:, None]
    z = np.abs(np.asarray(normalised, dtype=float))
    w = np.ones_like(z) if huber_k is None else np.minimum(1.0, huber_k / np.maximum(z, 1e-12))
    per = np.sqrt(w) / np.asarray(sigmas, dtype=float)
    return -(1.0 + scale) * u * per[:, None], per


def station_hypotheses(
    station_ids: Sequence[Hashable],
    times: ArrayLike,
    keyframes: ArrayLike,
    rows: ArrayLike,
    d_position: np.ndarray,
    d_bias: np.ndarray,
    bias_estimated: set[Hashable],
) -> list[FaultHypothesis]:
    """Per station heard: its position (2 dof), and a bias over its window and the steps of
    :func:`bias_parts` (unless the solution estimates that station's own bias). ``rows`` (M,)
    are the ranges' rows in the system, ``d_position``/``d_bias`` from
    :func:`range_directions`."""
    t, kf, r = (np.asarray(v) for v in (times, keyframes, rows))
    ids = np.array([str(s) for s in station_ids])
    out = []
    for sid in dict.fromkeys(station_ids):
        m = np.flatnonzero(ids == str(sid))
        if len(m) < MIN_STATION_RANGES:
            continue
        span = (int(kf[m].min()), int(kf[m].max()))
        out.append(FaultHypothesis("station_position", str(sid), span, r[m], d_position[m]))
        if sid in bias_estimated:
            continue
        for part in bias_parts(m, t[m]):
            part_span = (int(kf[part].min()), int(kf[part].max()))
            col = d_bias[part, None]
            out.append(FaultHypothesis("station_bias", str(sid), part_span, r[part], col))
    return out


def bias_parts(
    ranges: np.ndarray, times: np.ndarray, breaks: Sequence[float] = BIAS_BREAKS
) -> list[np.ndarray]:
    """The parts of one station's ``ranges`` (indices, with their ``times`` s) a bias is tested
    on: all of them, and those before and from each break (a share of their count, in time
    order), each with at least ``MIN_STATION_RANGES``, without repeats."""
    order = ranges[np.argsort(times, kind="stable")]
    cuts = sorted({int(round(q * len(order))) for q in breaks} - {0, len(order)})
    parts = [order] + [p for c in cuts for p in (order[:c], order[c:])]
    return [np.sort(p) for p in parts if len(p) >= MIN_STATION_RANGES]


def vo_scale_hypotheses(
    motions: ArrayLike, motion_sigmas: ArrayLike, rows: ArrayLike, window_m: float = VO_WINDOW_M
) -> list[FaultHypothesis]:
    """VO scale over stretches of ``window_m`` metres of travel and over the whole drive.

    Args:
        motions: (K-1, 3) body-frame VO motions ``(dx, dy, dphi)``, metres and radians.
        motion_sigmas: (K-1, 3) the sigmas the solution used.
        rows: (K-1, 3) the system rows of each motion's ``(x, y, phi)`` (GTSAM's diagonal
            whitening keeps one row per component).
    """
    mot = np.asarray(motions, dtype=float).reshape(-1, 3)
    sig = np.asarray(motion_sigmas, dtype=float).reshape(-1, 3)
    rws = np.asarray(rows, dtype=np.int64).reshape(-1, 3)
    col = np.column_stack([mot[:, 0] / sig[:, 0], mot[:, 1] / sig[:, 1], np.zeros(len(mot))])
    travel = np.concatenate([[0.0], np.cumsum(np.hypot(mot[:, 0], mot[:, 1]))])
    edges = np.searchsorted(travel, np.arange(0.0, travel[-1], window_m)[1:])
    bounds = zip(np.r_[0, edges], np.r_[edges, len(mot)], strict=True)
    spans = [(int(a), int(b)) for a, b in bounds if b > a]
    if len(spans) > 1:
        spans.append((0, len(mot)))
    return [
        FaultHypothesis("vo_scale", f"{a}-{b}", (a, b), rws[a:b].ravel(), col[a:b].reshape(-1, 1))
        for a, b in spans
    ]


def fusion_fault_tests(
    fusion: FusionResult,
    motions: ArrayLike,
    association: RangeAssociation,
    stations_w: Mapping[Any, ArrayLike],
    *,
    huber_k: float | None,
    false_alarm: float,
    per_station_bias: bool = False,
) -> list[FaultTest]:
    """Every hypothesis of the module docstring tested on a :func:`factors.fuse` solution made
    with ``linearize=True`` (or ``components=True``) on the VO ``motions`` (K-1, 3) and the
    ranges of ``association``; [] without its linear system."""
    system = fusion.system
    if system is None or fusion.range_sigmas is None or fusion.motion_sigmas is None:
        return []
    n_odo = len(fusion.motion_sigmas)
    m = len(association.rows)
    hyps = vo_scale_hypotheses(
        motions, fusion.motion_sigmas, system.rows(range(n_odo)).reshape(-1, 3)
    )
    if m:
        st = np.array([np.asarray(stations_w[s], dtype=float) for s in association.station_ids])
        d_pos, d_bias = range_directions(
            association.positions(fusion.poses), st, fusion.range_sigmas,
            fusion.range_normalised, fusion.scale, huber_k,
        )  # fmt: skip
        own = set(association.station_ids) if per_station_bias else set()
        hyps += station_hypotheses(
            association.station_ids, association.times, association.keyframe,
            system.rows(range(n_odo, n_odo + m)), d_pos, d_bias, own,
        )  # fmt: skip
    return run_tests(system, hyps, false_alarm)
