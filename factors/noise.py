"""Noise models for VO odometry as the paper assumes it (error proportional to distance)."""

from __future__ import annotations

import math

import gtsam
import numpy as np


def vo_sigmas(
    measured_pose2: gtsam.Pose2,
    fraction: float = 0.01,
    floor_m: float = 1e-3,
    heading_rad_per_m: float = 1e-3,
    floor_rad: float = 1e-4,
) -> np.ndarray:
    """Standard deviations (x m, y m, phi rad) of a VO relative motion.

    The translation sigma is ``fraction`` of the distance travelled (the paper's 1 %), the
    heading sigma ``heading_rad_per_m`` per metre travelled; each has a floor so that a
    standstill does not produce an infinitely confident factor.
    """
    if not (0.0 <= fraction and floor_m > 0.0 and heading_rad_per_m >= 0.0 and floor_rad > 0.0):
        raise ValueError("vo_sigmas: fraction and heading rate must be >= 0, floors > 0")
    distance = math.hypot(measured_pose2.x(), measured_pose2.y())
    s_xy = max(fraction * distance, floor_m)
    s_phi = max(heading_rad_per_m * distance, floor_rad)
    return np.array([s_xy, s_xy, s_phi])


def vo_noise(
    measured_pose2: gtsam.Pose2,
    fraction: float = 0.01,
    floor_m: float = 1e-3,
    heading_rad_per_m: float = 1e-3,
    floor_rad: float = 1e-4,
) -> gtsam.noiseModel.Diagonal:
    """The paper's VO noise for one relative motion as a diagonal GTSAM noise model.

    See :func:`vo_sigmas` for the parameters (metres, radians).
    """
    sigmas = vo_sigmas(measured_pose2, fraction, floor_m, heading_rad_per_m, floor_rad)
    return gtsam.noiseModel.Diagonal.Sigmas(sigmas)
