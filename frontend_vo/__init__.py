"""Stereo visual odometry front end of singlelink (paper Eq. 1-5).

Rectified stereo image pairs, or stereo feature observations from another stack, in; planar
keyframe poses ``(x, y, phi)`` in the session's navigation frame N with the covariance of each
keyframe-to-keyframe motion out.

Public API::

    from singlelink.frontend_vo import StereoRig, StereoVO, TrackStatus
    vo = StereoVO(StereoRig.load("rig.yaml"))
    result = vo.track(left, right, t)          # rectified images, t in seconds
    result = vo.track_features(rows, t)        # rows (n, 4): track_id, u_left, u_right, v (px)
    vo.keyframes                               # list[Keyframe]

See :mod:`frontend_vo.rig` for the frames and the calibration file format, and
:mod:`frontend_vo.calibration` for KITTI, ROS ``camera_info`` and OpenCV calibrations.
The front end estimates the camera's full motion (a car pitches and rolls) and gives its
ground-plane part (:mod:`frontend_vo.motion6`); ``VOConfig(motion="planar")`` is the level
3-DOF solver.
"""

from .bundle import BundleResult, planar_bundle_adjust
from .calibration import rig_from_kitti, rig_from_opencv, rig_from_ros_camera_info
from .motion6 import estimate_motion_6dof, project_6dof
from .pose_solver import PoseEstimate, SolverConfig, estimate_planar_motion, project_planar
from .rig import StereoRig, kitti_like_rig, planar_to_pose3, wvga_rig
from .stereo_match import StereoMatchConfig, match_stereo, refine_disparity
from .stereo_tracks import (
    StereoTracks,
    load_gtsam_stereo_tracks,
    planar_body_poses,
    stereo_bundle_adjustment,
)
from .vo import Keyframe, SessionLink, StereoVO, TrackResult, TrackStatus, VOConfig
from .window import SlidingWindow, WindowConfig

__all__ = [
    "BundleResult",
    "Keyframe",
    "SessionLink",
    "PoseEstimate",
    "SlidingWindow",
    "SolverConfig",
    "StereoMatchConfig",
    "StereoRig",
    "StereoTracks",
    "StereoVO",
    "TrackResult",
    "TrackStatus",
    "VOConfig",
    "WindowConfig",
    "estimate_motion_6dof",
    "estimate_planar_motion",
    "load_gtsam_stereo_tracks",
    "planar_body_poses",
    "stereo_bundle_adjustment",
    "kitti_like_rig",
    "match_stereo",
    "planar_bundle_adjust",
    "planar_to_pose3",
    "project_6dof",
    "project_planar",
    "refine_disparity",
    "rig_from_kitti",
    "rig_from_opencv",
    "rig_from_ros_camera_info",
    "wvga_rig",
]
