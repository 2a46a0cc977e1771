"""The joint anchor problem as a GTSAM graph: the station and the VO poses of a contact window.

Poses are variables tied by :class:`factors.PlanarOdometryFactor`, the first pose held by a
tight prior (it fixes N); every range is a :class:`factors.PolarAnchorFactor` centred on the
pose of the first range (the paper's ``beta_[1]``), so VO drift over the window is estimated
instead of being absorbed into the anchor. Solved with :func:`factors.optimize` (LM). This is
also the GTSAM reference for the fixed-pose numpy solver: with the poses held fixed the graph is
Eq. 8 exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from singlelink.factors.optimize import optimize
from singlelink.factors.planar_odometry import PlanarOdometryFactor
from singlelink.factors.polar_anchor import PolarAnchorFactor
from singlelink.factors.robust import Kernel
from singlelink.factors.vectorized import FactorGraph

ANCHOR_KEY = gtsam.symbol("z", 0)
BIAS_KEY = gtsam.symbol("b", 0)
_HELD_SIGMA = 1e-6


def pose_key(k: int) -> int:
    """Key of keyframe ``k``'s ``Pose2``."""
    return gtsam.symbol("x", k)


@dataclass(frozen=True)
class JointResult:
    """A joint solve: ``zeta`` (r m, varphi rad) about the centre pose, ``bias`` m or None,
    ``poses`` (K, 3) refined in N, ``station`` (2,) in N, ``covariance`` (2, 2) m² of the
    station (centre uncertainty included), ``bias_variance`` m², ``cost`` (the graph error),
    ``converged``, ``iterations``."""

    zeta: np.ndarray
    bias: float | None
    poses: np.ndarray
    station: np.ndarray
    covariance: np.ndarray
    bias_variance: float | None
    cost: float
    converged: bool
    iterations: int


def _odometry_noise(cov_or_sigma: np.ndarray) -> gtsam.noiseModel.Base:
    if cov_or_sigma.ndim == 1:
        return gtsam.noiseModel.Diagonal.Sigmas(cov_or_sigma)
    return gtsam.noiseModel.Gaussian.Covariance(cov_or_sigma)


def build_graph(
    poses: np.ndarray,
    keyframes: np.ndarray,
    rho: np.ndarray,
    sigma: np.ndarray,
    relative: np.ndarray | None,
    odometry_noise: np.ndarray | None,
    kernel: Kernel,
    *,
    bias: bool = False,
    bias_prior_sigma: float | None = None,
) -> gtsam.NonlinearFactorGraph:
    """The anchor graph. With ``relative is None`` every pose is held (the fixed-pose Eq. 8).

    Args: ``poses`` (K, 3) in N (the held values or the VO chain), ``keyframes`` (M,) pose index
    of each range, ``rho``/``sigma`` (M,) metres, ``relative`` (K-1, 3) body-frame VO motions
    with ``odometry_noise`` (K-1, 3) sigmas or (K-1, 3, 3) covariances.
    """
    graph = FactorGraph()
    held = gtsam.noiseModel.Isotropic.Sigma(3, _HELD_SIGMA)
    center = pose_key(int(keyframes[0]))
    if relative is None:
        for k in np.unique(keyframes):
            graph.add(gtsam.PriorFactorPose2(pose_key(int(k)), gtsam.Pose2(*poses[k]), held))
    else:
        graph.add(gtsam.PriorFactorPose2(pose_key(0), gtsam.Pose2(*poses[0]), held))
        assert odometry_noise is not None
        for k, (motion, noise) in enumerate(zip(relative, odometry_noise, strict=True)):
            graph.add(
                PlanarOdometryFactor(
                    pose_key(k), pose_key(k + 1), gtsam.Pose2(*motion), _odometry_noise(noise)
                )
            )
    for k, r, s in zip(keyframes, rho, sigma, strict=True):
        noise = kernel.noise_model(float(s))
        graph.add(
            PolarAnchorFactor(
                ANCHOR_KEY, pose_key(int(k)), r, noise, center, BIAS_KEY if bias else None
            )
        )
    if bias and bias_prior_sigma is not None:
        graph.add(
            gtsam.PriorFactorVector(
                BIAS_KEY, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, bias_prior_sigma)
            )
        )
    return graph


def initial_values(
    poses: np.ndarray, keyframes: np.ndarray, zeta: np.ndarray, bias: float | None, joint: bool
) -> gtsam.Values:
    """Initial ``Values``: the poses of the graph, ``zeta`` as a ``Point2``, the bias."""
    values = gtsam.Values()
    for k in range(len(poses)) if joint else np.unique(keyframes):
        values.insert(pose_key(int(k)), gtsam.Pose2(*poses[k]))
    values.insert(ANCHOR_KEY, gtsam.Point2(float(zeta[0]), float(zeta[1])))
    if bias is not None:
        values.insert(BIAS_KEY, np.array([bias]))
    return values


def solve_graph(
    poses: np.ndarray,
    keyframes: np.ndarray,
    rho: np.ndarray,
    sigma: np.ndarray,
    zeta0: np.ndarray,
    kernel: Kernel,
    *,
    relative: np.ndarray | None = None,
    odometry_noise: np.ndarray | None = None,
    bias0: float | None = None,
    bias_prior_sigma: float | None = None,
    max_iterations: int = 100,
) -> JointResult:
    """Solve the anchor graph from ``zeta0`` (and ``bias0``; ``None`` leaves the bias out).

    ``relative is None`` holds the poses (Eq. 8); otherwise poses are variables (joint mode).
    """
    joint = relative is not None
    graph = build_graph(
        poses,
        keyframes,
        rho,
        sigma,
        relative,
        odometry_noise,
        kernel,
        bias=bias0 is not None,
        bias_prior_sigma=bias_prior_sigma,
    )
    result = optimize(
        graph,
        initial_values(poses, keyframes, zeta0, bias0, joint),
        "lm",
        max_iterations=max_iterations,
        relative_error_tol=1e-10,
        absolute_error_tol=1e-12,
    )
    values = result.values
    z = values.atPoint2(ANCHOR_KEY)
    r, phi = float(z[0]), float(z[1])
    if r < 0.0:
        r, phi = -r, phi + np.pi
    phi = float((phi + np.pi) % (2.0 * np.pi) - np.pi)
    center_k = pose_key(int(keyframes[0]))
    c = values.atPose2(center_k)
    station = np.array([c.x(), c.y()]) + r * np.array([np.cos(phi), np.sin(phi)])
    keys = range(len(poses)) if joint else np.unique(keyframes)
    out_poses = np.array(poses, dtype=float, copy=True)
    for k in keys:
        p = values.atPose2(pose_key(int(k)))
        out_poses[k] = (p.x(), p.y(), p.theta())
    cov, bias_var = _station_covariance(graph, values, center_k, bias0 is not None)
    bias = float(values.atVector(BIAS_KEY)[0]) if bias0 is not None else None
    return JointResult(
        zeta=np.array([r, phi]),
        bias=bias,
        poses=out_poses,
        station=station,
        covariance=cov,
        bias_variance=bias_var,
        cost=float(result.error),
        converged=bool(result.converged),
        iterations=int(result.iterations),
    )


def _station_covariance(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, center_k: int, bias: bool
) -> tuple[np.ndarray, float | None]:
    """Station covariance in N from the marginals of ``zeta`` and the centre pose."""
    try:
        marginals = gtsam.Marginals(graph, values)
        keys = gtsam.KeyVector([ANCHOR_KEY, center_k])
        joint = marginals.jointMarginalCovariance(keys)
        blocks = [[joint.at(a, b) for b in (ANCHOR_KEY, center_k)] for a in (ANCHOR_KEY, center_k)]
        full = np.block(blocks)
        bias_var = float(marginals.marginalCovariance(BIAS_KEY)[0, 0]) if bias else None
    except RuntimeError:
        return np.full((2, 2), np.inf), (np.inf if bias else None)
    z = values.atPoint2(ANCHOR_KEY)
    r, phi = float(z[0]), float(z[1])
    c = values.atPose2(center_k)
    # station = c.t + r [cos, sin]: d/d zeta = G, d/d centre tangent = [R(theta_c), 0]
    g = np.array([[np.cos(phi), -r * np.sin(phi)], [np.sin(phi), r * np.cos(phi)]])
    ct, st = np.cos(c.theta()), np.sin(c.theta())
    jc = np.array([[ct, -st, 0.0], [st, ct, 0.0]])
    jac = np.hstack([g, jc])
    cov = jac @ full @ jac.T
    return 0.5 * (cov + cov.T), bias_var
