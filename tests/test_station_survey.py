"""The fleet's station survey: an unsurveyed station becomes usable after one resolved session,
a survey 5 m off is flagged while the fleet's estimate holds the truth in its 95 % ellipse, a
straight pass is never a confident answer, and the stated covariance is right over many fleets."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from singlelink.factors import OnlineConfig, OnlineSession, RangeModel, simulation, solve_session
from singlelink.factors.station_solver import SCALE_PRIOR_SIGMA
from singlelink.factors.station_survey import (
    RADIO_DETERMINED,
    StationMap,
    StationObservations,
    StationSurvey,
    correct_ranges,
    session_observations,
    survey_station,
    survey_stations,
    trusted_stations,
)

CHI2_95 = float(stats.chi2.ppf(0.95, 2))
STATION = "s_02_03"  # turned at and driven past from two sides in the drive below


@pytest.fixture(scope="module")
def grid():
    """A 10 min street-grid drive (seed 1); the station under test left out of its solve."""
    drive = simulation.street_grid_drive(600.0, 1, sigma=0.3)
    known = {k: v for k, v in drive.stations_w.items() if k != STATION}
    result = solve_session(drive.times, drive.vo_n, drive.range_rows, known, sigma_range=0.3)
    assert result.status == "resolved"
    return drive, result


def _d2(estimate, truth) -> float:
    err = estimate.fleet_position_w - np.asarray(truth, dtype=float)
    return float(err @ np.linalg.solve(estimate.fleet_covariance_w, err))


def test_an_unsurveyed_station_is_usable_after_one_resolved_session(grid) -> None:
    drive, result = grid
    obs = session_observations("v1", drive.times, result, drive.range_rows, stations=[STATION])
    est = survey_stations(obs.values(), {STATION: StationSurvey()})[STATION]
    assert est.status == "ok" and est.source == "fleet" and est.sessions == 1
    assert _d2(est, drive.stations_w[STATION]) < CHI2_95
    trusted = trusted_stations({STATION: StationSurvey()}, {STATION: est})
    np.testing.assert_array_equal(trusted[STATION], est.position_w)
    # the next vehicle's session takes it as known: its ranges are used, not rejected
    later = simulation.street_grid_drive(600.0, 6, sigma=0.3)  # another route past it
    before = {k: v for k, v in later.stations_w.items() if k != STATION}
    again = solve_session(
        later.times, later.vo_n, later.range_rows, before | trusted, sigma_range=0.3
    )
    alone = solve_session(later.times, later.vo_n, later.range_rows, before, sigma_range=0.3)
    assert again.status == alone.status == "resolved" and STATION in again.anchors
    unknown = f"unknown station {STATION!r}"
    assert sum(why == unknown for _, why in alone.rejected) == 22
    assert not any(why == unknown for _, why in again.rejected)


def test_a_survey_5_m_off_is_flagged_and_the_fleet_holds_the_truth(grid) -> None:
    drive, result = grid
    truth = np.asarray(drive.stations_w[STATION], dtype=float)
    survey = StationSurvey(truth + np.array([3.0, 4.0]), np.eye(2))  # stated: 1 m sigma
    obs = session_observations("v1", drive.times, result, drive.range_rows, stations=[STATION])
    est = survey_station(list(obs.values()), survey)
    assert est.status == "ok" and est.flagged
    assert est.survey_distance == pytest.approx(5.0, abs=1.0)
    assert est.source == "fleet" and _d2(est, truth) < CHI2_95
    np.testing.assert_array_equal(est.position_w, est.fleet_position_w)
    assert STATION in trusted_stations({STATION: survey}, {STATION: est})  # the data's answer


def test_a_consistent_rough_survey_is_fused(grid) -> None:
    drive, result = grid
    truth = np.asarray(drive.stations_w[STATION], dtype=float)
    survey = StationSurvey(truth + np.array([0.3, -0.2]), 0.25 * np.eye(2))
    obs = session_observations("v1", drive.times, result, drive.range_rows, stations=[STATION])
    est = survey_station(list(obs.values()), survey)
    assert est.status == "ok" and not est.flagged and est.source == "fleet+survey"
    fused, fleet = np.linalg.eigvalsh(est.covariance_w), np.linalg.eigvalsh(est.fleet_covariance_w)
    assert np.all(fused < fleet) and np.all(fused < 0.25)


def _pass(rng, station, curved: bool, n: int = 40):
    """Positions of one pass by ``station`` (W): a straight street 8 m from it, or an L-turn."""
    s = np.linspace(-25.0, 25.0, n)
    if curved:
        xy = np.where(
            s[:, None] < 0, np.column_stack([s, np.zeros(n)]), np.column_stack([np.zeros(n), s])
        )
        xy = xy + np.array([-6.0, -6.0])
    else:
        xy = np.column_stack([s, np.full(n, -8.0)])
    angle = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return station + xy @ rot.T


def _fleet(rng, station, sessions: int, curved: bool, offset=0.0, scale=0.0, sigma=0.3):
    """Observations by ``sessions`` vehicles whose world positions share an error each."""
    out = []
    for s in range(sessions):
        common = np.diag(rng.uniform(0.05, 0.4, 2) ** 2)
        true_xy = _pass(rng, station, curved)
        reported = true_xy - rng.multivariate_normal(np.zeros(2), common)
        dist = np.hypot(*(true_xy - station).T)
        rho = (1.0 + scale) * dist + offset + rng.normal(0.0, sigma, len(dist))
        sig = np.full(len(dist), sigma)
        out.append(StationObservations("st", s, reported, common, rho, sig))
    return out


def test_a_straight_pass_is_never_a_confident_answer() -> None:
    """One straight pass leaves the mirror image across the street: never ``ok``."""
    rng = np.random.default_rng(4)
    for _ in range(20):
        station = rng.uniform(-100, 100, 2)
        est = survey_station(_fleet(rng, station, 1, curved=False))
        assert est.status in ("ambiguous", "not_observable")
        assert not est.usable


def test_the_stated_covariance_holds_over_many_fleets() -> None:
    """400 stations, each heard by 1-4 vehicles on turning passes, radios with offsets and
    scale errors: the truth inside the 95 % ellipse 93-97 % of the time (fixed seed)."""
    rng = np.random.default_rng(7)
    inside, ok = 0, 0
    for _ in range(400):
        station = rng.uniform(-100, 100, 2)
        fleet = _fleet(
            rng,
            station,
            int(rng.integers(1, 5)),
            curved=True,
            offset=rng.normal(0, 0.5),
            scale=rng.normal(0, 0.03),
        )
        est = survey_station(fleet)
        if est.status == "ok":
            ok += 1
            inside += _d2(est, station) < CHI2_95
    assert ok >= 380
    assert 0.93 <= inside / ok <= 0.97


def test_the_range_model_is_recovered() -> None:
    rng = np.random.default_rng(11)
    station = np.array([40.0, -20.0])
    est = survey_station(_fleet(rng, station, 12, curved=True, offset=0.8, scale=0.07))
    assert est.status == "ok" and est.sessions == 12
    assert abs(est.offset - 0.8) < 3.0 * est.offset_sigma
    assert abs(est.scale - 0.07) < 3.0 * est.scale_sigma
    assert est.sigma == pytest.approx(0.3, rel=0.1)


def test_ranges_are_corrected_by_their_station_model() -> None:
    rng = np.random.default_rng(11)
    est = survey_station(_fleet(rng, np.array([40.0, -20.0]), 12, curved=True, offset=0.8))
    rows = correct_ranges(
        [(1.0, "st", 10.0, 0.2), (2.0, "st", 12.0), (3.0, "other", 5.0)], {"st": est}
    )
    gain = 1.0 + est.scale
    spread = np.linalg.eigvalsh(est.covariance_w)[-1]  # the position the fleet found
    assert est.source == "fleet" and spread > 0
    sigma = np.sqrt(0.2**2 + est.offset_sigma**2 + spread) / gain
    assert rows[0] == pytest.approx((1.0, "st", (10.0 - est.offset) / gain, sigma))
    expected = np.sqrt(est.sigma**2 + est.offset_sigma**2 + spread) / gain
    assert rows[1][3] == pytest.approx(expected)
    assert rows[2] == (3.0, "other", 5.0)
    # a station taken from an exact survey: its radio corrected, nothing added to the sigma
    surveyed = survey_station(
        _fleet(rng, np.array([40.0, -20.0]), 12, curved=True), StationSurvey(np.array([40, -20]))
    )
    assert surveyed.source == "survey" and surveyed.calibrated
    row = correct_ranges([(1.0, "st", 10.0, 0.2)], {"st": surveyed})[0]
    gain = 1 + surveyed.scale
    assert row[2:] == pytest.approx(((10.0 - surveyed.offset) / gain, 0.2 / gain))


def test_bad_evidence_is_refused() -> None:
    bad = StationObservations(
        "st", 0, np.array([[0.0, np.nan]] * 6), np.eye(2), np.ones(6), np.ones(6)
    )
    with pytest.raises(ValueError, match="non-finite"):
        survey_station([bad])
    few = survey_station(_fleet(np.random.default_rng(0), np.zeros(2), 1, True)[:1][:0])
    assert few.status == "insufficient_data" and not few.usable


def test_a_station_the_session_used_is_measured_from_its_poses_without_it(grid) -> None:
    """The evidence about a station a session used comes from its fusion without that
    station (a linear downdate): the same as solving the session again without it."""
    drive, without = grid  # the fixture's session did not use STATION
    with_it = solve_session(
        drive.times, drive.vo_n, drive.range_rows, drive.stations_w, sigma_range=0.3
    )
    assert with_it.status == "resolved"
    used = session_observations("v", drive.times, with_it, drive.range_rows, stations=[STATION])
    ref = session_observations("v", drive.times, without, drive.range_rows, stations=[STATION])
    a, b = used[STATION], ref[STATION]
    moved = np.abs(a.positions_w - b.positions_w).max()
    pulled = np.abs(
        with_it.world_poses[:, :2] - without.world_poses[:, :2]
    ).max()  # what using it did to the poses
    assert moved < 0.05 and moved < 0.2 * pulled  # measured: 0.020 m against 0.261 m
    np.testing.assert_allclose(a.common_covariance_w, b.common_covariance_w, rtol=0.15)


def test_the_windowed_downdate_is_the_exact_one_where_the_window_ends() -> None:
    """On a drive longer than the downdate's window, the evidence from the windowed downdate
    (the rest of the trajectory held) matches the exact one (the whole system) to centimetres;
    a window that covers the drive is the exact one."""
    drive = simulation.street_grid_drive(900.0, 0, sigma=0.3)
    res = solve_session(
        drive.times,
        drive.vo_n,
        drive.range_rows,
        drive.stations_w,
        sigma_range=0.3,
        covariances=True,
    )
    exact = session_observations("v", drive.times, res, drive.range_rows, margin=10**6)
    windowed = session_observations("v", drive.times, res, drive.range_rows)
    assert set(windowed) == set(exact) and len(exact) > 10
    moved = max(np.abs(windowed[s].positions_w - exact[s].positions_w).max() for s in exact)
    assert 0.0 < moved < 0.03
    for s in exact:
        np.testing.assert_allclose(
            windowed[s].common_covariance_w, exact[s].common_covariance_w, rtol=0.05, atol=1e-4
        )  # m^2: a centimetre squared
    with pytest.raises(ValueError, match="margin"):
        session_observations("v", drive.times, res, drive.range_rows, margin=0)


def test_a_session_corrects_the_ranges_of_a_calibrated_station() -> None:
    """An online session corrects a calibrated station's ranges by its range model as they
    are added (the station's sigma, else the default, with the model's uncertainty), and
    leaves the other stations' ranges as measured."""
    model = RangeModel(offset=0.8, scale=0.03, extra_sigma=0.2)
    stations = {"st": (0.0, 0.0), "plain": (5.0, 0.0), "bare": (9.0, 0.0)}
    online = OnlineSession(
        stations, OnlineConfig(default_sigma=0.5), {"st": 0.3}, {"st": model, "bare": model}
    )
    online.add([], [(1.0, "st", 10.0, None), (2.0, "st", 12.0, 0.1), (3.0, "plain", 5.0, None)])
    online.add([], [(4.0, "bare", 0.5, None)])
    expected = [
        (1.0, "st", 9.2 / 1.03, np.hypot(0.3, 0.2) / 1.03),
        (2.0, "st", 11.2 / 1.03, np.hypot(0.1, 0.2) / 1.03),
        (3.0, "plain", 5.0),
        (4.0, "bare", 0.0, np.hypot(0.5, 0.2) / 1.03),  # a range stays >= 0
    ]
    assert [r[1] for r in online.rows] == [e[1] for e in expected]
    for row, want in zip(online.rows, expected, strict=True):
        assert len(row) == len(want)
        assert [row[0], *row[2:]] == pytest.approx([want[0], *want[2:]], rel=1e-12)
    assert RangeModel().correct(7.0, 0.4) == (7.0, 0.4)
    for bad in ({"scale": -1.0}, {"offset": np.nan}, {"extra_sigma": -0.1}):
        with pytest.raises(ValueError, match="range model"):
            RangeModel(**bad)


def _street(rng, station, sessions: int, offset: float, scale: float, sigma: float = 0.3):
    """Observations by ``sessions`` vehicles on one straight street 8 m from ``station``: the
    mirror image across it stays."""
    along = np.linspace(-25.0, 25.0, 40)
    true_xy = station + np.column_stack([along, np.full(40, -8.0)])
    dist = np.hypot(*(true_xy - station).T)
    out = []
    for s in range(sessions):
        common = np.diag(rng.uniform(0.05, 0.4, 2) ** 2)
        reported = true_xy - rng.multivariate_normal(np.zeros(2), common)
        rho = (1.0 + scale) * dist + offset + rng.normal(0.0, sigma, len(dist))
        out.append(StationObservations("st", s, reported, common, rho, np.full(40, sigma)))
    return out


def test_an_exactly_surveyed_station_has_its_radio_calibrated() -> None:
    """With the position held at an exact survey, the radio's offset and scale are found even
    where the data alone do not locate the station (one straight street), calibrated once the
    data halve their priors' sigmas, their stated sigmas hold over many fleets, and a survey
    the data contradict gets no range model."""
    rng = np.random.default_rng(12)
    station = np.array([40.0, -20.0])
    # ranges all from 20 m: the offset and the scale cannot be told apart, not calibrated
    arc = np.linspace(0.0, np.pi / 2, 40)
    around = station + 20.0 * np.column_stack([np.cos(arc), np.sin(arc)])
    rho = 1.03 * 20.0 + 0.8 + rng.normal(0.0, 0.3, 40)
    circling = StationObservations("st", 0, around, 0.01 * np.eye(2), rho, np.full(40, 0.3))
    blind = survey_station([circling] * 1, StationSurvey(station))
    assert not blind.calibrated and blind.range_model() is None
    assert blind.scale_sigma > RADIO_DETERMINED * SCALE_PRIOR_SIGMA
    street = _street(rng, station, 12, offset=0.8, scale=0.03)
    alone = survey_station(street)
    est = survey_station(street, StationSurvey(station))
    assert alone.status == "ambiguous" and alone.range_model() is None
    # checked from the survey: the data's minimum nearest it (the mirror is not searched)
    assert est.calibrated and est.source == "survey" and est.status == "ok"
    model = est.range_model()
    assert model is not None and model.offset == est.offset and model.scale == est.scale
    assert abs(est.offset - 0.8) < 3.0 * est.offset_sigma < 0.5
    assert abs(est.scale - 0.03) < 3.0 * est.scale_sigma
    assert model.extra_sigma == 0.0  # the position is exact; the offset left is not noise
    off = survey_station(
        street + _fleet(rng, station, 4, curved=True), StationSurvey(station + [3.0, 4.0])
    )
    assert off.flagged and not off.calibrated and off.range_model() is None
    inside = []
    for _ in range(200):
        station = rng.uniform(-100, 100, 2)
        truth = rng.normal(0, 0.5), rng.normal(0, 0.03)
        fleet = _fleet(rng, station, int(rng.integers(4, 9)), bool(rng.integers(2)), *truth)
        got = survey_station(fleet, StationSurvey(station))
        if not got.calibrated:  # a right survey flagged (1e-3 false alarms, the data's own
            continue  # estimate a little optimistic), or not yet determined
        inside.append(abs(got.offset - truth[0]) < 1.96 * got.offset_sigma)
        inside.append(abs(got.scale - truth[1]) < 1.96 * got.scale_sigma)
    assert len(inside) >= 2 * 150 and 0.93 <= np.mean(inside) <= 0.97


def test_a_session_does_not_measure_a_station_its_poses_rest_on() -> None:
    """A session resolved by two stations measures neither of them (without one, nothing fixes
    its world frame), and keeps measuring the others it heard."""
    drive = simulation.street_grid_drive(300.0, 1, sigma=0.3)
    pair = {s: drive.stations_w[s] for s in ("s_02_03", "s_02_02")}
    res = solve_session(
        drive.times, drive.vo_n, drive.range_rows, pair, sigma_range=0.3, covariances=True
    )
    assert res.status == "resolved" and len(res.alignment.stations) == 2
    obs = session_observations("v", drive.times, res, drive.range_rows)
    heard = {r[1] for r in drive.range_rows}
    assert not set(obs) & set(pair) and len(obs) >= len(heard) - 2 - 3


def test_the_fleet_map_keeps_the_newest_sessions_of_each_station(grid) -> None:
    """A station's evidence is that of its newest ``max_sessions`` sessions: an update's cost
    does not grow with the fleet's age."""
    drive, result = grid
    fleet = StationMap({}, max_sessions=2)
    for session in ("a", "b", "c"):
        fleet.add_session(session, drive.times, result, drive.range_rows)
    assert fleet.evidence and all(len(obs) == 2 for obs in fleet.evidence.values())
    assert {o.session_id for o in fleet.evidence[STATION]} == {"b", "c"}
    assert fleet.update()[STATION].sessions == 2
