"""Integrity of a fused single-link solution: fault tests, alarms and protection levels.

The fault-free model is the calibrated one: range and VO noise levels estimated from the same
residuals (:mod:`factors.noise_calibration`), ranges heavy-tailed (Huber-reweighted, so that
NLOS outliers are expected and down-weighted). What is tested, each family at a false-alarm
probability ``p_fa`` split over its tests (Bonferroni):

- **named faults** (:mod:`factors.fault_detection`): GLR tests of a station off its world
  coordinates (2 dof), a station's ranges biased over its window or from or until part way
  (NLOS, a bias step; 1 dof), the VO scale off over a stretch of the drive (1 dof), with the
  trajectory, bias and scale re-estimated under each hypothesis; each with the smallest fault
  it detects at 95 % power (``FaultTest.mdb``);
- **range outliers**: a range whose normalised residual exceeds ``z(1 - p_fa / 2M)`` over all
  M ranges. Isolated outliers are expected; a station with more than ``max_outlier_fraction``
  of its ranges outliers is flagged (a burst of NLOS the kernel cannot absorb);
- **VO jumps**: a body-frame VO motion whose whitened residual exceeds the Bonferroni bound over
  all ``3 (K - 1)`` components (a VO failure that the ranges contradict);
- **global test**: chi-square of all inlier residuals against ``chi2(1 - p_fa, dof)``, raised
  only when the noise levels were given, not calibrated (calibration fits them to this very
  chi-square).

The anchors-versus-stations chi-square of the frame alignment is reported but raises no alarm:
the anchors are located with the poses held at the VO and without the range scale error, so on
real radios (the Plaza radios read 6.9 % long) it exceeds its threshold on every drive; the
station-position GLR test is the same question asked of the full model.

``consistent`` is True when no test fires; ``alarms`` (K,) marks the poses a fired test
concerns (a station's contact window, a stretch of VO, every pose for a station position or the
global test). The protection level of a pose is the radius of the circle that holds its position
with probability ``1 - integrity_risk`` under the fault-free model:
``PL = sqrt(chi2_2(1 - integrity_risk) * lambda_max(Sigma_xy))``, ``Sigma_xy`` the pose's
marginal covariance, which includes the range bias and scale uncertainty and, after the last
range, grows with the VO covariance of the motion since. It is a fault-free bound: meaningful
where ``alarms`` is False; it does not bound the effect of an undetected fault.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from singlelink.factors.alignment import Alignment
from singlelink.factors.fault_detection import FaultTest
from singlelink.factors.noise_calibration import gross_outliers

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
    """The outlier test of one station's ranges: ``outliers`` of its ``n`` ranges beyond the
    Bonferroni bound; ``flagged`` when more than ``max_outlier_fraction`` of them."""

    station_id: Hashable
    n: int
    outliers: int
    keyframes: tuple[int, int]
    flagged: bool
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "station_id": str(self.station_id),
            "n": self.n,
            "outliers": self.outliers,
            "keyframes": list(self.keyframes),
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
        stations: per-station outlier tests.
        faults: the GLR test of each named fault hypothesis (:mod:`factors.fault_detection`).
        outlier_rows: indices (into the association) of range outliers.
        vo_flagged: indices ``k`` of flagged VO motions ``k -> k+1``.
        protection_levels: (K,) metres (fault-free, see module docstring).
        alarms: (K,) True where a fired test concerns the pose.
        alignment_chi2, alignment_threshold: the anchors-versus-stations test (reported only).
        noise_levels: what the tests and protection levels stand on: ``calibrated`` (both noise
            levels estimated from the residuals), ``carried`` (levels calibrated on the
            vehicle's earlier drives, which this drive's global test did not reject: the test
            stays on), ``stated`` (the caller's, not calibrated) or
            ``assumed`` (a level the data could not calibrate is the library's model: the
            protection levels are then only as good as that model; state the sigmas).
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
    faults: tuple[FaultTest, ...] = ()
    alarms: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    noise_levels: str = "stated"

    @property
    def detected(self) -> tuple[FaultTest, ...]:
        """The fault tests that fired."""
        return tuple(f for f in self.faults if f.detected)

    def to_dict(self) -> dict[str, Any]:
        return {
            "consistent": self.consistent,
            "flags": list(self.flags),
            "chi2": float(self.chi2),
            "dof": int(self.dof),
            "chi2_threshold": float(self.chi2_threshold),
            "stations": {str(k): v.to_dict() for k, v in self.stations.items()},
            "faults": [f.to_dict() for f in self.faults],
            "outlier_rows": [int(i) for i in self.outlier_rows],
            "vo_flagged": [int(i) for i in self.vo_flagged],
            "protection_levels": [float(v) for v in self.protection_levels],
            "alarms": [bool(v) for v in self.alarms],
            "false_alarm": self.false_alarm,
            "integrity_risk": self.integrity_risk,
            "alignment_chi2": float(self.alignment_chi2),
            "alignment_threshold": float(self.alignment_threshold),
            "noise_levels": self.noise_levels,
        }


def _bonferroni_z(p_fa: float, count: int) -> float:
    return float(stats.norm.isf(p_fa / (2.0 * max(count, 1))))


def _station_tests(
    r: np.ndarray,
    ids: Sequence[Hashable],
    keyframes: np.ndarray,
    outlier: np.ndarray,
    max_fraction: float,
) -> dict[Hashable, StationTest]:
    """The outlier share of each station's ranges (module docstring)."""
    out: dict[Hashable, StationTest] = {}
    for sid in dict.fromkeys(ids):
        m = np.array([s == sid for s in ids], dtype=bool)
        n, n_out = int(m.sum()), int((m & outlier).sum())
        span = (int(keyframes[m].min()), int(keyframes[m].max())) if len(keyframes) else (0, 0)
        flagged = n_out > max_fraction * n
        reason = f"{n_out} of {n} ranges are outliers" if flagged else ""
        out[sid] = StationTest(sid, n, n_out, span, flagged, reason)
    return out


def _alarms(
    count: int,
    stations: Mapping[Hashable, StationTest],
    faults: Sequence[FaultTest],
    vo_flagged: np.ndarray,
    global_alarm: bool,
) -> np.ndarray:
    """(count,) poses concerned by a fired test (module docstring)."""
    alarms = np.zeros(count, dtype=bool)
    if global_alarm or any(f.detected and f.kind == "station_position" for f in faults):
        alarms[:] = True
    for a, b in [st.keyframes for st in stations.values() if st.flagged] + [
        f.keyframes for f in faults if f.detected
    ]:
        alarms[a : b + 1] = True
    for k in vo_flagged:
        alarms[k : k + 2] = True
    return alarms


def global_chi2(
    range_normalised: np.ndarray,
    odometry_normalised: np.ndarray,
    dof: int,
    outlier: np.ndarray | None = None,
) -> tuple[float, int]:
    """The global test's statistic over the inlier residuals and its degrees of freedom:
    ``(chi2, dof)``, the (M,) normalised range residuals but the ``outlier`` ones (default:
    :func:`factors.noise_calibration.gross_outliers`) and every (K-1, 3) whitened VO residual,
    against the redundancy ``dof`` less the outliers left out."""
    r = np.asarray(range_normalised, dtype=float).reshape(-1)
    odo = np.asarray(odometry_normalised, dtype=float).reshape(-1)
    out = gross_outliers(r) if outlier is None else np.asarray(outlier, dtype=bool)
    inl = r[~out]
    return float(inl @ inl + odo @ odo), max(int(dof) - int(out.sum()), 1)


def check_integrity(
    range_normalised: ArrayLike,
    station_ids: Sequence[Hashable],
    odometry_normalised: ArrayLike,
    covariances: ArrayLike | None,
    *,
    dof: int,
    alignment: Alignment | None = None,
    faults: Sequence[FaultTest] = (),
    range_keyframes: ArrayLike | None = None,
    global_test: bool = True,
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
        alignment: the frame alignment (its anchors-versus-stations test is reported).
        faults: the GLR tests of :func:`factors.fault_detection.fusion_fault_tests`.
        range_keyframes: (M,) the keyframe of each range (for the alarms' spans).
        global_test: raise the global chi-square test's alarm. Off when the noise levels were
            calibrated from these residuals: the calibration makes the chi-square match its
            degrees of freedom (up to the prior on the levels), so the test says nothing.
        false_alarm: false-alarm probability of each family of tests.
        integrity_risk: the probability a protection level may be exceeded, fault-free.
    """
    r = np.asarray(range_normalised, dtype=float).reshape(-1)
    odo = np.asarray(odometry_normalised, dtype=float).reshape(-1, 3)
    ids = list(station_ids)
    kf = np.zeros(len(r), dtype=int) if range_keyframes is None else np.asarray(range_keyframes)
    outlier = gross_outliers(r, false_alarm)
    stations = _station_tests(r, ids, kf, outlier, max_outlier_fraction)
    flags = [
        f"station {st.station_id!r}: {st.reason} (a burst of NLOS or bad ranging?)"
        for st in stations.values()
        if st.flagged
    ]
    flags += [f.describe() for f in faults if f.detected]
    vo_flagged = np.flatnonzero(np.any(np.abs(odo) > _bonferroni_z(false_alarm, odo.size), axis=1))
    if vo_flagged.size:
        flags.append(
            f"VO motion(s) {vo_flagged[:5].tolist()} inconsistent with the ranges (VO failure?)"
        )
    chi2_all, dof_in = global_chi2(r, odo, dof, outlier)
    thr_all = float(stats.chi2.isf(false_alarm, dof_in))
    global_alarm = global_test and chi2_all > thr_all
    if global_alarm:
        flags.append(f"global residual chi2 {chi2_all:.1f} > {thr_all:.1f} (dof {dof_in})")
    a_chi2, a_thr = 0.0, float("inf")
    if alignment is not None and alignment.status == "resolved" and alignment.dof >= 1:
        a_chi2, a_thr = alignment.chi2, float(stats.chi2.isf(false_alarm, alignment.dof))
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
        faults=tuple(faults),
        alarms=_alarms(len(odo) + 1, stations, faults, vo_flagged, global_alarm),
    )
