"""The online innovation tests (factors.range_monitor): quiet on a heavy-tailed radio, loud on a
biased station, exact across a checkpoint, and wired into the fixed-lag session."""

from __future__ import annotations

import json

import numpy as np

from singlelink.factors import OnlineConfig, OnlineSession, simulation
from singlelink.factors.batching import online_batches
from singlelink.factors.range_monitor import WINDOW, RangeMonitor
from singlelink.factors.simulation import bias_station


def _feed(monitor: RangeMonitor, z: np.ndarray, stations: np.ndarray, sigma: float = 0.5) -> None:
    """One range per update, no shared prediction variance."""
    for i, (zi, sid) in enumerate(zip(z, stations, strict=True)):
        monitor.observe(float(i), f"s{sid}", [float(zi) * sigma], [sigma], 0.0)


def test_ranges_sharing_the_estimates_error_count_as_one() -> None:
    """Ten ranges of one update share the predicted position error (variance c): they are one
    innovation of variance c + sigma^2 / 10, not ten independent ones. 2,000 updates whose
    shared error is drawn at that c raise no alarm; testing their ranges one by one would."""
    rng = np.random.default_rng(3)
    together, apart = RangeMonitor(), RangeMonitor()
    c, sigma = 0.3**2, 0.1
    for i in range(2_000):
        nu = np.sqrt(c) * rng.normal() + sigma * rng.normal(size=10)
        together.observe(float(i), "s", nu, np.full(10, sigma), c)
        for j, v in enumerate(nu):
            apart.observe(i + j / 10.0, "s", [v], [np.sqrt(c + sigma**2)], 0.0)
    assert together.alarm_count == 0
    assert apart.alarm_count > 0


def test_a_heavy_tailed_fault_free_radio_raises_no_alarm() -> None:
    """20,000 ranges to 10 stations, 3 % NLOS outliers of +10-40 sigma, the noise 1.5x what
    was stated: no alarm (the scale is estimated, the outliers clipped)."""
    rng = np.random.default_rng(0)
    z = 1.5 * rng.normal(size=20_000)
    out = rng.random(20_000) < 0.03
    z[out] += rng.uniform(10.0, 40.0, out.sum())
    monitor = RangeMonitor()
    _feed(monitor, z, np.repeat(np.arange(10), 2_000))
    assert monitor.tested > 19_000 and monitor.alarm_count == 0
    assert 1.4 < monitor.scale() < 1.7


def test_a_biased_station_raises_an_alarm_within_one_window() -> None:
    rng = np.random.default_rng(1)
    monitor = RangeMonitor()
    _feed(monitor, rng.normal(size=300), np.arange(300) % 3)  # learn the scale
    z = rng.normal(size=WINDOW) + 3.0  # 3 sigma long: an NLOS bias of 1.5 m at 0.5 m
    fired = [monitor.observe(300.0 + i, "nlos", [v * 0.5], [0.5], 0.0) for i, v in enumerate(z)]
    assert any(fired) and fired.index(True) < WINDOW
    event = monitor.summary()["events"][-1]
    assert event["station_id"] == "nlos" and event["mean_innovation_m"] > 1.0
    assert monitor.alarm_since(300.0) and not monitor.alarm_since(400.0)


def test_state_round_trip_continues_identically() -> None:
    rng = np.random.default_rng(2)
    a = RangeMonitor()
    _feed(a, rng.normal(size=200) + (np.arange(200) > 150) * 4.0, np.arange(200) % 2)
    b = RangeMonitor.from_state(json.loads(json.dumps(a.state())))
    more = rng.normal(size=50) + 4.0
    _feed(a, more, np.zeros(50, dtype=int))
    _feed(b, more, np.zeros(50, dtype=int))
    assert a.summary() == b.summary()


def test_an_nlos_station_after_resolution_raises_the_sessions_alarm() -> None:
    """A 300 s heavy-tailed grid drive: nominal, the current pose carries no alarm; with the
    ranges of the first station heard after 150 s 3 m long from its first range, the session
    alarms within 10 s and names it."""
    d = simulation.street_grid_drive(
        300.0, 100, sigma=0.3, bias=0.3, scale=0.05, outlier_fraction=0.03
    )
    first: dict[str, float] = {}
    for t, sid, _ in d.range_rows:
        first.setdefault(sid, t)
    sid = min((s for s, t in first.items() if t >= 150.0), key=lambda s: first[s])
    for rows, faulted in (
        (d.range_rows, False),
        (bias_station(d.range_rows, sid, 3.0, first[sid]), True),
    ):
        session = OnlineSession(d.stations_w, OnlineConfig(default_sigma=0.5))
        alarm_t = None
        for kfs, rng in online_batches(d.times, d.vo_n, rows):
            session.add(kfs, rng)
            if kfs and alarm_t is None and session.summary()["current"]["alarm"]:
                alarm_t = kfs[-1][0]
        summary = session.summary()
        assert summary["status"] == "resolved"
        assert summary["integrity"]["kind"] == "range_innovations"
        if not faulted:
            assert alarm_t is None and summary["integrity"]["alarm_count"] == 0
        else:
            assert alarm_t is not None and first[sid] <= alarm_t <= first[sid] + 10.0
            assert summary["integrity"]["events"][0]["station_id"] == sid


def test_a_station_not_heard_since_is_forgotten_and_its_events_kept() -> None:
    """``forget_before(t)`` drops the windows and open alarms of stations last heard before
    ``t``; raised events stay, and a station heard again starts a new window."""
    monitor = RangeMonitor()
    _feed(monitor, np.full(WINDOW, 6.0), np.zeros(WINDOW, dtype=int))  # s0 alarmed, t 0-9
    monitor.observe(20.0, "s1", [0.1], [0.5], 0.0)
    assert monitor.summary()["stations_alarmed"] == ["s0"]
    monitor.forget_before(15.0)
    assert set(monitor.windows) == {"s1"} and set(monitor.last_t) == {"s1"}
    assert monitor.summary()["stations_alarmed"] == []
    assert monitor.alarm_count == 1 and monitor.alarm_since(9.0)
    monitor.observe(30.0, "s0", [0.1], [0.5], 0.0)
    assert len(monitor.windows["s0"]) == 1
    restored = RangeMonitor.from_state(json.loads(json.dumps(monitor.state())))
    assert restored.last_t == {"s1": 20.0, "s0": 30.0}


def test_the_sessions_monitor_holds_only_the_stations_heard_within_its_lag() -> None:
    """A 20 min grid drive hears dozens of stations; the monitor keeps the windows of those
    heard within the smoother's lag (30 s, checked at each update with ranges), not of every
    station of the drive."""
    d = simulation.street_grid_drive(1200.0, 3)
    session = OnlineSession(d.stations_w, OnlineConfig(default_sigma=0.3))
    for kfs, rng in online_batches(d.times, d.vo_n, d.range_rows):
        session.add(kfs, rng)
    assert session.fusion is not None and session.fusion.monitor is not None
    heard = {r[1] for r in d.range_rows}
    # the last forget ran at the last update with ranges, at most a dead zone before the end
    lately = {r[1] for r in d.range_rows if r[0] >= d.times[-1] - 60.0}
    assert len(heard) > 20
    assert set(session.fusion.monitor.windows) <= lately
    assert len(session.fusion.monitor.windows) <= 3
