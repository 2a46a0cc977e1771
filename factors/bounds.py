"""Physical bounds on measurements: what a ground vehicle's sensors can report.

One finite but absurd value (a keyframe at ``x = 1e308``, a range sigma of ``5e-324``, a
covariance of ``1e308``) is not noise: inside a least-squares problem it is a weight or a
residual that swamps every other measurement, or an overflow. The service rejects such rows
at upload (its schema uses these limits) and the estimators screen the rows they are given
with :func:`keyframe_problem` and :func:`range_problem`, so that one bad row is set aside with a
reason instead of failing a whole session.

The limits are wide on purpose: they bound what is physically possible, not what is likely.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

MAX_COORDINATE_M = 1.0e7  # |x|, |y| of stations (W) and keyframes (N): 10,000 km
MAX_HEADING_RAD = 1.0e6  # |phi|: unwrapped headings of a whole day's turning
MAX_TIME_S = 1.0e10  # |t|: Unix time to the year 2286, or any session clock
MAX_RANGE_M = 1.0e6  # a radio range: 1,000 km
MIN_SIGMA_M = 1.0e-3  # range sigmas: 1 mm (below any radio's resolution)
MAX_SIGMA_M = 1.0e4
MIN_VARIANCE = 1.0e-14  # eigenvalues of a keyframe's motion covariance (m^2, rad^2):
MAX_VARIANCE = 1.0e4  # sigmas from 0.1 um / 0.1 urad (noise-free VO) to 100 m / 100 rad
SYMMETRY_TOLERANCE = 1.0e-9  # relative to the largest entry


def _bounded(value: float, limit: float) -> bool:
    return math.isfinite(value) and abs(value) <= limit


def covariance_problem(covariance: Any) -> str | None:
    """Why a 3x3 motion covariance (m^2, rad^2) is unusable, or None: it must be symmetric and
    positive definite with eigenvalues in [MIN_VARIANCE, MAX_VARIANCE]."""
    try:
        c = np.asarray(covariance, dtype=float)
    except (TypeError, ValueError):
        return "covariance must be a finite 3x3 matrix"
    if c.shape != (3, 3) or not np.isfinite(c).all():
        return "covariance must be a finite 3x3 matrix"
    scale = float(np.max(np.abs(c)))
    if scale > MAX_VARIANCE * 3.0:
        return f"covariance entries must be at most {MAX_VARIANCE:g}"
    if np.max(np.abs(c - c.T)) > SYMMETRY_TOLERANCE * max(scale, 1e-300):
        return "covariance must be symmetric"
    eig = np.linalg.eigvalsh(0.5 * (c + c.T))
    if eig[0] < MIN_VARIANCE or eig[-1] > MAX_VARIANCE:
        return (
            f"covariance eigenvalues must lie in [{MIN_VARIANCE:g}, {MAX_VARIANCE:g}] "
            f"(got {eig[0]:.3g} .. {eig[-1]:.3g})"
        )
    return None


def keyframe_problem(t: float, x: float, y: float, phi: float) -> str | None:
    """Why a keyframe ``(t s, x m, y m, phi rad)`` in N is unusable, or None (its covariance:
    :func:`covariance_problem`)."""
    if not _bounded(t, MAX_TIME_S):
        return f"t must be finite with |t| <= {MAX_TIME_S:g} s"
    if not (_bounded(x, MAX_COORDINATE_M) and _bounded(y, MAX_COORDINATE_M)):
        return f"x and y must be finite with |x|, |y| <= {MAX_COORDINATE_M:g} m"
    if not _bounded(phi, MAX_HEADING_RAD):
        return f"phi must be finite with |phi| <= {MAX_HEADING_RAD:g} rad"
    return None


def sigma_problem(sigma: float | None, what: str = "sigma") -> str | None:
    """Why a range standard deviation (m) is unusable, or None (``None`` means "default")."""
    if sigma is None:
        return None
    if not (math.isfinite(sigma) and MIN_SIGMA_M <= sigma <= MAX_SIGMA_M):
        return f"{what} must lie in [{MIN_SIGMA_M:g}, {MAX_SIGMA_M:g}] m"
    return None


def range_problem(t: float, range_m: float, sigma: float | None = None) -> str | None:
    """Why a range ``(t s, range m, sigma m | None)`` is unusable, or None."""
    if not _bounded(t, MAX_TIME_S):
        return f"t must be finite with |t| <= {MAX_TIME_S:g} s"
    if not (math.isfinite(range_m) and 0.0 <= range_m <= MAX_RANGE_M):
        return f"range must lie in [0, {MAX_RANGE_M:g}] m"
    return sigma_problem(sigma)


def station_problem(xy: Sequence[float], sigma: float | None = None) -> str | None:
    """Why a station (``xy`` m in W, range sigma m | None) is unusable, or None."""
    if len(xy) < 2 or not all(_bounded(float(v), MAX_COORDINATE_M) for v in xy[:2]):
        return f"station coordinates must be finite with |x|, |y| <= {MAX_COORDINATE_M:g} m"
    return sigma_problem(sigma, "range_sigma")
