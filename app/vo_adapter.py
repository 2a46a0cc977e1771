"""The one place the service calls the stereo front end (``frontend_vo``): stored frames in,
keyframes ``(t, x, y, phi, motion covariance)`` in the session's N frame out.

Frames are tracked in time order. The service session's navigation frame N is the front end's
first VO session. A short loss is bridged by the front end itself (the session goes on, the
keyframe after the gap has the constant-velocity motion and its inflated covariance). After a
longer loss the front end starts a new VO session; when its first keyframe carries a
:class:`frontend_vo.SessionLink` (a loss up to ``VOConfig.link_s``), the new session's
keyframes are put into N through the link's predicted motion, whose covariance enters the
fusion as that keyframe's motion covariance, so the fusion goes on in one N and its ranges pull
the trajectory after the gap into place. Keyframes of a session without a link (to N) are
counted in ``lost_keyframes`` and not used (the client should start a new session). Keyframe
poses are taken when the keyframe is made (later window refinements of earlier keyframes are
not fed back).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from typing import Any

import cv2
import numpy as np

from singlelink.factors import se2
from singlelink.frontend_vo import Keyframe, StereoRig, StereoVO

FrameRow = tuple[float, str, str | None, bytes | None, bytes | None]  # t, kind, features, L, R


def make_rig(rig: Mapping[str, Any]) -> StereoRig:
    """A :class:`frontend_vo.StereoRig` from the session's rig (pixels, metres, radians)."""
    height = rig.get("camera_height")
    return StereoRig(
        width=int(rig["width"]),
        height=int(rig["height"]),
        fx=float(rig["fx"]),
        fy=float(rig["fy"]),
        cx=float(rig["cx"]),
        cy=float(rig["cy"]),
        baseline=float(rig["baseline"]),
        mount_xyz=(0.0, 0.0, float(height)) if height is not None else (0.0, 0.0, 1.65),
        pitch=float(rig.get("pitch") or 0.0),
    )


def decode_image(data: bytes) -> np.ndarray | None:
    """8-bit grey image from PNG/JPEG bytes, or None when it does not decode."""
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
    return image if image is not None and image.size else None


class VoStream:
    """A session's front end: feed frames in time order, collect new keyframes."""

    def __init__(self, rig: Mapping[str, Any]) -> None:
        self.vo = StereoVO(make_rig(rig))
        self.last_t = -np.inf
        self.emitted = 0
        self.lost_keyframes = 0
        self.rejected_frames = 0
        self.bridged = 0  # short losses the front end bridged
        self.linked = 0  # VO sessions put into N through a SessionLink
        self._origin: dict[int, np.ndarray] = {0: np.zeros(3)}  # VO session -> its origin in N
        self._last_kf: dict[int, np.ndarray] = {}  # VO session -> its last keyframe's pose in N

    def feed(self, frames: Iterable[FrameRow]) -> list[tuple[float, float, float, float, Any]]:
        """Track ``frames`` (sorted by time, all newer than the last fed) and return the new
        keyframes of the first VO session as ``(t, x, y, phi, covariance 3x3 | None)``."""
        for t, kind, features_json, left, right in frames:
            self.last_t = t
            try:
                if kind == "features":
                    rows = np.asarray(json.loads(features_json or "[]"), dtype=float)
                    self.vo.track_features(rows.reshape(-1, 4), t)
                else:
                    a = decode_image(left or b"")
                    b = decode_image(right or b"")
                    if a is None or b is None:
                        raise ValueError("undecodable image")
                    self.vo.track(a, b, t)
            except ValueError:  # malformed frame: the front end keeps its state
                self.rejected_frames += 1
        out = [row for kf in self.vo.keyframes[self.emitted :] if (row := self._in_n(kf))]
        self.emitted = len(self.vo.keyframes)
        return out

    def _in_n(self, kf: Keyframe) -> tuple[float, float, float, float, Any] | None:
        """The keyframe as a row in N (pose, covariance of the motion into it), or None when
        its VO session has no link to N."""
        cov: Any = None if kf.is_session_start else np.asarray(kf.relative_cov, float).tolist()
        link = kf.link
        if kf.session not in self._origin and link is not None and kf.is_session_start:
            before = self._last_kf.get(link.from_session)
            if before is not None:
                self._origin[kf.session] = se2.compose(before, link.motion)
                cov = np.asarray(link.covariance, float).tolist()
                self.linked += 1
        origin = self._origin.get(kf.session)
        if origin is None:
            self.lost_keyframes += 1
            return None
        self.bridged += kf.bridged
        pose = se2.compose(origin, kf.pose_n)
        self._last_kf[kf.session] = pose
        return (float(kf.t), float(pose[0]), float(pose[1]), float(pose[2]), cov)
