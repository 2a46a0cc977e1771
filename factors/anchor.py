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
(an extra start), and when it fits the ranges as well as the best minimum (or the information is
near singular) the answer is ``not_observable`` with both candidates, never one of them; a range
bias can be estimated and is reported ``not_observable`` when the window cannot separate it from
the range ``r`` (design.md §6); robust kernels down-weight NLOS outliers.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from factors import anchor_solver as solver
from factors.anchor_joint import solve_graph
from factors.crlb import anchor_crlb, anchor_information
from factors.simulate import integrate, transform_poses
from factors.trilateration import trilaterate

Status = Literal["ok", "not_observable", "insufficient_data"]
BiasStatus = Literal["not_requested", "estimated", "not_observable"]
Robust = str | tuple[str, float] | solver.Kernel | None

_NAN2 = np.full(2, np.nan)
_NAN22 = np.full((2, 2), np.nan)
_INF22 = np.full((2, 2), np.inf)


@dataclass(frozen=True)
class AnchorEstimate:
    """A station located in the navigation frame N.

    Attributes:
        position: ``(2,)`` metres in N (NaN unless ``status == "ok"``).
        covariance: ``(2, 2)`` m² of ``position`` (robust weights applied; in joint mode the
            marginal of the graph, VO uncertainty included). NaN unless ``ok``.
        polar: ``(r m, varphi rad)`` of the station about ``center`` (Eq. 12).
        center: ``(2,)`` the polar centre: the position of the first range (the paper's
            ``beta_[1]``), metres in N (in joint mode, as refined).
        converged: the optimiser converged at the chosen minimum and ``status == "ok"``.
        status: ``ok``; ``not_observable`` (mirror-ambiguous or near-singular geometry: see
            ``candidates``); ``insufficient_data`` (fewer than 3 ranges).
        cost: ``0.5 sum loss(whitened residual)`` at the chosen minimum (the graph error in
            joint mode, odometry terms included).
        n_used: number of ranges used.
        bias: the estimated additive range bias, metres (``None`` unless ``bias_status ==
            "estimated"``); ``bias_std`` its standard deviation.
        bias_status: ``not_requested``, ``estimated`` or ``not_observable`` (the window cannot
            separate a bias from ``r``; the solution is then computed without one).
        crlb: ``(2, 2)`` m², the Cramér-Rao bound of this geometry evaluated at the estimate
            (with the VO noise when ``odometry`` is given, with the bias when estimated).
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
    ambiguity_chi2: float = 9.0,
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
            left out and ``bias_status == "not_observable"``.
        odometry: joint mode: ``(relative, noise)`` with ``relative`` ``(K-1, 3)`` the VO
            body-frame motions ``between(pose_k, pose_k+1)`` (x m, y m, phi rad) and ``noise``
            their ``(K-1, 3)`` sigmas or ``(K-1, 3, 3)`` covariances (e.g. the outputs of
            :func:`factors.simulate.vo_drift`). Poses become variables tied by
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
        ambiguity_chi2: a second distinct minimum whose ``2 * (cost - best cost)`` is below this
            makes the answer ``not_observable``.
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
    kernel = solver.Kernel.parse(robust)
    mode: Literal["fixed", "joint"] = "fixed" if data.relative is None else "joint"
    points, rho, sig, kf = data.points, data.rho, data.sig, data.kf
    m = len(rho)
    if m < 3:
        return _insufficient(points, m, parameterization, mode, estimate_bias)
    center = points[0]

    def problem(bias: bool) -> solver.Problem:
        return solver.Problem(
            points, rho, 1.0 / sig, center, parameterization, bias, bias_prior_sigma, kernel
        )

    bias_status: BiasStatus = "not_requested"
    notes: list[str] = []
    use_bias = False
    minima: list[_Minimum] | None = None
    if estimate_bias:
        if m >= 4:
            minima = _fixed_minima(problem(True), hypotheses, max_iterations)
            info3 = anchor_information(
                points, minima[0].station, sig, bias=True, bias_prior_sigma=bias_prior_sigma
            )
            use_bias = _bias_std(info3) <= max_bias_std
        bias_status = "estimated" if use_bias else "not_observable"
        if not use_bias:
            notes.append("the range bias is not separable from r in this window; solved without")
    prob = problem(use_bias)
    if not use_bias:
        minima = _fixed_minima(prob, hypotheses, max_iterations)
    assert minima is not None

    if mode == "joint":
        assert data.poses0 is not None and data.relative is not None and data.noise is not None
        poses0, odo_noise = data.poses0, data.noise
        refined = [
            solve_graph(
                poses0,
                kf,
                rho,
                sig,
                _polar_about(poses0[kf[0], :2], mn.station),
                kernel,
                relative=data.relative,
                odometry_noise=odo_noise,
                bias0=float(mn.theta[2]) if use_bias else None,
                bias_prior_sigma=bias_prior_sigma,
                max_iterations=max_iterations,
            )
            for mn in minima[:2]
        ]
        refined.sort(key=lambda j: j.cost)
        best = refined[0]
        cands = np.array([j.station for j in refined])
        costs = np.array([j.cost for j in refined])
        position, covariance, polar = best.station, best.covariance, best.zeta
        poses_out: np.ndarray | None = best.poses
        center_out = best.poses[kf[0], :2]
        bias_val, bias_var = best.bias, best.bias_variance
        converged, iterations, cost = best.converged, best.iterations, best.cost
        crlb = anchor_crlb(
            best.poses,
            position,
            sig,
            keyframes=kf,
            odometry_cov=odo_noise,
            bias=use_bias,
            bias_prior_sigma=bias_prior_sigma,
        )
    else:
        top = minima[0]
        cands = np.array([mn.station for mn in minima])
        costs = np.array([mn.cost for mn in minima])
        position = top.station
        cov_theta = solver.covariance(prob, top.theta)
        jac = solver.station_jacobian(prob, top.theta)
        covariance = jac @ cov_theta @ jac.T if np.all(np.isfinite(cov_theta)) else _INF22
        polar = _polar_about(center, position)
        poses_out, center_out = None, center
        bias_val = float(top.theta[2]) if use_bias else None
        bias_var = float(cov_theta[2, 2]) if use_bias else None
        converged, iterations, cost = top.converged, top.iterations, top.cost
        crlb = anchor_crlb(points, position, sig, bias=use_bias, bias_prior_sigma=bias_prior_sigma)

    status: Status = "ok"
    by_cost = np.argsort(costs, kind="stable")
    if len(costs) > 1 and 2.0 * (costs[by_cost[1]] - costs[by_cost[0]]) < ambiguity_chi2:
        status = "not_observable"
        notes.append(
            "two minima (the station and its mirror image across the motion) fit the ranges "
            f"equally well (delta chi2 = {2.0 * (costs[by_cost[1]] - costs[by_cost[0]]):.3g})"
        )
    distance = max(float(np.linalg.norm(position - center_out)), 1e-9)
    spread = (
        float(np.sqrt(np.max(np.linalg.eigvalsh(crlb)))) if np.all(np.isfinite(crlb)) else np.inf
    )
    if not np.isfinite(spread) or spread / distance > max_azimuth_std:
        status = "not_observable"
        notes.append(
            "the information is near singular (too little or straight-line motion): azimuth std "
            f"{spread / distance:.3g} rad"
        )
    ok = status == "ok"
    if not ok:
        # the two best minima (the station and its mirror image when the motion is straight)
        cands, costs = cands[by_cost[:2]], costs[by_cost[:2]]
    return AnchorEstimate(
        position=position if ok else _NAN2.copy(),
        covariance=0.5 * (covariance + covariance.T) if ok else _NAN22.copy(),
        polar=polar,
        center=center_out,
        converged=bool(converged and ok),
        status=status,
        cost=cost,
        n_used=m,
        bias=bias_val if use_bias else None,
        bias_std=float(np.sqrt(bias_var)) if use_bias and bias_var is not None else None,
        bias_status=bias_status,
        crlb=crlb,
        candidates=cands,
        candidate_costs=costs,
        parameterization=parameterization,
        mode=mode,
        poses=poses_out,
        iterations=iterations,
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
