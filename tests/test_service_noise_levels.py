"""Noise levels carried from a vehicle's sessions to its next ones: the first session
calibrates in its resolving solve, the vehicle keeps what it found, the next sessions start
from it and keep it while their residuals agree (the library's ``noise_levels``)."""

from __future__ import annotations

import numpy as np
import pytest

from singlelink.app import replay
from singlelink.factors import NoiseLevels, simulation, solve_session
from tests.conftest import AS_SERVED


def _rows(drive: simulation.TwoStationDrive, scale: float = 1.0) -> list[tuple]:
    """The drive's ranges, their stated sigmas divided by ``scale`` (a radio ``scale`` times
    noisier than it says)."""
    return [
        (t, s, r, sg / scale)
        for (t, s, r), sg in zip(drive.range_rows, drive.range_sigmas, strict=True)
    ]


def _session(client, drive, vehicle: str, options: dict | None = None, scale: float = 1.0) -> str:
    replay.put_stations(client, drive.stations_w)
    r = client.post(f"/v1/vehicles/{vehicle}/sessions", json={"options": options or {}})
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    for b in replay.batches(drive.times, drive.vo_n, _rows(drive, scale)):
        assert client.post(f"/v1/sessions/{sid}/{b.path}", json=b.body).status_code == 202
    client.app.state.worker.drain()
    return sid


def test_second_session_starts_from_the_first_ones_levels(client) -> None:
    first, second = simulation.two_station_drive(3), simulation.two_station_drive(4)
    sid1 = _session(client, first, "car")
    assert client.get(f"/v1/sessions/{sid1}").json()["noise_levels"] is None
    noise1 = client.get(f"/v1/sessions/{sid1}/estimate").json()["noise"]
    assert noise1["range_status"] == "calibrated"
    sid2 = _session(client, second, "car")
    carried = client.get(f"/v1/sessions/{sid2}").json()["noise_levels"]
    assert carried == {
        "range": noise1["range_sigma_scale"],
        "vo_translation": noise1["vo_sigma_scale"],
        "vo_heading": noise1["vo_heading_scale"],
        # the range level's relative 1-sigma (the VO's were not observable in that drive)
        "uncertainty": pytest.approx(
            noise1["range_sigma_scale_sigma"] / noise1["range_sigma_scale"], rel=1e-12
        ),
    }
    noise2 = client.get(f"/v1/sessions/{sid2}/estimate").json()["noise"]
    assert noise2["range_status"] == "carried"
    assert noise2["range_sigma_scale"] == pytest.approx(carried["range"], rel=1e-12)
    # another vehicle has nothing to carry: it calibrates
    sid3 = _session(client, second, "van")
    assert client.get(f"/v1/sessions/{sid3}").json()["noise_levels"] is None
    assert client.get(f"/v1/sessions/{sid3}/estimate").json()["noise"]["range_status"] == (
        "calibrated"
    )


def test_levels_the_data_reject_are_calibrated_again_and_carried_on(client) -> None:
    """A radio that now ranges 3x better than the carried levels say: the session's
    chi-square falls far below the band, it calibrates, and the vehicle carries the new
    levels to its next session."""
    a, b, c = (simulation.two_station_drive(s) for s in (5, 6, 7))
    _session(client, a, "bus")
    sid_b = _session(client, b, "bus", scale=1.0 / 3.0)
    noise_b = client.get(f"/v1/sessions/{sid_b}/estimate").json()["noise"]
    assert noise_b["range_status"] == "calibrated"
    assert noise_b["range_sigma_scale"] < 0.7  # towards the radio's 1/3 from the given 1
    sid_c = _session(client, c, "bus", scale=1.0 / 3.0)
    carried = client.get(f"/v1/sessions/{sid_c}").json()["noise_levels"]
    assert carried["range"] == pytest.approx(noise_b["range_sigma_scale"], rel=1e-12)


def test_library_keeps_levels_the_residuals_agree_with() -> None:
    """``solve_session(noise_levels=...)``: levels the drive agrees with are kept (and equal
    a solve at sigmas scaled by them, without calibration); levels 3x off give the solve
    made without them."""
    drive = simulation.two_station_drive(8)
    rows = _rows(drive)
    kept = solve_session(
        drive.times, drive.vo_n, rows, drive.stations_w, **AS_SERVED,
        noise_levels=NoiseLevels(1.0, 1.0, 1.0),
    )  # fmt: skip
    plain = solve_session(
        drive.times, drive.vo_n, rows, drive.stations_w, **{**AS_SERVED, "calibrate_noise": False}
    )
    assert kept.noise is not None and kept.noise.carried and not kept.noise.calibrated
    assert kept.integrity is not None and kept.integrity.noise_levels == "carried"
    np.testing.assert_allclose(kept.world_poses, plain.world_poses, atol=1e-12)
    off = solve_session(
        drive.times, drive.vo_n, rows, drive.stations_w, **AS_SERVED,
        noise_levels=NoiseLevels(1.0 / 3.0, 1.0, 1.0),
    )  # fmt: skip
    fresh = solve_session(drive.times, drive.vo_n, rows, drive.stations_w, **AS_SERVED)
    assert off.noise is not None and fresh.noise is not None and off.noise.calibrated
    assert str(off.noise) == str(fresh.noise)  # (NaN sigmas of the unobservable levels)
    np.testing.assert_array_equal(off.world_poses, fresh.world_poses)
    with pytest.raises(ValueError, match="noise level range"):
        NoiseLevels(float("nan"), 1.0, 1.0)


def test_carried_levels_allow_for_their_own_uncertainty() -> None:
    """Levels calibrated on one short drive (11 % uncertain) are kept on other drives of the same
    radio, and a radio that became 2x noisier is refused on each of them (fixed seeds)."""
    first = simulation.two_station_drive(10)
    calib = solve_session(
        first.times, first.vo_n, _rows(first), first.stations_w, **AS_SERVED
    ).noise
    assert calib is not None and 0.02 < calib.levels().uncertainty < 0.2
    kept = refused = 0
    for seed in range(11, 23):
        d = simulation.two_station_drive(seed)
        for scale, tally in ((1.0, "kept"), (0.5, "refused")):
            r = solve_session(
                d.times, d.vo_n, _rows(d, scale), d.stations_w, **AS_SERVED,
                noise_levels=calib.levels(),
            )  # fmt: skip
            assert r.noise is not None
            if tally == "kept":
                kept += r.noise.carried
            else:
                refused += not r.noise.carried
    assert kept >= 11 and refused == 12
