"""Range from a planar pose to a station at known coordinates (Eq. 17, first term)."""

from __future__ import annotations

from collections.abc import Sequence
from math import cos, hypot, sin
from typing import Any

import gtsam
import numpy as np

from singlelink.factors._checks import (
    distinct_keys,
    finite_range,
    finite_xy,
    noise_of_dim,
    picklable_noise,
)

# Below this distance (metres) the direction to the station is undefined; the Jacobian then uses
# the body x axis, which keeps error and Jacobian finite (a station at the pose).
_DEGENERATE_RANGE = 1e-9


class SingleRangeFactor(gtsam.CustomFactor):
    """Range ``(1 + k) ||t + R(phi) a - s|| + b`` from a ``Pose2`` to a station at known position.

    Args:
        pose_key: key of the vehicle's ``gtsam.Pose2`` (x, y in metres, phi in radians).
        station_xy: the station's position ``s``, metres, in the frame the pose is expressed in
            (W for the global fusion of Eq. 17, N when used in the navigation frame).
        measured_range: the measured range ``rho``, metres; NaN, infinite or negative raises
            ``ValueError``.
        noise_model: any 1-D GTSAM noise model, robust ones included (metres).
        bias_key: optional key of a 1-vector ``b`` (metres), an additive range bias.
        antenna_offset: the radio antenna's lever arm ``a`` in the body frame, metres.
        scale_key: optional key of a 1-vector ``k`` (dimensionless), a range scale error: radios
            whose clock or propagation constant is off measure ``(1 + k)`` times the distance
            (the Plaza radios read about 6.9 % long, see ``bench/results/plaza.md``).

    The error is ``h(x) - rho`` as in GTSAM's ``RangeFactor2D``, with analytic Jacobians with
    respect to the pose's tangent space (right perturbation, ``Pose2.retract``), the bias and the
    scale. Keys are ``[pose, bias?, scale?]`` in that order.
    """

    def __init__(
        self,
        pose_key: int,
        station_xy: Sequence[float],
        measured_range: float,
        noise_model: gtsam.noiseModel.Base,
        bias_key: int | None = None,
        antenna_offset: Sequence[float] = (0.0, 0.0),
        scale_key: int | None = None,
    ) -> None:
        rho = finite_range(measured_range)
        sx, sy = finite_xy(station_xy, "station_xy")
        ax, ay = finite_xy(antenna_offset, "antenna_offset")
        noise_of_dim(noise_model, 1, "SingleRangeFactor")
        keys = [k for k in (pose_key, bias_key, scale_key) if k is not None]
        distinct_keys(keys, "SingleRangeFactor")
        error = _range_error(pose_key, bias_key, scale_key, sx, sy, ax, ay, rho)
        super().__init__(noise_model, keys, error)
        self.measured = rho
        self.noise = noise_model  # read by factors.vectorized (the C++ side has no getter cost)
        self.station_xy = np.array([sx, sy])
        self.antenna_offset = np.array([ax, ay])
        self.pose_key = pose_key
        self.bias_key = bias_key
        self.scale_key = scale_key
        self._args = (pose_key, (sx, sy), rho, noise_model, bias_key, (ax, ay), scale_key)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        """Pickle by the constructor's arguments (GTSAM cannot serialise a ``CustomFactor``)."""
        picklable_noise(self._args[3], type(self).__name__)
        return (type(self), self._args)


def _range_error(
    pose_key: int,
    bias_key: int | None,
    scale_key: int | None,
    sx: float,
    sy: float,
    ax: float,
    ay: float,
    rho: float,
):
    """Build the error callback; a closure over floats keeps the per-call cost to a few µs."""

    def error(_: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        pose = values.atPose2(pose_key)
        c, s = cos(th := pose.theta()), sin(th)
        # antenna in the pose's frame: p = t + R a
        rax, ray = c * ax - s * ay, s * ax + c * ay
        dx, dy = pose.x() + rax - sx, pose.y() + ray - sy
        r = hypot(dx, dy)
        gain = 1.0 if scale_key is None else 1.0 + float(values.atVector(scale_key)[0])
        e = gain * r - rho
        if bias_key is not None:
            e += float(values.atVector(bias_key)[0])
        if H is not None:
            if r > _DEGENERATE_RANGE:
                ux, uy = gain * dx / r, gain * dy / r
            else:
                ux, uy = gain * c, gain * s
            # d r / d(local xy) = u^T R ; d r / d phi = u^T R [-ay, ax] = u . (-ray, rax)
            H[0] = np.array([[ux * c + uy * s, -ux * s + uy * c, -ux * ray + uy * rax]])
            if bias_key is not None:
                H[1] = np.ones((1, 1))
            if scale_key is not None:
                H[-1] = np.array([[r]])
        return np.array([e])

    return error
