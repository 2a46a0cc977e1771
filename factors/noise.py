"""Noise models for VO odometry as the paper assumes it (error proportional to distance)."""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import ArrayLike

#: heading sigma per metre travelled per unit of the translation fraction: 1 mrad/m at the
#: paper's 1 %. One level scales the whole model, so that the noise calibration's single VO
#: variance factor can correct it: a 30 % translation model with the 1 % model's heading
#: (a 300:1 shape, not 10:1) calibrated on Plaza2 to 4.0 m ATE with 118 of 4,091 poses beyond
#: their 1e-7 protection level; scaled together, 0.37 m and none.
HEADING_PER_FRACTION = 0.1


def vo_sigmas(
    measured: gtsam.Pose2 | ArrayLike,
    fraction: float = 0.01,
    floor_m: float = 1e-3,
    heading_rad_per_m: float | None = None,
    floor_rad: float = 1e-4,
) -> np.ndarray:
    """Standard deviations (x m, y m, phi rad) of VO relative motions.

    Args:
        measured: one motion as a ``gtsam.Pose2``, or motions ``(..., 3)`` as (x m, y m, phi rad)
            in the body frame of the earlier keyframe.
        fraction: translation sigma as a share of the distance travelled (the paper's 1 %).
        floor_m, floor_rad: lower bounds, so that a standstill is not infinitely confident.
        heading_rad_per_m: heading sigma per metre travelled; ``None``: ``fraction`` times
            ``HEADING_PER_FRACTION`` (1 mrad/m at 1 %).

    Returns:
        ``(3,)`` for a ``Pose2``, else ``(..., 3)``.
    """
    if heading_rad_per_m is None:
        heading_rad_per_m = HEADING_PER_FRACTION * fraction
    if not (0.0 <= fraction and floor_m > 0.0 and heading_rad_per_m >= 0.0 and floor_rad > 0.0):
        raise ValueError("vo_sigmas: fraction and heading rate must be >= 0, floors > 0")
    if isinstance(measured, gtsam.Pose2):
        motions = np.array([measured.x(), measured.y(), measured.theta()])
    else:
        motions = np.asarray(measured, dtype=float)
    if motions.shape[-1:] != (3,):
        raise ValueError(f"vo_sigmas: motions must be (..., 3), got shape {motions.shape}")
    distance = np.hypot(motions[..., 0], motions[..., 1])
    s_xy = np.maximum(fraction * distance, floor_m)
    s_phi = np.maximum(heading_rad_per_m * distance, floor_rad)
    return np.stack([s_xy, s_xy, s_phi], axis=-1)


def vo_noise(
    measured_pose2: gtsam.Pose2,
    fraction: float = 0.01,
    floor_m: float = 1e-3,
    heading_rad_per_m: float | None = None,
    floor_rad: float = 1e-4,
) -> gtsam.noiseModel.Diagonal:
    """The paper's VO noise for one relative motion as a diagonal GTSAM noise model.

    See :func:`vo_sigmas` for the parameters (metres, radians).
    """
    sigmas = vo_sigmas(measured_pose2, fraction, floor_m, heading_rad_per_m, floor_rad)
    return gtsam.noiseModel.Diagonal.Sigmas(sigmas)
