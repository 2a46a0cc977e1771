"""Small SE(2) helpers on (x, y, phi) arrays (same conventions as gtsam.Pose2)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["adjoint", "compose", "compose_covariance", "inverse", "between", "wrap", "scale_motion"]


def wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a * b: pose b (expressed in a's frame) composed onto a."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2])])


def inverse(a: np.ndarray) -> np.ndarray:
    """a^-1."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap(-a[2])])


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 * b: pose b expressed in a's frame (the body-frame relative motion a -> b)."""
    return compose(inverse(a), b)


def scale_motion(d: np.ndarray, f: float) -> np.ndarray:
    """First-order scaling of a small relative motion by ``f`` (constant-velocity prediction)."""
    return np.array([d[0] * f, d[1] * f, wrap(d[2] * f)])


def adjoint(a: np.ndarray) -> np.ndarray:
    """(3, 3) adjoint of pose a in the (x, y, phi) tangent (``gtsam.Pose2.AdjointMap``)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([[c, -s, a[1]], [s, c, -a[0]], [0.0, 0.0, 1.0]])


def compose_covariance(cov_a: np.ndarray, b: np.ndarray, cov_b: np.ndarray) -> np.ndarray:
    """(3, 3) first-order covariance of ``a * b`` in its body tangent, for independent a
    (covariance ``cov_a`` in a's tangent) and b (``cov_b``): ``Ad(b^-1) cov_a Ad(b^-1)^T +
    cov_b``."""
    ad = adjoint(inverse(b))
    return ad @ np.asarray(cov_a, float) @ ad.T + np.asarray(cov_b, float)
