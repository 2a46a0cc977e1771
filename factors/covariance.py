"""The covariance of a least-squares solution: joint marginals of any variables.

``gtsam.Marginals`` (sparse Cholesky of the information matrix) is the fast path. It refuses
systems that are well posed but badly conditioned (e.g. VO steps known to a millimetre beside a
motion bridged over a loss with metres of uncertainty, condition ~1e12); those are inverted
densely by an eigen-decomposition, up to ``DENSE_MARGINALS_MAX`` dimensions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gtsam
import numpy as np

DENSE_MARGINALS_MAX = 3000  # variables' total dimension up to which the dense fallback runs


Joint = Callable[[Sequence[int]], np.ndarray]


def solution_covariance(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> Joint | None:
    """keys -> their joint marginal covariance at ``values`` (the keys' tangent dimensions, in
    the given order).

    ``gtsam.Marginals`` (sparse Cholesky) refuses systems that are well posed but badly
    conditioned, e.g. VO steps known to a millimetre beside a motion bridged over a loss with
    metres of uncertainty (condition ~1e12). Then the information matrix is inverted densely
    (:func:`dense_covariance`); ``None`` when neither works (a direction the data do not
    determine: not observable).
    """
    try:
        marginals = gtsam.Marginals(graph, values)
    except RuntimeError:
        return dense_covariance(graph, values)

    def joint(keys: Sequence[int]) -> np.ndarray:
        if len(keys) == 1:
            return np.asarray(marginals.marginalCovariance(keys[0]))
        jm = marginals.jointMarginalCovariance(gtsam.KeyVector(list(keys)))
        return np.block([[jm.at(a, b) for b in keys] for a in keys])

    return joint


def dense_covariance(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values
) -> Callable[[Sequence[int]], np.ndarray] | None:
    """keys -> their joint covariance (tangent dimensions, in the given order) from a dense
    eigen-decomposition of the information matrix; ``None`` above ``DENSE_MARGINALS_MAX`` or
    for a singular one."""
    size = {int(k): int(d) for k, d in values.dims().items()}
    keys = list(size)
    if sum(size.values()) > DENSE_MARGINALS_MAX:
        return None
    ordering = gtsam.Ordering()
    for k in keys:
        ordering.push_back(k)
    a, _ = graph.linearize(values).jacobian(ordering)
    w, v = np.linalg.eigh(a.T @ a)
    if w[0] <= w[-1] * 1e-15:
        return None
    cov = (v / w) @ v.T
    ends = np.cumsum([size[k] for k in keys])
    start = {k: int(e) - size[k] for k, e in zip(keys, ends, strict=True)}

    def joint(ks: Sequence[int]) -> np.ndarray:
        idx = np.concatenate([np.arange(start[k], start[k] + size[k]) for k in ks])
        return cov[np.ix_(idx, idx)].copy()

    return joint
