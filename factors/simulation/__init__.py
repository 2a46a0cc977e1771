"""Simulated drives and injected faults, for tests, benchmarks and the demo.

``drives``: pure-numpy planar vehicles with VO and single-link ranging (a two-station drive, a
street grid with many stations, generic trajectories); ``faults``: the faults the integrity
tests must detect (a station off its coordinates, a biased station, a VO scale error).
"""

from singlelink.factors.simulation.drives import (
    StreetGridDrive,
    TrajectoryKind,
    TwoStationDrive,
    from_segments,
    from_waypoints,
    ranges,
    single_link,
    street_grid_drive,
    trajectory,
    two_station_drive,
    vo_drift,
    vo_sigmas_array,
)
from singlelink.factors.simulation.faults import bias_station, displace_station, scale_vo

__all__ = [
    "StreetGridDrive",
    "TrajectoryKind",
    "TwoStationDrive",
    "bias_station",
    "displace_station",
    "from_segments",
    "from_waypoints",
    "ranges",
    "scale_vo",
    "single_link",
    "street_grid_drive",
    "trajectory",
    "two_station_drive",
    "vo_drift",
    "vo_sigmas_array",
]
