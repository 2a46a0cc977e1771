"""Small SE(2) helpers on (x, y, phi) arrays (same conventions as gtsam.Pose2)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["compose", "inverse", "between", "wrap", "scale_motion"]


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
