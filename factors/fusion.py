"""The global fusion smoother of Eq. 17: ranges to known stations plus VO, in the world frame.

Eq. 17 writes the VO term with ``l_k`` in N against positions in W; in SE(2) the body-frame
relative motion is frame-invariant, so the VO term here is a ``PlanarOdometryFactor`` on the
body-frame motion. Ranges are ``SingleRangeFactor``s to the stations' known
world coordinates (with the lever arm from :mod:`factors.association` for ranges between
keyframes), an optional additive range bias, one shared by the radio or one per station, and an
optional range scale error shared by the radio (ranges read ``(1 + k)`` times the distance).
Batch solves use :func:`factors.optimize` (LM); :class:`IncrementalFusion` feeds the same factors
to iSAM2 through :class:`factors.IncrementalSmoother`.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import gtsam
import numpy as np
from numpy.typing import ArrayLike

from singlelink.factors.association import RangeAssociation
from singlelink.factors.covariance import solution_covariance
from singlelink.factors.incremental import IncrementalSmoother
from singlelink.factors.linear_system import (
    FactorRows,
    RowSelection,
    WhitenedSystem,
    whitened_system,
)
from singlelink.factors.noise import vo_sigmas
from singlelink.factors.noise_calibration import (
    RANGES,
    VO_HEADING,
    VO_TRANSLATION,
    VarianceComponent,
    gross_outliers,
    variance_components,
)
from singlelink.factors.optimize import optimize
from singlelink.factors.planar_odometry import PlanarOdometryFactor
from singlelink.factors.range_fold import fold_stations
from singlelink.factors.robust import HUBER_K, Kernel, huber_consistency
from singlelink.factors.single_range import SingleRangeFactor
from singlelink.factors.vectorized import FactorGraph

BiasMode = Literal["shared", "per_station", "none"]

SHARED = "shared"


def pose_key(k: int) -> int:
    """GTSAM key of keyframe ``k``'s ``Pose2``."""
    return gtsam.symbol("x", k)


def bias_key(j: int) -> int:
    """GTSAM key of range-bias variable ``j`` (a 1-vector, metres)."""
    return gtsam.symbol("b", j)


def scale_key() -> int:
    """GTSAM key of the radio's range-scale variable ``k`` (a 1-vector, dimensionless)."""
    return gtsam.symbol("k", 0)


def station_key(j: int) -> int:
    """GTSAM key of station ``j``'s ``Point2`` in a graph that holds the stations as pinned
    variables (GTSAM's own range factors, :func:`native_range_factor`)."""
    return gtsam.symbol("s", j)


#: metres: the prior that pins a station variable to its known coordinates (native range
#: factors); 1e-6 of a radio's centimetres to metres, well inside QR's precision
STATION_PIN_SIGMA = 1e-6


def native_range_factor(
    pose: int,
    station: int,
    range_m: float,
    noise: gtsam.noiseModel.Base,
    bias: int | None,
    antenna_offset: ArrayLike,
) -> gtsam.NoiseModelFactor:
    """One range term of Eq. 17 as GTSAM's C++ factor, equal in error and Jacobians to
    :class:`SingleRangeFactor` without a scale error (tests/test_factor_jacobians.py), on the
    station's ``Point2`` variable ``station`` (pin it with :func:`station_pin`) and, with
    ``bias``, a ``double`` bias variable: ``RangeFactorWithTransformBias2D`` or
    ``RangeFactorWithTransform2D``. For iSAM2, which evaluates every factor of its graph
    from C++ at each dogleg step, where a Python factor's callback costs ~10 us."""
    ax, ay = (float(v) for v in np.asarray(antenna_offset, dtype=float)[:2])
    lever = gtsam.Pose2(ax, ay, 0.0)
    if bias is None:
        return gtsam.RangeFactorWithTransform2D(pose, station, float(range_m), noise, lever)
    return gtsam.RangeFactorWithTransformBias2D(pose, station, bias, float(range_m), noise, lever)


def station_pin(station: int, xy: ArrayLike) -> gtsam.NoiseModelFactor:
    """The prior that holds station variable ``station`` at its known ``xy`` (m, W)."""
    noise = gtsam.noiseModel.Isotropic.Sigma(2, STATION_PIN_SIGMA)
    return gtsam.PriorFactorPoint2(station, np.asarray(xy, dtype=float)[:2], noise)


def dead_reckoning_covariances(poses: ArrayLike, motion_sigmas: ArrayLike) -> np.ndarray:
    """Covariances (K, 3, 3) of poses (K, 3) chained from independent body-frame motions with
    sigmas (K-1, 3), the first pose exact; in the poses' frame axes ``(x, y, phi)`` (first order).

    This is how uncertain a VO pose is *relative to the origin of N*: what an anchor located
    from poses held fixed does not know about itself.
    """
    p = np.asarray(poses, dtype=float)
    sig = np.asarray(motion_sigmas, dtype=float).reshape(-1, 3)
    out = np.zeros((len(p), 3, 3))
    for k in range(len(p) - 1):
        dx, dy = p[k + 1, 0] - p[k, 0], p[k + 1, 1] - p[k, 1]
        f = np.array([[1.0, 0.0, -dy], [0.0, 1.0, dx], [0.0, 0.0, 1.0]])
        c, s = np.cos(p[k, 2]), np.sin(p[k, 2])
        g = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        out[k + 1] = f @ out[k] @ f.T + (g * sig[k] ** 2) @ g.T
    return out


def odometry_sigmas(motions: ArrayLike, fraction: float = 0.01, **kwargs: float) -> np.ndarray:
    """Per-motion VO sigmas (K-1, 3) with the paper's model (:func:`factors.vo_sigmas`)."""
    return vo_sigmas(np.asarray(motions, dtype=float).reshape(-1, 3), fraction, **kwargs)


def _bias_slots(station_ids: Sequence[Hashable], mode: BiasMode) -> dict[Hashable, int]:
    """station id → bias variable index (``SHARED`` → 0 for the shared bias)."""
    if mode == "none":
        return {}
    if mode == "shared":
        return {SHARED: 0}
    if mode != "per_station":
        raise ValueError(f"bias must be 'shared', 'per_station' or 'none', got {mode!r}")
    slots: dict[Hashable, int] = {}
    for sid in station_ids:
        slots.setdefault(sid, len(slots))
    return slots


def _slot_of(slots: Mapping[Hashable, int], sid: Hashable) -> int | None:
    if not slots:
        return None
    return slots[SHARED] if SHARED in slots else slots[sid]


def range_noise(sigma: float, robust: bool) -> gtsam.noiseModel.Base:
    """1-D range noise model, metres, Huber-robust when ``robust``."""
    return Kernel("huber" if robust else "gaussian", HUBER_K).noise_model(sigma)


def range_factors(
    association: RangeAssociation,
    stations_w: Mapping[Any, ArrayLike],
    sigmas: ArrayLike,
    slots: Mapping[Hashable, int],
    robust: bool,
    select: ArrayLike | None = None,
    scale: bool = False,
    station_rows: ArrayLike | None = None,
) -> gtsam.NonlinearFactorGraph:
    """The range term of Eq. 17 for the ranges in ``association`` (or the ``select``ed ones),
    with the shared range-scale variable :func:`scale_key` when ``scale``; ``station_rows``
    (M, 2) metres replaces each range's station position (:mod:`factors.range_fold`)."""
    graph = FactorGraph()
    sig = np.asarray(sigmas, dtype=float)
    idx = np.arange(len(association.rows)) if select is None else np.asarray(select, dtype=int)
    moved = None if station_rows is None else np.asarray(station_rows, dtype=float)
    for m in idx:
        row = association.rows[m]
        slot = _slot_of(slots, row.station_id)
        xy = stations_w[row.station_id] if moved is None else moved[m]
        graph.add(
            SingleRangeFactor(
                pose_key(int(association.keyframe[m])),
                tuple(np.asarray(xy, dtype=float)),
                row.range_m,
                range_noise(sig[m], robust),
                bias_key=None if slot is None else bias_key(slot),
                antenna_offset=association.offset_body[m],
                scale_key=scale_key() if scale else None,
            )
        )
    return graph


def odometry_factor(
    key_i: int,
    key_j: int,
    motion: ArrayLike,
    sigmas: ArrayLike | None,
    native: bool = False,
    covariance: ArrayLike | None = None,
) -> gtsam.NoiseModelFactor:
    """One VO term of Eq. 17: body-frame ``motion`` (3,) from pose ``key_i`` to ``key_j`` with
    ``sigmas`` (3,) (m, m, rad), or a full ``covariance`` (3, 3) in the tangent at ``key_j``
    (a compounded chain, :func:`factors.decimation.compound_motion`) instead.

    ``native=True`` gives GTSAM's ``BetweenFactorPose2``, whose error and Jacobians equal
    :class:`PlanarOdometryFactor`'s (tests/test_factor_jacobians.py): for iSAM2, which
    relinearises factors one at a time from C++, where a Python factor's callback costs ~10 us
    per call against <1 us. :func:`factors.optimize`'s vectorised path needs the Python one."""
    measured = gtsam.Pose2(*np.asarray(motion, dtype=float))
    if covariance is not None:
        noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, dtype=float))
    else:
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=float))
    if native:
        return gtsam.BetweenFactorPose2(key_i, key_j, measured, noise)
    return PlanarOdometryFactor(key_i, key_j, measured, noise)


def odometry_factors(
    motions: np.ndarray, sigmas: np.ndarray, first: int = 0
) -> gtsam.NonlinearFactorGraph:
    """The VO term of Eq. 17: motion ``i`` links keyframes ``first + i`` and ``first + i + 1``."""
    graph = FactorGraph()
    for i, (m, s) in enumerate(zip(motions, sigmas, strict=True)):
        graph.add(odometry_factor(pose_key(first + i), pose_key(first + i + 1), m, s))
    return graph


def bias_priors(slots: Mapping[Hashable, int], prior_sigma: float) -> gtsam.NonlinearFactorGraph:
    """A zero-mean prior of ``prior_sigma`` metres on each bias: it bounds a bias that the data
    barely observe (a free per-station bias trades off against the station's ranges)."""
    graph = FactorGraph()
    for slot in slots.values():
        graph.add(
            gtsam.PriorFactorVector(
                bias_key(slot), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, prior_sigma)
            )
        )
    return graph


def scale_prior(prior_sigma: float) -> gtsam.NonlinearFactorGraph:
    """A zero-mean prior of ``prior_sigma`` (dimensionless) on the range scale error: it bounds
    the scale when the ranges barely vary (a scale then trades off against the bias)."""
    graph = FactorGraph()
    graph.add(
        gtsam.PriorFactorVector(
            scale_key(), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, prior_sigma)
        )
    )
    return graph


@dataclass(frozen=True)
class FusionResult:
    """The Eq. 17 solution.

    Attributes:
        poses: (K, 3) world poses ``(x, y, phi)``, metres and radians in W.
        covariances: (K, 3, 3) marginal covariances in W axes (the position block is in world
            x/y, not the Pose2 body tangent), or ``None`` when not requested; with ``fold``,
            linearised with the stations moved to their passes' bounds: the ones protection
            levels are computed from (:mod:`factors.range_fold`).
        accuracy_covariances: (K, 3, 3) the same linearised at the estimate itself, for 95 %
            ellipses and accuracy statements (the fold's bound is a 1e-7 one, so its
            covariances over-cover at 95 %); the ``covariances`` array itself where the fold
            moves no station, ``None`` when not requested (``fuse(..., accuracy=False)``).
        bias: station id (or ``"shared"``) → estimated range bias, metres.
        bias_sigma: the same keys → its 1-sigma, metres (NaN without covariances).
        scale: the estimated range scale error ``k`` (0.0 when not estimated); ``scale_sigma`` its
            1-sigma (NaN without covariances or when not estimated).
        range_residuals: (M,) ``predicted - measured`` range with the bias and scale, metres.
        range_normalised: (M,) ``range_residuals / sigma``.
        odometry_normalised: (K-1, 3) whitened VO residuals (no robust weighting).
        chi2: sum of squares of all whitened residuals without robust weighting; ``dof`` its
            redundancy (measurements minus unknowns).
        iterations, converged, error: from the optimiser (robust objective).
        components: the ``vo_translation``, ``vo_heading`` and ``ranges`` variance factors at
            the solution (``fuse(..., components=True)``), else ``None``.
        system: the whitened linearisation at the solution (``linearize=True`` or
            ``components=True``), for the fault tests of :mod:`factors.fault_detection`.
        range_sigmas, motion_sigmas: the (M,) and (K-1, 3) sigmas the solution was made with.
    """

    poses: np.ndarray
    covariances: np.ndarray | None
    bias: dict[Hashable, float]
    bias_sigma: dict[Hashable, float]
    scale: float
    scale_sigma: float
    range_residuals: np.ndarray
    range_normalised: np.ndarray
    odometry_normalised: np.ndarray
    chi2: float
    dof: int
    iterations: int
    converged: bool
    error: float
    components: dict[str, VarianceComponent] | None = None
    system: WhitenedSystem | None = field(default=None, repr=False)
    range_sigmas: np.ndarray | None = field(default=None, repr=False)
    motion_sigmas: np.ndarray | None = field(default=None, repr=False)
    accuracy_covariances: np.ndarray | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "poses": self.poses.tolist(),
            "covariances": None if self.covariances is None else self.covariances.tolist(),
            "bias": {str(k): float(v) for k, v in self.bias.items()},
            "bias_sigma": {str(k): float(v) for k, v in self.bias_sigma.items()},
            "scale": float(self.scale),
            "scale_sigma": float(self.scale_sigma),
            "chi2": float(self.chi2),
            "dof": int(self.dof),
            "iterations": int(self.iterations),
            "converged": bool(self.converged),
        }


def values_to_poses(values: gtsam.Values, count: int) -> np.ndarray:
    """(count, 3) poses ``(x, y, phi)`` of keys ``x0 .. x{count-1}``."""
    poses = gtsam.utilities.allPose2s(values)
    if poses.size() == count and list(poses.keys()) == [pose_key(k) for k in range(count)]:
        return gtsam.utilities.extractPose2(poses).reshape(count, 3)  # one C++ call, key order
    out = np.empty((count, 3))
    for k in range(count):
        p = values.atPose2(pose_key(k))
        out[k] = (p.x(), p.y(), p.theta())
    return out


def tangent_to_world(poses: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Pose2 body-tangent covariances (K, 3, 3) → W axes (rotate the position block by phi)."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    a = np.zeros((len(poses), 3, 3))
    a[:, 0, 0], a[:, 0, 1], a[:, 1, 0], a[:, 1, 1], a[:, 2, 2] = c, -s, s, c, 1.0
    return a @ covs @ a.transpose(0, 2, 1)


def _residuals(
    poses: np.ndarray,
    association: RangeAssociation,
    stations_w: Mapping[Any, ArrayLike],
    sigmas: np.ndarray,
    slots: Mapping[Hashable, int],
    biases: Mapping[int, float],
    motions: np.ndarray,
    motion_sigmas: np.ndarray,
    scale: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw range residuals, whitened range residuals, whitened odometry residuals."""
    if association.rows:
        pos = association.positions(poses)
        st = np.array([np.asarray(stations_w[s], dtype=float) for s in association.station_ids])
        b = np.array(
            [
                biases.get(slot, 0.0) if (slot := _slot_of(slots, s)) is not None else 0.0
                for s in association.station_ids
            ]
        )
        res = (1.0 + scale) * np.hypot(*(pos - st).T) + b - association.ranges
    else:
        res = np.zeros(0)
    odo = np.empty((len(motions), 3))
    for i, m in enumerate(motions):
        est = gtsam.Pose2(*poses[i]).between(gtsam.Pose2(*poses[i + 1]))
        odo[i] = gtsam.Pose2.Logmap(gtsam.Pose2(*m).between(est)) / motion_sigmas[i]
    return res, res / sigmas, odo


def _fold_stations(
    poses: np.ndarray,
    association: RangeAssociation,
    stations_w: Mapping[Any, ArrayLike],
    sigmas: np.ndarray,
    range_normalised: np.ndarray,
    robust: bool,
) -> np.ndarray | None:
    """(M, 2) stations to linearise the covariances at (:mod:`factors.range_fold`), or
    ``None`` when no pass moves its station."""
    if not association.rows:
        return None
    ids = association.station_ids
    st = np.array([np.asarray(stations_w[s], dtype=float) for s in ids])
    weights = Kernel("huber" if robust else "gaussian", HUBER_K).weight(range_normalised)
    moved = fold_stations(
        association.positions(poses), st, sigmas, weights, ids, association.keyframe
    )
    return None if np.array_equal(moved, st) else moved


def component_groups(
    motions: int, range_normalised: np.ndarray, robust: bool
) -> tuple[dict[str, RowSelection], dict[str, float]]:
    """The factors of a :func:`fuse` graph (``motions`` odometry factors, then the ranges) that
    the VO and the range variance components are estimated from, gross outliers of the (M,)
    ``range_normalised`` left out under ``robust``, and each group's consistency
    (:func:`factors.noise_calibration.variance_components`): the VO factors' translation rows
    (x, y) and their heading rows are two groups."""
    m = len(range_normalised)
    kept = np.flatnonzero(~gross_outliers(range_normalised)) if robust else np.arange(m)
    groups: dict[str, RowSelection] = {**vo_groups(motions), RANGES: motions + kept}
    return groups, {RANGES: huber_consistency(HUBER_K) if robust else 1.0}


def vo_groups(motions: int) -> dict[str, FactorRows]:
    """The rows of the first ``motions`` factors of a :func:`fuse` graph (its VO factors, error
    (x m, y m, phi rad)) that the VO translation and heading variance components weight."""
    k = np.arange(motions)
    return {VO_TRANSLATION: FactorRows(k, (0, 1)), VO_HEADING: FactorRows(k, (2,))}


def fuse(
    initial_poses_w: ArrayLike,
    motions: ArrayLike,
    motion_sigmas: ArrayLike,
    association: RangeAssociation,
    stations_w: Mapping[Any, ArrayLike],
    range_sigmas: ArrayLike,
    *,
    bias: BiasMode = "shared",
    bias_prior_sigma: float = 10.0,
    robust: bool = True,
    covariances: bool = True,
    initial_bias: float | Mapping[Hashable, float] = 0.0,
    estimate_scale: bool = False,
    scale_prior_sigma: float = 0.1,
    components: bool = False,
    linearize: bool = False,
    initial_scale: float = 0.0,
    max_iterations: int = 200,
    fold: bool = True,
    accuracy: bool = True,
) -> FusionResult:
    """Solve Eq. 17 in batch (Levenberg-Marquardt).

    Args:
        initial_poses_w: (K, 3) initial world poses, e.g. the coarse trajectory of Eq. 15.
        motions: (K-1, 3) VO body-frame motions (:func:`~singlelink.factors.se2.relative_motions`
            of the N poses).
        motion_sigmas: (K-1, 3) their standard deviations (metres, metres, radians).
        association: ranges attached to keyframes; every station id must be in ``stations_w``.
        stations_w: station id → (2,) world coordinates, metres.
        range_sigmas: (M,) range standard deviations, metres.
        bias: ``shared`` (one radio bias), ``per_station`` or ``none``.
        bias_prior_sigma: zero-mean prior on each bias, metres.
        robust: Huber kernel on the ranges.
        covariances: compute per-pose marginal covariances (``gtsam.Marginals``).
        initial_bias: initial value of every bias, metres, or of each (keyed as
            ``FusionResult.bias``; 0.0 for a key missing).
        estimate_scale: estimate a range scale error ``k`` shared by the radio (a range reads
            ``(1 + k) d + b``); observable when the ranges span a spread of distances.
        scale_prior_sigma: zero-mean prior on ``k`` (dimensionless, 0.1 = 10 %).
        components: also estimate the variance factors of the VO and range groups at the
            solution (:func:`factors.noise_calibration.variance_components`).
        linearize: keep the whitened linearisation at the solution (``FusionResult.system``,
            implied by ``components``).
        initial_scale: initial value of ``k`` (with ``estimate_scale``).
        max_iterations: LM iterations at most; 0 evaluates the initial state as the solution
            (the covariances and components of a solution found before, unchanged).
        fold: linearise the covariances with each station moved to its pass's inner bound
            (:mod:`factors.range_fold`), so that they hold where the route passes through a
            station; ``False``: at the estimate, as the optimiser sees it.
        accuracy: also the covariances at the estimate (``FusionResult.accuracy_covariances``,
            one more marginal solve where the fold moves a station); ``False``: ``None``.
    """
    init = np.asarray(initial_poses_w, dtype=float)
    mot = np.asarray(motions, dtype=float).reshape(-1, 3)
    msig = np.asarray(motion_sigmas, dtype=float).reshape(-1, 3)
    sig = np.asarray(range_sigmas, dtype=float).reshape(-1)
    k_count = len(init)
    if len(mot) != k_count - 1 or len(msig) != k_count - 1:
        raise ValueError(f"need {k_count - 1} motions and sigmas, got {len(mot)} and {len(msig)}")
    if len(sig) != len(association.rows):
        raise ValueError(f"need {len(association.rows)} range sigmas, got {len(sig)}")
    slots = _bias_slots(association.station_ids, bias)
    odometry = odometry_factors(mot, msig)
    priors = bias_priors(slots, bias_prior_sigma)
    if estimate_scale:
        priors.push_back(scale_prior(scale_prior_sigma))

    def with_ranges(station_rows: np.ndarray | None = None) -> gtsam.NonlinearFactorGraph:
        g = FactorGraph()
        g.push_back(odometry)
        g.push_back(
            range_factors(
                association,
                stations_w,
                sig,
                slots,
                robust,
                scale=estimate_scale,
                station_rows=station_rows,
            )
        )
        g.push_back(priors)
        return g

    graph = with_ranges()
    values = gtsam.Values()
    if estimate_scale:
        values.insert(scale_key(), np.array([float(initial_scale)]))
    for k, p in enumerate(init):
        values.insert(pose_key(k), gtsam.Pose2(*p))
    for sid, slot in slots.items():
        start = initial_bias.get(sid, 0.0) if isinstance(initial_bias, Mapping) else initial_bias
        values.insert(bias_key(slot), np.array([float(start)]))
    result = optimize(graph, values, "lm", max_iterations=max_iterations)
    poses = values_to_poses(result.values, k_count)
    biases = {slot: float(result.values.atVector(bias_key(slot))[0]) for slot in slots.values()}
    scale = float(result.values.atVector(scale_key())[0]) if estimate_scale else 0.0
    covs = None
    bias_sig = {sid: float("nan") for sid in slots}
    scale_sig = float("nan")
    res, res_n, odo_n = _residuals(
        poses, association, stations_w, sig, slots, biases, mot, msig, scale
    )
    found = None
    system = whitened_system(graph, result.values) if components or linearize else None
    if components and system is not None:
        groups, consistency = component_groups(len(mot), res_n, robust)
        found = variance_components(system, None, groups, consistency)
    # the scale's sigma is always wanted: it says whether the data show a scale error at all
    want = covariances or estimate_scale
    joint = None
    moved = None
    if want:
        moved = _fold_stations(poses, association, stations_w, sig, res_n, robust) if fold else None
        cov_graph = graph if moved is None else with_ranges(moved)
        joint = solution_covariance(cov_graph, result.values)
    accuracy_covs = None
    if joint is not None and covariances:
        covs = _pose_covariances(joint, poses)
        bias_sig = {sid: float(np.sqrt(joint([bias_key(s)])[0, 0])) for sid, s in slots.items()}
        if accuracy:
            again = moved is not None
            at_estimate = solution_covariance(graph, result.values) if again else None
            accuracy_covs = covs if at_estimate is None else _pose_covariances(at_estimate, poses)
    if joint is not None and estimate_scale:
        scale_sig = float(np.sqrt(joint([scale_key()])[0, 0]))
    prior_n = np.array(list(biases.values())) / bias_prior_sigma
    if estimate_scale:
        prior_n = np.append(prior_n, scale / scale_prior_sigma)
    chi2 = float(res_n @ res_n + np.sum(odo_n**2) + prior_n @ prior_n)
    dof = len(res) - 3  # the bias and scale priors count as measurements of them
    return FusionResult(
        poses=poses,
        covariances=covs,
        bias={sid: biases[s] for sid, s in slots.items()},
        bias_sigma=bias_sig,
        scale=scale,
        scale_sigma=scale_sig,
        range_residuals=res,
        range_normalised=res_n,
        odometry_normalised=odo_n,
        chi2=chi2,
        dof=dof,
        iterations=result.iterations,
        converged=result.converged,
        error=result.error,
        components=found,
        system=system,
        range_sigmas=sig,
        motion_sigmas=msig,
        accuracy_covariances=accuracy_covs,
    )


def _pose_covariances(joint: Any, poses: np.ndarray) -> np.ndarray:
    """(K, 3, 3) per-pose marginals in W axes from a :func:`solution_covariance` joint."""
    tangent = np.array([joint([pose_key(k)]) for k in range(len(poses))])
    return tangent_to_world(poses, tangent)


def _isam_params() -> gtsam.ISAM2Params:
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.01)
    params.relinearizeSkip = 1
    params.setFactorization("QR")  # Cholesky fails on a weak start prior (FixedLagConfig)
    return params


class IncrementalFusion:
    """Eq. 17 fed batch by batch to iSAM2 (:class:`factors.IncrementalSmoother`), in W.

    Use it once the session is resolved (``T_NW`` known): each batch brings new keyframes (their
    initial world poses, e.g. ``transform.apply_poses`` of the new VO poses, or the current
    estimate chained with the new motions), the VO motions that link them, and new ranges.
    After every batch the estimate matches the batch :func:`fuse` of everything so far to
    within the iSAM2 relinearisation tolerance (tested: 1 cm on the Fig. 10 drive).

    Args:
        stations_w: station id → (2,) world coordinates, metres.
        bias, bias_prior_sigma, robust, estimate_scale, scale_prior_sigma: as in :func:`fuse`.
        extra_iterations: further iSAM2 updates per batch (relinearisation steps).
        start_prior_sigmas: a weak prior (x m, y m, phi rad) on the first keyframe at its initial
            value: iSAM2 must solve after every batch, also before a second station pins the
            world; it moves the answer by far less than the ranges' uncertainty.
    """

    def __init__(
        self,
        stations_w: Mapping[Any, ArrayLike],
        *,
        bias: BiasMode = "shared",
        bias_prior_sigma: float = 10.0,
        robust: bool = True,
        extra_iterations: int = 3,
        params: gtsam.ISAM2Params | None = None,
        start_prior_sigmas: ArrayLike = (10.0, 10.0, 1.0),
        estimate_scale: bool = False,
        scale_prior_sigma: float = 0.1,
    ) -> None:
        if bias not in ("shared", "per_station", "none"):
            raise ValueError(f"bias must be 'shared', 'per_station' or 'none', got {bias!r}")
        self.stations_w = dict(stations_w)
        self.mode: BiasMode = bias
        self.bias_prior_sigma = bias_prior_sigma
        self.robust = robust
        self.extra_iterations = extra_iterations
        self.smoother = IncrementalSmoother(params or _isam_params())
        self.count = 0
        self.slots: dict[Hashable, int] = {}
        self.start_prior_sigmas = np.asarray(start_prior_sigmas, dtype=float)
        self.estimate_scale = estimate_scale
        self.scale_prior_sigma = scale_prior_sigma
        self._scale_added = False

    def add(
        self,
        initial_poses_w: ArrayLike,
        motions: ArrayLike,
        motion_sigmas: ArrayLike,
        association: RangeAssociation | None = None,
        range_sigmas: ArrayLike | None = None,
    ) -> None:
        """Add keyframes ``count .. count + n - 1`` and ranges attached to any keyframe so far.

        Args:
            initial_poses_w: (n, 3) initial world poses of the new keyframes (n may be 0).
            motions, motion_sigmas: (n, 3) body-frame motions into each new keyframe from the one
                before ((n - 1, 3) for the very first batch) and their sigmas.
            association: new ranges; their keyframe indices are global.
            range_sigmas: (M,) their sigmas, metres.
        """
        init = np.asarray(initial_poses_w, dtype=float).reshape(-1, 3)
        mot = np.asarray(motions, dtype=float).reshape(-1, 3)
        msig = np.asarray(motion_sigmas, dtype=float).reshape(-1, 3)
        first = self.count == 0
        need = len(init) - 1 if first and len(init) else len(init)
        if len(mot) != need or len(msig) != need:
            raise ValueError(f"need {need} motions and sigmas for {len(init)} new keyframes")
        graph = FactorGraph()
        values = gtsam.Values()
        for i, p in enumerate(init):
            values.insert(pose_key(self.count + i), gtsam.Pose2(*p))
        graph.push_back(odometry_factors(mot, msig, first=0 if first else self.count - 1))
        if first and len(init):
            graph.add(
                gtsam.PriorFactorPose2(
                    pose_key(0),
                    gtsam.Pose2(*init[0]),
                    gtsam.noiseModel.Diagonal.Sigmas(self.start_prior_sigmas),
                )
            )
        self.count += len(init)
        if association is not None and association.rows:
            if association.keyframe.max() >= self.count:
                raise ValueError("a range refers to a keyframe not added yet")
            new_slots = {
                sid: j
                for sid, j in _bias_slots(association.station_ids, self.mode).items()
                if sid not in self.slots
            }
            if self.mode == "per_station":
                new_slots = {s: len(self.slots) + i for i, s in enumerate(new_slots)}
            for sid, j in new_slots.items():
                self.slots[sid] = j
                values.insert(bias_key(j), np.zeros(1))
            graph.push_back(bias_priors(new_slots, self.bias_prior_sigma))
            if self.estimate_scale and not self._scale_added:
                values.insert(scale_key(), np.zeros(1))
                graph.push_back(scale_prior(self.scale_prior_sigma))
                self._scale_added = True
            sig = np.asarray(range_sigmas, dtype=float).reshape(-1)
            graph.push_back(
                range_factors(
                    association,
                    self.stations_w,
                    sig,
                    self.slots,
                    self.robust,
                    scale=self.estimate_scale,
                )
            )
        self.smoother.update(graph, values, extra_iterations=self.extra_iterations)

    def poses(self) -> np.ndarray:
        """(K, 3) current world poses."""
        return values_to_poses(self.smoother.estimate(), self.count)

    def bias(self) -> dict[Hashable, float]:
        est = self.smoother.estimate()
        return {sid: float(est.atVector(bias_key(j))[0]) for sid, j in self.slots.items()}

    def scale(self) -> float:
        """The current range scale error ``k`` (0.0 when not estimated or before any range)."""
        if not self._scale_added:
            return 0.0
        return float(self.smoother.estimate().atVector(scale_key())[0])

    def covariances(self) -> np.ndarray:
        """(K, 3, 3) marginal covariances in W axes."""
        tangent = np.array(
            [self.smoother.marginal_covariance(pose_key(k)) for k in range(self.count)]
        )
        return tangent_to_world(self.poses(), tangent)
