"""The one place the service calls the estimator: a session's log in, a JSON-able estimate out.

``estimate_log`` is a pure function of the log (keyframes, ranges, stations, options), so a
session's estimate can be rebuilt from its log exactly. It calls ``factors.solve_session`` on the
whole log (a batch re-solve, sorted by time, so arrival order does not matter).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.storage import SessionLog
from factors import SessionResult, solve_session


@dataclass(frozen=True)
class EstimateOutput:
    """``summary``: status, anchors, transform and the current pose; ``trajectory``: per-keyframe
    times, world poses and covariances (or null) and nav-frame poses. Both JSON-able."""

    status: str
    summary: dict[str, Any]
    trajectory: dict[str, Any]


def clean(value: Any) -> Any:
    """JSON-safe copy: arrays to lists, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return clean(value.tolist())
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def log_arrays(log: SessionLog, default_sigma: float) -> dict[str, Any]:
    """The log as the estimator's inputs: times (K,) s, poses_n (K, 3) m/rad in N, range rows
    (t, station_id, range m[, sigma m]) sorted by time, stations_w {id: (x, y)} m in W, and
    odometry sigmas (K-1, 3) where every keyframe after the first carries a covariance."""
    keyframes = log.keyframes
    times = np.array([k.t for k in keyframes], dtype=float)
    poses_n = np.array([[k.x, k.y, k.phi] for k in keyframes], dtype=float).reshape(-1, 3)
    rows = []
    for r in log.ranges:
        station = log.stations.get(r.station_id)
        sigma = r.sigma or (station.range_sigma if station else None)
        row: tuple[Any, ...] = (float(r.t), r.station_id, float(r.range_m))
        rows.append(row + (float(sigma),) if sigma else row)
    used = {r[1] for r in rows}
    stations_w = {
        sid: (float(s.x), float(s.y)) for sid, s in sorted(log.stations.items()) if sid in used
    }
    covs = [k.covariance_json for k in keyframes[1:]]
    odometry_sigmas = None
    if covs and all(c is not None for c in covs):
        diag = np.array([np.diag(json.loads(c)) for c in covs if c is not None], dtype=float)
        if np.all(diag > 0.0):
            odometry_sigmas = np.sqrt(diag)
    return {
        "times": times,
        "poses_n": poses_n,
        "ranges": rows,
        "stations_w": stations_w,
        "odometry_sigmas": odometry_sigmas,
        "sigma_range": default_sigma,
    }


def _empty(log: SessionLog, inputs: dict[str, Any], message: str) -> EstimateOutput:
    times, poses_n = inputs["times"], inputs["poses_n"]
    counts: dict[str, int] = {}
    for row in inputs["ranges"]:
        counts[row[1]] = counts.get(row[1], 0) + 1
    summary = {
        "status": "no_fix",
        "message": message,
        "keyframes": len(times),
        "ranges": len(inputs["ranges"]),
        "anchors": [
            {
                "station_id": sid,
                "status": "not_observable",
                "position_n": None,
                "covariance_n": None,
                "ranges": n,
            }
            for sid, n in sorted(counts.items())
        ],
        "transform": {
            "status": "no_fix",
            "rotation": None,
            "translation": None,
            "covariance": None,
            "stations": [],
        },
        "current": clean(_current(times, None, None, poses_n, None)),
    }
    trajectory = {"times": clean(times), "world": None, "world_covariances": None}
    trajectory["nav"] = clean(poses_n)
    return EstimateOutput("no_fix", summary, trajectory)


def _current(
    times: np.ndarray,
    world: np.ndarray | None,
    world_cov: np.ndarray | None,
    nav: np.ndarray,
    ambiguity: dict[str, Any] | None,
) -> dict[str, Any]:
    if len(times) == 0:
        return {"t": None, "pose": None, "covariance": None, "pose_n": None, "ambiguity": None}
    return {
        "t": float(times[-1]),
        "pose": world[-1] if world is not None else None,
        "covariance": world_cov[-1] if world_cov is not None else None,
        "pose_n": nav[-1],
        "ambiguity": ambiguity,
    }


def estimate_log(log: SessionLog, default_sigma: float = 1.0) -> EstimateOutput:
    """Solve a session's whole log. Deterministic: the same log gives the same output."""
    inputs = log_arrays(log, default_sigma)
    if len(inputs["times"]) < 2:
        return _empty(log, inputs, "fewer than two keyframes")
    if not inputs["ranges"]:
        return _empty(log, inputs, "no ranges yet")
    result = solve_session(
        inputs["times"],
        inputs["poses_n"],
        inputs["ranges"],
        inputs["stations_w"],
        sigma_range=inputs["sigma_range"],
        estimate_bias=bool(log.options.get("estimate_bias", True)),
        robust=bool(log.options.get("robust", True)),
        odometry_sigmas_n=inputs["odometry_sigmas"],
    )
    return from_result(inputs, result)


def from_result(inputs: dict[str, Any], result: SessionResult) -> EstimateOutput:
    """Map a :class:`factors.SessionResult` to the stored summary and trajectory."""
    times, poses_n = inputs["times"], inputs["poses_n"]
    resolved = result.status == "resolved"
    world = np.asarray(result.world_poses) if resolved else None
    world_cov = np.asarray(result.world_covariances) if resolved else None
    nav = np.asarray(result.nav_poses) if resolved else poses_n
    ambiguity = None
    if result.ambiguity is not None:
        radius = float(result.ambiguity.radii(poses_n[-1:, :2])[0])
        ambiguity = {
            "station_id": str(result.ambiguity.station_id),
            "center_w": clean(result.ambiguity.center_w),
            "radius": radius,
        }
    tf = result.transform
    summary = {
        "status": result.status,
        "message": result.message,
        "keyframes": len(times),
        "ranges": len(inputs["ranges"]),
        "anchors": [
            {
                "station_id": str(a.station_id),
                "status": a.status,
                "position_n": clean(a.position_n) if a.status == "ok" else None,
                "covariance_n": clean(a.covariance_n) if a.status == "ok" else None,
                "ranges": a.n_ranges,
            }
            for _, a in sorted(result.anchors.items(), key=lambda kv: str(kv[0]))
        ],
        "transform": {
            "status": result.status,
            "rotation": float(tf.theta) if tf is not None else None,
            "translation": clean(tf.translation) if tf is not None else None,
            "covariance": clean(tf.covariance) if tf is not None else None,
            "stations": [str(s) for s in result.alignment.stations] if result.alignment else [],
        },
        "current": clean(_current(times, world, world_cov, nav, ambiguity)),
        "bias": clean(result.bias),
        "bias_sigma": clean(result.bias_sigma),
        "residuals": clean(result.residuals),
        "integrity": clean(result.integrity.to_dict()) if result.integrity else None,
        "rejected": len(result.rejected),
    }
    trajectory = {
        "times": clean(times),
        "world": clean(world) if world is not None else None,
        "world_covariances": clean(world_cov) if world_cov is not None else None,
        "nav": clean(nav),
    }
    return EstimateOutput(result.status, summary, trajectory)
