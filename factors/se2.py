"""SE(2) on ``(x, y, phi)`` pose rows: the one implementation the library, the VO front end and
the service share.

Conventions are ``gtsam.Pose2``'s: ``(x, y)`` in metres, ``phi`` in radians wrapped to
``(-pi, pi]``, ``compose(a, b) = a * b`` with ``b`` expressed in ``a``'s body frame, and tangent
vectors ``(vx, vy, omega)``. Every function takes a single pose ``(3,)`` or a stack ``(..., 3)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import overload

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "adjoint",
    "between",
    "compose",
    "compose_covariance",
    "expmap_compose",
    "integrate",
    "inverse",
    "logmap_between",
    "relative_motions",
    "rotation",
    "scale_motion",
    "transform_poses",
    "wrap_angle",
]

# Below this rotation (rad) the SE(2) exp/log maps use their first-order (straight) forms.
_EXPMAP_SMALL = 1e-10


@overload
def wrap_angle(angle: float) -> float: ...
@overload
def wrap_angle(angle: np.ndarray) -> np.ndarray: ...
def wrap_angle(angle: float | np.ndarray) -> float | np.ndarray:
    """Angles (radians) wrapped to ``(-pi, pi]``; a float for a float."""
    if isinstance(angle, float | int):
        return math.atan2(math.sin(angle), math.cos(angle))
    a = (np.asarray(angle, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi
    return np.where(a == -np.pi, np.pi, a)


def rotation(theta: float) -> np.ndarray:
    """The 2x2 rotation matrix ``R(theta)``."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def compose(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """``a * b`` (``Pose2.compose``): pose ``b``, expressed in ``a``'s body frame, put on ``a``."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def inverse(a: ArrayLike) -> np.ndarray:
    """``a^-1`` (``Pose2.inverse``)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def between(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """``a^-1 * b`` (``Pose2.between``): pose ``b`` in ``a``'s body frame."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[..., 2] - a[..., 2])], axis=-1)


def relative_motions(poses: ArrayLike) -> np.ndarray:
    """Body-frame motions ``(K-1, 3)`` between consecutive poses ``(K, 3)`` of any frame:
    keyframe ``k+1`` in the body frame of keyframe ``k`` (metres, radians)."""
    p = np.asarray(poses, dtype=float).reshape(-1, 3)
    return between(p[:-1], p[1:])


def integrate(
    motions: ArrayLike, start: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)
) -> np.ndarray:
    """Chain body-frame motions ``(K-1, 3)`` from ``start`` ``(3,)``: poses ``(K, 3)`` (dead
    reckoning; the inverse of :func:`relative_motions`)."""
    m = np.asarray(motions, dtype=float).reshape(-1, 3)
    poses = np.empty((len(m) + 1, 3))
    poses[0] = np.asarray(start, dtype=float)
    # headings are a cumulative sum; positions then rotate each step by the heading before it
    poses[1:, 2] = poses[0, 2] + np.cumsum(m[:, 2])
    c, s = np.cos(poses[:-1, 2]), np.sin(poses[:-1, 2])
    steps = np.stack([c * m[:, 0] - s * m[:, 1], s * m[:, 0] + c * m[:, 1]], -1)
    poses[1:, :2] = poses[0, :2] + np.cumsum(steps, axis=0)
    poses[:, 2] = wrap_angle(poses[:, 2])
    return poses


def transform_poses(
    poses: ArrayLike, angle: float, translation: Sequence[float] | np.ndarray
) -> np.ndarray:
    """Apply the frame transform ``T = (R(angle), translation)`` (e.g. N -> W) to poses
    ``(..., 3)`` or positions ``(..., 2)``."""
    p = np.asarray(poses, dtype=float)
    c, s = math.cos(angle), math.sin(angle)
    out = p.copy()
    out[..., 0] = c * p[..., 0] - s * p[..., 1] + translation[0]
    out[..., 1] = s * p[..., 0] + c * p[..., 1] + translation[1]
    if p.shape[-1] == 3:
        out[..., 2] = wrap_angle(p[..., 2] + angle)
    return out


def scale_motion(d: ArrayLike, f: float) -> np.ndarray:
    """First-order scaling of a small relative motion by ``f`` (constant-velocity prediction)."""
    d = np.asarray(d, dtype=float)
    return np.stack([d[..., 0] * f, d[..., 1] * f, wrap_angle(d[..., 2] * f)], axis=-1)


def adjoint(a: ArrayLike) -> np.ndarray:
    """(..., 3, 3) adjoint of pose(s) ``a`` in the ``(x, y, phi)`` tangent
    (``Pose2.AdjointMap``)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    out = np.zeros((*a.shape[:-1], 3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = c, -s, a[..., 1]
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = s, c, -a[..., 0]
    out[..., 2, 2] = 1.0
    return out


def compose_covariance(cov_a: ArrayLike, b: ArrayLike, cov_b: ArrayLike) -> np.ndarray:
    """(3, 3) first-order covariance of ``a * b`` in its body tangent, for independent ``a``
    (covariance ``cov_a`` in its tangent) and ``b`` (``cov_b``):
    ``Ad(b^-1) cov_a Ad(b^-1)^T + cov_b``, symmetrised."""
    ad = adjoint(inverse(b))
    out = ad @ np.asarray(cov_a, float) @ ad.T + np.asarray(cov_b, float)
    return 0.5 * (out + out.T)


def expmap_compose(poses: ArrayLike, xi: ArrayLike) -> np.ndarray:
    """``pose * Pose2.Expmap(xi)`` for poses ``(P, 3)`` and tangent vectors ``(P, 3)``
    ``(vx m, vy m, omega rad)``."""
    xi = np.asarray(xi, dtype=float)
    vx, vy, w = xi[:, 0], xi[:, 1], xi[:, 2]
    small = np.abs(w) < _EXPMAP_SMALL
    ws = np.where(small, 1.0, w)
    c, s = np.cos(w), np.sin(w)
    ox, oy = -vy, vx  # R(pi/2) v
    tx = np.where(small, vx, (ox - (c * ox - s * oy)) / ws)
    ty = np.where(small, vy, (oy - (s * ox + c * oy)) / ws)
    return compose(poses, np.column_stack([tx, ty, w]))


def logmap_between(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """``Pose2.Logmap(a^-1 b)`` for poses ``(P, 3)``: the tangent taking ``a`` to ``b``."""
    tx, ty, th = between(a, b).T
    half = 0.5 * th
    small = np.abs(th) < _EXPMAP_SMALL
    alpha = np.where(small, 1.0, half / np.tan(np.where(small, 1.0, half)))
    return np.column_stack([alpha * tx + half * ty, alpha * ty - half * tx, th])
