"""Frame alignment (Eq. 14–16): exactness, invariance, ambiguity."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from singlelink.factors.alignment import FrameTransform, align_frames, rotation, wrap_angle

ANCHORS_N = {"A": (12.0, 5.0), "B": (20.0, 38.0), "C": (-7.0, 14.0)}


def _world(theta: float, t: np.ndarray, anchors: dict) -> dict:
    return {k: rotation(theta) @ np.asarray(v) + t for k, v in anchors.items()}


@settings(max_examples=40, deadline=None)
@given(
    theta=st.floats(-np.pi, np.pi),
    tx=st.floats(-1e4, 1e4),
    ty=st.floats(-1e4, 1e4),
    n=st.sampled_from([2, 3]),
)
def test_exact_on_noise_free_anchors(theta: float, tx: float, ty: float, n: int) -> None:
    anchors = dict(list(ANCHORS_N.items())[:n])
    t = np.array([tx, ty])
    result = align_frames(anchors, _world(theta, t, anchors))
    assert result.status == "resolved"
    assert result.transform is not None
    assert abs(float(wrap_angle(result.transform.theta - theta))) < 1e-9
    np.testing.assert_allclose(result.transform.translation, t, atol=1e-7)
    assert result.dof == 2 * n - 3


def test_invariance_rotating_and_shifting_the_world() -> None:
    rng = np.random.default_rng(3)
    anchors = {k: np.asarray(v) + rng.normal(0, 0.2, 2) for k, v in ANCHORS_N.items()}
    covs = {k: np.diag(rng.uniform(0.01, 0.2, 2)) for k in anchors}
    stations = _world(0.7, np.array([30.0, -40.0]), ANCHORS_N)
    base = align_frames(anchors, stations, covs)
    alpha, shift = -2.1, np.array([500.0, 120.0])
    moved = {k: rotation(alpha) @ v + shift for k, v in stations.items()}
    other = align_frames(anchors, moved, covs)
    assert base.transform is not None and other.transform is not None
    assert abs(float(wrap_angle(other.transform.theta - base.transform.theta - alpha))) < 1e-9
    np.testing.assert_allclose(
        other.transform.translation, rotation(alpha) @ base.transform.translation + shift, atol=1e-7
    )
    # the answer (world positions) moves with the world; its covariance rotates with it
    p = np.array([[3.0, 4.0, 0.2]])
    np.testing.assert_allclose(
        other.transform.apply_points(p[:, :2])[0],
        rotation(alpha) @ base.transform.apply_points(p[:, :2])[0] + shift,
        atol=1e-7,
    )
    assert other.chi2 == pytest.approx(base.chi2, rel=1e-6)


def test_one_station_is_ambiguous_with_circle() -> None:
    result = align_frames({"A": (3.0, 4.0)}, {"A": (100.0, 50.0), "B": (0.0, 0.0)})
    assert result.status == "ambiguous"
    assert result.transform is None
    assert result.ambiguity is not None and result.ambiguity.station_id == "A"
    radii = result.ambiguity.radii(np.array([[0.0, 0.0], [3.0, 0.0]]))
    np.testing.assert_allclose(radii, [5.0, 4.0])


def test_no_station_is_no_fix_and_unknown_stations_are_ignored() -> None:
    assert align_frames({}, {"A": (0.0, 0.0)}).status == "no_fix"
    assert align_frames({"X": (1.0, 1.0)}, {"A": (0.0, 0.0)}).status == "no_fix"


def test_coincident_anchors_are_not_a_rotation() -> None:
    result = align_frames(
        {"A": (1.0, 1.0), "B": (1.0, 1.01)},
        {"A": (0.0, 0.0), "B": (0.0, 0.01)},
        {"A": np.eye(2) * 0.25, "B": np.eye(2) * 0.25},
    )
    assert result.status == "ambiguous"
    assert "not observable" in result.message


def test_bad_input_names_the_station() -> None:
    with pytest.raises(ValueError, match="'B'"):
        align_frames({"A": (0.0, 0.0), "B": (np.nan, 0.0)}, {"A": (0, 0), "B": (1, 1)})
    with pytest.raises(ValueError, match="positive definite"):
        align_frames({"A": (0.0, 0.0)}, {"A": (0, 0)}, {"A": -np.eye(2)})


def test_pose_transform_round_trip_and_heading() -> None:
    tf = FrameTransform(1.0, np.array([5.0, -3.0]), np.diag([0.01, 0.01, 1e-4]))
    poses = np.array([[0.0, 0.0, 0.0], [10.0, 2.0, 3.0]])
    world = tf.apply_poses(poses)
    np.testing.assert_allclose(world[0], [5.0, -3.0, 1.0])
    np.testing.assert_allclose(tf.inverse_poses(world), wrap_angle_poses(poses), atol=1e-12)
    covs = tf.pose_covariances(poses)
    # a rotation uncertainty grows with the distance from N's origin
    assert covs[1, 0, 0] + covs[1, 1, 1] > covs[0, 0, 0] + covs[0, 1, 1]


def wrap_angle_poses(p: np.ndarray) -> np.ndarray:
    out = p.copy()
    out[:, 2] = wrap_angle(out[:, 2])
    return out
