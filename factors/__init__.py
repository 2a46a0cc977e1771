"""GTSAM factors and estimators for single-link ranging plus planar visual odometry.

Everything public is importable from here; see the README for a runnable example.
"""

from factors import bounds, decimation, simulate
from factors.alignment import Alignment, AmbiguityCircle, FrameTransform, align_frames
from factors.anchor import AnchorEstimate, estimate_anchor
from factors.association import RangeAssociation, associate_ranges
from factors.crlb import anchor_crlb
from factors.fixed_lag import FixedLagConfig, FixedLagFusion
from factors.fusion import FusionResult, IncrementalFusion, fuse
from factors.incremental import IncrementalSmoother
from factors.integrity import IntegrityReport, check_integrity, protection_levels
from factors.noise import vo_noise, vo_sigmas
from factors.online import KeyframeRow, OnlineConfig, OnlineSession, RangeInput, TrajectoryRow
from factors.optimize import OptimizeResult, optimize
from factors.planar_odometry import PlanarOdometryFactor
from factors.polar_anchor import PolarAnchorFactor
from factors.session import SessionResult, solve_session
from factors.single_range import SingleRangeFactor
from factors.trilateration import trilaterate
from factors.vectorized import FactorGraph

__all__ = [
    "AnchorEstimate",
    "bounds",
    "decimation",
    "Alignment",
    "AmbiguityCircle",
    "FactorGraph",
    "FixedLagConfig",
    "FixedLagFusion",
    "FrameTransform",
    "FusionResult",
    "IncrementalFusion",
    "IntegrityReport",
    "KeyframeRow",
    "OnlineConfig",
    "OnlineSession",
    "RangeInput",
    "TrajectoryRow",
    "RangeAssociation",
    "SessionResult",
    "align_frames",
    "associate_ranges",
    "check_integrity",
    "fuse",
    "protection_levels",
    "solve_session",
    "IncrementalSmoother",
    "OptimizeResult",
    "PlanarOdometryFactor",
    "PolarAnchorFactor",
    "SingleRangeFactor",
    "anchor_crlb",
    "estimate_anchor",
    "optimize",
    "simulate",
    "trilaterate",
    "vo_noise",
    "vo_sigmas",
]
