"""The Plaza1/Plaza2 ranging data sets (CMU, Djugash & Singh) and the single-link protocol.

Files, shipped in the gtsam wheel under ``gtsam/Data``: ``GT`` [t, x, y, heading]
ground truth, ``DR`` [t, distance travelled, heading change] odometry increments (one per GT row
after the first), ``TD`` [t, antenna id, beacon id, range m], ``TL`` [beacon id, x, y]. Positions
are metres in the data set's world frame W. The odometry's heading convention differs from the
ground truth's in places (Plaza2 by pi), so only GT *positions* are used, for coverage and for
evaluation; nothing is initialised from the GT heading.

The DR distance is unsigned (never negative): where the vehicle backs up, the odometry integrates
forward motion. :func:`backward_steps` finds those steps from GT's direction of motion and
:func:`with_backward_steps_signed` gives them their sign, a correction of the data set that uses
GT and is meant for benchmarks (what the vehicle's encoders would have reported), never an input
a vehicle has.

Pure numpy/scipy: nothing here needs gtsam except :func:`plaza_path` to find the files.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import numpy as np
import scipy.io

from singlelink.factors.se2 import wrap_angle
from singlelink.factors.simulation import single_link

PLAZA_NAMES = ("Plaza1", "Plaza2")
#: a GT step shorter than this (metres) has no direction to judge
MOVING_STEP_M = 0.02
#: moving steps on either side of a step over which the DR-to-GT heading offset is averaged
HEADING_WINDOW = 50


def plaza_path(name: str) -> str:
    """Path of ``<name>_.mat`` in the installed gtsam wheel's data folder."""
    import gtsam

    if name not in PLAZA_NAMES:
        raise ValueError(f"unknown data set {name!r}; expected one of {PLAZA_NAMES}")
    return os.path.join(os.path.dirname(gtsam.__file__), "Data", f"{name}_.mat")


@dataclass(frozen=True)
class PlazaData:
    """One Plaza drive.

    Attributes:
        name: ``Plaza1`` or ``Plaza2``.
        times: (K,) pose times, seconds.
        gt_xy: (K, 2) ground-truth positions, metres in W.
        motions: (K-1, 3) odometry as body-frame motions ``(distance, 0, heading change)``
            (drive then turn, as GTSAM's Plaza examples compose ``Pose2(d, 0, dtheta)``).
        range_times: (M,) seconds; ``range_beacons``: (M,) beacon ids; ``ranges``: (M,) metres.
        beacons: beacon id → (2,) position, metres in W.
    """

    name: str
    times: np.ndarray
    gt_xy: np.ndarray
    motions: np.ndarray
    range_times: np.ndarray
    range_beacons: np.ndarray
    ranges: np.ndarray
    beacons: dict[int, np.ndarray]

    def dead_reckoning(self) -> np.ndarray:
        """(K, 3) odometry poses in N (origin at the first pose, x along its heading)."""
        from singlelink.factors.se2 import integrate

        return integrate(self.motions)

    def range_rows(self, mask: np.ndarray | None = None) -> list[tuple[float, int, float]]:
        """``(t, beacon id, range)`` rows, all or where ``mask`` (M,) is true."""
        m = np.ones(len(self.ranges), dtype=bool) if mask is None else np.asarray(mask, bool)
        return [
            (float(t), int(b), float(r))
            for t, b, r in zip(
                self.range_times[m], self.range_beacons[m], self.ranges[m], strict=True
            )
        ]

    def gt_at(self, t: np.ndarray) -> np.ndarray:
        """(M, 2) ground-truth positions interpolated at times ``t`` (M,), metres in W."""
        tt = np.asarray(t, dtype=float)
        x = np.interp(tt, self.times, self.gt_xy[:, 0])
        return np.column_stack([x, np.interp(tt, self.times, self.gt_xy[:, 1])])

    def segment(self, start: int, stop: int) -> PlazaData:
        """Poses ``start .. stop - 1`` and the ranges within their time span: a part of the
        drive as a session of its own (its VO starts again at its first pose)."""
        if not 0 <= start < stop - 1 < len(self.times):
            raise ValueError(f"segment {start}:{stop} of {len(self.times)} poses")
        t0, t1 = self.times[start], self.times[stop - 1]
        m = (self.range_times >= t0) & (self.range_times <= t1)
        return PlazaData(
            self.name,
            self.times[start:stop],
            self.gt_xy[start:stop],
            self.motions[start : stop - 1],
            self.range_times[m],
            self.range_beacons[m],
            self.ranges[m],
            self.beacons,
        )

    def head(self, count: int) -> PlazaData:
        """The first ``count`` poses and the ranges within their time span."""
        m = self.range_times <= self.times[count - 1]
        return PlazaData(
            self.name,
            self.times[:count],
            self.gt_xy[:count],
            self.motions[: count - 1],
            self.range_times[m],
            self.range_beacons[m],
            self.ranges[m],
            self.beacons,
        )


def load_plaza(name: str = "Plaza1", path: str | None = None) -> PlazaData:
    """Load ``Plaza1`` or ``Plaza2`` (from ``path`` or the gtsam wheel).

    Raises:
        ValueError: the file's arrays are inconsistent (DR not one row per GT row after the first).
    """
    mat = scipy.io.loadmat(path or plaza_path(name))
    gt, dr, td, tl = (np.asarray(mat[k], dtype=float) for k in ("GT", "DR", "TD", "TL"))
    if len(dr) != len(gt) - 1:
        raise ValueError(f"{name}: {len(dr)} DR rows for {len(gt)} GT rows (expected one fewer)")
    motions = np.column_stack([dr[:, 1], np.zeros(len(dr)), dr[:, 2]])
    order = np.argsort(td[:, 0], kind="stable")
    td = td[order]
    return PlazaData(
        name=name,
        times=gt[:, 0],
        gt_xy=gt[:, 1:3],
        motions=motions,
        range_times=td[:, 0],
        range_beacons=td[:, 2].astype(int),
        ranges=td[:, 3],
        beacons={int(b): np.array([x, y]) for b, x, y in tl},
    )


def backward_steps(data: PlazaData) -> np.ndarray:
    """Indices (n,) into ``data.motions`` of the steps during which the vehicle drove backwards.

    A step's GT direction of motion (W) minus the DR heading (N) at the step's middle is the
    N-to-W rotation, up to the DR's slow heading drift, on every forward step and that plus pi
    on a backward one. The step is backward when it is more than pi/2 from the circular mean
    of that difference over the ``HEADING_WINDOW`` moving steps on either side (itself
    included: a reversal lasts a few steps, its neighbours go forward). Steps on which GT moves
    less than ``MOVING_STEP_M`` are not judged.
    """
    dr = data.dead_reckoning()
    step = np.diff(data.gt_xy, axis=0)
    moving = np.flatnonzero(np.hypot(*step.T) > MOVING_STEP_M)
    if not len(moving):
        return moving
    heading = dr[:-1, 2] + 0.5 * data.motions[:, 2]
    offset = np.exp(1j * wrap_angle(np.arctan2(step[moving, 1], step[moving, 0]) - heading[moving]))
    sums = np.concatenate([[0.0], np.cumsum(offset)])
    idx = np.arange(len(moving))
    lo = np.clip(idx - HEADING_WINDOW, 0, None)
    hi = np.clip(idx + HEADING_WINDOW + 1, None, len(moving))
    local = np.angle(sums[hi] - sums[lo])
    return moving[np.abs(wrap_angle(np.angle(offset) - local)) > 0.5 * np.pi]


def with_backward_steps_signed(data: PlazaData) -> PlazaData:
    """``data`` with the DR distance of each :func:`backward_steps` step negated: the odometry
    with the sign the data set does not record (found from GT; for benchmarks only)."""
    motions = data.motions.copy()
    motions[backward_steps(data), 0] *= -1.0
    return replace(data, motions=motions)


def single_link_mask(data: PlazaData, radius: float) -> np.ndarray:
    """The single-link protocol: which ranges (M,) the vehicle may use.

    A beacon is in coverage within ``radius`` metres of the ground-truth position; the vehicle
    keeps its current link while that beacon is in coverage, otherwise links to the nearest
    beacon in coverage (or none). The link is evolved over the GT poses; a range is kept when
    its beacon is the link at the last pose at or before the range time.
    """
    ids = sorted(data.beacons)
    st = np.array([data.beacons[i] for i in ids])
    dist = np.hypot(
        data.gt_xy[:, None, 0] - st[None, :, 0], data.gt_xy[:, None, 1] - st[None, :, 1]
    )
    link = single_link(dist, radius)
    k = np.clip(np.searchsorted(data.times, data.range_times, side="right") - 1, 0, None)
    col = {b: j for j, b in enumerate(ids)}
    beacon_col = np.array([col[int(b)] for b in data.range_beacons])
    return link[k] == beacon_col


def _true_distances(data: PlazaData) -> np.ndarray:
    """(M,) ground-truth distance of each range's pose to its beacon, metres."""
    pos = data.gt_at(data.range_times)
    st = np.array([data.beacons[int(b)] for b in data.range_beacons])
    return np.hypot(*(pos - st).T)


def range_bias(data: PlazaData) -> tuple[float, float]:
    """Median and robust std (1.4826 MAD) of ``range - true distance``, metres (GT positions)."""
    err = data.ranges - _true_distances(data)
    med = float(np.median(err))
    return med, float(1.4826 * np.median(np.abs(err - med)))


@dataclass(frozen=True)
class RangeErrorModel:
    """``range = (1 + scale) d + offset + noise`` fitted against ground truth.

    Attributes:
        offset: additive range error, metres.
        scale: range scale error, dimensionless (0.069 = ranges read 6.9 % long).
        sigma: robust std (1.4826 MAD) of the residual about the fit, metres.
        inliers: how many ranges the final fit used (residual within 3 sigma).
    """

    offset: float
    scale: float
    sigma: float
    inliers: int

    def correct(self, ranges: np.ndarray) -> np.ndarray:
        """Measured ranges (M,) → distances (M,) with the fitted offset and scale removed."""
        return (np.asarray(ranges, dtype=float) - self.offset) / (1.0 + self.scale)


def range_error_model(data: PlazaData, iterations: int = 3) -> RangeErrorModel:
    """Fit :class:`RangeErrorModel` to ``range - true distance`` (GT positions), trimming
    residuals beyond 3 robust sigmas and refitting ``iterations`` times (NLOS outliers)."""
    d = _true_distances(data)
    err = data.ranges - d
    keep = np.ones(len(d), dtype=bool)
    for _ in range(iterations + 1):
        scale, offset = np.polyfit(d[keep], err[keep], 1)
        res = err - (scale * d + offset)
        sigma = float(1.4826 * np.median(np.abs(res[keep] - np.median(res[keep]))))
        keep = np.abs(res) < 3.0 * sigma
    return RangeErrorModel(float(offset), float(scale), sigma, int(keep.sum()))
