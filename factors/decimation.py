"""Smoothing variables at a lower rate than keyframes (pure SE(2) functions).

A fixed-lag smoother's cost per second of drive grows with the number of pose variables it
adds per second, not with the number of keyframes the VO delivers. With keyframes at 10 Hz and
a variable every ``node_interval_s`` (e.g. 0.5 s), the keyframes between two variables ("inner"
keyframes) enter the graph in two ways:

- their VO steps are compounded into one relative motion between the two variables, with the
  first-order covariance of the chain (:func:`compound_motion`): to first order, exactly the
  information the chain of per-keyframe VO factors gives about the two end poses;
- ranges taken at them are attached to the variable before them with a lever arm, the VO
  displacement from that variable (what :func:`factors.associate_ranges` already does between
  keyframes); the inner VO noise is then neglected against the range's, millimetres against
  decimetres at 1 % VO over a few metres.

An inner keyframe's world pose is placed from the smoothed variables on either side of it by
its VO displacement from each, blended linearly in time (:func:`place`, :func:`blend`), so the
stored trajectory has a row per keyframe and no step at the variables.

Poses are ``(x m, y m, phi rad)``; ``nav``: in the VO's navigation frame N; ``world``: in W.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from singlelink.factors.se2 import integrate, wrap_angle


def compound_motion(motions: ArrayLike, sigmas: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """One relative motion for a chain of independent body-frame VO steps.

    Args:
        motions: (n, 3) consecutive body-frame motions, metres and radians.
        sigmas: (n, 3) their standard deviations, each in the tangent space at its step's end
            (as a ``BetweenFactorPose2`` reads a diagonal noise model).

    Returns:
        ``(motion (3,), covariance (3, 3))``: the chain's motion in the first pose's body frame
        and its covariance in the tangent space at the chain's end, first order (one step:
        ``diag(sigmas**2)`` exactly).
    """
    m = np.asarray(motions, dtype=float).reshape(-1, 3)
    q = np.asarray(sigmas, dtype=float).reshape(-1, 3) ** 2
    poses = integrate(m)  # (n + 1, 3): the chain in the first pose's frame
    ends, last = poses[1:], poses[-1]
    # step k's noise, in the tangent at its end, carried to the chain's end: Ad(T_k^-1) with
    # T_k the motion from step k's end to the chain's end (carry_covariance, all at once)
    c, s = np.cos(ends[:, 2]), np.sin(ends[:, 2])
    dx, dy = last[0] - ends[:, 0], last[1] - ends[:, 1]
    x, y = c * dx + s * dy, -s * dx + c * dy
    phi = last[2] - ends[:, 2]
    ca, sa = np.cos(phi), np.sin(phi)
    ad = np.zeros((len(m), 3, 3))
    ad[:, 0, 0], ad[:, 0, 1], ad[:, 0, 2] = ca, sa, sa * x - ca * y
    ad[:, 1, 0], ad[:, 1, 1], ad[:, 1, 2] = -sa, ca, ca * x + sa * y
    ad[:, 2, 2] = 1.0
    cov = np.einsum("kij,kj,klj->il", ad, q, ad)
    return last, 0.5 * (cov + cov.T)


def place(pose_w: ArrayLike, nav_ref: ArrayLike, nav: ArrayLike) -> np.ndarray:
    """World poses (n, 3) of keyframes ``nav`` (n, 3) in N, moved rigidly with a reference
    keyframe whose N pose is ``nav_ref`` and world pose ``pose_w`` (each (3,) or (n, 3)):
    ``pose_w ∘ (nav_ref⁻¹ ∘ nav)``."""
    w = np.atleast_2d(np.asarray(pose_w, dtype=float))
    r = np.atleast_2d(np.asarray(nav_ref, dtype=float))
    n = np.atleast_2d(np.asarray(nav, dtype=float))
    delta = w[:, 2] - r[:, 2]
    c, s = np.cos(delta), np.sin(delta)
    dx, dy = n[:, 0] - r[:, 0], n[:, 1] - r[:, 1]
    out = np.empty((max(len(w), len(r), len(n)), 3))
    out[:, 0] = w[:, 0] + c * dx - s * dy
    out[:, 1] = w[:, 1] + s * dx + c * dy
    out[:, 2] = wrap_angle(n[:, 2] + delta)
    return out


def blend(forward: np.ndarray, backward: np.ndarray, weight: ArrayLike) -> np.ndarray:
    """Poses (n, 3) ``(1 - w) forward + w backward`` (headings along the shorter arc); ``w`` in
    [0, 1] is the keyframe's time fraction between the variable before and after it."""
    w = np.asarray(weight, dtype=float).reshape(-1)
    out = forward + w[:, None] * (backward - forward)
    out[:, 2] = wrap_angle(forward[:, 2] + w * wrap_angle(backward[:, 2] - forward[:, 2]))
    return out


def carry_covariance(
    tangent_cov: np.ndarray, motion: ArrayLike, motion_cov: np.ndarray
) -> np.ndarray:
    """Covariance (3, 3) in the tangent at ``pose ∘ motion`` of a pose with tangent covariance
    ``tangent_cov`` composed with an independent ``motion`` (3,) of tangent covariance
    ``motion_cov`` (first order: ``Ad(motion⁻¹) P Ad(motion⁻¹)ᵀ + Q``)."""
    x, y, phi = np.asarray(motion, dtype=float)
    c, s = np.cos(phi), np.sin(phi)
    # the adjoint of the inverse motion, in Pose2's (x, y, theta) tangent order
    ad = np.array([[c, s, s * x - c * y], [-s, c, c * x + s * y], [0.0, 0.0, 1.0]])
    out = ad @ tangent_cov @ ad.T + motion_cov
    return 0.5 * (out + out.T)
