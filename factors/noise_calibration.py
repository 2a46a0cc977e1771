"""Noise levels estimated from the residuals: variance components of the ranges and of the VO.

The range sigma of a radio and how far the VO's own covariances can be trusted are what a user
does not know. Both are variance components of Eq. 17's least squares, estimated by Förstner's
iterated variance-component estimation (VCE): for a group ``g`` of factor rows (the ranges;
the VO motions' translation rows; their heading rows) with whitened residuals ``e_i`` at the
solution,

    f_g = sum_g |e_i|^2 / r_g,    r_g = sum_g (dim_i - tr(J_i Sigma J_i^T)),

where ``J_i`` is factor ``i``'s whitened Jacobian, ``Sigma`` the joint marginal covariance of
its variables and ``r_g`` the group's redundancy (its share of the degrees of freedom; the
``tr`` term is the factor's leverage). Each group's variances are multiplied by ``f_g`` and the
problem solved again, until the factors settle near 1. With a robust kernel the residuals and
Jacobians are the reweighted ones (GTSAM's linearisation), which makes the range sigma a
robust (Huber) scale estimate of a heavy-tailed radio; gross outliers (:func:`gross_outliers`)
are left out of the range group altogether. A group whose redundancy is below
``MIN_REDUNDANCY`` cannot tell its noise from the other groups': its variances stay as given
("not_observable"). The VO's translation and heading are two groups, so that a heading
level the data cannot see keeps its level while the translation's is calibrated: a VO model
whose shape is wrong for the vehicle (wheel odometry is not a camera) is corrected as far as
the data show it. A level the caller stated counts as ``PRIOR_DOF`` degrees of freedom of
evidence, one the library assumes ``MODEL_PRIOR_DOF``: the total factor is
``F = (F sum |e_i|^2 / r_g)^(r_g / (r_g + nu))`` at convergence (a log-normal prior on ``F``
worth ``nu``), so that a few residuals, or a fault among few, cannot move a stated level far. The
1-sigma of a factor is ``f sqrt(2 / r_g)`` (a chi-square variance).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy import sparse, stats

from singlelink.factors.linear_system import (
    RowSelection,
    WhitenedSystem,
    spd_factor,
    whitened_system,
)

#: a group's redundancy below which its noise level is not estimated (kept as given). The VO
#: heading of a single-link drive is often such a group: the ranges see it only through the
#: positions it bends (redundancy 2-4 on Plaza1 and on 120 s simulated drives with the VO
#: model, 16-24 on Plaza1 with the odometry's own per-step sigmas).
MIN_REDUNDANCY = 10.0
#: The given noise level counts as this many degrees of freedom of evidence: a short drive
#: keeps close to what it was given, a long one follows its residuals.
PRIOR_DOF = 30.0
#: What a level the library assumes (no sigma stated by the caller) is worth: a guess, which
#: the residuals overrule as soon as they are observable (wheel odometry is ~10x the VO model).
MODEL_PRIOR_DOF = 2.0
#: a variance factor is kept within these (per solve and in total): a sigma within 100x of what
#: was given, as far as the loosest VO start (``factors.session.VO_STARTS``). At 10x the
#: bound clipped Plaza2's VO heading with nothing given, whose level is 14-15x the model's.
FACTOR_BOUNDS = (1e-4, 1e4)
_CHUNK = 256  # Jacobian rows solved at once for the leverages
GROSS_OUTLIER_RISK = 1e-3  # see gross_outliers
EXACT_ROWS = 2048  # a group's leverage is exact up to this many rows, estimated beyond
PROBES = 64  # random probes of the leverage estimate
#: re-solves of a solution's linearisation at most between two solves of the graph
LINEAR_ITERATIONS = 20


@dataclass(frozen=True)
class VarianceComponent:
    """One group's estimated variance factor: ``factor`` multiplies the variances the solve
    used (``sqrt(factor)`` its sigmas), ``sigma`` the factor's 1-sigma, ``redundancy`` the
    group's degrees of freedom, ``omega`` its sum of squared whitened residuals, ``status``
    ``calibrated`` or ``not_observable``."""

    factor: float
    sigma: float
    redundancy: float
    omega: float
    status: str


def variance_components(
    graph: gtsam.NonlinearFactorGraph | WhitenedSystem,
    values: gtsam.Values | None,
    groups: Mapping[str, RowSelection],
    consistency: Mapping[str, float] | None = None,
) -> dict[str, VarianceComponent] | None:
    """The VCE factor of each group of rows (factor indices, or
    :class:`~factors.linear_system.FactorRows`) of ``graph`` at ``values`` (module
    docstring), or of an already linearised :class:`WhitenedSystem` (``values`` None); None
    when the information matrix is singular.

    The leverages come from one sparse LU of the information matrix ``A^T A`` of GTSAM's
    whitened (and robustly reweighted) linearisation and solves against each group's Jacobian
    rows, in chunks: O(rows) solves, no dense inverse. ``consistency``: a group's expected
    ``E[w(z) z^2]`` at unit Gaussian noise (a robust kernel's down-weighting; 1 without one),
    by which its residuals are divided so that Gaussian noise gives a factor of 1.
    """
    if isinstance(graph, WhitenedSystem):
        system: WhitenedSystem | None = graph
    else:
        if values is None:
            raise ValueError("values are needed to linearise a graph")
        system = whitened_system(graph, values)
    if system is None:  # singular: a direction no factor determines
        return None
    a, b = system.a, system.b
    rows_of = {name: system.rows(idx) for name, idx in groups.items()}
    # the leverages sum to the number of unknowns: the largest group's is what the rest leave
    largest = max(rows_of, key=lambda g: len(rows_of[g]))
    grouped = np.concatenate([*rows_of.values(), _NO_ROWS])
    rest = np.setdiff1d(np.arange(len(b)), grouped)
    lev = {g: _leverage(a[r], system) for g, r in rows_of.items() if g != largest}
    lev[largest] = system.unknowns - sum(lev.values()) - _leverage(a[rest], system)
    out = {}
    for name, sel in rows_of.items():
        c = (consistency or {}).get(name, 1.0)
        out[name] = _component(float(b[sel] @ b[sel]) / c, len(sel) - lev[name])
    return out


_NO_ROWS = np.zeros(0, dtype=np.int64)


def _leverage(rows: sparse.csr_matrix, system: WhitenedSystem) -> float:
    """``tr(A_g N^-1 A_g^T)`` for Jacobian rows ``A_g``: exactly (``system.trace``, or one
    solve per row, in chunks) up to ``EXACT_ROWS`` rows, else by Hutchinson's estimator with
    ``PROBES`` fixed random sign vectors, ``mean(z^T A_g N^-1 A_g^T z)``, so that the cost
    stays linear in the drive (each solve is O(unknowns)); its relative error is
    ~sqrt(2 / (PROBES rows)), well below 1 % for the thousands of rows it is used on."""
    m = rows.shape[0]
    if m <= EXACT_ROWS:
        if system.trace is not None:
            return sum(system.trace(rows[lo : lo + _CHUNK]) for lo in range(0, m, _CHUNK))
        total = 0.0
        for lo in range(0, m, _CHUNK):
            block = rows[lo : lo + _CHUNK]
            total += float(block.multiply(system.solve(block.T.toarray()).T).sum())
        return total
    z = np.random.default_rng(0).choice([-1.0, 1.0], size=(m, PROBES))
    v = np.asarray(rows.T @ z)
    return float(np.mean(np.sum(v * system.solve(v), axis=0)))


def gross_outliers(normalised: np.ndarray, risk: float = GROSS_OUTLIER_RISK) -> np.ndarray:
    """(M,) True where ``|z|`` of the (M,) normalised residuals exceeds the Bonferroni bound
    ``z(1 - risk / 2M)``: what Gaussian noise at these levels explains with probability below
    ``risk`` over all of them (NLOS, multipath). The range group's VCE leaves them out, so
    that a few gross errors, which the robust kernel already bounds in the solution, do not
    set the noise level of every range."""
    z = np.abs(np.asarray(normalised, dtype=float))
    return z > float(stats.norm.isf(risk / (2.0 * max(len(z), 1))))


def _component(omega: float, redundancy: float) -> VarianceComponent:
    if redundancy < MIN_REDUNDANCY:
        return VarianceComponent(1.0, float("nan"), redundancy, omega, "not_observable")
    f = float(np.clip(omega / redundancy, *FACTOR_BOUNDS))
    return VarianceComponent(
        f, f * float(np.sqrt(2.0 / redundancy)), redundancy, omega, "calibrated"
    )


@dataclass(frozen=True)
class NoiseEstimate:
    """The noise levels a solve found (iterated VCE, module docstring).

    ``range_sigma_scale`` multiplies every range sigma the caller gave (or the default),
    ``vo_sigma_scale`` the VO motions' translation sigmas (x, y) and ``vo_heading_scale`` their
    heading sigmas, two components, so that the calibration corrects the VO model's shape as
    well as its level (wheel odometry is not a camera); ``*_sigma`` are their 1-sigma.
    ``range_sigma`` is the resulting median range sigma, metres. ``*_status``: ``calibrated``,
    or ``not_observable`` (too little redundancy: the group keeps the level it had, from the
    first start the given one). ``iterations``: solves
    until the factors settled (within ``tolerance`` of 1) or the limit, over all ``starts``
    (the VO levels the iteration was started from, :func:`factors.solve_session`).
    """

    range_sigma_scale: float
    range_sigma_scale_sigma: float
    vo_sigma_scale: float
    vo_sigma_scale_sigma: float
    vo_heading_scale: float
    vo_heading_scale_sigma: float
    range_sigma: float
    range_status: str
    vo_status: str
    vo_heading_status: str
    range_redundancy: float
    vo_redundancy: float
    vo_heading_redundancy: float
    iterations: int
    converged: bool
    starts: int = 1

    def to_dict(self) -> dict[str, float | int | str | bool]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> NoiseEstimate:
        """From :meth:`to_dict` made JSON-safe (null for NaN); a field of an earlier release's
        dict that is missing takes the translation's value or NaN."""
        nan = float("nan")

        def num(key: str, default: object = nan) -> float:
            v = d.get(key, default)
            return nan if v is None else float(v)  # type: ignore[arg-type]

        return cls(
            num("range_sigma_scale"), num("range_sigma_scale_sigma"),
            num("vo_sigma_scale"), num("vo_sigma_scale_sigma"),
            num("vo_heading_scale", d.get("vo_sigma_scale")),
            num("vo_heading_scale_sigma", d.get("vo_sigma_scale_sigma")),
            num("range_sigma"), str(d.get("range_status")), str(d.get("vo_status")),
            str(d.get("vo_heading_status", d.get("vo_status"))),
            num("range_redundancy"), num("vo_redundancy"), num("vo_heading_redundancy"),
            int(d.get("iterations") or 0), bool(d.get("converged")), int(d.get("starts") or 1),  # type: ignore[call-overload]
        )  # fmt: skip

    @property
    def carried(self) -> bool:
        """The levels were carried in (:class:`NoiseLevels`), not estimated from this solve."""
        return self.range_status == CARRIED

    @property
    def calibrated(self) -> bool:
        """Some level was estimated from this solve's residuals."""
        return CALIBRATED in (self.range_status, self.vo_status, self.vo_heading_status)

    def levels(self) -> NoiseLevels:
        """The sigma scales found, to carry to the radio's and VO's next drives, with how well
        this drive determined them (the largest relative 1-sigma of a calibrated one)."""
        pairs = [
            (self.range_status, self.range_sigma_scale, self.range_sigma_scale_sigma),
            (self.vo_status, self.vo_sigma_scale, self.vo_sigma_scale_sigma),
            (self.vo_heading_status, self.vo_heading_scale, self.vo_heading_scale_sigma),
        ]
        rel = [sd / v for st, v, sd in pairs if st == CALIBRATED and math.isfinite(sd / v)]
        return NoiseLevels(
            self.range_sigma_scale,
            self.vo_sigma_scale,
            self.vo_heading_scale,
            min(max(rel, default=0.0), MAX_LEVELS_UNCERTAINTY),
        )

    @classmethod
    def of_carried(cls, levels: NoiseLevels, range_sigma: float) -> NoiseEstimate:
        """The estimate of a solve made at carried ``levels`` that its residuals did not
        reject (``range_sigma``: the median range sigma at them, metres)."""
        nan = float("nan")
        return cls(
            levels.range, nan, levels.vo_translation, nan, levels.vo_heading, nan,
            float(range_sigma), CARRIED, CARRIED, CARRIED, nan, nan, nan, 0, True, 0,
        )  # fmt: skip


CALIBRATED, CARRIED = "calibrated", "carried"
#: the largest relative uncertainty of carried levels (a level known to within a factor 2)
MAX_LEVELS_UNCERTAINTY = 0.5


@dataclass(frozen=True)
class NoiseLevels:
    """Sigma scales a vehicle carries from one drive to the next: ``range`` multiplies every
    range sigma given (or the default), ``vo_translation`` the VO motions' x, y sigmas and
    ``vo_heading`` their heading sigmas (:class:`NoiseEstimate`'s ``*_scale``);
    ``uncertainty`` is how well the drive that calibrated them determined them (relative
    1-sigma, the largest of its calibrated levels': ``f sqrt(2 / r)`` over ``f``).

    A solve started at carried levels (:func:`factors.solve_session`'s ``noise_levels``) keeps
    them while its residuals agree (a two-sided chi-square test), so that the calibration's
    iterations are paid once per vehicle, not once per drive; where they disagree (the radio
    or the VO changed) it calibrates as if none had been carried.

    Raises:
        ValueError: a level that is not finite and within ``sqrt(FACTOR_BOUNDS)``.
    """

    range: float = 1.0
    vo_translation: float = 1.0
    vo_heading: float = 1.0
    uncertainty: float = 0.0

    def __post_init__(self) -> None:
        lo, hi = (math.sqrt(b) for b in FACTOR_BOUNDS)
        for name in ("range", "vo_translation", "vo_heading"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"noise level {name} must be a number in [{lo:g}, {hi:g}]: {v!r}")
        u = self.uncertainty
        if not (isinstance(u, int | float) and 0.0 <= u <= MAX_LEVELS_UNCERTAINTY):
            raise ValueError(
                f"noise level uncertainty must be in [0, {MAX_LEVELS_UNCERTAINTY:g}]: {u!r}"
            )

    def as_tuple(self) -> tuple[float, float, float, float]:
        """``(range, vo_translation, vo_heading, uncertainty)``."""
        return (
            float(self.range),
            float(self.vo_translation),
            float(self.vo_heading),
            float(self.uncertainty),
        )

    def scales(self) -> tuple[float, float, float]:
        """``(range, vo_translation, vo_heading)``."""
        return self.as_tuple()[:3]

    def to_dict(self) -> dict[str, float]:
        return dict(zip(_LEVEL_NAMES, self.as_tuple(), strict=True))

    @classmethod
    def from_dict(cls, d: Mapping[str, float]) -> NoiseLevels:
        return cls(
            float(d["range"]),
            float(d["vo_translation"]),
            float(d["vo_heading"]),
            float(d.get("uncertainty", 0.0)),
        )


_LEVEL_NAMES = ("range", "vo_translation", "vo_heading", "uncertainty")


def restricted_log_likelihood(
    system: WhitenedSystem,
    error: float,
    rows: Mapping[str, int],
    factors: Mapping[str, float],
    prior_dof: Mapping[str, float],
) -> float:
    """The restricted (REML) log-likelihood of a solution at the variance factors it was
    computed at, up to a constant, with the log-normal prior of the calibration on each factor:

        l = -1/2 (sum_g n_g log F_g + 2 E + log det N) - sum_g nu_g / 4 (log F_g)^2,

    ``n_g`` the rows of group ``g`` (``rows``), ``F_g`` its total factor on the given variances
    (``factors``), ``nu_g`` what the given level is worth (``prior_dof``), ``E`` the graph's
    (robust) error at the solution and ``N`` the information matrix of ``system``.

    It compares fixed points of the iteration started from different levels. Where the VO is
    far too tight for the data the ranges only place the trajectory, the VO's redundancy
    vanishes and its level cannot move: the iteration is stuck there, and the likelihood
    tells that point from the level the data support."""
    logs = {g: math.log(factors[g]) for g in rows}
    fit = sum(n * logs[g] for g, n in rows.items()) + 2.0 * error + system.logdet
    return float(-0.5 * fit - sum(prior_dof[g] / 4.0 * v * v for g, v in logs.items()))


def resolved(system: WhitenedSystem, row_scale: np.ndarray) -> WhitenedSystem | None:
    """``system`` with its rows multiplied by ``row_scale`` (sigmas divided by it) and solved
    again: the linearised solution at the new levels, its ``b`` minus the whitened residuals
    there; None when singular."""
    a = sparse.csr_matrix(sparse.diags(row_scale) @ system.a)
    b = row_scale * system.b
    factor = spd_factor(sparse.csc_matrix(a.T @ a))
    if factor is None:
        return None
    solve = factor[0]
    return WhitenedSystem(a, b - a @ solve(a.T @ b), system.starts, *factor, columns=system.columns)


def _posterior(total: float, c: VarianceComponent, prior_dof: float) -> float:
    """The total variance factor after one solve at ``total``: the residuals' estimate
    ``total sum |e_i|^2 / r_g`` (worth ``r_g`` degrees of freedom) and the given level 1 (worth
    ``prior_dof``) averaged in log by their weights (a log-normal prior: a level too high and
    one too low by the same ratio are pulled back alike)."""
    if c.status != "calibrated":
        return total
    data = max(total * c.omega / c.redundancy, FACTOR_BOUNDS[0])
    w = c.redundancy / (c.redundancy + prior_dof)
    return float(np.clip(data**w, *FACTOR_BOUNDS))


#: the variance components of a session's solve: its ranges, and the translation (x, y) and
#: heading rows of its VO factors
RANGES, VO_TRANSLATION, VO_HEADING = "ranges", "vo_translation", "vo_heading"


class Calibration:
    """The running product of the variance factors over the iterations of a solve, one per
    group: ``RANGES``, ``VO_TRANSLATION`` and ``VO_HEADING``."""

    def __init__(self, vo_factor: float = 1.0, vo_prior_dof: float = PRIOR_DOF) -> None:
        """``vo_factor``: the variance factor of both VO groups in the first solve (a start
        point); ``vo_prior_dof``: what the given VO level is worth (``PRIOR_DOF`` when the
        caller stated it, ``MODEL_PRIOR_DOF`` for the library's model)."""
        self.factors = {RANGES: 1.0, VO_TRANSLATION: vo_factor, VO_HEADING: vo_factor}
        self.prior_dof = {RANGES: PRIOR_DOF, VO_TRANSLATION: vo_prior_dof, VO_HEADING: vo_prior_dof}
        self.iterations = 0

    @property
    def vo_factor(self) -> float:
        """The VO translation's total variance factor (the VO level)."""
        return self.factors[VO_TRANSLATION]

    def update(
        self, comps: Mapping[str, VarianceComponent], tolerance: float, count: bool = True
    ) -> bool:
        """Fold one solve's components in (with the prior on the total factors); True when all
        settled within ``tolerance``. ``count``: a solve of the graph (not of its
        linearisation, :meth:`settle_linear`). A group the residuals cannot observe keeps
        its factor."""
        self.iterations += int(count)
        new = {g: _posterior(f, comps[g], self.prior_dof[g]) for g, f in self.factors.items()}
        settled = all(abs(new[g] / self.factors[g] - 1.0) <= tolerance for g in new)
        self.factors = new
        return settled

    def settle_linear(
        self,
        system: WhitenedSystem,
        weighted: Mapping[str, RowSelection],
        groups: Mapping[str, RowSelection],
        at: Mapping[str, float],
        consistency: Mapping[str, float],
        tolerance: float,
    ) -> None:
        """Iterate the factors on the linearisation ``system`` of a solution made at the total
        factors ``at`` (its robust weights held), solving it again at each new level, until
        they settle or ``LINEAR_ITERATIONS``: what the graph's own solves would do if it were
        linear, at a fraction of their cost. ``weighted``: the factors each group's level
        weights; ``groups``: those its residuals are estimated from (factor indices)."""
        rows = {g: system.rows(idx) for g, idx in weighted.items()}
        for _ in range(LINEAR_ITERATIONS):
            scale = np.ones(len(system.b))
            for g, r in rows.items():
                scale[r] = 1.0 / math.sqrt(self.factor(g) / at[g])
            moved = resolved(system, scale)
            comps = None if moved is None else variance_components(moved, None, groups, consistency)
            if comps is None or self.update(comps, tolerance, count=False):
                return

    def factor(self, group: str) -> float:
        """The total variance factor of a group."""
        return self.factors[group]

    def estimate(
        self,
        comps: Mapping[str, VarianceComponent],
        range_sigmas: np.ndarray,
        scales: tuple[float, float, float],
        converged: bool,
    ) -> NoiseEstimate:
        """The result of the last solve, made with range sigmas ``range_sigmas`` (M,) m, i.e.
        the given ones times ``scales[0]``, and the VO's translation and heading sigmas times
        ``scales[1]`` and ``scales[2]``; ``comps`` are its components."""
        r, v, h = comps[RANGES], comps[VO_TRANSLATION], comps[VO_HEADING]
        rs, vs, hs = scales
        return NoiseEstimate(
            range_sigma_scale=float(rs),
            range_sigma_scale_sigma=float(rs * r.sigma / (2.0 * r.factor)),
            vo_sigma_scale=float(vs),
            vo_sigma_scale_sigma=float(vs * v.sigma / (2.0 * v.factor)),
            vo_heading_scale=float(hs),
            vo_heading_scale_sigma=float(hs * h.sigma / (2.0 * h.factor)),
            range_sigma=float(np.median(range_sigmas)) if len(range_sigmas) else float("nan"),
            range_status=r.status,
            vo_status=v.status,
            vo_heading_status=h.status,
            range_redundancy=r.redundancy,
            vo_redundancy=v.redundancy,
            vo_heading_redundancy=h.redundancy,
            iterations=self.iterations,
            converged=converged,
        )
