"""Batch optimisers for graphs holding Python factors, driven from Python over C++ linear algebra.

GTSAM's own optimisers hand a ``CustomFactor`` a ``Values`` that Python does not hold, and
pybind11 then copies the whole ``Values`` for every factor call, so a Python factor costs O(N)
per call and a linearisation O(N^2). Here the nonlinear loop runs in Python on a ``Values``
Python holds: ``graph.linearize(values)`` and the sparse elimination stay in C++ and each
factor call is O(1). The iterations follow GTSAM's Gauss-Newton, Levenberg-Marquardt (default
parameters) and Powell Dogleg optimisers, so the answers agree with theirs to the convergence
tolerance.

For LM and Gauss-Newton, a graph whose ``SingleRangeFactor``s and ``PlanarOdometryFactor``s are
alive is linearised vectorised instead (:mod:`~singlelink.factors.vectorized`): the same
iterations on the same linear system, without a Python call per factor. "Alive" means that
``graph.at(i)`` still returns our Python object: always in a
:class:`~singlelink.factors.FactorGraph`; in a plain ``gtsam.NonlinearFactorGraph`` only while
the caller keeps a reference to each factor (otherwise pybind11 hands back a bare
``CustomFactor``, and :func:`optimize` warns with :class:`SlowPathWarning`).
:attr:`OptimizeResult.path` says which path ran.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from math import sqrt
from typing import Any, Literal

import gtsam
import numpy as np

from singlelink.factors.vectorized import MIN_FACTORS, build_system

Method = Literal["lm", "gn", "dogleg"]
Path = Literal["vectorized", "gtsam"]


class SlowPathWarning(RuntimeWarning):
    """:func:`optimize` linearises many Python factors one pybind11 call each, because their
    Python objects are gone (a plain ``gtsam.NonlinearFactorGraph`` does not keep them)."""


@dataclass(frozen=True)
class OptimizeResult:
    """What :func:`optimize` found.

    Attributes:
        values: the estimate (a new ``gtsam.Values``).
        error: the graph's error ``0.5 sum ||whitened residual||^2`` at ``values``.
        initial_error: the error at the initial values.
        iterations: nonlinear iterations run (linearisations).
        converged: True when the relative or absolute decrease fell below its tolerance.
        path: ``"vectorized"`` when our range and odometry factors were linearised in numpy
            (:mod:`~singlelink.factors.vectorized`), ``"gtsam"`` when every factor went through
            ``graph.linearize``.
    """

    values: gtsam.Values
    error: float
    initial_error: float
    iterations: int
    converged: bool
    path: Path = "gtsam"


def _converged(
    current: float, new: float, relative_tol: float, absolute_tol: float, error_tol: float
) -> bool:
    """GTSAM's ``checkConvergence``."""
    if new <= error_tol:
        return True
    decrease = current - new
    relative = decrease / current if current > 0.0 else 0.0
    return relative <= relative_tol or decrease <= absolute_tol


def optimize(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    method: Method = "lm",
    *,
    max_iterations: int = 100,
    relative_error_tol: float = 1e-5,
    absolute_error_tol: float = 1e-5,
    error_tol: float = 0.0,
    lambda_initial: float = 1e-5,
    lambda_factor: float = 10.0,
    lambda_upper_bound: float = 1e5,
    delta_initial: float = 1.0,
    ordering: gtsam.Ordering | None = None,
    vectorize: bool | None = None,
) -> OptimizeResult:
    """Optimise ``graph`` from ``initial`` with Levenberg-Marquardt, Gauss-Newton or Dogleg.

    Works for any ``gtsam.NonlinearFactorGraph`` (C++ factors, ``CustomFactor``s, ours) and is
    the fast way to solve graphs that hold Python factors. Parameters mirror GTSAM's
    ``LevenbergMarquardtParams`` / ``GaussNewtonParams`` / ``DoglegParams`` defaults
    (``delta_initial`` is the Dogleg trust-region radius in tangent units).

    ``vectorize``: ``None`` (default) linearises our range and odometry factors vectorised for
    LM and Gauss-Newton when the graph allows it and holds at least
    :data:`factors.vectorized.MIN_FACTORS` of them (:func:`factors.vectorized.build_system`),
    ``False`` never, ``True`` whenever it applies (``ValueError`` when it does not, or for
    Dogleg). ``ordering`` is the elimination ordering (default COLAMD) on either path.

    Raises:
        ValueError: unknown method, a variable of the graph missing from ``initial``, or
            ``vectorize=True`` where it does not apply.
        RuntimeError: Gauss-Newton on a singular linear system (an unconstrained variable),
            with a message naming the variable.
    """
    if method not in ("lm", "gn", "dogleg"):
        raise ValueError(f"method must be 'lm', 'gn' or 'dogleg', got {method!r}")
    missing = [k for k in graph.keyVector() if not initial.exists(k)]
    if missing:
        names = ", ".join(gtsam.DefaultKeyFormatter(k) for k in missing[:5])
        raise ValueError(f"initial values lack {len(missing)} variable(s) of the graph: {names}")
    if vectorize and method == "dogleg":
        raise ValueError("vectorize=True applies to 'lm' and 'gn', not 'dogleg'")
    tolerances = (relative_error_tol, absolute_error_tol, error_tol)
    system: Any = None
    if vectorize is not False and method in ("lm", "gn"):
        minimum = 1 if vectorize else MIN_FACTORS
        system = build_system(graph, initial, ordering, min_factors=minimum)
    if system is None and vectorize:
        raise ValueError("vectorize=True, but the graph holds none of our factors alive")
    if system is None and vectorize is None and method in ("lm", "gn"):
        _warn_orphaned(graph)
    if method == "dogleg" or system is None:
        order = ordering if ordering is not None else graph.orderingCOLAMD()
        if method == "dogleg":
            values = gtsam.Values(initial)
            error = initial_error = graph.error(values)
            values, error, iterations, converged = _dogleg_loop(
                graph,
                values,
                error,
                order,
                max_iterations=max_iterations,
                tolerances=tolerances,
                delta_initial=delta_initial,
            )
            return OptimizeResult(values, error, initial_error, iterations, converged)
        system = _GtsamSystem(graph, initial, order)
    state = system.initial_state()
    error = initial_error = system.error(state)
    loops: dict[str, Callable[..., tuple[Any, float, int, bool]]] = {
        "lm": _lm_loop,
        "gn": _gn_loop,
    }
    state, error, iterations, converged = loops[method](
        system,
        state,
        error,
        max_iterations=max_iterations,
        tolerances=tolerances,
        lambdas=(lambda_initial, lambda_factor, lambda_upper_bound),
    )
    path: Path = "gtsam" if isinstance(system, _GtsamSystem) else "vectorized"
    return OptimizeResult(system.values(state), error, initial_error, iterations, converged, path)


def _warn_orphaned(graph: gtsam.NonlinearFactorGraph) -> None:
    """Warn when the graph holds many bare ``CustomFactor``s: Python factors (ours among them,
    perhaps) whose objects are gone, so each linearisation is a Python call per factor."""
    orphans = sum(type(graph.at(i)) is gtsam.CustomFactor for i in range(graph.size()))
    if orphans >= MIN_FACTORS:
        warnings.warn(
            f"optimize: {orphans} CustomFactors of this graph have no live Python object (a "
            "plain gtsam.NonlinearFactorGraph does not keep them), so each is linearised by a "
            "Python call; build the graph in singlelink.factors.FactorGraph, or keep the "
            "factors referenced, for the vectorised path",
            SlowPathWarning,
            stacklevel=3,
        )


class _GtsamLinear:
    """GTSAM's linearised graph, damped and eliminated in C++."""

    def __init__(self, linear: gtsam.GaussianFactorGraph, system: _GtsamSystem) -> None:
        self.linear = linear
        self.system = system
        self.error0 = linear.error(system.zero)

    def error(self, delta: gtsam.VectorValues) -> float:
        return self.linear.error(delta)

    def solve(self, lam: float) -> gtsam.VectorValues | None:
        """The step damped by ``lam`` (None when singular); ``lam == 0`` raises GTSAM's error
        naming the unconstrained variable."""
        if lam == 0.0:
            return self.linear.optimize(self.system.order)
        damped = self.linear.clone()
        damped.push_back(self.system.damping(lam))
        try:
            return damped.optimize(self.system.order)
        except RuntimeError:
            return None


class _GtsamSystem:
    """A graph linearised by GTSAM on a ``Values`` that Python holds, so that each Python
    factor's call gets that ``Values`` without a copy."""

    def __init__(
        self, graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, order: gtsam.Ordering
    ) -> None:
        self.graph = graph
        self.initial = initial
        self.order = order
        self.damping = _Damping(initial)
        self.zero = initial.zeroVectors()

    def initial_state(self) -> gtsam.Values:
        return gtsam.Values(self.initial)

    def error(self, values: gtsam.Values) -> float:
        return self.graph.error(values)

    def linearize(self, values: gtsam.Values) -> _GtsamLinear:
        return _GtsamLinear(self.graph.linearize(values), self)

    def retract(self, values: gtsam.Values, delta: gtsam.VectorValues) -> gtsam.Values:
        return values.retract(delta)

    def values(self, values: gtsam.Values) -> gtsam.Values:
        return values


def _gn_loop(system, state, error, *, max_iterations, tolerances, **_):
    converged = error <= tolerances[2]
    iterations = 0
    while not converged and iterations < max_iterations:
        linear = system.linearize(state)
        delta = linear.solve(0.0)
        if delta is None:
            names = ", ".join(gtsam.DefaultKeyFormatter(k) for k in linear.unconstrained()[:5])
            detail = f": unconstrained variable(s) {names}" if names else " (ill-conditioned)"
            raise RuntimeError(f"singular linear system{detail}")
        state = system.retract(state, delta)
        new_error = system.error(state)
        iterations += 1
        converged = _converged(error, new_error, *tolerances)
        error = new_error
    return state, error, iterations, converged


class _Damping:
    """LM damping ``sqrt(lambda) I`` per variable, built once per lambda (LM's lambdas are a
    geometric ladder, so a few graphs serve the whole run)."""

    def __init__(self, values: gtsam.Values) -> None:
        zero = values.zeroVectors()
        self._dims = [(k, zero.at(k).shape[0]) for k in values.keys()]
        self._cache: dict[float, gtsam.GaussianFactorGraph] = {}

    def __call__(self, lam: float) -> gtsam.GaussianFactorGraph:
        damping = self._cache.get(lam)
        if damping is None:
            damping = gtsam.GaussianFactorGraph()
            blocks = {
                dim: (sqrt(lam) * np.eye(dim), np.zeros(dim), gtsam.noiseModel.Unit.Create(dim))
                for dim in {d for _, d in self._dims}
            }
            for key, dim in self._dims:
                damping.push_back(gtsam.JacobianFactor(key, *blocks[dim]))
            self._cache[lam] = damping
        return damping


def _lm_loop(system, state, error, *, max_iterations, tolerances, lambdas, **_):
    """GTSAM's LM with default parameters: fixed lambda factor, model fidelity 1e-3."""
    lam, factor, upper = lambdas
    converged = error <= tolerances[2]
    iterations = 0
    while not converged and iterations < max_iterations:
        linear = system.linearize(state)
        iterations += 1
        while True:
            delta = linear.solve(lam)
            if delta is not None:
                new_state = system.retract(state, delta)
                new_error = system.error(new_state)
                model_decrease = linear.error0 - linear.error(delta)
                fidelity = (error - new_error) / model_decrease if model_decrease > 0 else -1.0
                if model_decrease > 0 and fidelity >= 1e-3 and new_error <= error:
                    lam = max(lam / factor, 0.0)
                    converged = _converged(error, new_error, *tolerances)
                    state, error = new_state, new_error
                    break
            if lam >= upper:
                # no step decreases the error any more: a minimum to numerical precision
                return state, error, iterations, True
            lam *= factor
    return state, error, iterations, converged


def _dogleg_step(
    gn: gtsam.VectorValues, sd: gtsam.VectorValues, delta: float
) -> gtsam.VectorValues:
    """Powell's dogleg point inside a trust region of radius ``delta``."""
    gn_norm = gn.norm()
    if gn_norm <= delta:
        return gn
    sd_norm = sd.norm()
    if sd_norm >= delta:
        return sd.scale(delta / sd_norm)
    # the point on the segment sd -> gn at distance delta: ||sd + tau (gn - sd)|| = delta
    diff = gn.subtract(sd)
    a = diff.dot(diff)
    b = 2.0 * sd.dot(diff)
    c = sd.dot(sd) - delta * delta
    tau = (-b + sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a)
    return sd.add(diff.scale(tau))


def _dogleg_loop(graph, values, error, order, *, max_iterations, tolerances, delta_initial, **_):
    """Powell's dogleg with GTSAM's trust-region rules (grow x2 or to 3|dx|, shrink x0.5)."""
    delta = delta_initial
    converged = error <= tolerances[2]
    iterations = 0
    while not converged and iterations < max_iterations:
        linear = graph.linearize(values)
        iterations += 1
        gn = linear.optimize(order)
        sd = linear.optimizeGradientSearch()
        linear_error0 = linear.error(values.zeroVectors())
        while True:
            dx = _dogleg_step(gn, sd, delta)
            new_values = values.retract(dx)
            new_error = graph.error(new_values)
            model_decrease = linear_error0 - linear.error(dx)
            rho = (error - new_error) / model_decrease if model_decrease > 0 else -1.0
            step_norm = dx.norm()
            if rho >= 0.75:
                delta = max(delta, 3.0 * step_norm)
            elif rho < 0.25:
                delta = 0.5 * delta
            if rho >= 0.0 and new_error <= error:
                converged = _converged(error, new_error, *tolerances)
                values, error = new_values, new_error
                break
            if delta < 1e-12:
                return values, error, iterations, True
    return values, error, iterations, converged
