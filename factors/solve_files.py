"""Solve a drive from files: VO poses in N, a ranges log, station coordinates → W trajectory.

The library behind ``singlelink solve``: :func:`solve_files` reads the three inputs
(:mod:`singlelink.factors.trajectory_io`, :mod:`singlelink.factors.ranging_io`), runs
:func:`singlelink.factors.solve_session` on them and returns a :class:`FileSolution` that
writes the world trajectory (TUM, KITTI or CSV), a JSON report and a plot.

Usage::

    from singlelink.factors.solve_files import solve_files

    sol = solve_files("vo.tum", "ranges.csv", "stations.csv", sigma_fraction=0.005)
    sol.result.status                      # "resolved", "ambiguous" or "no_fix"
    sol.write_trajectory("world.tum")      # W poses at the keyframe times
    report = sol.report(truth=read_trajectory("truth.tum"))  # with the ATE against it

The command line::

    singlelink solve vo.tum ranges.csv stations.csv --out world.tum --report report.json \\
        [--plot world.png] [--truth truth.tum] [--sigma-fraction 0.005] ...

Inputs: VO keyframe poses in N, ``(x m, y m, yaw rad)`` at times in seconds (TUM, KITTI with a
times file, or CSV); ranges ``t,station_id,range_m[,sigma_m]`` on the same clock; stations
``station_id,x,y`` in W, metres (CSV or YAML).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from singlelink.factors.jsonsafe import jsonable
from singlelink.factors.ranging_io import RangeRow, read_ranges, read_stations
from singlelink.factors.session import SessionResult, solve_session
from singlelink.factors.trajectory import ate_statistics
from singlelink.factors.trajectory_io import (
    Trajectory,
    TrajectoryFormat,
    read_trajectory,
    write_trajectory,
)

__all__ = [
    "FileSolution",
    "SessionInputs",
    "plot_solution",
    "read_session_inputs",
    "solve_files",
]

PathLike = str | os.PathLike[str]
#: seconds: a truth pose is matched to an estimated one this close in time (evo's default)


@dataclass(frozen=True)
class SessionInputs:
    """What :func:`solve_session` takes, read from files.

    Attributes:
        times: (K,) keyframe times, seconds.
        poses_n: (K, 3) VO keyframe poses ``(x m, y m, yaw rad)`` in N.
        ranges: ``(t s, station_id, range_m[, sigma_m])`` rows.
        stations_w: station id → ``(x, y)`` in W, metres.
    """

    times: np.ndarray
    poses_n: np.ndarray
    ranges: list[RangeRow]
    stations_w: dict[str, tuple[float, float]]


def read_session_inputs(
    vo_path: PathLike,
    ranges_path: PathLike,
    stations_path: PathLike,
    *,
    vo_format: str | None = None,
    vo_times: PathLike | None = None,
) -> SessionInputs:
    """Read the VO poses, ranges and stations files.

    Args:
        vo_path: VO keyframe poses in N (``tum``, ``kitti``, ``csv``; see ``vo_format``).
        ranges_path: ranges CSV.
        stations_path: stations CSV or YAML.
        vo_format: the VO file's format; ``None``: from its extension.
        vo_times: times file of a KITTI VO file (required for KITTI, which has no times).

    Raises:
        ValueError: a malformed file (naming file and line), or KITTI poses without times.
        OSError: a file that cannot be read.
    """
    traj = read_trajectory(vo_path, vo_format, times=vo_times)
    if traj.times is None:
        raise ValueError(f"{os.fspath(vo_path)}: KITTI poses hold no times; give a times file")
    if len(traj.poses) == 0:
        raise ValueError(f"{os.fspath(vo_path)}: no poses")
    return SessionInputs(
        traj.times, traj.poses, read_ranges(ranges_path), read_stations(stations_path)
    )


@dataclass(frozen=True)
class FileSolution:
    """A solved drive and what it was solved from.

    Attributes:
        inputs: the inputs read from the files.
        result: :func:`solve_session`'s result (W poses at ``inputs.times``).
    """

    inputs: SessionInputs
    result: SessionResult

    @property
    def times(self) -> np.ndarray:
        """(K,) keyframe times, seconds."""
        return self.inputs.times

    def write_trajectory(
        self,
        path: PathLike,
        fmt: str | None = None,
        *,
        times_path: PathLike | None = None,
    ) -> TrajectoryFormat:
        """Write the world trajectory (W poses at the keyframe times; CSV adds the covariances).

        Args:
            path: the file; the format from ``fmt`` or the extension (``.tum``, ``.kitti``,
                ``.csv``).
            fmt: ``tum``, ``kitti`` or ``csv``.
            times_path: KITTI only: a times file to write next to it.

        Raises:
            ValueError: the session is not resolved (there are no world poses).
        """
        if self.result.status != "resolved":
            raise ValueError(
                f"the session is {self.result.status}, no world trajectory: {self.result.message}"
            )
        return write_trajectory(
            path,
            self.times,
            self.result.world_poses,
            fmt,
            covariances=self.result.world_covariances,
            times_path=times_path,
        )

    def report(self, truth: Trajectory | None = None) -> dict[str, Any]:
        """A JSON-safe report: ``SessionResult.to_dict()`` (status, message, anchors, transform
        ``T_NW``, integrity, world poses and covariances, ...; NaN as ``None``), the keyframe
        ``times``, input counts, and with ``truth`` the ``ate`` of
        :func:`singlelink.factors.trajectory.ate_statistics` (``None`` unless resolved)."""
        out: dict[str, Any] = {
            "status": self.result.status,
            "message": self.result.message,
            "inputs": {
                "keyframes": len(self.times),
                "ranges": len(self.inputs.ranges),
                "stations": len(self.inputs.stations_w),
            },
            **jsonable(self.result.to_dict()),
            "times": self.times.tolist(),
        }
        if truth is not None:
            out["ate"] = (
                ate_statistics(self.times, self.result.world_poses, truth.times, truth.poses)
                if self.result.status == "resolved"
                else None
            )
        return out


def solve_files(
    vo_path: PathLike,
    ranges_path: PathLike,
    stations_path: PathLike,
    *,
    vo_format: str | None = None,
    vo_times: PathLike | None = None,
    **solve_kwargs: Any,
) -> FileSolution:
    """Read the inputs (:func:`read_session_inputs`) and solve them with :func:`solve_session`.

    Args:
        vo_path, ranges_path, stations_path, vo_format, vo_times: see
            :func:`read_session_inputs`.
        **solve_kwargs: keyword arguments of :func:`solve_session` (``sigma_range``,
            ``sigma_fraction``, ``vo_fraction``, ``bias``, ``robust``, ...).

    Returns:
        :class:`FileSolution` (``result`` is exactly ``solve_session(times, poses_n, ranges,
        stations_w, **solve_kwargs)`` on the arrays read).
    """
    inputs = read_session_inputs(
        vo_path, ranges_path, stations_path, vo_format=vo_format, vo_times=vo_times
    )
    result = solve_session(
        inputs.times, inputs.poses_n, inputs.ranges, inputs.stations_w, **solve_kwargs
    )
    return FileSolution(inputs, result)


def plot_solution(solution: FileSolution, path: PathLike, truth: Trajectory | None = None) -> None:
    """Save a plan view (PNG, SVG, PDF by extension) of the world trajectory, the stations and
    their anchors moved to W, and ``truth`` if given. Needs matplotlib (the ``plot`` extra).

    Raises:
        ImportError: matplotlib is not installed.
    """
    from matplotlib.figure import Figure  # the plot extra; no pyplot, so no GUI backend

    res = solution.result
    fig = Figure(figsize=(7.0, 6.0))
    ax = fig.add_subplot()
    if res.status == "resolved":
        w = res.world_poses
        ax.plot(w[:, 0], w[:, 1], "C0-", lw=1.5, label="estimate (W)")
        ax.plot(w[:1, 0], w[:1, 1], "C0o", label="start")
    if truth is not None:
        ax.plot(truth.poses[:, 0], truth.poses[:, 1], "k--", lw=1.0, label="truth")
    xy = np.array(list(solution.inputs.stations_w.values()), dtype=float).reshape(-1, 2)
    ax.plot(xy[:, 0], xy[:, 1], "C3^", ms=8, ls="none", label="stations")
    for sid, p in solution.inputs.stations_w.items():
        ax.annotate(str(sid), p, textcoords="offset points", xytext=(5, 5))
    if res.transform is not None:
        ok = [a.position_n for a in res.anchors.values() if a.status == "ok"]
        if ok:
            aw = res.transform.apply_points(np.array(ok))
            ax.plot(aw[:, 0], aw[:, 1], "C1x", ms=8, ls="none", label="anchors (N to W)")
    ax.set_xlabel("x (m, W)")
    ax.set_ylabel("y (m, W)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"{res.status}: {res.message.split(';')[0]}", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.savefig(os.fspath(path), dpi=120, bbox_inches="tight")
