"""Analytic Jacobians of the three factors equal central differences, whitened by any noise model.

Each configuration builds the factor under test and a reference ``CustomFactor`` with the same
error differentiated numerically through ``Pose2.retract``; both are linearised under Gaussian,
Huber and Cauchy noise models and their whitened systems (A, b) must agree.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from singlelink.factors import PlanarOdometryFactor, PolarAnchorFactor, SingleRangeFactor
from tests.factor_helpers import noise_models, numeric_factor, random_pose

N_CONFIGS = 120
MODELS = ["gaussian", "huber", "cauchy"]
P, Q, C, A, B, S = 1, 2, 3, 10, 20, 30  # keys: pose, pose, centre pose, anchor, bias, scale


def _assert_same_linearization(ours: gtsam.NonlinearFactor, ref, values: gtsam.Values) -> None:
    A_ours, b_ours = ours.linearize(values).jacobian()
    A_ref, b_ref = ref.linearize(values).jacobian()
    np.testing.assert_allclose(b_ours, b_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(A_ours, A_ref, rtol=1e-5, atol=2e-5)


def _range_configs(rng: np.random.Generator):
    """Poses and stations; every 4th near-zero range, every 5th heading near +-pi."""
    for i in range(N_CONFIGS):
        pose = random_pose(rng)
        if i % 5 == 0:
            pose = gtsam.Pose2(pose.x(), pose.y(), np.pi - 1e-7 * rng.uniform(0, 1))
        if i % 4 == 0:
            direction = rng.normal(size=2)
            station = pose.translation() + 1e-3 * direction / np.linalg.norm(direction)
        else:
            station = rng.uniform(-30, 30, 2)
        yield i, pose, station


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("with_bias", [False, True])
@pytest.mark.parametrize("with_scale", [False, True])
def test_single_range_jacobians(model: str, with_bias: bool, with_scale: bool) -> None:
    rng = np.random.default_rng(1)
    for i, pose, station in _range_configs(rng):
        offset = (0.0, 0.0) if i % 2 else tuple(rng.uniform(-1, 1, 2))
        measured = abs(rng.normal(5.0, 3.0))
        noise = noise_models(1, 0.3)[model]
        values = gtsam.Values()
        values.insert(P, pose)
        keys = [P]
        if with_bias:
            values.insert(B, np.array([rng.normal(0, 2)]))
            keys.append(B)
        if with_scale:
            values.insert(S, np.array([rng.normal(0, 0.1)]))
            keys.append(S)
        ours = SingleRangeFactor(
            P,
            station,
            measured,
            noise,
            bias_key=B if with_bias else None,
            antenna_offset=offset,
            scale_key=S if with_scale else None,
        )

        def error(v: gtsam.Values, station=station, offset=offset, measured=measured):
            p = v.atPose2(P)
            antenna = p.transformFrom(np.asarray(offset, float))
            b = v.atVector(B)[0] if with_bias else 0.0
            k = v.atVector(S)[0] if with_scale else 0.0
            return np.array([(1.0 + k) * np.linalg.norm(antenna - station) + b - measured])

        _assert_same_linearization(ours, numeric_factor(noise, keys, error), values)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("centre", ["origin", "pose"])
@pytest.mark.parametrize("with_bias", [False, True])
def test_polar_anchor_jacobians(model: str, centre: str, with_bias: bool) -> None:
    rng = np.random.default_rng(2)
    for i, pose, station in _range_configs(rng):
        center = random_pose(rng, 5.0) if centre == "pose" else gtsam.Pose2()
        rel = station - center.translation()
        r, phi = np.linalg.norm(rel), np.arctan2(rel[1], rel[0])
        if i % 7 == 0:
            phi = np.pi - 1e-7  # bearing near the seam
        if i % 11 == 0:
            r = -r  # a negative radius is a legal point of the Point2 chart
        zeta = np.array([r, phi])
        measured = abs(rng.normal(5.0, 3.0))
        noise = noise_models(1, 0.5)[model]
        values = gtsam.Values()
        values.insert(A, zeta)
        values.insert(P, pose)
        keys = [A, P]
        if centre == "pose":
            values.insert(C, center)
            keys.append(C)
        if with_bias:
            values.insert(B, np.array([rng.normal(0, 2)]))
            keys.append(B)
        ours = PolarAnchorFactor(
            A,
            P,
            measured,
            noise,
            center_key=C if centre == "pose" else None,
            bias_key=B if with_bias else None,
        )

        def error(v: gtsam.Values, measured=measured):
            rr, ph = v.atVector(A)
            c = v.atPose2(C).translation() if centre == "pose" else np.zeros(2)
            s = c + rr * np.array([np.cos(ph), np.sin(ph)])
            b = v.atVector(B)[0] if with_bias else 0.0
            return np.array([np.linalg.norm(s - v.atPose2(P).translation()) + b - measured])

        _assert_same_linearization(ours, numeric_factor(noise, keys, error, step=1e-8), values)


@pytest.mark.parametrize("model", MODELS)
def test_planar_odometry_jacobians(model: str) -> None:
    rng = np.random.default_rng(3)
    for i in range(N_CONFIGS):
        xi, xj = random_pose(rng), random_pose(rng)
        if i % 3 == 0:  # headings either side of the +-pi seam: the relative angle wraps
            xi = gtsam.Pose2(xi.x(), xi.y(), np.pi - 1e-7)
            xj = gtsam.Pose2(xj.x(), xj.y(), -np.pi + 2e-7)
            m = xi.between(xj).compose(gtsam.Pose2(0.1, -0.2, 0.3 * rng.normal()))
        elif i % 3 == 1:  # near-zero residual (the small-angle branch)
            m = xi.between(xj).compose(gtsam.Pose2(0.01, 0.02, 1e-6))
        else:
            m = random_pose(rng)
        noise = noise_models(3, 0.2)[model]
        values = gtsam.Values()
        values.insert(P, xi)
        values.insert(Q, xj)
        ours = PlanarOdometryFactor(P, Q, m, noise)

        def error(v: gtsam.Values, m=m):
            return m.localCoordinates(v.atPose2(P).between(v.atPose2(Q)))

        _assert_same_linearization(ours, numeric_factor(noise, [P, Q], error, (2,)), values)


def test_odometry_matches_between_factor_everywhere() -> None:
    """Error and Jacobians equal GTSAM's BetweenFactorPose2 (whose small-angle Jacobian is a
    first-order approximation, hence the tolerance)."""
    rng = np.random.default_rng(4)
    noise = gtsam.noiseModel.Diagonal.Sigmas([0.1, 0.2, 0.05])
    for _ in range(200):
        xi, xj, m = random_pose(rng), random_pose(rng), random_pose(rng)
        values = gtsam.Values()
        values.insert(P, xi)
        values.insert(Q, xj)
        ours = PlanarOdometryFactor(P, Q, m, noise)
        ref = gtsam.BetweenFactorPose2(P, Q, m, noise)
        assert ours.error(values) == pytest.approx(ref.error(values), rel=1e-12)
        _assert_same_linearization(ours, ref, values)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("with_bias", [False, True])
def test_range_matches_native_range_factor(model: str, with_bias: bool) -> None:
    """:func:`factors.fusion.native_range_factor` (GTSAM's C++ range factor with a lever arm
    and a double bias, on a station variable) has our range factor's error and pose and bias
    Jacobians, under every noise model (ranges away from the degenerate zero range)."""
    from singlelink.factors.fusion import native_range_factor

    rng = np.random.default_rng(5)
    for i, pose, station in _range_configs(rng):
        if i % 4 == 0:
            continue  # a range of 1 mm: the two factors' degenerate directions differ
        noise = noise_models(1, 0.3)[model]
        offset = rng.uniform(-1.0, 1.0, 2)
        rho = float(np.hypot(*(station - pose.translation()))) + rng.normal(0, 0.5)
        ours = SingleRangeFactor(
            P, tuple(station), rho, noise, bias_key=B if with_bias else None, antenna_offset=offset
        )
        native = native_range_factor(P, A, rho, noise, B if with_bias else None, offset)
        v_ours, v_native = gtsam.Values(), gtsam.Values()
        for v in (v_ours, v_native):
            v.insert(P, pose)
        v_native.insert(A, np.asarray(station, dtype=float))
        if with_bias:
            v_ours.insert(B, np.array([0.7]))
            v_native.insert(B, 0.7)
        assert native.error(v_native) == pytest.approx(ours.error(v_ours), rel=1e-9, abs=1e-12)
        a_ours, b_ours = ours.linearize(v_ours).jacobian()
        a_native, b_native = native.linearize(v_native).jacobian()
        np.testing.assert_allclose(b_native, b_ours, rtol=1e-9, atol=1e-12)
        keep = [0, 1, 2] + ([5] if with_bias else [])  # pose, then (station x, y), bias
        np.testing.assert_allclose(a_native[:, keep], a_ours, rtol=1e-9, atol=1e-12)


def test_station_at_the_pose_is_finite() -> None:
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.1)
    values = gtsam.Values()
    values.insert(P, gtsam.Pose2(3.0, 4.0, 0.7))
    values.insert(A, np.array([5.0, np.arctan2(4.0, 3.0)]))  # the station is at the pose
    for factor in (
        SingleRangeFactor(P, (3.0, 4.0), 2.0, noise),
        PolarAnchorFactor(A, P, 2.0, noise),
    ):
        A_, b = factor.linearize(values).jacobian()
        assert np.all(np.isfinite(A_)) and np.all(np.isfinite(b))
        assert factor.error(values) == pytest.approx(0.5 * (2.0 / 0.1) ** 2)


def test_polar_centre_at_the_pose_itself() -> None:
    """The first range of a contact is taken at the polar centre: the range is |r|."""
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
    values = gtsam.Values()
    values.insert(P, gtsam.Pose2(3.0, 4.0, 0.7))
    values.insert(A, np.array([7.0, 1.0]))
    f = PolarAnchorFactor(A, P, 5.0, noise, center_key=P)
    assert f.keys() == [A, P]
    assert f.unwhitenedError(values)[0] == pytest.approx(2.0)
    A_, _ = f.linearize(values).jacobian()
    np.testing.assert_allclose(A_, [[1.0, 0.0, 0.0, 0.0, 0.0]])
    values.insert(B, np.array([0.5]))
    f = PolarAnchorFactor(A, P, 5.0, noise, center_key=P, bias_key=B)
    assert f.keys() == [A, P, B]
    assert f.unwhitenedError(values)[0] == pytest.approx(2.5)
    A_, _ = f.linearize(values).jacobian()
    np.testing.assert_allclose(A_, [[1.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
