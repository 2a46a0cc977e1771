"""GTSAM's whitened linearisation of a solved graph, as sparse numpy, with a solver for its
information matrix: what the variance components (:mod:`factors.noise_calibration`) and the
fault tests (:mod:`factors.fault_detection`) are computed from.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

from singlelink.factors.vectorized import build_system

Solver = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class FactorRows:
    """Some rows of some factors: row ``dims`` (indices within each factor's error vector) of
    each factor index in ``factors``. A group of a variance component that is one part of a
    factor, such as the heading row of every VO factor."""

    factors: Sequence[int] | np.ndarray
    dims: tuple[int, ...]


#: a group of rows: factor indices (all their rows), or :class:`FactorRows`
RowSelection = Iterable[int] | FactorRows


@dataclass(frozen=True)
class WhitenedSystem:
    """``A dx = b`` of a graph linearised at its solution, every factor whitened (and robustly
    reweighted: GTSAM's ``WhitenSystem``), so that ``b = -e`` is minus the whitened error.

    Attributes:
        a: (rows, unknowns) sparse whitened Jacobian, columns in GTSAM's key order.
        b: (rows,) minus the whitened errors.
        starts: (factors + 1,) the first row of each factor (factor ``i`` holds rows
            ``starts[i]:starts[i + 1]``).
        solve: ``x -> N^-1 x`` for the information matrix ``N = A^T A`` (x: (unknowns,) or
            (unknowns, n)).
        logdet: ``log det N`` (NaN when not computed).
        trace: ``R -> tr(R N^-1 R^T)`` for sparse rows ``R`` (m, unknowns), the leverage of
            those rows (None: not provided; ``solve`` column by column then).
        columns: GTSAM key -> its first column (keys in sorted order; empty when not known).
    """

    a: sparse.csr_matrix
    b: np.ndarray
    starts: np.ndarray
    solve: Solver
    logdet: float = float("nan")
    trace: Callable[[sparse.csr_matrix], float] | None = None
    columns: Mapping[int, int] = field(default_factory=dict)

    @property
    def unknowns(self) -> int:
        return int(self.a.shape[1])

    def rows(self, selection: RowSelection) -> np.ndarray:
        """The row indices of the given factor indices (or :class:`FactorRows`), in order."""
        if isinstance(selection, FactorRows):
            k = np.asarray(selection.factors, dtype=np.int64)
            first = self.starts[k]
            if len(k) and max(selection.dims) >= int(np.min(self.starts[k + 1] - first)):
                raise ValueError(f"rows {selection.dims} beyond a factor's error vector")
            return (first[:, None] + np.asarray(selection.dims, dtype=np.int64)).ravel()
        parts = [np.arange(self.starts[k], self.starts[k + 1]) for k in selection]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def whitened_system(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values
) -> WhitenedSystem | None:
    """:class:`WhitenedSystem` of ``graph`` at ``values``; None when the information matrix is
    singular (a direction no factor determines).

    Our range and odometry factors are linearised vectorised (:func:`factors.vectorized.
    build_system`, as the optimiser does) when the graph keeps their Python objects and holds
    every variable of ``values``; GTSAM linearises the rest, and everything otherwise. The two
    give the same system (columns in key order, rows in factor order)."""
    keys = sorted(int(k) for k in graph.keyVector())
    vectorized = None
    if len(keys) == values.size():
        ordering = gtsam.Ordering()
        for k in keys:
            ordering.push_back(k)
        vectorized = build_system(graph, values, ordering)
    if vectorized is None:
        return _gtsam_system(graph, values)
    lin = vectorized.linearize(vectorized.initial_state())
    order, starts = vectorized.graph_rows()
    a, b = lin.jac[order], lin.rhs[order]
    factor = spd_factor(sparse.csc_matrix(a.T @ a))
    if factor is None:
        return None
    return WhitenedSystem(a, b, starts, *factor, columns=dict(vectorized.layout.offset))


def _gtsam_system(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> WhitenedSystem | None:
    lin = graph.linearize(values)
    i, j, x = lin.sparseJacobian_()
    rows, cols = i.astype(np.int64) - 1, j.astype(np.int64) - 1
    n_col = int(sum(values.dims().values()))
    dims = np.array([graph.at(k).dim() for k in range(graph.size())], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(dims)])
    rhs = cols == n_col  # the augmented column: b
    a = sparse.csr_matrix((x[~rhs], (rows[~rhs], cols[~rhs])), shape=(int(starts[-1]), n_col))
    b = np.zeros(int(starts[-1]))
    b[rows[rhs]] = x[rhs]
    factor = spd_factor(sparse.csc_matrix(a.T @ a))
    if factor is None:
        return None
    ordered = sorted(int(k) for k in graph.keyVector())
    sizes = values.dims()
    first = np.cumsum([0] + [int(sizes[k]) for k in ordered])[:-1].tolist()
    return WhitenedSystem(a, b, starts, *factor, columns=dict(zip(ordered, first, strict=True)))


def spd_factor(
    n: sparse.csc_matrix,
) -> tuple[Solver, float, Callable[[sparse.csr_matrix], float]] | None:
    """``(solver, log det n, trace)`` of the symmetric positive definite ``n`` (``trace``:
    ``R -> tr(R n^-1 R^T)``, :class:`WhitenedSystem`): sparse LU without pivoting, the dense
    columns (the bias and scale, tied to every range) eliminated last so that the chain of
    poses keeps its band; None when ``n`` is singular."""
    size = n.shape[0]
    dense = np.flatnonzero(np.diff(n.indptr) > max(64, size // 50))
    perm = np.concatenate([np.setdiff1d(np.arange(size), dense), dense])
    try:
        lu = splu(
            n[perm][:, perm].tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )  # fmt: skip
    except RuntimeError:
        return None
    inverse = np.argsort(perm)

    def solve(rhs: np.ndarray) -> np.ndarray:
        return lu.solve(rhs[perm])[inverse]

    def trace(rows: sparse.csr_matrix) -> float:
        # R^T laid out in the factor's order at once, and R's nonzeros read back from the
        # solution: no dense copies of R and no permutations of the (unknowns, m) solution
        c = sparse.coo_matrix(rows)
        rhs = np.zeros((size, rows.shape[0]), order="F")
        rhs[inverse[c.col], c.row] = c.data
        return float(np.sum(c.data * lu.solve(rhs)[inverse[c.col], c.row]))

    # no pivoting: L has a unit diagonal and det n = prod diag(U)
    return solve, float(np.sum(np.log(np.abs(lu.U.diagonal())))), trace
