"""Range from a planar pose to a station held in polar form (Eq. 8, 12)."""

from __future__ import annotations

from math import cos, hypot, sin
from typing import Any

import gtsam
import numpy as np

from singlelink.factors._checks import distinct_keys, finite_range, noise_of_dim, picklable_noise

_DEGENERATE_RANGE = 1e-9


class PolarAnchorFactor(gtsam.CustomFactor):
    """Range from a ``Pose2`` to a station ``x_b = c + r [cos varphi, sin varphi]`` (Eq. 12).

    Args:
        anchor_key: key of a ``gtsam.Point2`` used as the 2-vector ``zeta = (r, varphi)``:
            ``r`` in metres, ``varphi`` in radians measured in N (not in the centre's body frame).
        pose_key: key of the vehicle's ``gtsam.Pose2`` in N.
        measured_range: the measured range, metres; NaN, infinite or negative raises ``ValueError``.
        noise_model: any 1-D GTSAM noise model, robust ones included (metres).
        center_key: key of the ``Pose2`` whose position ``c`` is the polar centre (the pose at first
            contact, the paper's ``beta_[1]``); ``None`` puts the centre at the origin of N.
            ``center_key == pose_key`` is allowed: the range is then ``|r|``.
        bias_key: optional key of a 1-vector ``b`` (metres), an additive range bias, as in
            :class:`factors.SingleRangeFactor`.

    Keys are ordered ``[anchor, pose, centre?, bias?]``. With the poses held fixed, a set of these
    factors is the anchor problem of Eq. 8. The error is ``h + b - rho``; Jacobians are analytic:
    ``zeta`` is a vector space (``Point2``), the poses are perturbed on the right
    (``Pose2.retract``).
    """

    def __init__(
        self,
        anchor_key: int,
        pose_key: int,
        measured_range: float,
        noise_model: gtsam.noiseModel.Base,
        center_key: int | None = None,
        bias_key: int | None = None,
    ) -> None:
        rho = finite_range(measured_range)
        noise_of_dim(noise_model, 1, "PolarAnchorFactor")
        keys = [anchor_key, pose_key]
        if center_key is not None and center_key != pose_key:
            keys.append(center_key)
        if bias_key is not None:
            keys.append(bias_key)
        distinct_keys(keys, "PolarAnchorFactor")
        super().__init__(
            noise_model, keys, _polar_error(anchor_key, pose_key, center_key, bias_key, rho)
        )
        self.measured = rho
        self.anchor_key = anchor_key
        self.pose_key = pose_key
        self.center_key = center_key
        self.bias_key = bias_key
        self._args = (anchor_key, pose_key, rho, noise_model, center_key, bias_key)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        """Pickle by the constructor's arguments (GTSAM cannot serialise a ``CustomFactor``)."""
        picklable_noise(self._args[3], type(self).__name__)
        return (type(self), self._args)


def _polar_error(
    anchor_key: int, pose_key: int, center_key: int | None, bias_key: int | None, rho: float
):
    """Build the error callback for one range."""
    at_pose = center_key == pose_key
    has_center = center_key is not None and not at_pose
    ckey = center_key if has_center and center_key is not None else pose_key
    bias_slot = 3 if has_center else 2

    def error(_: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        r, phi = values.atPoint2(anchor_key)
        b = 0.0 if bias_key is None else float(values.atVector(bias_key)[0])
        if bias_key is not None and H is not None:
            H[bias_slot] = np.ones((1, 1))
        if at_pose:
            # the centre moves with the pose: the station is r away whatever the pose
            if H is not None:
                H[0] = np.array([[1.0 if r >= 0.0 else -1.0, 0.0]])
                H[1] = np.zeros((1, 3))
            return np.array([abs(r) + b - rho])
        cp, sp = cos(phi), sin(phi)
        pose = values.atPose2(pose_key)
        if has_center:
            center = values.atPose2(ckey)
            cx, cy = center.x(), center.y()
        else:
            cx = cy = 0.0
        dx, dy = cx + r * cp - pose.x(), cy + r * sp - pose.y()
        d = hypot(dx, dy)
        if H is not None:
            if d > _DEGENERATE_RANGE:
                ux, uy = dx / d, dy / d
            else:
                ux, uy = cp, sp
            H[0] = np.array([[ux * cp + uy * sp, r * (-ux * sp + uy * cp)]])
            c, s = cos(th := pose.theta()), sin(th)
            H[1] = np.array([[-(ux * c + uy * s), -(-ux * s + uy * c), 0.0]])
            if has_center:
                c, s = cos(th := center.theta()), sin(th)
                H[2] = np.array([[ux * c + uy * s, -ux * s + uy * c, 0.0]])
        return np.array([d + b - rho])

    return error
