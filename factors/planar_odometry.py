"""VO relative planar motion between two keyframes (Eq. 17, second term, in SE(2))."""

from __future__ import annotations

from math import cos, isfinite, sin, tan
from typing import Any

import gtsam
import numpy as np

from singlelink.factors._checks import distinct_keys, noise_of_dim, picklable_noise
from singlelink.factors.se2 import wrap_angle

_SMALL_ANGLE = 1e-4


class PlanarOdometryFactor(gtsam.CustomFactor):
    """Relative motion ``x_i^-1 x_j`` of two ``Pose2`` keyframes measured by VO.

    Args:
        key_i, key_j: keys of the two ``gtsam.Pose2`` keyframes (any one frame, N or W: the
            body-frame relative motion ``x_i^-1 x_j`` is the same in both).
        measured_pose2: the measured motion of keyframe j in the body frame of keyframe i
            (metres, radians); non-finite values raise ``ValueError``.
        noise_model: any 3-D GTSAM noise model on the (x, y, phi) tangent; see
            :func:`factors.vo_noise` for the paper's distance-proportional VO noise.

    The error is ``Logmap(measured^-1 x_i^-1 x_j)``, the same as GTSAM's ``BetweenFactorPose2``,
    so the heading residual wraps to (-pi, pi]. Jacobians are analytic.
    """

    def __init__(
        self,
        key_i: int,
        key_j: int,
        measured_pose2: gtsam.Pose2,
        noise_model: gtsam.noiseModel.Base,
    ) -> None:
        if not isinstance(measured_pose2, gtsam.Pose2):
            raise ValueError(f"measured_pose2 must be a gtsam.Pose2, got {measured_pose2!r}")
        mx, my, mt = measured_pose2.x(), measured_pose2.y(), measured_pose2.theta()
        if not (isfinite(mx) and isfinite(my) and isfinite(mt)):
            raise ValueError(f"measured_pose2 must be finite, got ({mx}, {my}, {mt})")
        noise_of_dim(noise_model, 3, "PlanarOdometryFactor")
        distinct_keys([key_i, key_j], "PlanarOdometryFactor")
        super().__init__(noise_model, [key_i, key_j], _odometry_error(key_i, key_j, mx, my, mt))
        self.measured = gtsam.Pose2(mx, my, mt)
        self.measured_xyt = (mx, my, mt)
        self.noise = noise_model  # read by factors.vectorized
        self.key_i = key_i
        self.key_j = key_j
        self._args = (key_i, key_j, self.measured, noise_model)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        """Pickle by the constructor's arguments (GTSAM cannot serialise a ``CustomFactor``)."""
        picklable_noise(self._args[3], type(self).__name__)
        return (type(self), self._args)


def _odometry_error(key_i: int, key_j: int, mx: float, my: float, mt: float):
    """Build the error callback; the SE(2) algebra is written out to avoid binding calls."""
    cm, sm = cos(mt), sin(mt)

    def error(_: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        pi_, pj = values.atPose2(key_i), values.atPose2(key_j)
        ti = pi_.theta()
        ci, si = cos(ti), sin(ti)
        dx, dy = pj.x() - pi_.x(), pj.y() - pi_.y()
        # hx = x_i^-1 x_j
        hx, hy, ht = ci * dx + si * dy, -si * dx + ci * dy, pj.theta() - ti
        # E = measured^-1 hx
        ex, ey = hx - mx, hy - my
        tx, ty = cm * ex + sm * ey, -sm * ex + cm * ey
        th = wrap_angle(ht - mt)
        # Log(E) = (V^-1(th) t, th) with V^-1 = alpha I - (th/2) S, alpha = (th/2) cot(th/2)
        half = 0.5 * th
        if abs(th) < _SMALL_ANGLE:
            alpha = 1.0 - th * th / 12.0
            dalpha = -th / 6.0
        else:
            t2 = tan(half)
            alpha = half / t2
            dalpha = 0.5 / t2 - 0.5 * half / (sin(half) ** 2)
        rho_x, rho_y = alpha * tx + half * ty, alpha * ty - half * tx
        if H is not None:
            ce, se = cos(th), sin(th)
            # M = d Log(E Exp(d)) / d d at d = 0, rows (m0, m1, m2); the last row is (0, 0, 1)
            a0, a1 = alpha * ce + half * se, -alpha * se + half * ce
            a2 = dalpha * tx + 0.5 * ty
            b0, b1 = -half * ce + alpha * se, half * se + alpha * ce
            b2 = dalpha * ty - 0.5 * tx
            # H_i = -M Ad(hx^-1); Ad(hx^-1) = [[ch, sh, iy], [-sh, ch, -ix], [0, 0, 1]] with
            # (ix, iy) the translation of hx^-1
            ch, sh = cos(ht), sin(ht)
            ix, iy = -(ch * hx + sh * hy), sh * hx - ch * hy
            H[0] = np.array(
                [
                    [sh * a1 - ch * a0, -sh * a0 - ch * a1, a1 * ix - a0 * iy - a2],
                    [sh * b1 - ch * b0, -sh * b0 - ch * b1, b1 * ix - b0 * iy - b2],
                    [0.0, 0.0, -1.0],
                ]
            )
            H[1] = np.array([[a0, a1, a2], [b0, b1, b2], [0.0, 0.0, 1.0]])
        return np.array([rho_x, rho_y, th])

    return error
