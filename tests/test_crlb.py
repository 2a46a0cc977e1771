"""The joint Cramér-Rao bound is sparse: exact against the dense inverse, and O(K) in memory."""

from __future__ import annotations

import numpy as np

from singlelink.factors import se2
from singlelink.factors import simulation as sim
from singlelink.factors.crlb import anchor_crlb, joint_information, marginal_covariance


def _window(k: int) -> tuple[np.ndarray, np.ndarray]:
    truth = sim.trajectory("arc", length_m=float(k - 1), radius_m=60.0)
    return truth, sim.vo_sigmas_array(se2.relative_motions(truth))


def test_sparse_bound_equals_dense_inverse() -> None:
    poses, sig = _window(60)
    station = np.array([20.0, -20.0])
    info = joint_information(poses, np.arange(len(poses)), station, 1.0, sig, bias=True)
    dense = np.linalg.inv(info.toarray())[:3, :3]
    np.testing.assert_allclose(marginal_covariance(info, 3), dense, rtol=1e-9, atol=1e-15)


def test_long_contact_window_is_cheap() -> None:
    """Thousands of poses in one window (as on the Plaza data): a dense Jacobian would need
    ~1 GB here."""
    poses, sig = _window(4000)
    bound = anchor_crlb(poses, np.array([30.0, 40.0]), 1.0, odometry_cov=sig)
    assert bound.shape == (2, 2) and np.all(np.isfinite(bound))
    assert np.all(np.linalg.eigvalsh(bound) > 0.0)
