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

from singlelink.factors.se2 import adjoint, between, compose, integrate, inverse, wrap_angle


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
    # T_k the motion from step k's end to the chain's end (se2.compose_covariance, all at once)
    ad = adjoint(inverse(between(ends, last)))
    cov = np.einsum("kij,kj,klj->il", ad, q, ad)
    return last, 0.5 * (cov + cov.T)


def place(pose_w: ArrayLike, nav_ref: ArrayLike, nav: ArrayLike) -> np.ndarray:
    """World poses (n, 3) of keyframes ``nav`` (n, 3) in N, moved rigidly with a reference
    keyframe whose N pose is ``nav_ref`` and world pose ``pose_w`` (each (3,) or (n, 3)):
    ``pose_w ∘ (nav_ref⁻¹ ∘ nav)``."""
    return np.atleast_2d(compose(pose_w, between(nav_ref, nav)))


def blend(forward: np.ndarray, backward: np.ndarray, weight: ArrayLike) -> np.ndarray:
    """Poses (n, 3) ``(1 - w) forward + w backward`` (headings along the shorter arc); ``w`` in
    [0, 1] is the keyframe's time fraction between the variable before and after it."""
    w = np.asarray(weight, dtype=float).reshape(-1)
    out = forward + w[:, None] * (backward - forward)
    out[:, 2] = wrap_angle(forward[:, 2] + w * wrap_angle(backward[:, 2] - forward[:, 2]))
    return out
