"""Vectorised linearisation of a graph's range and odometry factors, for the batch optimisers.

A Python factor costs a C++-to-Python call per linearisation (about 7 µs, measured), which
makes a batch solve of a long drive several times slower than the same graph of GTSAM's C++
factors. Here the graph's :class:`~factors.SingleRangeFactor` and
:class:`~factors.PlanarOdometryFactor` are gathered into arrays once, and every iteration
linearises all of them in a few numpy passes; the graph's other factors (GTSAM's own,
:class:`~factors.PolarAnchorFactor`, any ``CustomFactor``) are linearised by GTSAM and joined
to them through ``GaussianFactorGraph.sparseJacobian_``. The normal equations are solved by
SciPy's sparse LU. :func:`factors.optimize` uses this for Levenberg-Marquardt and Gauss-Newton
whenever it applies (:func:`build_system`); the iterations are the same as on the GTSAM path.

Only factors whose Python objects are alive are recognised: ``graph.at(i)`` returns our class
while the object lives, and a plain ``CustomFactor`` once it is gone. Build graphs with
:class:`FactorGraph`, which keeps them, or keep the factors yourself.

Supported noise models: Gaussian ones (``Isotropic``, ``Diagonal``, ``Unit``, full
``Gaussian``) and ``Robust`` with a Huber or Cauchy estimator over one of them; a factor with
another model is left to GTSAM. Variables must be ``Pose2`` or vectors (``Point2``, ``Vector``);
otherwise the graph is not vectorised at all.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from singlelink.factors._checks import picklable_noise
from singlelink.factors.planar_odometry import _SMALL_ANGLE, PlanarOdometryFactor
from singlelink.factors.robust import Kernel
from singlelink.factors.se2 import expmap_compose, logmap_between, wrap_angle
from singlelink.factors.single_range import _DEGENERATE_RANGE, SingleRangeFactor

_add = gtsam.NonlinearFactorGraph.add  # bound once: add is called per factor


class FactorGraph(gtsam.NonlinearFactorGraph):
    """A ``gtsam.NonlinearFactorGraph`` that keeps the Python objects of the factors added to
    it, so that :func:`~singlelink.factors.optimize` can linearise our factors vectorised. Use it
    exactly like a ``NonlinearFactorGraph``.

    It pickles (``pickle``, ``copy.deepcopy``, multiprocessing): our factors by their
    constructor arguments, GTSAM's own factors by GTSAM's serialisation. ``graph.serialize()``
    (GTSAM's Boost text format) cannot hold a ``CustomFactor``, ours included; use pickle.
    """

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        factors = []
        for i in range(self.size()):
            f = self.at(i)
            if type(f) is gtsam.CustomFactor:
                raise TypeError(
                    f"factor {i} is a CustomFactor without its Python object; it cannot be pickled"
                )
            if isinstance(f, gtsam.NoiseModelFactor) and not isinstance(f, gtsam.CustomFactor):
                picklable_noise(f.noiseModel(), f"factor {i} ({type(f).__name__})")
            factors.append(f)
        return (_graph_of, (factors,))

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self._held: list[Any] = []

    def add(self, factor: Any, *args: Any) -> None:
        _add(self, factor, *args)
        if not args:
            self._held.append(factor)

    def push_back(self, other: Any) -> None:
        super().push_back(other)
        if isinstance(other, FactorGraph):
            self._held.extend(other._held)
        elif isinstance(other, gtsam.NonlinearFactor):
            self._held.append(other)


def _graph_of(factors: list[Any]) -> FactorGraph:
    """The :class:`FactorGraph` of ``factors`` in order (unpickling; removed slots are not
    kept)."""
    graph = FactorGraph()
    for f in factors:
        if f is not None:
            graph.add(f)
    return graph


@dataclass(frozen=True)
class _Noise:
    """A noise model as arrays: square-root information ``R`` (d, d) and a robust kernel."""

    R: np.ndarray
    kernel: str  # "gaussian", "huber" or "cauchy"
    k: float


def _parse_noise(noise: gtsam.noiseModel.Base) -> _Noise | None:
    """The model's whitening and kernel, or ``None`` when it is not one we reproduce."""
    kernel, k = "gaussian", 0.0
    if isinstance(noise, gtsam.noiseModel.Robust):
        estimator = noise.robust()
        if isinstance(estimator, gtsam.noiseModel.mEstimator.Huber):
            # weight(e) = k / |e| beyond the core
            kernel, k = "huber", float(estimator.weight(1e6) * 1e6)
        elif isinstance(estimator, gtsam.noiseModel.mEstimator.Cauchy):
            w = float(estimator.weight(1.0))  # k^2 / (k^2 + 1)
            kernel, k = "cauchy", float(np.sqrt(w / (1.0 - w)))
        else:
            return None
        noise = noise.noise()
    if not isinstance(noise, gtsam.noiseModel.Gaussian) or noise.isConstrained():
        return None
    return _Noise(np.asarray(noise.R(), dtype=float), kernel, k)


class _Kernels:
    """The robust kernels of a block's factors, grouped by (kernel, width) once: per factor
    ``(sqrt weight, loss)`` of whitened-error norms, by GTSAM's rules (the system is scaled by
    ``sqrt(weight(|e|))``, the error is ``loss(|e|)``), with
    :class:`~singlelink.factors.robust.Kernel`
    doing the arithmetic."""

    def __init__(self, noises: list[_Noise]) -> None:
        groups: dict[tuple[str, float], list[int]] = {}
        for i, n in enumerate(noises):
            groups.setdefault((n.kernel, n.k), []).append(i)
        self.groups = [
            (Kernel(name, k), np.array(idx, dtype=int))  # type: ignore[arg-type]
            for (name, k), idx in groups.items()
            if name != "gaussian"
        ]

    def __call__(self, norm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = np.ones_like(norm)
        loss = 0.5 * norm * norm
        for kernel, idx in self.groups:
            w[idx] = kernel.weight(norm[idx])
            loss[idx] = kernel.loss(norm[idx])
        return np.sqrt(w), loss


class _RangeBlock:
    """All vectorised ``SingleRangeFactor``s of a graph."""

    def __init__(self, factors: list[SingleRangeFactor], noises: list[_Noise], layout: _Layout):
        self.n = len(factors)
        self.pose = np.array([layout.pose_row[f.pose_key] for f in factors], dtype=int)
        self.pose_col = layout.offset_of(f.pose_key for f in factors)
        self.bias_col = np.array([layout.column(f.bias_key) for f in factors], dtype=int)
        self.scale_col = np.array([layout.column(f.scale_key) for f in factors], dtype=int)
        self.bias = np.array([layout.vector_index(f.bias_key) for f in factors], dtype=int)
        self.scale = np.array([layout.vector_index(f.scale_key) for f in factors], dtype=int)
        self.station = np.array([f.station_xy for f in factors], dtype=float)
        self.offset = np.array([f.antenna_offset for f in factors], dtype=float)
        self.rho = np.array([f.measured for f in factors], dtype=float)
        self.inv_sigma = np.array([n.R[0, 0] for n in noises])
        self.robust = _Kernels(noises)

    def evaluate(self, state: _State, jacobians: bool):
        p = state.poses[self.pose]
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        ax, ay = self.offset[:, 0], self.offset[:, 1]
        rax, ray = c * ax - s * ay, s * ax + c * ay
        dx, dy = p[:, 0] + rax - self.station[:, 0], p[:, 1] + ray - self.station[:, 1]
        r = np.hypot(dx, dy)
        padded = np.append(state.vectors, 0.0)  # index -1: no bias / scale variable
        gain = 1.0 + padded[self.scale]
        e = (gain * r - self.rho + padded[self.bias]) * self.inv_sigma
        sqrt_w, loss = self.robust(np.abs(e))
        if not jacobians:
            return loss
        ok = r > _DEGENERATE_RANGE
        rs = np.where(ok, r, 1.0)
        ux = np.where(ok, dx / rs, c) * gain
        uy = np.where(ok, dy / rs, s) * gain
        scale = self.inv_sigma * sqrt_w
        blocks = np.column_stack([ux * c + uy * s, -ux * s + uy * c, -ux * ray + uy * rax])
        blocks *= scale[:, None]
        rows = np.arange(self.n)
        parts = [(rows[:, None], self.pose_col, blocks)]
        has_bias = self.bias_col >= 0
        if has_bias.any():
            parts.append((rows[has_bias], self.bias_col[has_bias], scale[has_bias]))
        has_scale = self.scale_col >= 0
        if has_scale.any():
            parts.append((rows[has_scale], self.scale_col[has_scale], (r * scale)[has_scale]))
        return loss, -e * sqrt_w, parts


class _OdometryBlock:
    """All vectorised ``PlanarOdometryFactor``s of a graph."""

    def __init__(
        self, factors: list[PlanarOdometryFactor], noises: list[_Noise], layout: _Layout
    ) -> None:
        self.n = len(factors)
        self.i = np.array([layout.pose_row[f.key_i] for f in factors], dtype=int)
        self.j = np.array([layout.pose_row[f.key_j] for f in factors], dtype=int)
        self.col_i = layout.offset_of(f.key_i for f in factors)
        self.col_j = layout.offset_of(f.key_j for f in factors)
        m = np.array([f.measured_xyt for f in factors], dtype=float).reshape(-1, 3)
        self.mx, self.my, self.mt = m[:, 0], m[:, 1], m[:, 2]
        self.cm, self.sm = np.cos(self.mt), np.sin(self.mt)
        self.R = np.array([n.R for n in noises]).reshape(-1, 3, 3)
        self.robust = _Kernels(noises)

    def evaluate(self, state: _State, jacobians: bool):
        pi_, pj = state.poses[self.i], state.poses[self.j]
        ti = pi_[:, 2]
        ci, si = np.cos(ti), np.sin(ti)
        dx, dy = pj[:, 0] - pi_[:, 0], pj[:, 1] - pi_[:, 1]
        hx, hy, ht = ci * dx + si * dy, -si * dx + ci * dy, pj[:, 2] - ti
        ex, ey = hx - self.mx, hy - self.my
        tx, ty = self.cm * ex + self.sm * ey, -self.sm * ex + self.cm * ey
        th = wrap_angle(ht - self.mt)
        half = 0.5 * th
        small = np.abs(th) < _SMALL_ANGLE
        hs = np.where(small, 1.0, half)
        t2 = np.tan(hs)
        alpha = np.where(small, 1.0 - th * th / 12.0, hs / t2)
        dalpha = np.where(small, -th / 6.0, 0.5 / t2 - 0.5 * hs / np.sin(hs) ** 2)
        err = np.column_stack([alpha * tx + half * ty, alpha * ty - half * tx, th])
        e = np.einsum("fab,fb->fa", self.R, err)
        sqrt_w, loss = self.robust(np.linalg.norm(e, axis=1))
        if not jacobians:
            return loss
        ce, se = np.cos(th), np.sin(th)
        a0, a1 = alpha * ce + half * se, -alpha * se + half * ce
        a2 = dalpha * tx + 0.5 * ty
        b0, b1 = -half * ce + alpha * se, half * se + alpha * ce
        b2 = dalpha * ty - 0.5 * tx
        ch, sh = np.cos(ht), np.sin(ht)
        ix, iy = -(ch * hx + sh * hy), sh * hx - ch * hy
        zero, one = np.zeros(self.n), np.ones(self.n)
        hi = np.stack(
            [
                np.column_stack([sh * a1 - ch * a0, -sh * a0 - ch * a1, a1 * ix - a0 * iy - a2]),
                np.column_stack([sh * b1 - ch * b0, -sh * b0 - ch * b1, b1 * ix - b0 * iy - b2]),
                np.column_stack([zero, zero, -one]),
            ],
            axis=1,
        )
        hj = np.stack(
            [
                np.column_stack([a0, a1, a2]),
                np.column_stack([b0, b1, b2]),
                np.column_stack([zero, zero, one]),
            ],
            axis=1,
        )
        w = self.R * sqrt_w[:, None, None]
        hi, hj = w @ hi, w @ hj
        rows = (3 * np.arange(self.n)[:, None] + np.arange(3)[None, :])[:, :, None]  # (F, 3, 1)
        parts = [(rows, self.col_i[:, None, :], hi), (rows, self.col_j[:, None, :], hj)]
        return loss, (-e * sqrt_w[:, None]).ravel(), parts


class _Layout:
    """Columns of the linear system: every variable of the graph in elimination order (so that
    the sparse factorisation needs no ordering of its own)."""

    def __init__(self, values: gtsam.Values, keys: list[int], pose_keys: set[int]) -> None:
        zero = values.zeroVectors()
        self.keys = list(keys)
        self.dims = [3 if k in pose_keys else int(zero.at(k).shape[0]) for k in self.keys]
        starts = np.concatenate([[0], np.cumsum(self.dims)]).astype(int)
        self.offset = {k: int(o) for k, o in zip(self.keys, starts[:-1], strict=True)}
        self.size = int(starts[-1])
        self.dim = dict(zip(self.keys, self.dims, strict=True))
        self.pose_keys = sorted(k for k in self.keys if k in pose_keys)  # extractPose2's order
        self.pose_row = {k: i for i, k in enumerate(self.pose_keys)}
        self.pose_cols = self.offset_of(self.pose_keys).reshape(-1, 3)
        self.vector_keys = sorted(k for k in self.keys if k not in pose_keys)
        # every vector variable's coordinates, flattened in key order, and their columns
        spans = [range(self.offset[k], self.offset[k] + self.dim[k]) for k in self.vector_keys]
        self.vector_cols = np.array([c for span in spans for c in span], dtype=int)
        starts = np.concatenate([[0], np.cumsum([self.dim[k] for k in self.vector_keys])])
        self.vector_start = {k: int(o) for k, o in zip(self.vector_keys, starts[:-1], strict=True)}

    def column(self, key: int | None) -> int:
        """The first column of a variable, -1 for ``None``."""
        return -1 if key is None else self.offset[key]

    def vector_index(self, key: int | None) -> int:
        """Where a vector variable's first coordinate sits in the flat vector state (-1: none)."""
        return -1 if key is None else self.vector_start[key]

    def offset_of(self, keys: Any) -> np.ndarray:
        """(F, 3) column indices of each key's 3 Pose2 tangent coordinates."""
        base = np.fromiter((self.offset[k] for k in keys), dtype=int)
        return base[:, None] + np.arange(3)[None, :] if len(base) else np.zeros((0, 3), int)


@dataclass
class _State:
    """The variables in arrays: Pose2s (P, 3) in layout order, every vector variable's
    coordinates flattened (V,), and a ``gtsam.Values`` of the variables that the
    GTSAM-linearised factors touch."""

    poses: np.ndarray
    vectors: np.ndarray
    rest: gtsam.Values


class VectorizedSystem:
    """A graph split into vectorised blocks and a GTSAM remainder, over one variable layout.

    The optimiser's interface: :meth:`linearize`, :meth:`retract`, :meth:`error`, and
    :meth:`values` to turn a state back into a ``gtsam.Values``.
    """

    def __init__(
        self,
        initial: gtsam.Values,
        layout: _Layout,
        ranges: _RangeBlock | None,
        odometry: _OdometryBlock | None,
        rest: gtsam.NonlinearFactorGraph,
    ) -> None:
        self.initial = initial
        self.layout = layout
        self.blocks = [b for b in (ranges, odometry) if b is not None]
        self.rest = rest
        rest_keys = sorted(set(rest.keyVector()))
        self.rest_keys = rest_keys
        # columns of the rest graph's sparse Jacobian (its keys in sorted order) -> ours
        rest_cols = [layout.offset[k] + d for k in rest_keys for d in range(layout.dim[k])]
        self.rest_cols = np.array(rest_cols, dtype=int)
        self._rows = [b.n * (3 if isinstance(b, _OdometryBlock) else 1) for b in self.blocks]
        self._rest_rows = sum(rest.at(i).dim() for i in range(rest.size()))
        self._start: _State | None = None
        self.sources: list[np.ndarray] = []  # per block, then the rest: the graph's indices

    def graph_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """``(order, starts)``: :meth:`linearize`'s rows taken in ``order`` follow the factors
        of the graph this was built from, factor ``i`` on rows ``starts[i]:starts[i + 1]``."""
        spans: dict[int, tuple[int, int]] = {}  # graph index -> (first row, rows)
        start = 0
        for block, sources in zip(self.blocks, self.sources, strict=False):
            dim = 3 if isinstance(block, _OdometryBlock) else 1
            for local, g in enumerate(sources):
                spans[int(g)] = (start + local * dim, dim)
            start += block.n * dim
        for local, g in enumerate(self.sources[-1]):
            spans[int(g)] = (start, self.rest.at(local).dim())
            start += spans[int(g)][1]
        ordered = [spans[g] for g in sorted(spans)]
        order = [np.arange(first, first + n) for first, n in ordered]
        starts = np.cumsum([0] + [n for _, n in ordered])
        return np.concatenate([*order, np.zeros(0, dtype=np.int64)]), starts.astype(np.int64)

    def initial_state(self) -> _State:
        if self._start is None:
            self._start = self._read_initial()
        return self._start

    def _read_initial(self) -> _State:
        poses = gtsam.utilities.extractPose2(self.initial).reshape(-1, 3)
        if len(poses) != len(self.layout.pose_keys):  # Values holds Pose2s the graph lacks
            poses = np.array(
                [_pose_array(self.initial.atPose2(k)) for k in self.layout.pose_keys]
            ).reshape(-1, 3)
        parts = [_vector_of(self.initial, k) for k in self.layout.vector_keys]
        vectors = np.concatenate(parts) if parts else np.zeros(0)
        rest = _subset(self.initial, self.rest_keys, set(self.layout.pose_keys))
        return _State(poses, vectors, rest)

    def error(self, state: _State) -> float:
        total = sum(float(np.sum(b.evaluate(state, False))) for b in self.blocks)
        if self.rest.size():
            total += self.rest.error(state.rest)
        return total

    def linearize(self, state: _State) -> _LinearSystem:
        rows, cols, vals, rhs = [], [], [], []
        start = 0
        for block, count in zip(self.blocks, self._rows, strict=True):
            _, b, parts = block.evaluate(state, True)
            for r, c, v in parts:  # row, column and value arrays that broadcast together
                rr, cc, vv = np.broadcast_arrays(r + start, c, v)
                rows.append(rr.ravel())
                cols.append(cc.ravel())
                vals.append(vv.ravel())
            rhs.append(b)
            start += count
        if self.rest.size():
            lin = self.rest.linearize(state.rest)
            triplets = lin.sparseJacobian_()
            i = triplets[0].astype(int) - 1
            j = triplets[1].astype(int) - 1
            v = triplets[2]
            n_rest = len(self.rest_cols)
            is_b = j == n_rest
            m_rest = self._rest_rows  # all of them, also trailing rows that are all zero
            b_rest = np.zeros(m_rest)
            b_rest[i[is_b]] = v[is_b]
            a = ~is_b
            rows.append(i[a] + start)
            cols.append(self.rest_cols[j[a]])
            vals.append(v[a])
            rhs.append(b_rest)
            start += m_rest
        jac = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(start, self.layout.size),
        )
        return _LinearSystem(jac, np.concatenate(rhs), self.layout)

    def retract(self, state: _State, delta: np.ndarray) -> _State:
        lay = self.layout
        poses = expmap_compose(state.poses, delta[lay.pose_cols])
        vectors = state.vectors + delta[lay.vector_cols]
        rest = state.rest
        if self.rest_keys:
            dv = gtsam.VectorValues()
            for k in self.rest_keys:
                dv.insert(k, delta[lay.offset[k] : lay.offset[k] + lay.dim[k]])
            rest = state.rest.retract(dv)
        return _State(poses, vectors, rest)

    def values(self, state: _State) -> gtsam.Values:
        """The state as a ``gtsam.Values`` of the initial's types (one retract of the initial)."""
        lay = self.layout
        start = self.initial_state()
        dv = gtsam.VectorValues()
        steps = logmap_between(start.poses, state.poses)
        for k, step in zip(lay.pose_keys, steps, strict=True):
            dv.insert(k, step)
        step = state.vectors - start.vectors
        for k in lay.vector_keys:
            o = lay.vector_start[k]
            dv.insert(k, step[o : o + lay.dim[k]])
        return self.initial.retract(dv)


def _pose_array(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def _vector_of(values: gtsam.Values, key: int) -> np.ndarray:
    try:
        return np.asarray(values.atVector(key), dtype=float)
    except RuntimeError:
        return np.asarray(values.atPoint2(key), dtype=float)


def _subset(values: gtsam.Values, keys: list[int], pose_keys: set[int]) -> gtsam.Values:
    """The ``keys`` of ``values`` (a copy)."""
    out = gtsam.Values()
    if all(k in pose_keys for k in keys):
        for k in keys:
            out.insert(k, values.atPose2(k))
        return out
    wanted = set(keys)
    drop = [k for k in values.keys() if k not in wanted]
    out = gtsam.Values(values)
    for k in drop:
        out.erase(k)
    return out


class _LinearSystem:
    """``J delta = b`` (whitened, robust-weighted); LM solves ``(J'J + lam I) delta = J'b``."""

    def __init__(self, jac: sp.csr_matrix, rhs: np.ndarray, layout: _Layout) -> None:
        # columns are in elimination order: factorise without reordering, SPD (no pivoting)
        self.jac = jac
        self.rhs = rhs
        self.layout = layout
        self.hessian = (jac.T @ jac).tocsc()
        self.gradient = jac.T @ rhs
        self.error0 = 0.5 * float(rhs @ rhs)

    def error(self, delta: np.ndarray) -> float:
        r = self.jac @ delta - self.rhs
        return 0.5 * float(r @ r)

    def solve(self, lam: float) -> np.ndarray | None:
        """The damped step, or ``None`` when the system is singular at this ``lam``."""
        h = self.hessian
        if lam > 0.0:
            h = h + lam * sp.identity(h.shape[0], format="csc")
        try:
            lu = spla.splu(
                h, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
            )
            delta = lu.solve(self.gradient)
        except RuntimeError:  # "Factor is exactly singular"
            return None
        return delta if np.all(np.isfinite(delta)) else None

    def unconstrained(self) -> list[int]:
        """Keys whose columns carry no information (an empty Hessian diagonal)."""
        diag = self.hessian.diagonal()
        lay = self.layout
        return [
            k for k in lay.keys if np.any(diag[lay.offset[k] : lay.offset[k] + lay.dim[k]] <= 0)
        ]


# Below this many vectorisable factors the fixed cost of the numpy and SciPy calls (about 2 ms
# a solve) exceeds what the Python calls cost (measured crossover: 30-100 factors).
MIN_FACTORS = 64


def build_system(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    ordering: gtsam.Ordering | None = None,
    min_factors: int = 1,
) -> VectorizedSystem | None:
    """Split ``graph`` into vectorised blocks and a GTSAM remainder, or ``None`` when
    vectorising does not apply (fewer than ``min_factors`` of our factors alive in the graph,
    or a variable that is neither a ``Pose2`` nor a vector). Columns follow ``ordering``
    (default: GTSAM's COLAMD ordering of the graph, as its own optimisers use)."""
    ranges: list[SingleRangeFactor] = []
    range_noise: list[_Noise] = []
    odometry: list[PlanarOdometryFactor] = []
    odo_noise: list[_Noise] = []
    rest = gtsam.NonlinearFactorGraph()
    sources: tuple[list[int], list[int], list[int]] = ([], [], [])  # ranges, odometry, rest
    parsed: dict[int, tuple[Any, _Noise | None]] = {}

    def noise_of(model: gtsam.noiseModel.Base) -> _Noise | None:
        held = parsed.get(id(model))
        if held is None:
            held = (model, _parse_noise(model))  # holding the model keeps its id unique
            parsed[id(model)] = held
        return held[1]

    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        if type(f) is SingleRangeFactor and (n := noise_of(f.noise)) is not None:
            ranges.append(f)
            range_noise.append(n)
            sources[0].append(i)
        elif type(f) is PlanarOdometryFactor and (n := noise_of(f.noise)) is not None:
            odometry.append(f)
            odo_noise.append(n)
            sources[1].append(i)
        else:
            rest.add(f)
            sources[2].append(i)
    if len(ranges) + len(odometry) < max(min_factors, 1):
        return None
    order = ordering if ordering is not None else graph.orderingCOLAMD()
    keys = [order.at(i) for i in range(order.size())]
    if set(keys) != set(graph.keyVector()):
        raise ValueError("ordering must hold every variable of the graph exactly once")
    pose_keys = set(gtsam.utilities.allPose2s(initial).keys())
    for k in keys:
        if k in pose_keys:
            continue
        try:
            _vector_of(initial, k)
        except RuntimeError:
            return None  # a variable we cannot retract in numpy (Pose3, Rot2, ...)
    layout = _Layout(initial, keys, pose_keys)
    system = VectorizedSystem(
        initial,
        layout,
        _RangeBlock(ranges, range_noise, layout) if ranges else None,
        _OdometryBlock(odometry, odo_noise, layout) if odometry else None,
        rest,
    )
    kept = [np.array(src, dtype=np.int64) for src in sources[:2] if src]
    system.sources = [*kept, np.array(sources[2], dtype=np.int64)]
    return system
