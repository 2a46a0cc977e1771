"""GTSAM factors and estimators for single-link ranging plus planar visual odometry.

Everything public is importable from here; see the README for a runnable example.
"""

from singlelink.factors import (
    bounds,
    decimation,
    ranging_io,
    robust,
    se2,
    simulation,
    trajectory,
    trajectory_io,
)
from singlelink.factors.alignment import Alignment, AmbiguityCircle, FrameTransform, align_frames
from singlelink.factors.anchor import AnchorEstimate, estimate_anchor
from singlelink.factors.association import RangeAssociation, associate_ranges
from singlelink.factors.crlb import anchor_crlb
from singlelink.factors.fixed_lag import FixedLagConfig, FixedLagFusion
from singlelink.factors.fusion import FusionResult, IncrementalFusion, fuse
from singlelink.factors.incremental import IncrementalSmoother
from singlelink.factors.integrity import IntegrityReport, check_integrity, protection_levels
from singlelink.factors.noise import vo_noise, vo_sigmas
from singlelink.factors.noise_calibration import NoiseEstimate, NoiseLevels
from singlelink.factors.online import (
    KeyframeRow,
    OnlineConfig,
    OnlineSession,
    RangeInput,
    TrajectoryRow,
)
from singlelink.factors.optimize import OptimizeResult, SlowPathWarning, optimize
from singlelink.factors.planar_odometry import PlanarOdometryFactor
from singlelink.factors.polar_anchor import PolarAnchorFactor
from singlelink.factors.range_model import RangeModel
from singlelink.factors.session import SessionResult, solve_session
from singlelink.factors.single_range import SingleRangeFactor
from singlelink.factors.solve_files import FileSolution, solve_files
from singlelink.factors.station_survey import (
    StationEstimate,
    StationMap,
    StationObservations,
    StationSurvey,
    session_observations,
    survey_station,
    survey_stations,
)
from singlelink.factors.trilateration import trilaterate
from singlelink.factors.vectorized import FactorGraph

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
    "NoiseEstimate",
    "NoiseLevels",
    "OnlineConfig",
    "OnlineSession",
    "RangeInput",
    "TrajectoryRow",
    "RangeAssociation",
    "SessionResult",
    "FileSolution",
    "solve_files",
    "StationEstimate",
    "StationMap",
    "StationObservations",
    "StationSurvey",
    "session_observations",
    "RangeModel",
    "survey_station",
    "survey_stations",
    "align_frames",
    "associate_ranges",
    "check_integrity",
    "fuse",
    "protection_levels",
    "solve_session",
    "IncrementalSmoother",
    "OptimizeResult",
    "SlowPathWarning",
    "PlanarOdometryFactor",
    "PolarAnchorFactor",
    "SingleRangeFactor",
    "anchor_crlb",
    "estimate_anchor",
    "optimize",
    "ranging_io",
    "robust",
    "se2",
    "trajectory",
    "trajectory_io",
    "simulation",
    "trilaterate",
    "vo_noise",
    "vo_sigmas",
]
