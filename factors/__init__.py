"""GTSAM factors and estimators for single-link ranging plus planar visual odometry.

Everything public is importable from here; see the README for a runnable example.
"""

from factors import simulate
from factors.incremental import IncrementalSmoother
from factors.noise import vo_noise, vo_sigmas
from factors.optimize import OptimizeResult, optimize
from factors.planar_odometry import PlanarOdometryFactor
from factors.polar_anchor import PolarAnchorFactor
from factors.single_range import SingleRangeFactor

__all__ = [
    "IncrementalSmoother",
    "OptimizeResult",
    "PlanarOdometryFactor",
    "PolarAnchorFactor",
    "SingleRangeFactor",
    "optimize",
    "simulate",
    "vo_noise",
    "vo_sigmas",
]
