"""The one place the service calls the stereo front end (``frontend_vo``): stored frames in,
keyframes ``(t, x, y, phi, motion covariance)`` in the session's N frame out.

Frames are tracked in time order. Only the front end's first VO session is used: when the
track is lost the front end starts a new navigation frame, which is a new service session;
later keyframes are counted in ``lost_keyframes`` and not used (the client should start a new
session). Keyframe poses are taken when the keyframe is made (later window refinements of
earlier keyframes are not fed back).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from typing import Any

import cv2
import numpy as np

from frontend_vo import StereoRig, StereoVO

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
        out = []
        for kf in self.vo.keyframes[self.emitted :]:
            if kf.session != 0:
                self.lost_keyframes += 1
                continue
            first = kf.is_session_start
            cov = None if first else np.asarray(kf.relative_cov, dtype=float).tolist()
            x, y, phi = (float(v) for v in kf.pose_n)
            out.append((float(kf.t), x, y, phi, cov))
        self.emitted = len(self.vo.keyframes)
        return out
