"""Stereo visual odometry: rectified stereo pairs or stereo features in, planar keyframes out.

Pipeline per frame (paper Eq. 1-5):

1. images are validated, converted to 8-bit grey and gain/offset normalised (exposure changes);
2. the reference keyframe's features are tracked into the current left and right images by KLT,
   seeded by projecting their 3-D points through a constant-velocity prediction; tracks must stay
   on a common rectified row (``|v_L - v_R|`` small) with a disparity inside the depth limits;
3. the planar motion of the body relative to the reference keyframe minimises the stereo
   reprojection error (Eq. 5) robustly (:mod:`frontend_vo.pose_solver`);
4. a new keyframe is made when tracks thin out or the motion since the reference grows; it gets
   fresh FAST features in empty grid cells, matched along rectified rows
   (:mod:`frontend_vo.stereo_match`), and the recent keyframes and their shared points are
   refined jointly (:mod:`frontend_vo.window`, GTSAM stereo factors);
5. a frame that cannot be tracked is skipped (no motion is invented); after
   ``max_skipped`` consecutive failures a loss shorter than ``bridge_s`` is bridged (a keyframe
   at the constant-velocity prediction with an inflated covariance, the session goes on), a
   longer one is reported lost and the next good frame starts a new session (a new navigation
   frame N), linked to the old one by the predicted motion when the loss was shorter than
   ``link_s``. On the features path, tracks that begin after the reference keyframe are
   triangulated where they appear and used from the next frame on.

Poses are planar body poses ``(x, y, phi)`` in the session's N (metres, radians,
counter-clockwise; ``gtsam.Pose2``); see :mod:`frontend_vo.rig` for the frames.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Literal

import numpy as np

from singlelink.factors import se2

from .features import as_grey_u8, detect_features, image_is_blank, image_sharpness, normalise
from .motion6 import estimate_motion_6dof, points_in_reference
from .pose_solver import SolverConfig, estimate_planar_motion, project_planar
from .rig import StereoRig
from .stereo_match import StereoMatchConfig, match_stereo, refine_disparity
from .tracking import KltConfig, klt_track
from .window import SlidingWindow, WindowConfig

#: A bridge needs this many frames tracked since the previous one: bridges never chain into a
#: prediction over a long stretch without texture (that is a real loss, and honest as one).
MIN_TRACKED_BEFORE_BRIDGE = 3

__all__ = ["StereoVO", "VOConfig", "Keyframe", "SessionLink", "TrackResult", "TrackStatus"]


class TrackStatus(StrEnum):
    """Outcome of one :meth:`StereoVO.track` / :meth:`StereoVO.track_features` call."""

    INITIALISED = "initialised"  #: first keyframe of a new session (pose (0, 0, 0) in its N)
    TRACKING = "tracking"  #: pose estimated, not a keyframe
    KEYFRAME = "keyframe"  #: pose estimated and a new keyframe made
    SKIPPED = "skipped"  #: frame rejected (blur, too few inliers); session continues
    #: a short loss bridged: a keyframe at the constant-velocity prediction with an inflated
    #: covariance (``Keyframe.bridged``), tracking starts again from it; session continues
    BRIDGED = "bridged"
    LOST = "lost"  #: no session: track lost or could not initialise; see ``reason``


@dataclass
class Keyframe:
    """One VO keyframe, the unit the back end consumes (a BetweenFactorPose2-like edge).

    ``t``: time (s). ``pose_n``: (3,) body pose (x m, y m, phi rad) in the session's N.
    ``relative``: (3,) body-frame motion from the previous keyframe of the same session
    (``Pose2.between``); zeros for a session's first keyframe. ``relative_cov``: (3, 3)
    covariance of ``relative`` in the Pose2 tangent (x, y, theta); zeros for a first keyframe.
    ``session``: 0-based session number (a new N after each lost track). ``n_tracks``: features
    tracked from the previous keyframe (inliers). ``frame_index``: index of the input frame.
    ``bridged``: the motion into it is a constant-velocity prediction over a short loss, not a
    measurement (its covariance says how little is known). ``link``: on a session's first
    keyframe after a loss too long to bridge but shorter than ``VOConfig.link_s``, the
    predicted motion from the previous session's last keyframe (:class:`SessionLink`).
    """

    t: float
    pose_n: np.ndarray
    relative: np.ndarray
    relative_cov: np.ndarray
    session: int
    n_tracks: int
    frame_index: int
    bridged: bool = False
    link: SessionLink | None = None

    @property
    def is_session_start(self) -> bool:
        return self.n_tracks == 0 and not np.any(self.relative) and not self.bridged


@dataclass(frozen=True)
class SessionLink:
    """How a new session's first keyframe relates to the previous session, predicted over the
    loss: ``motion`` (3,) body-frame motion (x m, y m, phi rad) from the previous session's
    last keyframe (``from_t`` s) to this one, ``covariance`` (3, 3) in the Pose2 tangent (the
    motion since that keyframe's tracked estimate plus the gap's prediction uncertainty,
    ``VOConfig.gap_velocity_sigma``/``gap_accel_sigma``)."""

    from_session: int
    from_t: float
    motion: np.ndarray
    covariance: np.ndarray


@dataclass
class TrackResult:
    """Result of one frame. ``pose_n`` is None unless the status is INITIALISED/TRACKING/KEYFRAME.

    ``keyframe`` is the keyframe made by this frame (its pose may later be refined in
    :attr:`StereoVO.keyframes`). ``timings`` are seconds per stage.
    """

    status: TrackStatus
    t: float
    session: int
    pose_n: np.ndarray | None = None
    n_tracks: int = 0
    n_inliers: int = 0
    keyframe: Keyframe | None = None
    reason: str = ""
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.pose_n is not None


@dataclass(frozen=True)
class VOConfig:
    """Front-end settings (pixels, metres, radians)."""

    max_features: int = 500
    grid: tuple[int, int] = (12, 4)
    fast_threshold: int = 10
    detector: str = "gftt"
    min_depth: float = 3.5
    max_depth: float = 70.0
    #: The far limit for rows given to ``track_features`` (another front end's matches): far
    #: points carry the heading. On GTSAM's real KITTI tracks it took the heading drift from
    #: 0.245 to 0.126 deg/100 m (sequence 00, against the full bundle adjustment); our own
    #: matcher's small disparities on rendered images did not gain from it (curved road ATE
    #: 0.044 -> 0.059 m at 400 m), so images keep ``max_depth``.
    features_max_depth: float = 400.0
    min_init_points: int = 40
    min_inliers: int = 15
    kf_inlier_ratio: float = 0.5
    kf_min_inliers: int = 100
    kf_max_translation: float = 5.0
    kf_max_rotation: float = math.radians(10.0)
    max_skipped: int = 2
    #: A loss shorter than this (s, from the last tracked frame) is bridged: after
    #: ``max_skipped`` failed frames the first frame with enough stereo features becomes a
    #: keyframe at the constant-velocity prediction (``TrackStatus.BRIDGED``) and the session
    #: (its N) goes on. 0 turns bridging off.
    bridge_s: float = 0.5
    #: A longer loss, up to this (s), still starts a new session, whose first keyframe carries
    #: a :class:`SessionLink` to the old one (the service continues the same N through it).
    link_s: float = 3.0
    #: 1-sigma of the constant-velocity prediction over a gap of ``dt`` s:
    #: ``velocity sigma * dt + accel sigma * dt^2 / 2`` per axis (x, y m; phi rad).
    gap_velocity_sigma: tuple[float, float, float] = (0.3, 0.3, math.radians(2.0))
    gap_accel_sigma: tuple[float, float, float] = (2.0, 2.0, math.radians(10.0))
    #: A motion whose 1-sigma (after ``covariance_scale``) exceeds these is not accepted: the
    #: frame is skipped, and a run of them ends the session (weak geometry, low texture).
    max_position_sigma: float = 0.1
    max_heading_sigma_deg: float = 0.2
    #: A frame whose sharpness (mean |Laplacian|) is below this share of the median of the last
    #: five frames is treated as motion-blurred and skipped.
    blur_ratio: float = 0.6
    max_epipolar: float = 1.5
    #: Variance inflation applied to each keyframe's relative-motion covariance: the solver's
    #: covariance treats KLT errors as independent across frames; this factor was calibrated on
    #: the rendered benchmark sequences so that the normalised error is about 1 (bench/vo.py).
    covariance_scale: float = 10.0
    #: "6dof" (default): the camera's full motion, its ground-plane part to the fusion (height,
    #: pitch and roll estimated, :mod:`frontend_vo.motion6`): a car pitches and rolls, which the
    #: level model reads as outliers and loses track; "planar": a level 3-DOF camera (exact on
    #: flat worlds only; refined by the planar two-view and sliding-window adjustments).
    motion: Literal["6dof", "planar"] = "6dof"
    use_window: bool = True
    window: WindowConfig = field(default_factory=WindowConfig)
    klt: KltConfig = field(default_factory=KltConfig)
    stereo: StereoMatchConfig = field(default_factory=StereoMatchConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)


@dataclass(frozen=True)
class _LostState:
    """The motion state when a session was lost: its last keyframe and last tracked pose."""

    session: int
    kf_t: float
    kf_pose: np.ndarray
    last_pose: np.ndarray
    last_t: float
    last_cov: np.ndarray


@dataclass
class _Ref:
    kf: Keyframe
    ids: np.ndarray
    obs: np.ndarray  # (m, 3) u_L, u_R, v in the keyframe
    X_c: np.ndarray  # (m, 3) points in the keyframe's left camera frame
    prev_l: np.ndarray | None = None  # last tracked frame (normalised images), KLT source
    prev_r: np.ndarray | None = None
    prev_obs: np.ndarray | None = None  # (m, 3) track positions in that frame
    alive: np.ndarray | None = None  # (m,) tracks still followed

    def start_tracking(self, left: np.ndarray | None, right: np.ndarray | None) -> None:
        self.prev_l, self.prev_r = left, right
        self.prev_obs = self.obs.copy()
        self.alive = np.ones(len(self.ids), bool)


class StereoVO:
    """Stereo VO for one vehicle. Feed frames in time order with :meth:`track` (images) or
    :meth:`track_features` (feature rows); read :attr:`keyframes`.

    Example::

        vo = StereoVO(StereoRig.load("rig.yaml"))
        for t, left, right in frames:
            r = vo.track(left, right, t)
            if r.status is TrackStatus.LOST:
                print("lost:", r.reason)
        for kf in vo.keyframes:
            print(kf.t, kf.pose_n, kf.relative_cov)
    """

    def __init__(self, rig: StereoRig, config: VOConfig | None = None, seed: int = 0) -> None:
        self.rig = rig
        self.config = config or VOConfig()
        cfg = self.config
        fb = rig.focal_baseline
        self._stereo_cfg = StereoMatchConfig(
            d_min=fb / cfg.max_depth,
            d_max=min(fb / cfg.min_depth, rig.width / 3),
            patch=cfg.stereo.patch,
            refine_patch=cfg.stereo.refine_patch,
            min_zncc=cfg.stereo.min_zncc,
            uniqueness=cfg.stereo.uniqueness,
            lr_tolerance=cfg.stereo.lr_tolerance,
            lk_iterations=cfg.stereo.lk_iterations,
        )
        self._rng = np.random.default_rng(seed)
        self._window = SlidingWindow(rig, cfg.window)
        self.keyframes: list[Keyframe] = []
        self.session = -1
        self.frame_index = -1
        self._ref: _Ref | None = None
        self._mode: str | None = None
        self._next_id = 0
        self._last_t: float | None = None
        self._t_in: float | None = None
        self._last_pose: np.ndarray | None = None
        self._vel = np.zeros(3)  # body-frame motion per second
        self._vel_t: float | None = None
        self._skipped = 0
        self._last_cov = np.zeros((3, 3))  # of the last tracked pose, from the reference keyframe
        self._tracked_since_bridge = MIN_TRACKED_BEFORE_BRIDGE  # frames tracked since a bridge
        self._lost: _LostState | None = None  # the motion state at the last real loss
        self._kf_by_id: dict[int, int] = {}
        self._last_inliers: np.ndarray | None = None
        self._sharpness: list[float] = []

    # ------------------------------------------------------------------ public
    def reset(self) -> None:
        """End the current session; the next frame starts a new one."""
        self._ref = None
        self._window.reset()
        self._skipped = 0

    def track(self, left: np.ndarray, right: np.ndarray, t: float) -> TrackResult:
        """Process one rectified stereo pair taken at time ``t`` (seconds, increasing).

        ``left``/``right``: (H, W) grey or (H, W, 3) RGB arrays (uint8, uint16 or float),
        both of the rig's size. Raises ``ValueError`` on malformed input; a blank or
        featureless frame is not an error but a SKIPPED/LOST result.
        """
        tic = time.perf_counter()
        t = self._check_time(t)
        L = as_grey_u8(left, "left image")
        R = as_grey_u8(right, "right image")
        if L.shape != R.shape:
            raise ValueError(f"left and right images differ in size: {L.shape} vs {R.shape}")
        if L.shape != (self.rig.height, self.rig.width):
            raise ValueError(
                f"image size {L.shape[1]}x{L.shape[0]} does not match the rig "
                f"({self.rig.width}x{self.rig.height})"
            )
        self._t_in = t
        self.frame_index += 1
        if self._mode != "images":
            self.reset()
            self._mode = "images"
        if image_is_blank(L) or image_is_blank(R):
            return self._fail(t, "blank image (no texture)", {})
        Ln, Rn = normalise(L), normalise(R)
        pl, pr = Ln, Rn
        sharp = image_sharpness(Ln)
        recent = float(np.median(self._sharpness)) if self._sharpness else sharp
        self._sharpness = [*self._sharpness[-4:], sharp]
        if sharp < self.config.blur_ratio * recent:
            # A sudden drop against the last five frames is blur; a lasting one (a stretch of
            # low texture) becomes the new normal after three frames.
            return self._fail(
                t, f"motion blur (sharpness {sharp / recent:.2f} of recent frames)", {}
            )
        timings = {"preprocess": time.perf_counter() - tic}
        if self._ref is None:
            return self._init_images(Ln, Rn, pl, pr, t, timings)
        tic = time.perf_counter()
        ref = self._ref
        pred = self._predict(t)
        P = project_planar(self.rig, ref.X_c, pred)
        h, w = L.shape
        bad = ~np.isfinite(P).all(axis=1) | (P[:, 0] < 0) | (P[:, 0] >= w) | (P[:, 2] < 0)
        bad |= P[:, 2] >= h
        assert ref.alive is not None and ref.prev_obs is not None
        assert ref.prev_l is not None and ref.prev_r is not None
        P[bad] = ref.prev_obs[bad]
        idx = np.nonzero(ref.alive)[0]
        src = ref.prev_obs[idx]
        kc = self.config.klt
        tl, okl = klt_track(ref.prev_l, pl, src[:, [0, 2]], P[idx][:, [0, 2]], kc)
        # Right image: re-match along the current row from the predicted disparity (gain
        # invariant, sub-pixel), instead of tracking it independently through time.
        d_pred = P[idx, 0] - P[idx, 1]
        d_prev = src[:, 0] - src[:, 1]
        d0 = np.where(
            np.isfinite(d_pred) & (np.abs(d_pred - d_prev) < 0.5 * d_prev + 3), d_pred, d_prev
        )
        disp, okd = refine_disparity(Ln, Rn, tl, d0, self._stereo_cfg)
        obs = np.stack([tl[:, 0], tl[:, 0] - disp, tl[:, 1]], axis=1).astype(float)
        ok = okl & okd
        timings["klt"] = time.perf_counter() - tic

        def new_ref(ids: np.ndarray, tracked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return self._augment(Ln, Rn, ids, tracked)

        self._last_inliers = None
        res = self._step(idx[ok], obs[ok], t, pred, new_ref, timings)
        if self._ref is not None and self._ref is not ref:
            self._ref.start_tracking(Ln, Rn)
        elif res.status is TrackStatus.TRACKING:
            # Chain KLT from this frame; drop failed tracks and pose outliers.
            good = idx[ok]
            if self._last_inliers is not None:
                good = good[self._last_inliers]
            ref.alive[:] = False
            ref.alive[good] = True
            ref.prev_obs[idx[ok]] = obs[ok]
            ref.prev_l, ref.prev_r = Ln, Rn
        return res

    def track_features(self, observations: np.ndarray, t: float) -> TrackResult:
        """Process stereo feature observations from another front end, taken at time ``t`` (s).

        ``observations``: (n, 4) rows ``(track_id, u_left, u_right, v)``: an integer id that
        stays the same while a feature is tracked, and its rectified pixel coordinates (px; the
        disparity is ``u_left - u_right`` > 0). Rows with non-positive disparity or a depth
        outside the configured limits are ignored. Raises ``ValueError`` on malformed rows.
        """
        tic = time.perf_counter()
        t = self._check_time(t)
        rows = self._check_rows(observations)
        self._t_in = t
        self.frame_index += 1
        if self._mode != "features":
            self.reset()
            self._mode = "features"
        ids = rows[:, 0].astype(np.int64)
        obs = rows[:, 1:4]
        timings = {"preprocess": time.perf_counter() - tic}
        if self._ref is None:
            return self._init_from(ids, obs, t, None, None, timings)
        ref = self._ref
        _, ia, ib = np.intersect1d(ref.ids, ids, assume_unique=True, return_indices=True)

        def new_ref(_ids: np.ndarray, _tracked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            keep = self._valid_depth(obs)
            return ids[keep], obs[keep]

        res = self._step(ia, obs[ib], t, self._predict(t), new_ref, timings)
        if res.status is TrackStatus.TRACKING and self._ref is ref:
            self._adopt_new_tracks(ids, obs)
        return res

    def _adopt_new_tracks(self, ids: np.ndarray, obs: np.ndarray) -> None:
        """Tracks that began after the reference keyframe: triangulated in this frame and put
        into the reference camera frame through this frame's estimated motion, so that the next
        frames use them (real tracks are short: a median of 2-3 frames). They have no
        reference observation (NaN), so the two-view refinement leaves them out."""
        ref, est = self._ref, self._last_est
        assert ref is not None and est is not None
        fresh = ~np.isin(ids, ref.ids) & self._valid_depth(obs)
        if not fresh.any():
            return
        q = est.full if est.full is not None else np.array([*est.delta, 0.0, 0.0, 0.0])
        o = obs[fresh]
        X_ref = points_in_reference(self.rig, q, self.rig.triangulate(o[:, 0], o[:, 1], o[:, 2]))
        ref.ids = np.concatenate([ref.ids, ids[fresh]])
        ref.obs = np.vstack([ref.obs, np.full((len(o), 3), np.nan)])
        ref.X_c = np.vstack([ref.X_c, X_ref])

    @property
    def poses(self) -> np.ndarray:
        """(K, 5) array of keyframes ``[t, x, y, phi, session]``."""
        return np.array([[k.t, *k.pose_n, k.session] for k in self.keyframes]).reshape(-1, 5)

    # ----------------------------------------------------------------- helpers
    def _check_time(self, t: float) -> float:
        try:
            t = float(t)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"time t must be a number (s), got {t!r}") from exc
        if not math.isfinite(t):
            raise ValueError("time t must be finite")
        if self._t_in is not None and t <= self._t_in:
            raise ValueError(f"time must increase: got t={t} after t={self._t_in}")
        return t

    @staticmethod
    def _check_rows(observations: np.ndarray) -> np.ndarray:
        try:
            rows = np.asarray(observations, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"observations must be numeric (n, 4) rows: {exc}") from exc
        if rows.ndim != 2 or rows.shape[1] != 4:
            raise ValueError(
                f"observations must have shape (n, 4) [track_id, u_left, u_right, v], "
                f"got {rows.shape}"
            )
        if not np.all(np.isfinite(rows)):
            raise ValueError("observations contain NaN or infinite values")
        if np.any(rows[:, 0] != np.round(rows[:, 0])):
            raise ValueError("track_id (column 0) must be integers")
        if len(np.unique(rows[:, 0])) != len(rows):
            raise ValueError("track_id (column 0) must be unique within a frame")
        return rows

    def _valid_depth(self, obs: np.ndarray) -> np.ndarray:
        """Rows whose stereo depth is within the limits (``features_max_depth`` for rows from
        :meth:`track_features`, ``max_depth`` for our own matches)."""
        d = obs[:, 0] - obs[:, 1]
        far = self.config.features_max_depth if self._mode == "features" else self.config.max_depth
        return (d >= self.rig.focal_baseline / far) & (
            d <= self.rig.focal_baseline / self.config.min_depth
        )

    def _predict(self, t: float) -> np.ndarray:
        """Constant-velocity guess of the current body pose relative to the reference."""
        assert self._ref is not None
        if self._last_pose is None or self._last_t is None:
            return np.zeros(3)
        guess = se2.compose(self._last_pose, se2.scale_motion(self._vel, t - self._last_t))
        return se2.between(self._ref.kf.pose_n, guess)

    def _fail(
        self,
        t: float,
        reason: str,
        timings: dict[str, float],
        new_ref: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
    ) -> TrackResult:
        """A frame that could not be tracked: skipped, bridged (``new_ref`` gives its stereo
        features) or, past ``bridge_s``, the end of the session."""
        if self._ref is None:
            return TrackResult(TrackStatus.LOST, t, self.session, reason=reason, timings=timings)
        self._skipped += 1
        cfg = self.config
        if self._skipped <= cfg.max_skipped:
            return TrackResult(TrackStatus.SKIPPED, t, self.session, reason=reason, timings=timings)
        assert self._last_t is not None
        gap = t - self._last_t
        bridgeable = self._tracked_since_bridge >= MIN_TRACKED_BEFORE_BRIDGE
        if gap <= cfg.bridge_s and self._vel_t is not None and bridgeable:
            if new_ref is not None:
                bridged = self._bridge(t, new_ref, timings)
                if bridged is not None:
                    return bridged
            return TrackResult(
                TrackStatus.SKIPPED, t, self.session,
                reason=f"{reason}; {gap:.2f} s since the last tracked frame, to be bridged",
                timings=timings,
            )  # fmt: skip
        n = self._skipped
        self._remember_loss()
        self.reset()
        return TrackResult(
            TrackStatus.LOST, t, self.session,
            reason=f"track lost after {n} failed frames ({gap:.2f} s): {reason}",
            timings=timings,
        )  # fmt: skip

    def _gap_prediction(
        self, kf_pose: np.ndarray, last_pose: np.ndarray, last_cov: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Constant velocity over ``dt`` s from the last tracked pose: the predicted pose in N,
        the motion from keyframe ``kf_pose`` to it and that motion's covariance."""
        cfg = self.config
        m = se2.scale_motion(self._vel, dt)
        sig = np.asarray(cfg.gap_velocity_sigma) * dt
        sig = sig + 0.5 * np.asarray(cfg.gap_accel_sigma) * dt**2
        pose = se2.compose(last_pose, m)
        cov = se2.compose_covariance(last_cov, m, np.diag(sig**2))
        return pose, se2.between(kf_pose, pose), cov

    def _bridge(
        self,
        t: float,
        new_ref: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
        timings: dict[str, float],
    ) -> TrackResult | None:
        """A keyframe at the constant-velocity prediction, tracking restarted from this frame's
        stereo features; None when the frame has too few to start from."""
        ref = self._ref
        assert ref is not None and self._last_t is not None and self._last_pose is not None
        ids, obs = new_ref(np.empty(0, np.int64), np.empty((0, 3)))
        keep = self._valid_depth(obs)
        ids, obs = ids[keep], obs[keep]
        if len(ids) < self.config.min_init_points:
            return None
        gap = t - self._last_t
        pose, delta, cov = self._gap_prediction(ref.kf.pose_n, self._last_pose, self._last_cov, gap)
        kf = Keyframe(t, pose, delta, cov, self.session, 0, self.frame_index, bridged=True)
        self._add_keyframe(kf)
        self._window.reset()
        self._window.add(len(self.keyframes) - 1, pose, ids, obs)
        self._ref = _Ref(kf, ids, obs, self.rig.triangulate(obs[:, 0], obs[:, 1], obs[:, 2]))
        self._ref.start_tracking(None, None)
        self._last_pose, self._last_t, self._last_cov = pose, t, np.zeros((3, 3))
        self._skipped = 0
        self._tracked_since_bridge = 0
        return TrackResult(
            TrackStatus.BRIDGED, t, self.session, pose.copy(), 0, 0, kf,
            reason=f"bridged a {gap:.2f} s loss by constant velocity",
            timings=timings,
        )  # fmt: skip

    def _remember_loss(self) -> None:
        ref = self._ref
        if ref is None or self._last_pose is None or self._last_t is None or self._vel_t is None:
            return
        self._lost = _LostState(
            self.session, ref.kf.t, ref.kf.pose_n.copy(), self._last_pose.copy(), self._last_t,
            self._last_cov.copy(),
        )  # fmt: skip

    def _link(self, t: float) -> SessionLink | None:
        """The link of a session starting at ``t`` to the one lost before, if recent enough."""
        lost, self._lost = self._lost, None
        if lost is None or t - lost.last_t > self.config.link_s:
            return None
        _, motion, cov = self._gap_prediction(
            lost.kf_pose, lost.last_pose, lost.last_cov, t - lost.last_t
        )
        return SessionLink(lost.session, lost.kf_t, motion, cov)

    def _init_images(self, Ln, Rn, pl, pr, t, timings) -> TrackResult:
        tic = time.perf_counter()
        pts = detect_features(
            Ln, self.config.max_features, grid=self.config.grid,
            fast_threshold=self.config.fast_threshold, method=self.config.detector,
        )  # fmt: skip
        disp, ok = match_stereo(Ln, Rn, pts, self._stereo_cfg)
        obs = np.stack([pts[ok, 0], pts[ok, 0] - disp[ok], pts[ok, 1]], axis=1).astype(float)
        ids = np.arange(self._next_id, self._next_id + len(obs), dtype=np.int64)
        self._next_id += len(obs)
        timings["features"] = time.perf_counter() - tic
        return self._init_from(ids, obs, t, pl, pr, timings)

    def _init_from(self, ids, obs, t, pl, pr, timings) -> TrackResult:
        keep = self._valid_depth(obs)
        ids, obs = ids[keep], obs[keep]
        self._last_t = t
        if len(ids) < self.config.min_init_points:
            return TrackResult(
                TrackStatus.LOST, t, self.session,
                reason=f"too few stereo features to initialise ({len(ids)} < "
                f"{self.config.min_init_points})",
                timings=timings,
            )  # fmt: skip
        link = self._link(t)
        self.session += 1
        pose = np.zeros(3)
        kf = Keyframe(
            t, pose, np.zeros(3), np.zeros((3, 3)), self.session, 0, self.frame_index, link=link
        )
        self._add_keyframe(kf)
        self._window.reset()
        self._window.add(len(self.keyframes) - 1, pose, ids, obs)
        X_c = self.rig.triangulate(obs[:, 0], obs[:, 1], obs[:, 2])
        self._ref = _Ref(kf, ids, obs, X_c)
        self._ref.start_tracking(pl, pr)
        self._last_pose = pose.copy()
        self._last_cov = np.zeros((3, 3))
        # The body-frame velocity is frame-invariant: keep a recent one (from before a lost
        # track) as the seed for the next KLT prediction; it never enters a pose estimate.
        if self._vel_t is None or t - self._vel_t > 1.0:
            self._vel = np.zeros(3)
        self._skipped = 0
        return TrackResult(
            TrackStatus.INITIALISED, t, self.session, pose.copy(), len(ids), len(ids), kf,
            timings=timings,
        )  # fmt: skip

    def _add_keyframe(self, kf: Keyframe) -> None:
        self.keyframes.append(kf)

    def _augment(self, Ln, Rn, ids, tracked) -> tuple[np.ndarray, np.ndarray]:
        """Tracked features plus new ones detected in empty cells and stereo-matched."""
        cfg = self.config
        pts = detect_features(
            Ln, cfg.max_features, existing=tracked[:, [0, 2]], grid=cfg.grid,
            fast_threshold=cfg.fast_threshold, method=cfg.detector,
        )  # fmt: skip
        disp, ok = match_stereo(Ln, Rn, pts, self._stereo_cfg)
        new = np.stack([pts[ok, 0], pts[ok, 0] - disp[ok], pts[ok, 1]], axis=1).astype(float)
        nid = np.arange(self._next_id, self._next_id + len(new), dtype=np.int64)
        self._next_id += len(new)
        return np.concatenate([ids, nid]), np.concatenate([tracked, new])

    def _step(
        self,
        ref_idx: np.ndarray,
        obs: np.ndarray,
        t: float,
        pred: np.ndarray,
        new_ref: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
        timings: dict[str, float],
    ) -> TrackResult:
        ref = self._ref
        assert ref is not None
        cfg = self.config
        tic = time.perf_counter()
        n_tracks = len(ref_idx)
        if n_tracks < cfg.min_inliers:
            return self._fail(t, f"too few tracked features ({n_tracks})", timings, new_ref)
        solve = estimate_motion_6dof if cfg.motion == "6dof" else estimate_planar_motion
        est = solve(
            self.rig,
            ref.X_c[ref_idx],
            obs,
            prior=pred,
            obs_ref=ref.obs[ref_idx],
            config=cfg.solver,
            rng=self._rng,
        )
        timings["pose"] = time.perf_counter() - tic
        if est is None or est.n_inliers < cfg.min_inliers:
            n = 0 if est is None else est.n_inliers
            return self._fail(t, f"too few inliers for a pose ({n})", timings, new_ref)
        sig = np.sqrt(np.maximum(np.diag(est.cov) * cfg.covariance_scale, 0.0))
        if (
            not np.all(np.isfinite(sig))
            or math.hypot(sig[0], sig[1]) > cfg.max_position_sigma
            or math.degrees(sig[2]) > cfg.max_heading_sigma_deg
        ):
            return self._fail(
                t,
                f"pose too uncertain (1-sigma {math.hypot(sig[0], sig[1]):.3f} m, "
                f"{math.degrees(sig[2]):.3f} deg; {est.n_inliers} inliers)",
                timings,
                new_ref,
            )
        self._last_inliers = est.inliers
        self._last_est = est
        self._tracked_since_bridge += 1
        delta = est.delta
        pose = se2.compose(ref.kf.pose_n, delta)
        prev_pose, prev_t = self._last_pose, self._last_t
        self._skipped = 0
        n_in = est.n_inliers
        need_kf = (
            n_in < max(cfg.kf_min_inliers, cfg.kf_inlier_ratio * len(ref.ids))
            or math.hypot(delta[0], delta[1]) > cfg.kf_max_translation
            or abs(delta[2]) > cfg.kf_max_rotation
        )
        kf = None
        status = TrackStatus.TRACKING
        self._last_cov = est.cov * cfg.covariance_scale
        if need_kf:
            tic = time.perf_counter()
            inl = ref_idx[est.inliers]
            ids, kobs = new_ref(ref.ids[inl], obs[est.inliers])
            timings["features"] = time.perf_counter() - tic
            cov = est.cov * cfg.covariance_scale
            kf = Keyframe(t, pose, delta, cov, self.session, n_in, self.frame_index)
            self._add_keyframe(kf)
            kf_id = len(self.keyframes) - 1
            X_c = self.rig.triangulate(kobs[:, 0], kobs[:, 1], kobs[:, 2])
            if cfg.motion == "planar":  # the window adjusts level cameras
                tic = time.perf_counter()
                pose = self._window_step(kf_id, pose, ids, kobs, X_c)
                timings["window"] = time.perf_counter() - tic
            keep = self._valid_depth(kobs) & (X_c[:, 2] > cfg.min_depth * 0.5)
            self._ref = _Ref(kf, ids[keep], kobs[keep], X_c[keep])
            self._ref.start_tracking(None, None)
            self._last_cov = np.zeros((3, 3))
            status = TrackStatus.KEYFRAME
        if prev_pose is not None and prev_t is not None and t > prev_t:
            self._vel = se2.scale_motion(se2.between(prev_pose, pose), 1.0 / (t - prev_t))
            self._vel_t = t
        self._last_pose, self._last_t = pose, t
        return TrackResult(
            status, t, self.session, pose.copy(), n_tracks, n_in, kf, timings=timings
        )

    def _window_step(
        self, kf_id: int, pose: np.ndarray, ids: np.ndarray, kobs: np.ndarray, X_c: np.ndarray
    ) -> np.ndarray:
        """Add keyframe ``kf_id`` to the sliding window, refine it (``use_window``) and put the
        window's landmarks into ``X_c`` (in place). Returns the keyframe's pose."""
        self._window.add(kf_id, pose, ids, kobs)
        if self.config.use_window:
            self._apply_refined(self._window.optimise())
            pose = self.keyframes[kf_id].pose_n.copy()
        T_cn = np.linalg.inv(self.rig.camera_pose_in_n(pose))
        lm = self._window.landmarks
        for j, i in enumerate(ids):
            xn = lm.get(int(i))
            if xn is not None:
                X_c[j] = T_cn[:3, :3] @ xn + T_cn[:3, 3]
        return pose

    def _apply_refined(self, refined: dict[int, np.ndarray]) -> None:
        for kf_id in sorted(refined):
            kf = self.keyframes[kf_id]
            kf.pose_n = np.asarray(refined[kf_id], float).copy()
            if kf_id > 0 and self.keyframes[kf_id - 1].session == kf.session and kf.n_tracks:
                kf.relative = se2.between(self.keyframes[kf_id - 1].pose_n, kf.pose_n)
