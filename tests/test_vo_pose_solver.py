"""Planar pose solver (Eq. 5) and the planar bundle adjustment."""

import numpy as np
import pytest

from singlelink.factors.robust import Kernel
from singlelink.frontend_vo import (
    estimate_planar_motion,
    kitti_like_rig,
    planar_bundle_adjust,
    wvga_rig,
)
from singlelink.frontend_vo.pose_solver import project_planar

RIG = kitti_like_rig()


def _scene(rng, n=200):
    return np.stack(
        [rng.uniform(-12, 12, n), rng.uniform(-4, 1.6, n), rng.uniform(4, 50, n)], axis=1
    )


@pytest.mark.parametrize("seed", range(5))
def test_exact_recovery_noise_free(seed):
    rng = np.random.default_rng(seed)
    X = _scene(rng)
    delta = np.array([rng.uniform(-0.3, 2.0), rng.uniform(-0.3, 0.3), rng.uniform(-0.1, 0.1)])
    obs = project_planar(RIG, X, delta)
    est = estimate_planar_motion(RIG, X, obs)
    assert est is not None
    np.testing.assert_allclose(est.delta, delta, atol=1e-9)
    assert est.n_inliers == len(X)
    # Two-view maximum-likelihood path (reference observations given) is exact too.
    est2 = estimate_planar_motion(RIG, X, obs, obs_ref=RIG.project(X))
    np.testing.assert_allclose(est2.delta, delta, atol=1e-8)


def test_rejects_30_percent_outliers():
    rng = np.random.default_rng(42)
    X = _scene(rng, 300)
    delta = np.array([1.1, 0.04, 0.03])
    obs = project_planar(RIG, X, delta)
    bad = rng.random(len(X)) < 0.3
    obs[bad] += rng.uniform(5, 40, (bad.sum(), 3)) * rng.choice([-1, 1], (bad.sum(), 3))
    obs += rng.normal(0, 0.3, obs.shape)
    est = estimate_planar_motion(
        RIG, X, obs, obs_ref=RIG.project(X) + rng.normal(0, 0.3, obs.shape)
    )
    assert est is not None
    assert abs(est.delta[0] - delta[0]) < 0.02
    assert abs(est.delta[1] - delta[1]) < 0.02
    assert abs(est.delta[2] - delta[2]) < 5e-4
    assert np.mean(est.inliers == ~bad) > 0.97
    # Reported 1-sigma is of the right order (not absurdly small or large).
    sig = np.sqrt(np.diag(est.cov))
    assert np.all(sig > 1e-5) and np.all(sig < 0.05)


def test_too_few_points_gives_none():
    X = _scene(np.random.default_rng(1), 5)
    assert estimate_planar_motion(RIG, X, project_planar(RIG, X, np.zeros(3))) is None


def test_bundle_adjustment_converges_exactly():
    rig = wvga_rig()
    rng = np.random.default_rng(3)
    P = np.stack([rng.uniform(8, 50, 150), rng.uniform(-8, 8, 150), rng.uniform(0, 5, 150)], 1)
    poses = np.array([[0, 0, 0], [1.0, 0.05, 0.02], [2.0, 0.1, 0.05]])
    kidx = np.repeat(np.arange(3), len(P))
    jidx = np.tile(np.arange(len(P)), 3)
    obs = []
    for p in poses:
        T = np.linalg.inv(rig.camera_pose_in_n(p))
        obs.append(rig.project(P @ T[:3, :3].T + T[:3, 3]))
    init = poses + [[0, 0, 0], [0.05, -0.03, 0.01], [0.1, 0.05, -0.01]]
    res = planar_bundle_adjust(
        rig, init, P + rng.normal(0, 0.1, P.shape), kidx, jidx, np.vstack(obs), iterations=20
    )
    np.testing.assert_allclose(res.poses, poses, atol=1e-7)
    np.testing.assert_allclose(res.points, P, atol=1e-5)
    assert res.pose_cov.shape == (6, 6)


def test_robust_kernels_exact():
    e = np.array([0.0, 0.5, 1.5, 4.0, np.nan])
    k = 1.5
    np.testing.assert_allclose(Kernel("huber", k).loss(e[:4]), [0.0, 0.125, 1.125, 4.875])
    np.testing.assert_allclose(
        Kernel("cauchy", k).loss(e[:4]), 0.5 * k * k * np.log1p((e[:4] / k) ** 2)
    )
    np.testing.assert_allclose(Kernel("huber", k).weight(e), [1.0, 1.0, 1.0, 0.375, 0.0])
    np.testing.assert_allclose(
        Kernel("cauchy", k).weight(e), [1.0, 0.9, 0.5, 0.1233, 0.0], atol=1e-4
    )


def _two_view(rng, tail_share):
    """Two-view problem: 0.1 px noise, plus a heavy tail (0.6-2 px on u_L and u_R, the shift
    of a mis-tracked left feature whose right match follows it) on ``tail_share`` of the
    current observations."""
    X = _scene(rng, 250)
    delta = np.array([1.0, 0.02, 0.01])
    obs_ref = RIG.project(X) + rng.normal(0, 0.1, (len(X), 3))
    obs = project_planar(RIG, X, delta) + rng.normal(0, 0.1, (len(X), 3))
    tail = rng.random(len(X)) < tail_share
    shift = rng.uniform(0.6, 2.0, tail.sum()) * rng.choice([-1, 1], tail.sum())
    obs[tail, 0] += shift
    obs[tail, 1] += shift
    m = len(X)
    Xb = X @ RIG.T_BC[:3, :3].T + RIG.T_BC[:3, 3]
    args = (np.array([np.zeros(3), delta]), Xb, np.repeat([0, 1], m), np.tile(np.arange(m), 2))
    return args, np.vstack([obs_ref, obs]), delta


def test_adaptive_scale_cauchy_resists_a_heavy_tail():
    """At the rig's nominal 0.5 px a Huber kernel keeps the 0.6-2 px tail at full weight; at the
    residuals' own scale a Cauchy kernel does not, and the heading error drops."""
    err = {"nominal huber": [], "adaptive cauchy": []}
    for seed in range(12):
        (poses, Xb, kidx, jidx), obs, delta = _two_view(np.random.default_rng(seed), 0.15)
        fixed = planar_bundle_adjust(RIG, poses, Xb, kidx, jidx, obs, width=1.345)
        robust = planar_bundle_adjust(
            RIG, poses, Xb, kidx, jidx, obs, width=1.5, kernel="cauchy", adapt_sigma=True
        )
        err["nominal huber"].append(fixed.poses[1, 2] - delta[2])
        err["adaptive cauchy"].append(robust.poses[1, 2] - delta[2])
        # The adapted scale is the inliers' noise level, not the nominal 0.5 px.
        assert 0.07 < robust.scale < 0.2
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in err.items()}
    assert rms["adaptive cauchy"] < 0.7 * rms["nominal huber"], rms
