"""Anchor detection in the navigation frame N from single-link ranges and VO motion (Eq. 7-12).

:func:`estimate_anchor` locates one station in N. Which path solves what:

- the multi-hypothesis search (Eq. 10-11) and the fixed-pose mode (poses held at the VO
  positions, Eq. 8) run in the vectorised numpy LM of :mod:`factors.anchor_solver`: all
  azimuth hypotheses in one array, so a 500-run Monte Carlo takes seconds;
- the joint mode (``odometry=``) starts from the best fixed-pose minima and refines them in a
  GTSAM graph of :class:`factors.PolarAnchorFactor` and :class:`factors.PlanarOdometryFactor`
  (:mod:`factors.anchor_joint`), so VO drift over the contact window is estimated rather than
  absorbed into the anchor. The same graph with the poses held is the reference the tests
  compare the numpy path with.

Beyond the paper: the mirror image of the station across the line of motion is always tested
(an extra start), and the answer is ``ok`` only when every other minimum, the mirror image
first, is rejected at a stated confidence; otherwise it is ``not_observable`` with both
candidates, never one of them. A range bias can be estimated and is reported
``not_observable`` when the window cannot separate it from the range ``r`` (over a window
whose ranges barely change, a bias trades against ``r``);
robust kernels down-weight NLOS outliers.

**The mirror test.** Let ``d`` be the whitened difference of the ranges predicted from the
station and from its mirror image, and ``D = 2 (cost_mirror - cost_station)``. Under the
Gaussian model ``D ~ N(|d|^2, 4 |d|^2)``, so the mirror wins by more than ``T`` with
probability ``Phi(-(T + |d|^2) / (2 |d|))``, largest at ``|d|^2 = T`` where it is
``Phi(-sqrt(T))``. Hence ``T = z_{1-alpha}^2`` with ``alpha = mirror_risk`` (default 1e-3,
``T = 9.55``; the former fixed ``T = 9`` allowed 1.35e-3): a second minimum whose
``2 (cost - best cost)`` is below ``T`` makes the answer ``not_observable``
(:func:`mirror_threshold`; ``ambiguity_chi2`` gives ``T`` directly). With a robust kernel the
costs are the robust ones; for Huber (k = 1.345) ``D ~ N(a |d|^2, 4 b |d|^2)`` with
``a = 0.821``, ``b = 0.710``, whose worst case ``Phi(-sqrt(a T / b))`` = 4.4e-4 is below
``alpha``. An estimated bias is a nuisance parameter: ``d`` is what remains after it.

**A bias that cannot be separated** (``estimate_bias`` and its std above ``max_bias_std``) is
left out of the solution, but not out of the answer's claims: the covariance is the position
block of the bias model's covariance at the bias-free solution (a consider covariance,
``P + s s^T var(b)``), and the mirror test is repeated with the bias free in both fits (the
bias-free costs prefer the wrong image when a real bias is absorbed). On a near-straight drive
the bias then hides the mirror image and the answer is ``not_observable``; before, 4.0 % of
the near-straight runs of ``bench/anchor_integrity.py`` (half of them with a 0.5-3 m bias)
answered ``ok`` about the bias away from the station, far outside their 99.9 % ellipse.

**The ellipse must describe the region.** The ranges fix the station in polar coordinates;
when the azimuth std is large the region is an arc the Cartesian ellipse misses. The answer
is withheld when that arc, over the ``1 - mirror_risk`` azimuth interval, bends out of the
ellipse by more than ``MAX_AZIMUTH_BEND`` radial stds (:func:`azimuth_bend`): a station ahead
of a near-straight drive and close to its line of motion.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from scipy.special import ndtri

from singlelink.factors import anchor_solver as solver
from singlelink.factors.anchor_joint import solve_graph
from singlelink.factors.crlb import anchor_crlb, anchor_information
from singlelink.factors.robust import Kernel
from singlelink.factors.se2 import integrate, transform_poses
from singlelink.factors.trilateration import trilaterate

Status = Literal["ok", "not_observable", "insufficient_data"]
BiasStatus = Literal["not_requested", "estimated", "not_observable"]
Robust = str | tuple[str, float] | Kernel | None

_NAN2 = np.full(2, np.nan)
_NAN22 = np.full((2, 2), np.nan)
_INF22 = np.full((2, 2), np.inf)
DEFAULT_MIRROR_RISK = 1e-3  # accepted probability that an ``ok`` answer is the mirror image
# radial stds the azimuth arc may bend out of the covariance ellipse: at 0.5 a station spread
# Gaussian in (r, varphi) leaves the 1 - 1e-3 ellipse with probability 1.1e-3 (1.4e-3 at 1)
MAX_AZIMUTH_BEND = 0.5


@dataclass(frozen=True)
class AnchorEstimate:
    """A station located in the navigation frame N.

    Attributes:
        position: ``(2,)`` metres in N (NaN unless ``status == "ok"``).
        covariance: ``(2, 2)`` m² of ``position`` (robust weights applied; in joint mode the
            marginal of the graph, VO uncertainty included; with a requested bias that could
            not be separated, that bias's uncertainty included). NaN unless ``ok``.
        polar: ``(r m, varphi rad)`` of the station about ``center`` (Eq. 12).
        center: ``(2,)`` the polar centre: the position of the first range (the paper's
            ``beta_[1]``), metres in N (in joint mode, as refined).
        converged: the optimiser converged at the chosen minimum and ``status == "ok"``.
        status: ``ok``; ``not_observable`` (the mirror image not rejected at
            ``mirror_risk``, near-singular geometry, or an azimuth too uncertain for an
            ellipse: see ``message`` and ``candidates``); ``insufficient_data`` (fewer than 3
            ranges).
        cost: ``0.5 sum loss(whitened residual)`` at the chosen minimum (the graph error in
            joint mode, odometry terms included).
        n_used: number of ranges used.
        bias: the estimated additive range bias, metres (``None`` unless ``bias_status ==
            "estimated"``); ``bias_std`` its standard deviation.
        bias_status: ``not_requested``, ``estimated`` or ``not_observable`` (the window cannot
            separate a bias from ``r``; the solution is then computed without one).
        crlb: ``(2, 2)`` m², the Cramér-Rao bound of this geometry evaluated at the estimate
            (with the VO noise when ``odometry`` is given, with the bias when requested).
        candidates: ``(n, 2)`` the distinct minima found, best first (both mirror images when
            ``not_observable``); ``candidate_costs`` their costs.
        parameterization, mode: ``polar``/``cartesian``; ``fixed`` (poses held) or ``joint``.
        poses: ``(K, 3)`` the refined poses in N in joint mode, else ``None``.
        message: why the status is what it is, in words.
    """

    position: np.ndarray
    covariance: np.ndarray
    polar: np.ndarray
    center: np.ndarray
    converged: bool
    status: Status
    cost: float
    n_used: int
    bias: float | None
    bias_std: float | None
    bias_status: BiasStatus
    crlb: np.ndarray
    candidates: np.ndarray
    candidate_costs: np.ndarray
    parameterization: str
    mode: Literal["fixed", "joint"]
    poses: np.ndarray | None = None
    iterations: int = 0
    message: str = ""


# ---------------------------------------------------------------------------------------------
# input checks


def _bad_index(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


@dataclass(frozen=True)
class _Inputs:
    """Checked inputs: ``points`` (M, 2) the VO position of each range, ``rho``/``sig`` (M,),
    ``kf`` (M,) the pose index of each range (into the window in joint mode), and for joint
    mode ``poses0`` (K, 3), ``relative`` (K-1, 3) and ``noise``."""

    points: np.ndarray
    rho: np.ndarray
    sig: np.ndarray
    kf: np.ndarray
    poses0: np.ndarray | None = None
    relative: np.ndarray | None = None
    noise: np.ndarray | None = None


def _check_keyframes(keyframes: object, m: int, k: int, name: str) -> np.ndarray:
    kf = np.asarray(keyframes)
    if kf.ndim != 1 or len(kf) != m:
        raise ValueError(f"{name} must be (M,) with M = len(ranges) = {m}, got shape {kf.shape}")
    if m and not np.issubdtype(kf.dtype, np.integer):
        raise ValueError(f"{name} must be integer indices")
    bad = (kf < 0) | (kf >= k)
    if bad.any():
        i = _bad_index(bad)
        raise ValueError(f"{name}[{i}] = {kf[i]} is outside the {k} poses")
    return kf.astype(int)


def _check_odometry(odometry: tuple, k: int | None) -> tuple[np.ndarray, np.ndarray]:
    try:
        relative, noise = (np.asarray(a, dtype=float) for a in odometry[:2])
    except (TypeError, ValueError) as exc:
        raise ValueError("odometry must be (relative (K-1, 3), sigmas or covariances)") from exc
    n = len(relative) if k is None else k - 1
    if relative.ndim != 2 or relative.shape != (n, 3):
        raise ValueError(f"odometry relative motions must be ({n}, 3), got {relative.shape}")
    if noise.shape not in ((n, 3), (n, 3, 3)):
        raise ValueError(f"odometry noise must be ({n}, 3) sigmas or ({n}, 3, 3) covariances")
    for name, arr in (("relative", relative), ("noise", noise)):
        bad = ~np.all(np.isfinite(arr.reshape(len(arr), -1)), axis=1)
        if bad.any():
            raise ValueError(f"odometry {name}[{_bad_index(bad)}] is not finite")
    if noise.ndim == 2:
        bad = np.any(noise <= 0.0, axis=1)
    else:
        bad = np.array([np.any(np.linalg.eigvalsh(c) <= 0.0) for c in noise], dtype=bool)
    if bad.any():
        raise ValueError(f"odometry noise[{_bad_index(bad)}] must be positive (definite)")
    return relative, noise


def _check_inputs(
    positions: np.ndarray,
    ranges: np.ndarray,
    sigma: np.ndarray | float,
    keyframes: np.ndarray | None,
    odometry: tuple | None,
) -> _Inputs:
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f"positions must be (K, 2) or (K, 3), got shape {p.shape}")
    bad = ~np.all(np.isfinite(p), axis=1)
    if bad.any():
        i = _bad_index(bad)
        raise ValueError(f"positions[{i}] is not finite: {p[i].tolist()}")
    rho = np.asarray(ranges, dtype=float)
    if rho.ndim != 1:
        raise ValueError(f"ranges must be 1-D, got shape {rho.shape}")
    bad = ~np.isfinite(rho) | (rho < 0.0)
    if bad.any():
        i = _bad_index(bad)
        raise ValueError(f"ranges[{i}] = {rho[i]}: ranges must be finite and non-negative")
    if np.ndim(sigma) > 1 or (np.ndim(sigma) == 1 and np.shape(sigma)[0] != len(rho)):
        raise ValueError(f"sigma must be a scalar or have one entry per range ({len(rho)})")
    sig = np.broadcast_to(np.asarray(sigma, dtype=float), rho.shape).copy()
    bad = ~np.isfinite(sig) | (sig <= 0.0)
    if bad.any():
        i = _bad_index(bad)
        raise ValueError(f"sigma[{i}] = {sig[i]}: range sigmas must be finite and > 0")
    if odometry is not None and len(odometry) == 3:
        # (relative, noise, keyframes): positions hold one VO position per range
        if keyframes is not None:
            raise ValueError("give keyframes either in odometry or as keyframes=, not both")
        if len(p) != len(rho):
            raise ValueError(f"ranges has {len(rho)} entries but positions has {len(p)}")
        relative, noise = _check_odometry(odometry, None)
        kf = _check_keyframes(odometry[2], len(rho), len(relative) + 1, "odometry keyframes")
        poses0 = _window_poses(relative, kf, p, given_are_window=False) if len(rho) else None
        return _Inputs(p[:, :2], rho, sig, kf, poses0, relative, noise)
    if keyframes is None:
        if len(rho) != len(p):
            raise ValueError(
                f"ranges has {len(rho)} entries but positions has {len(p)}; pass keyframes= "
                "to map ranges to positions"
            )
        kf = np.arange(len(p))
    else:
        kf = _check_keyframes(keyframes, len(rho), len(p), "keyframes")
    if odometry is None:
        return _Inputs(p[kf, :2], rho, sig, kf)
    if len(odometry) != 2:
        raise ValueError("odometry must be (relative, noise) or (relative, noise, keyframes)")
    relative, noise = _check_odometry(odometry, len(p))
    poses0 = _window_poses(relative, kf, p, given_are_window=True)
    return _Inputs(p[kf, :2], rho, sig, kf, poses0, relative, noise)


def _window_poses(
    relative: np.ndarray, kf: np.ndarray, given: np.ndarray, given_are_window: bool
) -> np.ndarray:
    """Initial poses ``(K, 3)`` of the joint graph's window.

    ``given`` are the caller's positions/poses: the whole window (``given_are_window``) or one
    per range. Poses ``(., 3)`` of the whole window are used as they are; otherwise the
    odometry is chained and rigidly aligned onto the given positions (a pose at the first range
    fixes the alignment exactly, positions by 2-D Procrustes); window positions are kept and
    only their headings come from the chain.
    """
    if given_are_window and given.shape[1] == 3:
        return given.copy()
    chain = integrate(relative)
    at = np.arange(len(chain)) if given_are_window else kf
    if given.shape[1] == 3:
        c0, g0 = chain[at[0]], given[0]
        angle = float(g0[2] - c0[2])
        rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        shift = g0[:2] - rot @ c0[:2]
    else:
        src, dst = chain[at, :2], given[:, :2]
        ms, md = src.mean(axis=0), dst.mean(axis=0)
        u, _, vt = np.linalg.svd((src - ms).T @ (dst - md))
        d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
        rot = vt.T @ np.diag([1.0, d]) @ u.T
        angle = float(np.arctan2(rot[1, 0], rot[0, 0]))
        shift = md - rot @ ms
    aligned = transform_poses(chain, angle, shift)
    if given_are_window:
        # the caller's positions are the VO positions: keep them, take the headings from VO
        aligned[:, :2] = given[:, :2]
    return aligned


# ---------------------------------------------------------------------------------------------
# the fixed-pose stage: hypotheses, the mirror start, distinct minima


@dataclass(frozen=True)
class _Minimum:
    theta: np.ndarray
    station: np.ndarray
    cost: float
    converged: bool
    iterations: int


def _mirror(points: np.ndarray, station: np.ndarray) -> np.ndarray:
    """``station`` reflected across the principal line of ``points`` (M, 2)."""
    mean = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - mean, full_matrices=False)
    direction = vt[0]
    v = station - mean
    along = direction * (v @ direction)
    return mean + 2.0 * along - v


def _initial_theta(problem: solver.Problem, hypotheses: int) -> np.ndarray:
    if problem.parameterization == "cartesian":
        x0 = trilaterate(problem.positions, problem.rho, method="three_point")
        return solver.to_parameters(problem, x0[None, :])
    if hypotheses < 1:
        raise ValueError(f"hypotheses must be >= 1, got {hypotheses}")
    phi = 2.0 * np.pi * np.arange(hypotheses) / hypotheses
    theta = np.column_stack([np.full(hypotheses, problem.rho[0]), phi])
    if problem.bias:
        theta = np.column_stack([theta, np.zeros(hypotheses)])
    return theta


def _fixed_minima(problem: solver.Problem, hypotheses: int, max_iterations: int) -> list[_Minimum]:
    """Distinct minima from the hypotheses and the mirror start, lowest cost first (Eq. 11;
    for ``cartesian`` the trilateration start's minimum first)."""
    sol = solver.solve(problem, _initial_theta(problem, hypotheses), max_iterations=max_iterations)
    best = int(np.argmin(np.where(sol.converged, sol.cost, np.inf)))
    if not sol.converged[best]:
        best = int(np.argmin(sol.cost))
    starts = [_mirror(problem.positions, sol.station[best])[None, :]]
    if problem.parameterization == "cartesian":
        # the azimuth starts too, only to test ambiguity: a trilateration start on the line of
        # motion never leaves it
        starts.append(
            solver.station_of(
                replace(problem, parameterization="polar"),
                _initial_theta(replace(problem, parameterization="polar", bias=False), hypotheses),
            )
        )
    extra = np.vstack(starts)
    bias0 = np.full(len(extra), sol.theta[best, 2]) if problem.bias else None
    msol = solver.solve(
        problem, solver.to_parameters(problem, extra, bias0), max_iterations=max_iterations
    )
    thetas = np.vstack([sol.theta, msol.theta])
    stations = np.vstack([sol.station, msol.station])
    costs = np.concatenate([sol.cost, msol.cost])
    conv = np.concatenate([sol.converged, msol.converged])
    its = np.concatenate([sol.iterations, msol.iterations])
    order = np.lexsort((costs, ~conv))
    if problem.parameterization == "cartesian":
        # the baseline answers with the minimum its trilateration start reaches (Eq. 7 as the
        # paper runs it); the mirror start only feeds the ambiguity test
        order = np.concatenate([[0], order[order != 0]])
    minima: list[_Minimum] = []
    # minima closer than a tenth of the best one's std (at most 1 % of its range) are one
    lowest = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
    cov = _station_cov(problem, thetas[lowest])
    scale = float(np.sqrt(np.max(np.linalg.eigvalsh(cov)))) if np.all(np.isfinite(cov)) else np.inf
    reach = float(np.linalg.norm(stations[lowest] - problem.center))
    tol = 1e-6 * (1.0 + reach) + min(0.1 * scale, 0.01 * reach)
    for i in order:
        if not np.isfinite(costs[i]):
            continue
        if any(np.linalg.norm(stations[i] - m.station) <= tol for m in minima):
            continue
        minima.append(_Minimum(thetas[i], stations[i], float(costs[i]), bool(conv[i]), int(its[i])))
    return minima


def _station_cov(problem: solver.Problem, theta: np.ndarray) -> np.ndarray:
    cov = solver.covariance(problem, theta)
    if not np.all(np.isfinite(cov)):
        return np.full((2, 2), np.inf)
    jac = solver.station_jacobian(problem, theta)
    out = jac @ cov @ jac.T
    return 0.5 * (out + out.T)


def _bias_std(info3: np.ndarray) -> float:
    try:
        var = float(np.linalg.inv(info3)[2, 2])
    except np.linalg.LinAlgError:
        return float("inf")
    if not np.isfinite(var) or var <= 0.0 or np.linalg.cond(info3) > 1e12:
        return float("inf")
    return float(np.sqrt(var))


# ---------------------------------------------------------------------------------------------
# the mirror test and the answer of each mode


def mirror_threshold(risk: float = DEFAULT_MIRROR_RISK) -> float:
    """The ``Delta chi2`` a second minimum must exceed for an ``ok``: ``z_{1-risk}^2``.

    Under the Gaussian model the mirror image wins by more than ``T`` with probability
    ``Phi(-(T + |d|^2) / (2 |d|))`` (``d`` the whitened range difference of the two images),
    at most ``Phi(-sqrt(T))`` (at ``|d|^2 = T``); ``T = z_{1-risk}^2`` bounds it by ``risk``.
    ``risk = 1e-3`` gives 9.55.
    """
    if not 0.0 < risk < 0.5:
        raise ValueError(f"mirror_risk must be in (0, 0.5), got {risk}")
    return float(ndtri(risk)) ** 2


@dataclass(frozen=True)
class _Answer:
    """One mode's solution at the best minimum: ``position`` (2,) m and ``covariance``
    (2, 2) m² in N, ``polar`` (r m, varphi rad) about ``center`` (2,) m, the refined ``poses``
    (joint mode), the bias and its variance (m, m²; ``None`` without), the optimiser's
    outcome, the CRLB (2, 2) m², and the distinct minima ``candidates`` (n, 2) m with their
    ``costs``."""

    position: np.ndarray
    covariance: np.ndarray
    polar: np.ndarray
    center: np.ndarray
    poses: np.ndarray | None
    bias: float | None
    bias_var: float | None
    converged: bool
    iterations: int
    cost: float
    crlb: np.ndarray
    candidates: np.ndarray
    costs: np.ndarray


def _fixed_answer(
    prob: solver.Problem, minima: list[_Minimum], sig: np.ndarray, crlb_bias: bool
) -> _Answer:
    """The fixed-pose answer (Eq. 8): the best minimum, its IRLS covariance and the CRLB
    (with an unknown bias when ``crlb_bias``)."""
    top = minima[0]
    cov_theta = solver.covariance(prob, top.theta)
    jac = solver.station_jacobian(prob, top.theta)
    covariance = jac @ cov_theta @ jac.T if np.all(np.isfinite(cov_theta)) else _INF22
    return _Answer(
        position=top.station,
        covariance=covariance,
        polar=_polar_about(prob.center, top.station),
        center=prob.center,
        poses=None,
        bias=float(top.theta[2]) if prob.bias else None,
        bias_var=float(cov_theta[2, 2]) if prob.bias else None,
        converged=top.converged,
        iterations=top.iterations,
        cost=top.cost,
        crlb=anchor_crlb(
            prob.positions,
            top.station,
            sig,
            bias=crlb_bias,
            bias_prior_sigma=prob.bias_prior_sigma,
        ),
        candidates=np.array([mn.station for mn in minima]),
        costs=np.array([mn.cost for mn in minima]),
    )


def _joint_answer(
    data: _Inputs,
    minima: list[_Minimum],
    kernel: Kernel,
    use_bias: bool,
    bias_prior_sigma: float | None,
    max_iterations: int,
    crlb_bias: bool,
) -> _Answer:
    """The joint answer: the two best fixed-pose minima refined in the GTSAM graph with the VO
    poses as variables (:func:`factors.anchor_joint.solve_graph`), the lower-cost one kept;
    the CRLB with the VO noise (and an unknown bias when ``crlb_bias``)."""
    assert data.poses0 is not None and data.relative is not None and data.noise is not None
    poses0, kf = data.poses0, data.kf
    refined = [
        solve_graph(
            poses0,
            kf,
            data.rho,
            data.sig,
            _polar_about(poses0[kf[0], :2], mn.station),
            kernel,
            relative=data.relative,
            odometry_noise=data.noise,
            bias0=float(mn.theta[2]) if use_bias else None,
            bias_prior_sigma=bias_prior_sigma,
            max_iterations=max_iterations,
        )
        for mn in minima[:2]
    ]
    refined.sort(key=lambda j: j.cost)
    best = refined[0]
    crlb = anchor_crlb(
        best.poses,
        best.station,
        data.sig,
        keyframes=kf,
        odometry_cov=data.noise,
        bias=crlb_bias,
        bias_prior_sigma=bias_prior_sigma,
    )
    return _Answer(
        position=best.station,
        covariance=best.covariance,
        polar=best.zeta,
        center=best.poses[kf[0], :2],
        poses=best.poses,
        bias=best.bias,
        bias_var=best.bias_variance,
        converged=best.converged,
        iterations=best.iterations,
        cost=best.cost,
        crlb=crlb,
        candidates=np.array([j.station for j in refined]),
        costs=np.array([j.cost for j in refined]),
    )


def _with_unknown_bias(answer: _Answer, free: solver.Problem, biased: solver.Problem) -> _Answer:
    """The bias-free ``answer`` with the covariance of a bias that may be there but could
    not be separated from ``r``: the position block of the bias model's covariance at the
    answer with the bias held at 0 (a consider covariance: ``P + s s^T var(b)``, ``s`` the
    answer's shift per metre of bias), added in joint mode as the fixed-pose increment."""
    theta_free = solver.to_parameters(free, answer.position[None, :])[0]
    theta_b = solver.to_parameters(biased, answer.position[None, :], np.zeros(1))[0]
    extra = _station_cov(biased, theta_b) - _station_cov(free, theta_free)
    return replace(answer, covariance=answer.covariance + extra)


def _mirror_delta_with_bias(
    biased: solver.Problem, station: np.ndarray, max_iterations: int
) -> float:
    """``Delta chi2`` of the mirror image of ``station`` (2,) m over ``station`` with the
    bias free in both fits (started at 0): the mirror test under the model the covariance of
    :func:`_with_unknown_bias` states. ``inf`` when the mirror start does not stay on its
    side of the line of motion (no mirror minimum); negative when the mirror fits better."""
    starts = np.vstack([station, _mirror(biased.positions, station)])
    sol = solver.solve(
        biased, solver.to_parameters(biased, starts, np.zeros(2)), max_iterations=max_iterations
    )
    if _side(biased.positions, sol.station[0]) == _side(biased.positions, sol.station[1]):
        return float("inf")
    return float(2.0 * (sol.cost[1] - sol.cost[0]))


def azimuth_bend(
    center: np.ndarray,
    station: np.ndarray,
    covariance: np.ndarray,
    risk: float = DEFAULT_MIRROR_RISK,
) -> float:
    """How far the station's azimuth arc bends out of its Cartesian ellipse, in radial stds.

    The ranges fix the station in polar coordinates ``(r, varphi)`` about ``center`` (2,) m
    (Eq. 12); over the azimuth interval ``+-k sigma_varphi`` (``k^2 = -2 ln(risk)``, the
    ``1 - risk`` ellipse of ``covariance`` (2, 2) m²) the circle of radius ``r`` departs from
    its tangent by ``r (1 - cos(k sigma_varphi))``. Returns that over the radial std ``beta``:
    a station spread Gaussian in ``(r, varphi)`` leaves the ellipse with probability
    ``risk`` at ``beta = 0``, 1.1 ``risk`` at 0.5, 1.4 ``risk`` at 1 and 2.8 ``risk`` at 2
    (``risk = 1e-3``); well above 1 (a station near the line of motion, ahead of it, with a
    lateral std of metres) the region is a curved band the ellipse misses.
    ``inf`` for a non-finite covariance or a station at the centre.
    """
    offset = station - center
    r = float(np.hypot(offset[0], offset[1]))
    if not np.all(np.isfinite(covariance)) or r < 1e-9:
        return float("inf")
    u = offset / r
    t = np.array([-u[1], u[0]])
    sigma_r = float(np.sqrt(max(u @ covariance @ u, 0.0)))
    sigma_t = float(np.sqrt(max(t @ covariance @ t, 0.0)))
    angle = min(np.sqrt(-2.0 * np.log(risk)) * sigma_t / r, np.pi)
    bend = r * (1.0 - np.cos(angle))
    return bend / sigma_r if sigma_r > 0.0 else (0.0 if bend == 0.0 else float("inf"))


def _side(points: np.ndarray, station: np.ndarray) -> float:
    """The side (+1, -1 or 0) of ``station`` relative to the principal line of ``points``."""
    mean = points.mean(axis=0)
    direction = np.linalg.svd(points - mean, full_matrices=False)[2][0]
    v = station - mean
    return float(np.sign(direction[0] * v[1] - direction[1] * v[0]))


def _status(
    answer: _Answer,
    threshold: float,
    max_azimuth_std: float,
    bias_delta: float = np.inf,
    bend: float = 0.0,
) -> tuple[Status, list[str]]:
    """``ok`` unless a second minimum is within ``threshold`` (``Delta chi2``) of the best, the
    mirror image is within it with the bias free (``bias_delta``, when the bias was not
    separable), the geometry is near singular, or the azimuth arc bends out of the ellipse
    by more than ``MAX_AZIMUTH_BEND`` radial stds (``bend``, see :func:`azimuth_bend`); the
    reasons in words."""
    notes: list[str] = []
    costs = np.sort(answer.costs)
    if len(costs) > 1 and 2.0 * (costs[1] - costs[0]) < threshold:
        notes.append(
            "two minima (the station and its mirror image across the motion) fit the ranges "
            f"too closely to reject one (delta chi2 = {2.0 * (costs[1] - costs[0]):.3g} < "
            f"{threshold:.3g})"
        )
    elif bias_delta < threshold:
        notes.append(
            "with the range bias free the mirror image across the motion fits the ranges too "
            f"closely to reject (delta chi2 = {bias_delta:.3g} < {threshold:.3g})"
        )
    distance = max(float(np.linalg.norm(answer.position - answer.center)), 1e-9)
    crlb, cov = answer.crlb, answer.covariance
    spread = (
        float(np.sqrt(np.max(np.linalg.eigvalsh(crlb)))) if np.all(np.isfinite(crlb)) else np.inf
    )
    if (
        not np.isfinite(spread)
        or spread / distance > max_azimuth_std
        or not np.all(np.isfinite(cov))
    ):
        notes.append(
            "the information is near singular (too little or straight-line motion): azimuth std "
            f"{spread / distance:.3g} rad"
        )
    elif bend > MAX_AZIMUTH_BEND:
        notes.append(
            "the azimuth is too uncertain for a covariance ellipse: its arc bends out of the "
            f"ellipse by {bend:.3g} radial stds"
        )
    return ("not_observable" if notes else "ok"), notes


# ---------------------------------------------------------------------------------------------
# the public entry point


def estimate_anchor(
    positions: np.ndarray,
    ranges: np.ndarray,
    sigma: np.ndarray | float,
    *,
    hypotheses: int = 8,
    robust: Robust = None,
    estimate_bias: bool = False,
    odometry: tuple[np.ndarray, np.ndarray] | None = None,
    parameterization: solver.Parameterization = "polar",
    keyframes: np.ndarray | None = None,
    bias_prior_sigma: float | None = None,
    mirror_risk: float = DEFAULT_MIRROR_RISK,
    ambiguity_chi2: float | None = None,
    max_azimuth_std: float = 0.5,
    max_bias_std: float = 1.0,
    max_iterations: int = 100,
) -> AnchorEstimate:
    """Locate a station in N from single-link ranges and VO positions (Eq. 7-12).

    Args:
        positions: ``(K, 2)`` VO positions or ``(K, 3)`` VO poses ``(x, y, phi)`` in N, metres
            and radians, one per keyframe.
        ranges: ``(M,)`` measured ranges, metres (``M == K`` unless ``keyframes`` is given).
        sigma: range std, metres: a scalar or ``(M,)``.
        hypotheses: number of azimuth initialisations ``varphi_j = 2 pi j / N_j`` (Eq. 11); the
            range ``r`` starts at the first range. Ignored for ``cartesian``.
        robust: ``None``, ``"huber"``, ``"cauchy"`` or ``(name, k)`` (k in sigmas) for NLOS.
        estimate_bias: also estimate one additive range bias (metres); when the window cannot
            separate it from ``r`` (its std would exceed ``max_bias_std`` metres) the bias is
            left out of the solution and ``bias_status == "not_observable"``, but its
            uncertainty stays in the covariance and the mirror test (module docstring).
        odometry: joint mode: ``(relative, noise)`` with ``relative`` ``(K-1, 3)`` the VO
            body-frame motions ``between(pose_k, pose_k+1)`` (x m, y m, phi rad) and ``noise``
            their ``(K-1, 3)`` sigmas or ``(K-1, 3, 3)`` covariances (e.g. the outputs of
            :func:`factors.simulation.vo_drift`). Poses become variables tied by
            ``PlanarOdometryFactor``; the first pose of the window is held, so the covariance
            is relative to it. ``positions`` are then the K window poses (or positions, their
            headings taken from the odometry) with ``keyframes`` mapping ranges to them; or
            pass ``(relative, noise, keyframes)`` with ``keyframes`` ``(M,)`` indices into the
            window of ``len(relative) + 1`` poses and ``positions`` one VO position (or pose)
            per range: the odometry chain is aligned onto them.
        parameterization: ``"polar"`` (the paper's method) or ``"cartesian"`` (the baseline:
            one start from trilateration, ref. [13], whose minimum is the answer even when the
            mirror start finds a lower one; kept to reproduce Table 1, use ``"polar"``).
        keyframes: ``(M,)`` index into ``positions`` of each range (default one range per
            position); the polar centre is the position of the first range.
        bias_prior_sigma: optional zero-mean prior on the bias, metres (bounds it).
        mirror_risk: the accepted probability that an ``ok`` answer is the station's mirror
            image (or another wrong minimum) under the model: a second distinct minimum whose
            ``Delta chi2 = 2 * (cost - best cost)`` is below :func:`mirror_threshold` of it
            (9.55 at the default 1e-3) makes the answer ``not_observable``.
        ambiguity_chi2: that ``Delta chi2`` threshold given directly instead (overrides
            ``mirror_risk``).
        max_azimuth_std: ``not_observable`` when the CRLB's largest std over the distance from
            the centre (the azimuth's std, radians) exceeds this.

    Returns:
        An :class:`AnchorEstimate`. Bad input (NaN, infinite or negative ranges, non-finite
        positions, mismatched lengths) raises ``ValueError`` naming the first bad index.
    """
    data = _check_inputs(positions, ranges, sigma, keyframes, odometry)
    if parameterization not in ("polar", "cartesian"):
        raise ValueError(
            f"parameterization must be 'polar' or 'cartesian', got {parameterization!r}"
        )
    threshold = mirror_threshold(mirror_risk)  # also checks the risk the bend test uses
    if ambiguity_chi2 is not None:
        threshold = float(ambiguity_chi2)
    kernel = Kernel.parse(robust)
    mode: Literal["fixed", "joint"] = "fixed" if data.relative is None else "joint"
    points, rho, sig = data.points, data.rho, data.sig
    m = len(rho)
    if m < 3:
        return _insufficient(points, m, parameterization, mode, estimate_bias)

    def problem(bias: bool) -> solver.Problem:
        return solver.Problem(
            points, rho, 1.0 / sig, points[0], parameterization, bias, bias_prior_sigma, kernel
        )

    use_bias, minima = _choose_bias(
        problem, estimate_bias, hypotheses, max_iterations, max_bias_std
    )
    notes: list[str] = []
    bias_status: BiasStatus = "not_requested"
    if estimate_bias:
        bias_status = "estimated" if use_bias else "not_observable"
    if mode == "joint":
        answer = _joint_answer(
            data, minima, kernel, use_bias, bias_prior_sigma, max_iterations, estimate_bias
        )
    else:
        answer = _fixed_answer(problem(use_bias), minima, sig, estimate_bias)
    if estimate_bias and not use_bias:
        notes.append(
            "the range bias is not separable from r in this window; solved without, its "
            "uncertainty in the covariance"
        )
        answer = _with_unknown_bias(answer, problem(False), problem(True))
        bias_delta = _mirror_delta_with_bias(problem(True), answer.position, max_iterations)
    else:
        bias_delta = np.inf
    bend = azimuth_bend(answer.center, answer.position, answer.covariance, mirror_risk)
    status, reasons = _status(answer, threshold, max_azimuth_std, bias_delta, bend)
    return _estimate(answer, status, notes + reasons, m, bias_status, parameterization, mode)


def _choose_bias(
    problem: Callable[[bool], solver.Problem],
    estimate_bias: bool,
    hypotheses: int,
    max_iterations: int,
    max_bias_std: float,
) -> tuple[bool, list[_Minimum]]:
    """Whether the bias is estimated (requested, 4 or more ranges, its std at the best
    minimum at most ``max_bias_std`` metres), and the fixed-pose minima of the model used."""
    if estimate_bias and len(problem(True).rho) >= 4:
        biased = problem(True)
        minima = _fixed_minima(biased, hypotheses, max_iterations)
        info3 = anchor_information(
            biased.positions,
            minima[0].station,
            1.0 / biased.inv_sigma,
            bias=True,
            bias_prior_sigma=biased.bias_prior_sigma,
        )
        if _bias_std(info3) <= max_bias_std:
            return True, minima
    return False, _fixed_minima(problem(False), hypotheses, max_iterations)


def _estimate(
    answer: _Answer,
    status: Status,
    notes: list[str],
    m: int,
    bias_status: BiasStatus,
    parameterization: str,
    mode: Literal["fixed", "joint"],
) -> AnchorEstimate:
    ok = status == "ok"
    cands, costs = answer.candidates, answer.costs
    if not ok:
        # the two best minima (the station and its mirror image when the motion is straight)
        by_cost = np.argsort(costs, kind="stable")[:2]
        cands, costs = cands[by_cost], costs[by_cost]
    estimated = bias_status == "estimated"
    cov = answer.covariance
    return AnchorEstimate(
        position=answer.position if ok else _NAN2.copy(),
        covariance=0.5 * (cov + cov.T) if ok else _NAN22.copy(),
        polar=answer.polar,
        center=answer.center,
        converged=bool(answer.converged and ok),
        status=status,
        cost=answer.cost,
        n_used=m,
        bias=answer.bias if estimated else None,
        bias_std=(
            float(np.sqrt(answer.bias_var)) if estimated and answer.bias_var is not None else None
        ),
        bias_status=bias_status,
        crlb=answer.crlb,
        candidates=cands,
        candidate_costs=costs,
        parameterization=parameterization,
        mode=mode,
        poses=answer.poses,
        iterations=answer.iterations,
        message="; ".join(notes),
    )


def _polar_about(center: np.ndarray, station: np.ndarray) -> np.ndarray:
    d = station - center
    return np.array([np.hypot(d[0], d[1]), np.arctan2(d[1], d[0])])


def _insufficient(
    points: np.ndarray, m: int, parameterization: str, mode: str, estimate_bias: bool
) -> AnchorEstimate:
    return AnchorEstimate(
        position=_NAN2.copy(),
        covariance=_NAN22.copy(),
        polar=_NAN2.copy(),
        center=np.array(points[0], dtype=float) if m else _NAN2.copy(),
        converged=False,
        status="insufficient_data",
        cost=float("nan"),
        n_used=m,
        bias=None,
        bias_std=None,
        bias_status="not_observable" if estimate_bias else "not_requested",
        crlb=np.full((2, 2), np.inf),
        candidates=np.empty((0, 2)),
        candidate_costs=np.empty(0),
        parameterization=parameterization,
        mode=mode,  # type: ignore[arg-type]
        message=f"{m} range(s): at least 3 are needed",
    )
