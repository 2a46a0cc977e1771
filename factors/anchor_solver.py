"""Vectorised Levenberg-Marquardt for the fixed-pose anchor problem (Eq. 8-11).

All azimuth hypotheses are solved at once: the residuals of H hypotheses over M ranges are one
``(H, M)`` array, the normal equations one ``(H, n, n)`` stack. This is the fast path used for
the multi-hypothesis search, for the fixed-pose mode and inside Monte Carlo runs; the GTSAM
graph of :class:`factors.PolarAnchorFactor` gives the same minima (tests compare them).

Parameters per hypothesis: polar ``(r, varphi[, b])`` with the station at
``center + r [cos varphi, sin varphi]`` (Eq. 12), or Cartesian ``(x, y[, b])`` (Eq. 7); ``b`` is
an additive range bias. Units: metres, radians, in N.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from singlelink.factors.robust import Kernel

Parameterization = Literal["polar", "cartesian"]


@dataclass(frozen=True)
class Problem:
    """The fixed-pose anchor problem: ranges ``rho`` (M,) m from ``positions`` (M, 2) m in N."""

    positions: np.ndarray
    rho: np.ndarray
    inv_sigma: np.ndarray
    center: np.ndarray
    parameterization: Parameterization = "polar"
    bias: bool = False
    bias_prior_sigma: float | None = None
    kernel: Kernel = Kernel()

    @property
    def dim(self) -> int:
        return 3 if self.bias else 2


@dataclass(frozen=True)
class Solution:
    """Per-hypothesis results: ``theta`` (H, n), ``cost`` (H,), ``converged`` (H,),
    ``iterations`` (H,), ``station`` (H, 2) in N."""

    theta: np.ndarray
    cost: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    station: np.ndarray


def station_of(problem: Problem, theta: np.ndarray) -> np.ndarray:
    """Station positions ``(H, 2)`` in N of parameters ``theta`` ``(H, n)`` (Eq. 12)."""
    if problem.parameterization == "cartesian":
        return theta[:, :2].copy()
    r, phi = theta[:, 0], theta[:, 1]
    return problem.center + r[:, None] * np.stack([np.cos(phi), np.sin(phi)], axis=-1)


def to_parameters(
    problem: Problem, station: np.ndarray, bias: np.ndarray | None = None
) -> np.ndarray:
    """Parameters ``(H, n)`` of stations ``(H, 2)`` (and biases ``(H,)``)."""
    station = np.atleast_2d(station)
    if problem.parameterization == "cartesian":
        theta = station.copy()
    else:
        d = station - problem.center
        theta = np.stack([np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0])], axis=-1)
    if problem.bias:
        b = np.zeros(len(theta)) if bias is None else np.asarray(bias, dtype=float)
        theta = np.column_stack([theta, b])
    return theta


def _offsets(problem: Problem, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Station-minus-position vectors ``(H, M, 2)`` and their lengths ``(H, M)``."""
    x = station_of(problem, theta)
    d = x[:, None, :] - problem.positions[None, :, :]
    return d, np.hypot(d[..., 0], d[..., 1])


def _whitened_residuals(problem: Problem, theta: np.ndarray, dist: np.ndarray) -> np.ndarray:
    e = dist - problem.rho[None, :]
    if problem.bias:
        e = e + theta[:, 2:3]
    return e * problem.inv_sigma[None, :]


def _linearize(problem: Problem, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whitened residuals ``(H, M)`` and Jacobians ``(H, M, n)`` at ``theta`` ``(H, n)``."""
    d, dist = _offsets(problem, theta)
    safe = np.maximum(dist, 1e-12)
    u = d / safe[..., None]
    jac = np.empty((*dist.shape, problem.dim))
    if problem.parameterization == "cartesian":
        jac[..., 0], jac[..., 1] = u[..., 0], u[..., 1]
    else:
        cp, sp = np.cos(theta[:, 1])[:, None], np.sin(theta[:, 1])[:, None]
        jac[..., 0] = u[..., 0] * cp + u[..., 1] * sp
        jac[..., 1] = theta[:, 0:1] * (-u[..., 0] * sp + u[..., 1] * cp)
    if problem.bias:
        jac[..., 2] = 1.0
    w = problem.inv_sigma[None, :]
    return _whitened_residuals(problem, theta, dist), jac * w[..., None]


def _cost(problem: Problem, theta: np.ndarray, ew: np.ndarray) -> np.ndarray:
    cost = problem.kernel.loss(ew).sum(axis=1)
    if problem.bias and problem.bias_prior_sigma is not None:
        cost = cost + 0.5 * (theta[:, 2] / problem.bias_prior_sigma) ** 2
    return cost


def _residual_cost(problem: Problem, theta: np.ndarray) -> np.ndarray:
    return _cost(problem, theta, _whitened_residuals(problem, theta, _offsets(problem, theta)[1]))


def normal_equations(problem: Problem, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """IRLS-weighted ``(A (H, n, n), g (H, n))`` of the Gauss-Newton step ``A delta = -g``."""
    ew, jw = _linearize(problem, theta)
    w = problem.kernel.weight(ew)
    a = np.einsum("hmi,hm,hmj->hij", jw, w, jw)
    g = np.einsum("hmi,hm,hm->hi", jw, w, ew)
    if problem.bias and problem.bias_prior_sigma is not None:
        a[:, 2, 2] += 1.0 / problem.bias_prior_sigma**2
        g[:, 2] += theta[:, 2] / problem.bias_prior_sigma**2
    return a, g


def canonical(problem: Problem, theta: np.ndarray) -> np.ndarray:
    """Polar parameters with ``r >= 0`` and ``varphi`` in ``[-pi, pi)``."""
    if problem.parameterization == "cartesian":
        return theta
    theta = theta.copy()
    neg = theta[:, 0] < 0.0
    theta[neg, 0] = -theta[neg, 0]
    theta[neg, 1] += np.pi
    theta[:, 1] = (theta[:, 1] + np.pi) % (2.0 * np.pi) - np.pi
    return theta


def solve(
    problem: Problem,
    theta0: np.ndarray,
    *,
    max_iterations: int = 100,
    relative_tol: float = 1e-10,
    step_tol: float = 1e-10,
) -> Solution:
    """Levenberg-Marquardt (Marquardt's diagonal scaling) from each row of ``theta0`` (H, n).

    A hypothesis has converged when an accepted step changes the cost by less than
    ``relative_tol`` (relative) or moves the parameters by less than ``step_tol`` (relative), or
    when no damped step decreases the cost any more (a minimum to numerical precision).
    """
    theta = np.array(theta0, dtype=float, copy=True)
    h, n = theta.shape
    lam = np.full(h, 1e-4)
    cost = _residual_cost(problem, theta)
    done = ~np.isfinite(cost)
    converged = np.zeros(h, dtype=bool)
    iterations = np.zeros(h, dtype=int)
    eye = np.eye(n)
    for _ in range(max_iterations):
        active = ~done
        if not active.any():
            break
        a, g = normal_equations(problem, theta[active])
        diag = np.maximum(np.einsum("hii->hi", a), 1e-12)
        damped = a + lam[active, None, None] * diag[:, :, None] * eye
        try:
            delta = -np.linalg.solve(damped, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            delta = -np.einsum("hij,hj->hi", np.linalg.pinv(damped), g)
        trial = theta[active] + delta
        new_cost = _residual_cost(problem, trial)
        old = cost[active]
        accept = np.isfinite(new_cost) & (new_cost <= old)
        idx = np.flatnonzero(active)
        iterations[idx] += 1
        small_step = np.linalg.norm(delta, axis=1) <= step_tol * (
            1.0 + np.linalg.norm(trial, axis=1)
        )
        small_decrease = (old - new_cost) <= relative_tol * np.maximum(old, 1e-300)
        tiny = new_cost <= 1e-28
        acc = idx[accept]
        theta[acc] = trial[accept]
        cost[acc] = new_cost[accept]
        lam[acc] = np.maximum(lam[acc] * 0.1, 1e-12)
        rej = idx[~accept]
        lam[rej] *= 10.0
        finished = accept & (small_step | small_decrease | tiny)
        stuck = ~accept & (lam[idx] > 1e12)
        converged[idx[finished | stuck]] = True
        done[idx[finished | stuck]] = True
    theta = canonical(problem, theta)
    return Solution(theta, cost, converged, iterations, station_of(problem, theta))


def covariance(problem: Problem, theta: np.ndarray) -> np.ndarray:
    """Parameter covariance ``(n, n)`` of one solution ``theta`` (n,): the inverse of the
    IRLS-weighted information (robust weights downweight the ranges judged outliers)."""
    a, _ = normal_equations(problem, theta[None, :])
    try:
        cov = np.linalg.inv(a[0])
    except np.linalg.LinAlgError:
        return np.full((problem.dim, problem.dim), np.inf)
    return 0.5 * (cov + cov.T)


def station_jacobian(problem: Problem, theta: np.ndarray) -> np.ndarray:
    """``d station / d theta`` ``(2, n)`` at one solution (identity block for Cartesian)."""
    jac = np.zeros((2, problem.dim))
    if problem.parameterization == "cartesian":
        jac[:, :2] = np.eye(2)
    else:
        r, phi = theta[0], theta[1]
        jac[:, 0] = np.cos(phi), np.sin(phi)
        jac[:, 1] = -r * np.sin(phi), r * np.cos(phi)
    return jac
