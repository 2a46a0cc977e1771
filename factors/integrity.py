"""Integrity of a fused single-link solution: residual tests and protection levels.

What the checks mean (all at a false-alarm probability ``p_fa`` per test, residuals whitened by
the *assumed* sigmas, so they are only as good as those sigmas):

- **range outliers**: a range whose normalised residual exceeds the Bonferroni bound
  ``z(1 - p_fa / 2M)`` over all M ranges. Isolated outliers are expected (NLOS, multipath); the
  robust kernel already down-weights them, so they only count against a station in bulk.
- **station test**: per station, (a) the share of its ranges that are outliers exceeds
  ``max_outlier_fraction``, (b) the chi-square of its inlier residuals exceeds the
  ``chi2(1 - p_fa, n)`` quantile, or (c) their mean, scaled by ``sqrt(n)``, exceeds
  ``z(1 - p_fa/2)``
  (a systematic offset: a moved station, or a station mistaken for another, i.e. a wrong id).
- **alignment test**: the anchors in N, moved by ``T_NW``, must land on the stations' world
  coordinates: chi-square with ``2 n - 3`` degrees of freedom (with two stations this is the
  test that the anchors are as far apart as the stations). The anchor covariances do not hold the
  VO drift between contact windows, so the test is loose only in that sense.
- **VO test**: a body-frame VO motion whose whitened residual exceeds the Bonferroni bound over
  all ``3 (K - 1)`` components: a VO failure (jump) that the ranges contradict.
- **global test**: chi-square of all inlier residuals against ``chi2(1 - p_fa, dof)``.

``consistent`` is True when no test fires. The protection level of a pose is the radius of the
circle that holds its position with probability ``1 - integrity_risk`` under the fault-free
Gaussian model: ``PL = sqrt(chi2_2(1 - integrity_risk) * lambda_max(Sigma_xy))``. It is a
*fault-free* bound: it is meaningful only when ``consistent`` is True (the tests are the fault
monitor), and it does not bound the effect of an undetected fault.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from factors.alignment import Alignment

DEFAULT_FALSE_ALARM = 1e-3
DEFAULT_INTEGRITY_RISK = 1e-7
MAX_OUTLIER_FRACTION = 0.2


def protection_levels(
    covariances: ArrayLike, integrity_risk: float = DEFAULT_INTEGRITY_RISK
) -> np.ndarray:
    """Per-pose horizontal protection level (K,), metres, from (K, 2+, 2+) covariances (m²) whose
    top-left 2×2 block is the position covariance in W axes."""
    c = np.asarray(covariances, dtype=float)[:, :2, :2]
    lam = np.linalg.eigvalsh(0.5 * (c + c.transpose(0, 2, 1)))[:, -1]
    return np.sqrt(_chi2_2(integrity_risk) * np.maximum(lam, 0.0))


@lru_cache(maxsize=8)
def _chi2_2(integrity_risk: float) -> float:
    """The chi-square (2 dof) quantile at ``1 - integrity_risk`` (50 us in scipy: once per risk,
    not per pose read)."""
    return float(stats.chi2.ppf(1.0 - integrity_risk, 2))


@dataclass(frozen=True)
class StationTest:
    """The residual tests of one station's ranges (see the module docstring)."""

    station_id: Hashable
    n: int
    outliers: int
    chi2: float
    chi2_threshold: float
    mean_normalised: float
    flagged: bool
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "station_id": str(self.station_id),
            "n": self.n,
            "outliers": self.outliers,
            "chi2": float(self.chi2),
            "chi2_threshold": float(self.chi2_threshold),
            "mean_normalised": float(self.mean_normalised),
            "flagged": self.flagged,
            "reason": self.reason,
        }


@dataclass(frozen=True)
class IntegrityReport:
    """The result of :func:`check_integrity`.

    Attributes:
        consistent: no test fired.
        flags: one sentence per test that fired.
        chi2, dof, chi2_threshold: the global test over inlier residuals.
        stations: per-station tests.
        outlier_rows: indices (into the association) of range outliers.
        vo_flagged: indices ``k`` of flagged VO motions ``k -> k+1``.
        protection_levels: (K,) metres (fault-free, see module docstring).
    """

    consistent: bool
    flags: tuple[str, ...]
    chi2: float
    dof: int
    chi2_threshold: float
    stations: dict[Hashable, StationTest]
    outlier_rows: np.ndarray
    vo_flagged: np.ndarray
    protection_levels: np.ndarray
    false_alarm: float
    integrity_risk: float
    alignment_chi2: float = 0.0
    alignment_threshold: float = float("inf")
    extra: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "consistent": self.consistent,
            "flags": list(self.flags),
            "chi2": float(self.chi2),
            "dof": int(self.dof),
            "chi2_threshold": float(self.chi2_threshold),
            "stations": {str(k): v.to_dict() for k, v in self.stations.items()},
            "outlier_rows": [int(i) for i in self.outlier_rows],
            "vo_flagged": [int(i) for i in self.vo_flagged],
            "protection_levels": [float(v) for v in self.protection_levels],
            "false_alarm": self.false_alarm,
            "integrity_risk": self.integrity_risk,
            "alignment_chi2": float(self.alignment_chi2),
            "alignment_threshold": float(self.alignment_threshold),
        }


def _bonferroni_z(p_fa: float, count: int) -> float:
    return float(stats.norm.isf(p_fa / (2.0 * max(count, 1))))


def check_integrity(
    range_normalised: ArrayLike,
    station_ids: Sequence[Hashable],
    odometry_normalised: ArrayLike,
    covariances: ArrayLike | None,
    *,
    dof: int,
    alignment: Alignment | None = None,
    false_alarm: float = DEFAULT_FALSE_ALARM,
    integrity_risk: float = DEFAULT_INTEGRITY_RISK,
    max_outlier_fraction: float = MAX_OUTLIER_FRACTION,
) -> IntegrityReport:
    """Run the residual tests on a fused solution.

    Args:
        range_normalised: (M,) range residuals divided by their sigma (no robust weighting).
        station_ids: (M,) the station of each range.
        odometry_normalised: (K-1, 3) whitened VO residuals.
        covariances: (K, 3, 3) pose covariances in W axes, or ``None`` (no protection levels).
        dof: redundancy of the fused problem (measurements minus unknowns).
        alignment: the frame alignment, for the anchor-consistency test.
        false_alarm: false-alarm probability of each test.
        integrity_risk: the probability a protection level may be exceeded, fault-free.
    """
    r = np.asarray(range_normalised, dtype=float).reshape(-1)
    odo = np.asarray(odometry_normalised, dtype=float).reshape(-1, 3)
    ids = list(station_ids)
    flags: list[str] = []
    z_out = _bonferroni_z(false_alarm, len(r))
    outlier = np.abs(r) > z_out
    stations: dict[Hashable, StationTest] = {}
    z_mean = float(stats.norm.isf(false_alarm / 2.0))
    for sid in dict.fromkeys(ids):
        m = np.array([s == sid for s in ids])
        inl = r[m & ~outlier]
        n, n_out = int(m.sum()), int((m & outlier).sum())
        chi2 = float(inl @ inl)
        thr = float(stats.chi2.isf(false_alarm, max(len(inl), 1)))
        mean = float(inl.mean() * np.sqrt(len(inl))) if len(inl) else 0.0
        reasons = []
        if n_out > max_outlier_fraction * n:
            reasons.append(f"{n_out} of {n} ranges are outliers")
        if chi2 > thr:
            reasons.append(f"residual chi2 {chi2:.1f} > {thr:.1f}")
        if abs(mean) > z_mean:
            reasons.append(f"systematic residual (sqrt(n) x mean = {mean:.1f} sigma)")
        stations[sid] = StationTest(
            sid, n, n_out, chi2, thr, mean, bool(reasons), "; ".join(reasons)
        )
        if reasons:
            flags.append(
                f"station {sid!r}: {'; '.join(reasons)} (wrong id, moved station or bad ranging?)"
            )
    z_vo = _bonferroni_z(false_alarm, odo.size)
    vo_flagged = np.flatnonzero(np.any(np.abs(odo) > z_vo, axis=1))
    if vo_flagged.size:
        flags.append(
            f"VO motion(s) {vo_flagged[:5].tolist()} inconsistent with the ranges (VO failure?)"
        )
    inl = r[~outlier]
    chi2_all = float(inl @ inl + np.sum(odo**2))
    dof_in = max(dof - int(outlier.sum()), 1)
    thr_all = float(stats.chi2.isf(false_alarm, dof_in))
    if chi2_all > thr_all:
        flags.append(f"global residual chi2 {chi2_all:.1f} > {thr_all:.1f} (dof {dof_in})")
    a_chi2, a_thr = 0.0, float("inf")
    if alignment is not None and alignment.status == "resolved" and alignment.dof >= 1:
        a_chi2 = alignment.chi2
        a_thr = float(stats.chi2.isf(false_alarm, alignment.dof))
        if a_chi2 > a_thr:
            flags.append(
                f"anchors do not fit the stations' world coordinates "
                f"(chi2 {a_chi2:.1f} > {a_thr:.1f}, dof {alignment.dof})"
            )
    pls = (
        protection_levels(covariances, integrity_risk)
        if covariances is not None
        else np.full(0, np.nan)
    )
    return IntegrityReport(
        consistent=not flags,
        flags=tuple(flags),
        chi2=chi2_all,
        dof=dof_in,
        chi2_threshold=thr_all,
        stations=stations,
        outlier_rows=np.flatnonzero(outlier),
        vo_flagged=vo_flagged,
        protection_levels=pls,
        false_alarm=false_alarm,
        integrity_risk=integrity_risk,
        alignment_chi2=a_chi2,
        alignment_threshold=a_thr,
    )
