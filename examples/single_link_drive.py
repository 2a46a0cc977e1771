"""A simulated single-link drive solved with the singlelink factors alone.

The vehicle drives through station A's coverage circle, a dead zone, then station B's
(the paper's Fig. 7). For each contact window, the VO keyframes become Pose2
variables tied by ``PlanarOdometryFactor`` and the station a polar anchor about the first pose
of the window (``PolarAnchorFactor``, Eq. 8-12); the graph is solved from several azimuth
hypotheses (Eq. 11) with ``factors.optimize`` and the lowest cost wins.

    python examples/single_link_drive.py [--seed 3]
"""

from __future__ import annotations

import argparse

import gtsam
import numpy as np

from singlelink import factors
from singlelink.factors import simulation

X = gtsam.symbol_shorthand.X
Z = gtsam.symbol_shorthand.Z


def anchor_in_n(drive: simulation.TwoStationDrive, station: str, hypotheses: int = 8):
    """Station position (2,) in N and its 2x2 covariance from one contact window."""
    keyframes, rho = drive.ranges_of(station)
    first, last = int(keyframes[0]), int(keyframes[-1])
    sigmas = drive.range_sigmas[[i for i, r in enumerate(drive.range_rows) if r[1] == station]]
    graph = gtsam.NonlinearFactorGraph()
    start = gtsam.Pose2(*drive.vo_n[first])
    # VO fixes the window's first pose in N up to its own drift; a prior says how well
    graph.add(gtsam.PriorFactorPose2(X(first), start, gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
    values = gtsam.Values()
    values.insert(X(first), start)
    for k in range(first, last):
        motion = gtsam.Pose2(*drive.vo_relative[k])
        noise = gtsam.noiseModel.Diagonal.Sigmas(drive.vo_sigmas[k])
        graph.add(factors.PlanarOdometryFactor(X(k), X(k + 1), motion, noise))
        values.insert(X(k + 1), gtsam.Pose2(*drive.vo_n[k + 1]))
    for k, r, s in zip(keyframes, rho, sigmas, strict=True):
        noise = gtsam.noiseModel.Isotropic.Sigma(1, float(s))
        graph.add(factors.PolarAnchorFactor(Z(0), X(int(k)), float(r), noise, center_key=X(first)))
    best = None
    for varphi in np.linspace(-np.pi, np.pi, hypotheses, endpoint=False):
        trial = gtsam.Values(values)
        trial.insert(Z(0), np.array([rho[0], varphi]))
        result = factors.optimize(graph, trial, "lm")
        if best is None or result.error < best.error:
            best = result
    assert best is not None
    r, varphi = best.values.atPoint2(Z(0))
    centre = best.values.atPose2(X(first)).translation()
    position = centre + r * np.array([np.cos(varphi), np.sin(varphi)])
    # covariance of the Cartesian station from the polar marginal, by the Jacobian of Eq. 12
    cov_polar = gtsam.Marginals(graph, best.values).marginalCovariance(Z(0))
    J = np.array([[np.cos(varphi), -r * np.sin(varphi)], [np.sin(varphi), r * np.cos(varphi)]])
    return position, J @ cov_polar @ J.T, len(rho)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args(argv)
    drive = simulation.two_station_drive(np.random.default_rng(args.seed))
    length = float(np.sum(np.hypot(*np.diff(drive.truth_n[:, :2], axis=0).T)))
    vo_end = float(np.linalg.norm(drive.vo_n[-1, :2] - drive.truth_n[-1, :2]))
    print(
        f"simulated drive: {len(drive.times)} keyframes, {length:.0f} m, "
        f"{len(drive.range_rows)} ranges, VO end error {vo_end:.2f} m"
    )
    print("station  ranges  estimate in N (m)       truth in N (m)        error (m)  1-sigma (m)")
    for station in drive.stations_n:
        position, cov, n = anchor_in_n(drive, station)
        truth = np.asarray(drive.stations_n[station])
        error = float(np.linalg.norm(position - truth))
        sigma = float(np.sqrt(np.trace(cov)))
        print(
            f"{station:>7}  {n:6d}  ({position[0]:7.2f}, {position[1]:7.2f})    "
            f"({truth[0]:7.2f}, {truth[1]:7.2f})    {error:8.2f}  {sigma:10.2f}"
        )


if __name__ == "__main__":
    main()
