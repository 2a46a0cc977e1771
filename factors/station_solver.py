"""The estimator of :mod:`factors.station_survey`: one station's position in W, range offset
and scale from many sessions' ranges, by Levenberg-Marquardt with each session's common error
``delta_s`` eliminated (Schur complement), O(ranges + sessions) a solve.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from singlelink.factors.robust import HUBER_K, Kernel, huber_consistency

if TYPE_CHECKING:
    from singlelink.factors.station_survey import StationObservations

#: metres: zero-mean prior on a station's range offset (a radio errs by a few metres at most)
OFFSET_PRIOR_SIGMA = 2.0
#: zero-mean prior on a station's range scale error (0.1 = 10 %; the Plaza radios read ~7 % long)
SCALE_PRIOR_SIGMA = 0.1
HYPOTHESES = 8  # initial azimuths about the positions' centre
#: 1/m^2: a known position's prior (0.1 mm), with which only the radio is estimated
_KNOWN_INFO = 1e8


@dataclass(frozen=True)
class Solution:
    theta: np.ndarray  # (4,) p_x, p_y, b, k
    delta: np.ndarray  # (S, 2)
    cost: float  # 0.5 sum loss + priors
    covariance: np.ndarray | None  # (4, 4) of theta, the deltas eliminated
    chi2: float  # sum of the squared whitened range residuals (robust weights applied)


@dataclass(frozen=True)
class Problem:
    x: np.ndarray  # (M, 2) positions
    rho: np.ndarray  # (M,)
    sigma: np.ndarray  # (M,)
    session: np.ndarray  # (M,) index into the sessions
    info: np.ndarray  # (S, 2, 2) inverse of each session's common covariance
    kernel: Kernel
    known: np.ndarray | None = None  # (2,) the station's position held (an exact survey)

    @property
    def m(self) -> int:
        return len(self.rho)

    @classmethod
    def of(cls, obs: Sequence[StationObservations], kernel: Kernel) -> Problem:
        x = np.concatenate([o.positions_w for o in obs]).reshape(-1, 2) if obs else np.zeros((0, 2))
        rho = np.concatenate([o.ranges for o in obs]) if obs else np.zeros(0)
        sig = np.concatenate([o.sigmas for o in obs]) if obs else np.zeros(0)
        sess = (
            np.concatenate([np.full(len(o.ranges), i) for i, o in enumerate(obs)])
            if obs
            else np.zeros(0, dtype=int)
        )
        floor = 1e-6 * np.eye(2)  # a session given as exact keeps a (tiny) common error
        info = np.array([np.linalg.inv(o.common_covariance_w + floor) for o in obs]).reshape(
            -1, 2, 2
        )
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(rho)) and np.all(sig > 0)):
            raise ValueError("survey_station: non-finite positions or ranges, or sigmas <= 0")
        return cls(x, rho, sig, sess.astype(int), info, kernel)

    def starts(self) -> list[np.ndarray]:
        """Initial ``p`` at ``HYPOTHESES`` azimuths about the positions' centre, at the
        median range."""
        centre = self.x.mean(axis=0)
        r = float(np.median(self.rho))
        az = 2.0 * np.pi * np.arange(HYPOTHESES) / HYPOTHESES
        return [centre + r * np.array([np.cos(a), np.sin(a)]) for a in az]

    def residuals(self, theta: np.ndarray, delta: np.ndarray):
        d = self.x + delta[self.session] - theta[:2]
        n = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        e = ((1.0 + theta[3]) * n + theta[2] - self.rho) / self.sigma
        return e, d / n[:, None], n

    def cost(self, theta: np.ndarray, delta: np.ndarray) -> float:
        e, _, _ = self.residuals(theta, delta)
        priors = (theta[2] / OFFSET_PRIOR_SIGMA) ** 2 + (theta[3] / SCALE_PRIOR_SIGMA) ** 2
        if self.known is not None:
            priors += _KNOWN_INFO * float(np.sum((theta[:2] - self.known) ** 2))
        deltas = np.einsum("si,sij,sj->", delta, self.info, delta)
        return float(np.sum(self.kernel.loss(e)) + 0.5 * (priors + deltas))

    def normal_equations(self, theta: np.ndarray, delta: np.ndarray):
        """The Gauss-Newton system with the deltas eliminated: ``(H, g)`` for theta (4) and
        per session ``(H_ss^-1, H_gs, g_s)`` to back-substitute."""
        e, u, n = self.residuals(theta, delta)
        w = self.kernel.weight(e)
        inv = 1.0 / self.sigma
        gain = 1.0 + theta[3]
        jg = np.column_stack([-gain * u * inv[:, None], inv, n * inv])  # (M, 4)
        jl = gain * u * inv[:, None]  # (M, 2)
        s = len(self.info)
        h_gg = (jg * w[:, None]).T @ jg + np.diag(
            [0, 0, OFFSET_PRIOR_SIGMA**-2, SCALE_PRIOR_SIGMA**-2]
        )
        g_g = -(jg * (w * e)[:, None]).sum(axis=0) - np.array(
            [0.0, 0.0, theta[2] / OFFSET_PRIOR_SIGMA**2, theta[3] / SCALE_PRIOR_SIGMA**2]
        )
        if self.known is not None:
            h_gg[:2, :2] += _KNOWN_INFO * np.eye(2)
            g_g[:2] -= _KNOWN_INFO * (theta[:2] - self.known)
        h_ss = self.info.copy()
        np.add.at(h_ss, self.session, np.einsum("mi,mj->mij", jl * w[:, None], jl))
        h_gs = np.zeros((s, 4, 2))
        np.add.at(h_gs, self.session, np.einsum("mi,mj->mij", jg * w[:, None], jl))
        g_s = -np.einsum("sij,sj->si", self.info, delta)
        np.add.at(g_s, self.session, -jl * (w * e)[:, None])
        h_inv = np.linalg.inv(h_ss)
        reduced = h_gg - np.einsum("sai,sij,sbj->ab", h_gs, h_inv, h_gs)
        rhs = g_g - np.einsum("sai,sij,sj->a", h_gs, h_inv, g_s)
        return reduced, rhs, (h_inv, h_gs, g_s)

    def solve(self, start: np.ndarray, iterations: int = 100) -> Solution:
        """Levenberg-Marquardt from ``p = start``, ``b = k = delta = 0``."""
        theta = np.array([start[0], start[1], 0.0, 0.0])
        delta = np.zeros((len(self.info), 2))
        cost, lam = self.cost(theta, delta), 1e-3
        for _ in range(iterations):
            reduced, rhs, (h_inv, h_gs, g_s) = self.normal_equations(theta, delta)
            damped = reduced + lam * np.diag(np.maximum(np.diag(reduced), 1e-9))
            try:
                step = np.linalg.solve(damped, rhs)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            d_delta = np.einsum("sij,sj->si", h_inv, g_s - np.einsum("sai,a->si", h_gs, step))
            new_theta, new_delta = theta + step, delta + d_delta
            new_cost = self.cost(new_theta, new_delta)
            if new_cost < cost:
                done = cost - new_cost < 1e-10 * max(cost, 1.0) and np.linalg.norm(step) < 1e-7
                theta, delta, cost, lam = new_theta, new_delta, new_cost, max(lam / 10.0, 1e-9)
                if done:
                    break
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        reduced, _, _ = self.normal_equations(theta, delta)
        cov: np.ndarray | None = None
        try:
            inv = np.linalg.inv(reduced)
            cov = inv if np.all(np.isfinite(inv)) and np.linalg.eigvalsh(inv)[0] > 0 else None
        except np.linalg.LinAlgError:
            pass  # singular: a direction the ranges do not determine
        e, _, _ = self.residuals(theta, delta)
        chi2 = float(np.sum(self.kernel.weight(e) * e * e))
        return Solution(theta, delta, cost, cov, chi2)

    def variance_factor(self, sol: Solution) -> float:
        """The ranges' variance factor: robust chi2 over the redundancy (ranges minus the
        station's four parameters, two with its position known), divided by the kernel's
        consistency."""
        c = huber_consistency(HUBER_K) if self.kernel.name == "huber" else 1.0
        return float(sol.chi2 / max(self.m - (2 if self.known is not None else 4), 1) / c)
