"""Plaza1 single-link (R = 30 m) uploaded through the API as a fleet backend would:
the same world ATE as ``factors.solve_session`` on the same data."""

from __future__ import annotations

import numpy as np
import pytest

from singlelink.app import replay
from singlelink.factors import solve_session
from singlelink.factors.datasets.plaza import load_plaza, single_link_mask
from singlelink.factors.trajectory import ate

ODO_SIGMAS = (0.02, 0.02, 0.002)  # per DR step: x m, y m, heading rad (bench/plaza.py's)
SIGMA_RANGE = 0.55  # metres, with the range scale error estimated (bench/plaza.py's)
RADIUS = 30.0
BATCH_S = 30.0


@pytest.fixture(scope="module")
def plaza():
    data = load_plaza("Plaza1")
    rows = [(t, str(b), r) for t, b, r in data.range_rows(single_link_mask(data, RADIUS))]
    stations = {str(b): tuple(xy) for b, xy in sorted(data.beacons.items())}
    poses = data.dead_reckoning()
    direct = solve_session(
        data.times,
        poses,
        rows,
        stations,
        sigma_range=SIGMA_RANGE,
        estimate_scale=True,
        odometry_sigmas_n=np.tile(ODO_SIGMAS, (len(data.motions), 1)),
        covariances=False,  # the noise levels calibrated, as the service's sessions solve
    )
    assert direct.status == "resolved"
    return data, poses, rows, stations, direct


def _upload(client, data, poses, rows, stations, solver: str) -> str:
    for sid, xy in stations.items():
        body = {"x": xy[0], "y": xy[1], "range_sigma": SIGMA_RANGE}
        assert client.put(f"/v1/stations/{sid}", json=body).status_code == 200
    # Plaza1 drives at ~1 m/s with long dead zones: a 120 s fixed-lag window (the default 30 s
    # gives 0.41 m against 0.35 m)
    session = {"options": {"solver": solver, "estimate_scale": True, "lag_s": 120.0}}
    sid = client.post("/v1/vehicles/plaza1/sessions", json=session).json()["session_id"]
    cov = np.diag(np.square(ODO_SIGMAS)).tolist()
    for b in replay.batches(data.times, poses, rows, BATCH_S):
        if b.path == "keyframes":
            for k in b.body["keyframes"]:
                k["covariance"] = cov
        assert client.post(f"/v1/sessions/{sid}/{b.path}", json=b.body).status_code == 202
    return sid


@pytest.mark.parametrize(("solver", "tolerance_m"), [("batch", 1e-9), ("incremental", 0.05)])
def test_plaza1_single_link_through_the_api(client, plaza, solver, tolerance_m) -> None:
    data, poses, rows, stations, direct = plaza
    direct_ate = ate(direct.world_poses, data.gt_xy)
    sid = _upload(client, data, poses, rows, stations, solver)
    client.app.state.worker.drain()
    traj = client.get(f"/v1/sessions/{sid}/trajectory").json()
    assert traj["status"] == "resolved" and len(traj["poses"]) == len(data.times)
    api_ate = ate(np.asarray(traj["poses"]), data.gt_xy)
    # batch: the very same solve; incremental: fixed-lag iSAM2 folded batch by batch
    assert api_ate == pytest.approx(direct_ate, abs=tolerance_m)
    assert api_ate < 1.0  # the Plaza1 R = 30 m target of bench/plaza.py
    scale = client.get(f"/v1/sessions/{sid}/estimate").json()["scale"]
    assert scale == pytest.approx(direct.scale, abs=tolerance_m / 10.0)
