"""A pure-numpy simulator of a planar ground vehicle with VO and single-link ranging.

Frames and units (docs/design.md, "Frames and units"): poses are ``(x, y, phi)`` rows, metres
and radians; ground truth and VO live in the navigation frame N (origin and heading of the first
keyframe), station coordinates are given in N or in the world frame W; ``T_NW`` maps N to W as
``p_W = R(angle) p_N + translation``. Relative motions are body-frame ``Pose2.between`` rows
``(x, y, phi)`` of keyframe k+1 seen from keyframe k, which are the same in N and W.

The simulation itself is numpy (the VO noise model is :func:`factors.vo_sigmas`); everything
takes a ``numpy.random.Generator`` (or a seed) so that a run is reproducible.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from singlelink.factors.noise import vo_sigmas
from singlelink.factors.se2 import (
    compose,
    integrate,
    relative_motions,
    transform_poses,
    wrap_angle,
)

TrajectoryKind = Literal["straight", "arc", "s_curve", "random_turns", "loop"]

# Floors of the VO noise (those of factors.vo_sigmas), so that a standstill is not an
# infinitely confident measurement.
_VO_FLOOR_M = 1e-3
_VO_FLOOR_RAD = 1e-4
_STRAIGHT = 1e-12


def _rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _arc(curvature: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Body-frame motion ``(n, 3)`` along arcs of constant curvature (1/m) and length (m)."""
    dphi = curvature * length
    straight = np.abs(curvature) < _STRAIGHT
    k = np.where(straight, 1.0, curvature)
    x = np.where(straight, length, np.sin(dphi) / k)
    y = np.where(straight, 0.5 * curvature * length**2, (1.0 - np.cos(dphi)) / k)
    return np.stack([x, y, dphi], axis=-1)


def from_segments(
    segments: Sequence[tuple[float, float]],
    step_m: float = 1.0,
    start: Sequence[float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """Poses ``(K, 3)`` sampled every ``step_m`` metres of arc length along a chain of segments.

    Args:
        segments: ``(length m, curvature 1/m)`` pieces driven in order; curvature > 0 turns left.
        step_m: arc length between keyframes; the end of the path is always the last keyframe.
        start: the first pose ``(x, y, phi)``.
    """
    seg = np.asarray(segments, dtype=float).reshape(-1, 2)
    if step_m <= 0.0 or np.any(seg[:, 0] < 0.0) or not np.all(np.isfinite(seg)):
        raise ValueError("from_segments: step_m must be > 0 and segments finite, lengths >= 0")
    lengths, curvatures = seg[:, 0], seg[:, 1]
    total = float(lengths.sum())
    s = np.arange(0.0, total, step_m)
    if len(s) == 0 or total - s[-1] > 1e-9 * max(total, 1.0):
        s = np.append(s, total)
    # pose at the start of every segment, then the partial arc into the segment holding s
    seg_start = np.empty((len(seg) + 1, 3))
    seg_start[0] = start
    for i, piece in enumerate(_arc(curvatures, lengths)):
        seg_start[i + 1] = compose(seg_start[i], piece)
    bounds = np.concatenate([[0.0], np.cumsum(lengths)])
    idx = np.clip(np.searchsorted(bounds, s, side="right") - 1, 0, len(seg) - 1)
    return compose(seg_start[idx], _arc(curvatures[idx], s - bounds[idx]))


def from_waypoints(
    waypoints: Sequence[Sequence[float]],
    step_m: float = 1.0,
    turn_radius_m: float = 0.0,
) -> np.ndarray:
    """Poses ``(K, 3)`` along a polyline through ``waypoints`` (``(n, 2)`` metres).

    The vehicle starts at the first waypoint heading along the first leg; each corner is rounded
    with an arc of ``turn_radius_m`` (0 turns on the spot: the heading jumps at the corner and the
    keyframe there is kept). Waypoints in N starting at ``(0, 0)`` with the first leg along +x give
    a trajectory that starts at the N origin, as VO does.
    """
    pts = np.asarray(waypoints, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2 or not np.all(np.isfinite(pts)):
        raise ValueError("from_waypoints: waypoints must be a finite (n >= 2, 2) array")
    legs = np.diff(pts, axis=0)
    leg_len = np.hypot(legs[:, 0], legs[:, 1])
    if np.any(leg_len <= 0.0):
        raise ValueError(
            f"from_waypoints: waypoint {int(np.argmin(leg_len)) + 1} repeats the one before"
        )
    heading = np.arctan2(legs[:, 1], legs[:, 0])
    turns = wrap_angle(np.diff(heading))
    cut = turn_radius_m * np.tan(0.5 * np.abs(turns))
    trims = np.concatenate([[0.0], cut]) + np.concatenate([cut, [0.0]])
    if np.any(trims > leg_len + 1e-9):
        raise ValueError("from_waypoints: turn_radius_m too large for the legs")
    segments: list[tuple[float, float]] = []
    for i, length in enumerate(leg_len):
        segments.append((max(float(length - trims[i]), 0.0), 0.0))
        if i < len(turns):
            if turn_radius_m > 0.0:
                segments.append((turn_radius_m * abs(turns[i]), np.sign(turns[i]) / turn_radius_m))
            else:
                segments.append((0.0, 0.0))
    if turn_radius_m > 0.0:
        return from_segments(segments, step_m, (pts[0, 0], pts[0, 1], heading[0]))
    # sharp corners: sample each leg separately and turn on the spot at its end
    # sharp corners: sample each leg on its own; the corner keyframe keeps the incoming heading
    parts = [
        from_segments([(float(length), 0.0)], step_m, (*pts[i], heading[i]))[(1 if i else 0) :]
        for i, length in enumerate(leg_len)
    ]
    return np.concatenate(parts)


def trajectory(
    kind: TrajectoryKind,
    length_m: float,
    step_m: float = 1.0,
    rng: np.random.Generator | int | None = None,
    *,
    radius_m: float | None = None,
    max_curvature: float = 0.1,
    turn_length_m: float = 10.0,
) -> np.ndarray:
    """Ground-truth planar poses ``(K, 3)`` in N of a ground vehicle starting at ``(0, 0, 0)``.

    Args:
        kind: ``"straight"`` along +x; ``"arc"`` a constant left turn of ``radius_m`` (default: a
            quarter circle over ``length_m``; negative turns right); ``"s_curve"`` left then right,
            curvature ``max_curvature * sin(2 pi s / length_m)``; ``"random_turns"`` smooth random
            heading changes: curvature a random walk correlated over ``turn_length_m`` metres and
            bounded by ``max_curvature`` (1/m); ``"loop"`` a closed circle of circumference
            ``length_m`` (the last pose equals the first).
        length_m: path length, metres; ``step_m``: arc length between keyframes, metres.
        rng: generator or seed (only ``"random_turns"`` draws).
    """
    if length_m <= 0.0 or step_m <= 0.0:
        raise ValueError("trajectory: length_m and step_m must be > 0")
    if kind == "straight":
        return from_segments([(length_m, 0.0)], step_m)
    if kind == "arc":
        radius = radius_m if radius_m is not None else 2.0 * length_m / np.pi
        return from_segments([(length_m, 1.0 / radius)], step_m)
    if kind == "loop":
        return from_segments([(length_m, 2.0 * np.pi / length_m)], step_m)
    n = max(int(np.ceil(length_m / step_m)), 1)
    ds = np.full(n, length_m / n)
    s_mid = (np.arange(n) + 0.5) * ds
    if kind == "s_curve":
        curvature = max_curvature * np.sin(2.0 * np.pi * s_mid / length_m)
    elif kind == "random_turns":
        gen = _rng(rng)
        # an Ornstein-Uhlenbeck curvature: correlation length turn_length_m, stationary std
        # max_curvature / 2, clipped to the bound
        a = np.exp(-ds[0] / turn_length_m)
        noise = gen.normal(0.0, 0.5 * max_curvature * np.sqrt(1.0 - a * a), n)
        curvature = np.empty(n)
        k = gen.normal(0.0, 0.5 * max_curvature)
        for i in range(n):
            k = a * k + noise[i]
            curvature[i] = k
        curvature = np.clip(curvature, -max_curvature, max_curvature)
    else:
        raise ValueError(f"trajectory: unknown kind {kind!r}")
    return from_segments(list(zip(ds, curvature, strict=True)), step_m=float(ds[0]))


def vo_sigmas_array(
    relative: np.ndarray,
    fraction: float = 0.01,
    heading_sigma_per_m: float = 1e-3,
    floor_m: float = _VO_FLOOR_M,
    floor_rad: float = _VO_FLOOR_RAD,
) -> np.ndarray:
    """Sigmas ``(K-1, 3)`` (m, m, rad) of VO relative motions ``(K-1, 3)``.

    The paper's model of :func:`factors.vo_sigmas` with this module's argument order:
    ``fraction`` of the distance travelled in x and y, ``heading_sigma_per_m`` radians per metre
    in heading, each with a floor.
    """
    return vo_sigmas(relative, fraction, floor_m, heading_sigma_per_m, floor_rad)


def vo_drift(
    truth: np.ndarray,
    fraction: float = 0.01,
    rng: np.random.Generator | int | None = None,
    heading_sigma_per_m: float = 1e-3,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """VO as a random walk over the true poses ``truth`` ``(K, 3)`` in N.

    Each body-frame relative motion gets Gaussian noise of the sigmas of
    :func:`vo_sigmas_array` (``fraction`` x translation length in x and y, plus
    ``heading_sigma_per_m`` x length in heading); the noisy motions are re-integrated from the
    first true pose, so the VO poses drift.

    Returns:
        ``(vo_poses (K, 3) in N, relative (K-1, 3) the noisy measured motions,
        relative_sigmas (K-1, 3) their standard deviations)``.
    """
    truth = np.asarray(truth, dtype=float)
    true_rel = relative_motions(truth)
    sigmas = vo_sigmas_array(true_rel, fraction, heading_sigma_per_m)
    measured = true_rel + _rng(rng).normal(size=true_rel.shape) * sigmas
    measured[:, 2] = wrap_angle(measured[:, 2])
    return integrate(measured, truth[0]), measured, sigmas


def ranges(
    truth: np.ndarray,
    station_xy: Sequence[float],
    rng: np.random.Generator | int | None = None,
    sigma: float | None = None,
    sigma_fraction: float | None = None,
    coverage_radius: float | None = None,
    outlier_fraction: float = 0.0,
    outlier_range: tuple[float, float] = (5.0, 20.0),
    bias: float = 0.0,
    scale: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Simulated ranges (Eq. 6) from the keyframes ``truth`` ``(K, 2 or 3)`` to one station.

    Args:
        station_xy: the station, metres, in the frame of ``truth``.
        sigma: absolute range noise std, metres; ``sigma_fraction``: noise std as a fraction of the
            true range (give one or both; both add in quadrature; neither is noise-free).
        coverage_radius: only keyframes at true distance <= this (metres) get a range.
        outlier_fraction: share of the ranges (rounded) that get a positive NLOS error drawn
            uniformly from ``outlier_range`` (metres).
        bias: additive offset, metres, on every range.
        scale: range scale error: the range reads ``(1 + scale)`` times the distance.

    Returns:
        ``(indices (M,) of the keyframes ranged, ranges (M,) metres)``; ranges are clipped at 0.
    """
    gen = _rng(rng)
    pts = np.asarray(truth, dtype=float)[:, :2]
    true = np.hypot(pts[:, 0] - station_xy[0], pts[:, 1] - station_xy[1])
    idx = (
        np.arange(len(pts)) if coverage_radius is None else np.flatnonzero(true <= coverage_radius)
    )
    d = true[idx]
    std = np.zeros_like(d)
    if sigma is not None:
        std = std + sigma**2
    if sigma_fraction is not None:
        std = std + (sigma_fraction * d) ** 2
    rho = (1.0 + scale) * d + gen.normal(size=d.shape) * np.sqrt(std) + bias
    n_out = int(round(outlier_fraction * len(idx)))
    if n_out:
        which = gen.choice(len(idx), size=n_out, replace=False)
        rho[which] += gen.uniform(outlier_range[0], outlier_range[1], n_out)
    return idx, np.maximum(rho, 0.0)


@dataclass(frozen=True)
class TwoStationDrive:
    """The paper's Fig. 7/10 scenario: two stations heard in sequence, no overlap.

    Attributes:
        times: ``(K,)`` keyframe times, seconds from the first keyframe.
        truth_n, truth_w: ``(K, 3)`` true poses in N and in W.
        vo_n: ``(K, 3)`` VO poses in N (drifting; the first equals the truth, the N origin).
        vo_relative, vo_sigmas: ``(K-1, 3)`` measured body-frame VO motions and their sigmas.
        range_rows: ``(t s, station_id, range m)``, only the current single link per keyframe.
        range_keyframes: ``(M,)`` keyframe index of each row of ``range_rows``.
        range_sigmas: ``(M,)`` the std used for each range, metres.
        stations_w, stations_n: station id -> ``(x, y)`` metres in W and (true) in N.
        T_NW: the true ``(angle rad, translation (2,) m)`` with ``p_W = R(angle) p_N + t``.
        coverage_radius: metres.
    """

    times: np.ndarray
    truth_n: np.ndarray
    truth_w: np.ndarray
    vo_n: np.ndarray
    vo_relative: np.ndarray
    vo_sigmas: np.ndarray
    range_rows: list[tuple[float, str, float]]
    range_keyframes: np.ndarray
    range_sigmas: np.ndarray
    stations_w: dict[str, tuple[float, float]]
    stations_n: dict[str, tuple[float, float]]
    T_NW: tuple[float, np.ndarray]
    coverage_radius: float
    meta: dict[str, float] = field(default_factory=dict)

    def ranges_of(self, station_id: str) -> tuple[np.ndarray, np.ndarray]:
        """``(keyframe indices (M,), ranges (M,) m)`` of one station's rows."""
        rows = [i for i, row in enumerate(self.range_rows) if row[1] == station_id]
        return self.range_keyframes[rows], np.array([self.range_rows[i][2] for i in rows])


# Fig. 7-like geometry in N: a drive east, a left turn inside station A's circle, north through
# a dead zone, a right turn inside station B's circle, then east.
_DRIVE_WAYPOINTS = ((0.0, 0.0), (16.0, 0.0), (16.0, 42.0), (40.0, 42.0))
_DRIVE_STATIONS_N = {"A": (12.0, 5.0), "B": (20.0, 38.0)}


def single_link(distances: np.ndarray, coverage_radius: float) -> np.ndarray:
    """The single-link protocol over ``(K, S)`` true distances, metres.

    Keep the current station while it is in coverage, else link to the nearest one in coverage,
    else none. Returns ``(K,)`` station column indices, -1 for no link.
    """
    link = np.full(len(distances), -1)
    current = -1
    for k, row in enumerate(distances):
        if current < 0 or row[current] > coverage_radius:
            inside = np.flatnonzero(row <= coverage_radius)
            current = int(inside[np.argmin(row[inside])]) if len(inside) else -1
        link[k] = current
    return link


def two_station_drive(
    rng: np.random.Generator | int | None = None,
    coverage_radius: float = 10.0,
    sigma_fraction: float = 0.005,
    vo_fraction: float = 0.01,
    *,
    sigma: float | None = None,
    heading_sigma_per_m: float = 1e-3,
    step_m: float = 1.0,
    speed_mps: float = 2.0,
    turn_radius_m: float = 5.0,
    bias: float = 0.0,
    outlier_fraction: float = 0.0,
    scale: float = 0.0,
) -> TwoStationDrive:
    """Simulate the paper's Fig. 7/10 drive: station A's 10 m circle, a dead zone, station B's.

    The path (in N, about 75 m, one keyframe per ``step_m`` at ``speed_mps``) turns inside each
    circle, so each contact window is observable; the circles do not overlap. ``T_NW`` is drawn
    from ``rng`` (angle uniform, translation uniform in +-100 m) so that the start pose is unknown.
    Ranges follow :func:`ranges` (``sigma_fraction`` of the range, plus ``sigma`` m absolute) and
    are taken only to the current single link (:func:`single_link`).
    """
    gen = _rng(rng)
    truth_n = from_waypoints(_DRIVE_WAYPOINTS, step_m, turn_radius_m)
    times = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(truth_n[:, :2], axis=0).T))])
    times = times / speed_mps
    angle = float(gen.uniform(-np.pi, np.pi))
    translation = gen.uniform(-100.0, 100.0, 2)
    truth_w = transform_poses(truth_n, angle, translation)
    vo_n, vo_rel, vo_sig = vo_drift(truth_n, vo_fraction, gen, heading_sigma_per_m)
    ids = list(_DRIVE_STATIONS_N)
    st_n = np.array([_DRIVE_STATIONS_N[i] for i in ids])
    st_w = transform_poses(st_n, angle, translation)
    dist = np.hypot(truth_n[:, None, 0] - st_n[None, :, 0], truth_n[:, None, 1] - st_n[None, :, 1])
    link = single_link(dist, coverage_radius)
    rows: list[tuple[float, str, float]] = []
    keyframes: list[int] = []
    sig: list[float] = []
    for j, sid in enumerate(ids):
        on = np.flatnonzero(link == j)
        idx, rho = ranges(
            truth_n[on],
            st_n[j],
            gen,
            sigma=sigma,
            sigma_fraction=sigma_fraction,
            outlier_fraction=outlier_fraction,
            bias=bias,
            scale=scale,
        )
        d = dist[on[idx], j]
        std = np.sqrt((sigma or 0.0) ** 2 + ((sigma_fraction or 0.0) * d) ** 2)
        for k, r, s in zip(on[idx], rho, std, strict=True):
            rows.append((float(times[k]), sid, float(r)))
            keyframes.append(int(k))
            sig.append(float(s))
    order = np.argsort([r[0] for r in rows], kind="stable")
    return TwoStationDrive(
        times=times,
        truth_n=truth_n,
        truth_w=truth_w,
        vo_n=vo_n,
        vo_relative=vo_rel,
        vo_sigmas=vo_sig,
        range_rows=[rows[i] for i in order],
        range_keyframes=np.array(keyframes, dtype=int)[order],
        range_sigmas=np.array(sig)[order],
        stations_w={sid: (float(p[0]), float(p[1])) for sid, p in zip(ids, st_w, strict=True)},
        stations_n={sid: (float(p[0]), float(p[1])) for sid, p in zip(ids, st_n, strict=True)},
        T_NW=(angle, translation),
        coverage_radius=coverage_radius,
        meta={"speed_mps": speed_mps, "step_m": step_m, "bias": bias, "scale": scale},
    )


@dataclass(frozen=True)
class StreetGridDrive(TwoStationDrive):
    """A long drive on a square street grid with a ranging station at every intersection.

    The attributes and their meaning are those of :class:`TwoStationDrive` (``ranges_of``
    included); W is the grid frame (intersection ``(i, j)`` at ``(i block_m, j block_m)``, station
    id ``"s_ii_jj"`` by column ``i`` and row ``j``), N the frame of the first true pose.
    """


# Grid directions, counter-clockwise: a left turn is +1, a right turn -1 (mod 4).
_GRID_DIRS = np.array([(1, 0), (0, 1), (-1, 0), (0, -1)])
# Keyframes per chunk of the single-link pass (bounds the dense distance arrays).
_GRID_CHUNK = 4096


def _grid_route(gen: np.random.Generator, blocks: int, n_edges: int) -> np.ndarray:
    """Intersections ``(n_edges + 1, 2)`` (integer grid indices) of a random route on the grid.

    The first edge is drawn uniformly (start node and a direction staying in the grid); at
    every further intersection the route goes straight, left or right, uniformly among the moves
    that stay in ``[0, blocks]^2`` (never a U-turn).
    """
    node = gen.integers(0, blocks + 1, 2)
    first = [
        d
        for d in range(4)
        if np.all((node + _GRID_DIRS[d] >= 0) & (node + _GRID_DIRS[d] <= blocks))
    ]
    d = first[int(gen.integers(len(first)))]
    nodes = np.empty((n_edges + 1, 2), dtype=int)
    nodes[0], nodes[1] = node, node + _GRID_DIRS[d]
    u = gen.random(n_edges)
    for e in range(1, n_edges):
        here = nodes[e]
        options = [
            c
            for c in (d, (d + 1) % 4, (d + 3) % 4)
            if 0 <= here[0] + _GRID_DIRS[c, 0] <= blocks
            and 0 <= here[1] + _GRID_DIRS[c, 1] <= blocks
        ]
        d = options[int(u[e] * len(options))]
        nodes[e + 1] = here + _GRID_DIRS[d]
    return nodes


def _grid_single_link(
    pos_w: np.ndarray,
    pos_n: np.ndarray,
    st_n: np.ndarray,
    blocks: int,
    block_m: float,
    radius: float,
) -> np.ndarray:
    """:func:`single_link` over all grid stations, computed against nearby stations only.

    Keyframes are taken in chunks of ``_GRID_CHUNK``; in each, the candidates of a keyframe are
    the intersections of a small window around it (every station within ``radius`` is in it),
    and :func:`single_link` runs on the ``(chunk, stations in coverage in the chunk)`` array. The
    link is carried into the next chunk by a leading row where only the current station is in
    coverage. Returns ``(K,)`` flat station indices ``i (blocks + 1) + j``, -1 for no link.
    """
    n = blocks + 1
    width = int(np.floor(2.0 * radius / block_m)) + 2
    offsets = np.arange(width)
    link = np.full(len(pos_w), -1)
    current = -1
    for start in range(0, len(pos_w), _GRID_CHUNK):
        w, p = pos_w[start : start + _GRID_CHUNK], pos_n[start : start + _GRID_CHUNK]
        lo = np.floor((w - radius) / block_m).astype(int)
        ii = lo[:, 0, None, None] + offsets[None, :, None]
        jj = lo[:, 1, None, None] + offsets[None, None, :]
        ii, jj = np.broadcast_arrays(ii, jj)
        ii, jj = ii.reshape(len(w), -1), jj.reshape(len(w), -1)
        valid = (ii >= 0) & (ii < n) & (jj >= 0) & (jj < n)
        flat = np.where(valid, ii * n + jj, 0)
        dist = np.hypot(p[:, None, 0] - st_n[flat, 0], p[:, None, 1] - st_n[flat, 1])
        inside = valid & (dist <= radius)
        cols = np.unique(flat[inside])
        if len(cols) == 0:
            current = -1
            continue
        dense = np.full((len(w) + 1, len(cols)), np.inf)
        rows, which = np.nonzero(inside)
        dense[rows + 1, np.searchsorted(cols, flat[rows, which])] = dist[rows, which]
        carry = int(np.searchsorted(cols, current)) if current >= 0 else -1
        if carry >= 0 and (carry == len(cols) or cols[carry] != current):
            carry = -1
        if carry >= 0:
            dense[0, carry] = 0.0
        got = single_link(dense, radius)[1:]
        link[start : start + len(w)] = np.where(got >= 0, cols[np.maximum(got, 0)], -1)
        current = int(link[start + len(w) - 1])
    return link


def street_grid_drive(
    duration_s: float,
    rng: np.random.Generator | int | None = None,
    *,
    speed_mps: float = 5.0,
    keyframe_hz: float = 2.0,
    block_m: float = 100.0,
    blocks: int = 8,
    turn_radius_m: float = 8.0,
    coverage_radius: float = 30.0,
    sigma: float = 0.3,
    vo_fraction: float = 0.01,
    heading_sigma_per_m: float = 1e-3,
    bias: float = 0.0,
    scale: float = 0.0,
    outlier_fraction: float = 0.0,
) -> StreetGridDrive:
    """Simulate an all-day drive on a ``blocks`` x ``blocks`` street grid, stations at corners.

    Streets run every ``block_m`` metres in x and y of W over ``[0, blocks block_m]^2``. The route
    starts in the middle of a random street, heading along it; at each intersection it goes
    straight, left or right at random, never a U-turn and never leaving the grid (so it keeps
    revisiting the same streets); turns are arcs of ``turn_radius_m`` (:func:`from_waypoints`).
    Keyframes come at ``keyframe_hz`` at constant ``speed_mps`` for ``duration_s`` seconds
    (``floor(duration_s keyframe_hz)`` of them, times from 0). VO is :func:`vo_drift`. Each
    keyframe gets one range (:func:`ranges`: ``sigma`` m absolute, ``bias``, ``scale``,
    ``outlier_fraction``) to its current single link (:func:`single_link` over the stations
    within ``coverage_radius``), or none in the dead zones between intersections. ``T_NW`` is the
    first true pose in W. Runs in O(K) time and memory: distances are only computed to the
    stations near each keyframe.
    """
    n_kf = int(np.floor(duration_s * keyframe_hz + 1e-9))
    if n_kf < 2 or speed_mps <= 0.0 or keyframe_hz <= 0.0:
        raise ValueError("street_grid_drive: need speed, rate > 0 and at least two keyframes")
    if blocks < 1 or block_m <= 0.0 or not 0.0 <= turn_radius_m <= 0.5 * block_m:
        raise ValueError(
            "street_grid_drive: need blocks >= 1, block_m > 0, turn_radius_m <= block_m/2"
        )
    if coverage_radius <= 0.0 or sigma < 0.0:
        raise ValueError("street_grid_drive: need coverage_radius > 0 and sigma >= 0")
    gen = _rng(rng)
    step = speed_mps / keyframe_hz
    length = (n_kf - 1) * step
    # each turn shortens a block by (2 - pi/2) turn_radius_m; two spare blocks for the tail
    n_edges = int(np.ceil(length / (block_m - (2.0 - 0.5 * np.pi) * turn_radius_m))) + 2
    nodes = _grid_route(gen, blocks, n_edges)
    way_w = np.concatenate([[0.5 * (nodes[0] + nodes[1])], nodes[1:]]) * block_m
    d0 = way_w[1] - way_w[0]
    angle = float(np.arctan2(d0[1], d0[0]))
    translation = way_w[0].copy()
    way_n = transform_poses(way_w - translation, -angle, (0.0, 0.0))
    truth_n = from_waypoints(way_n.tolist(), step, turn_radius_m)[:n_kf]
    if len(truth_n) < n_kf:
        raise RuntimeError("street_grid_drive: route too short (a bug)")
    truth_w = transform_poses(truth_n, angle, translation)
    times = np.arange(n_kf) / keyframe_hz
    vo_n, vo_rel, vo_sig = vo_drift(truth_n, vo_fraction, gen, heading_sigma_per_m)

    n = blocks + 1
    grid = np.arange(n) * block_m
    st_w = np.stack(np.meshgrid(grid, grid, indexing="ij"), axis=-1).reshape(-1, 2)
    st_n = transform_poses(st_w - translation, -angle, (0.0, 0.0))
    ids = [f"s_{i:02d}_{j:02d}" for i in range(n) for j in range(n)]
    link = _grid_single_link(truth_w[:, :2], truth_n[:, :2], st_n, blocks, block_m, coverage_radius)

    # one ranges() call per station over the keyframes linked to it; every keyframe is
    # ranged at most once, so the results are gathered by keyframe (time order)
    linked = np.flatnonzero(link >= 0)
    by_station = linked[np.argsort(link[linked], kind="stable")]
    stations, starts = np.unique(link[by_station], return_index=True)
    rho = np.full(n_kf, np.nan)
    groups = np.split(by_station, starts[1:]) if len(stations) else []  # none: no station heard
    for j, on in zip(stations, groups, strict=True):
        idx, r = ranges(
            truth_n[on],
            st_n[j],
            gen,
            sigma=sigma,
            outlier_fraction=outlier_fraction,
            bias=bias,
            scale=scale,
        )
        rho[on[idx]] = r
    return StreetGridDrive(
        times=times,
        truth_n=truth_n,
        truth_w=truth_w,
        vo_n=vo_n,
        vo_relative=vo_rel,
        vo_sigmas=vo_sig,
        range_rows=[(float(times[k]), ids[link[k]], float(rho[k])) for k in linked.tolist()],
        range_keyframes=linked,
        range_sigmas=np.full(len(linked), float(sigma)),
        stations_w={sid: (float(p[0]), float(p[1])) for sid, p in zip(ids, st_w, strict=True)},
        stations_n={sid: (float(p[0]), float(p[1])) for sid, p in zip(ids, st_n, strict=True)},
        T_NW=(angle, translation),
        coverage_radius=coverage_radius,
        meta={
            "duration_s": float(duration_s),
            "speed_mps": speed_mps,
            "keyframe_hz": keyframe_hz,
            "step_m": step,
            "block_m": block_m,
            "blocks": float(blocks),
            "turn_radius_m": turn_radius_m,
            "sigma": sigma,
            "bias": bias,
            "scale": scale,
        },
    )
