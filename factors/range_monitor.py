"""Sequential fault tests of the ranges a fixed-lag smoother takes in, before it takes them in.

An all-day session cannot re-run the batch GLR tests of :mod:`factors.fault_detection` on every
update, so the online path tests *innovations*: a range minus its prediction from the
smoother's estimate before the range is added, ``nu``, with variance ``c + sigma^2``, where
``c = u^T P u`` is the predicted position covariance ``P`` along the line of sight ``u``.
Innovations of a correct model are white from one update to the next, but the ranges of one
update share the estimate's error ``c``: so each update gives one innovation per station, the
mean of its ranges', of variance
``c + mean(sigma^2) / n``. Per station a run of them tests a fault:

- each range's innovation is clipped at ``CLIP`` = 2.5 of its standard deviations, so that an
  NLOS outlier moves its update's innovation by a bounded amount (a heavy-tailed radio passes;
  a Gaussian one loses 6 % of its variance to the clip, which is ignored: conservative);
- the update's innovation is standardised, ``z``, and divided by a robust scale of recent
  standardised ranges (``1.4826 median |nu| / sqrt(c + sigma^2)`` over the last ``POOL``: the
  noise level is calibrated from the data, as in :mod:`factors.noise_calibration`);
- over the station's last ``WINDOW`` updates, ``T = (sum z)^2 / n`` is chi-square with 1 dof
  under no fault; ``T > chi2_1(1 - risk)`` raises the alarm (a station off its coordinates or
  an NLOS bias: the station's innovations keep one sign).

One update's tests cost O(its ranges); the state is O(stations heard recently + ``POOL``): the
smoother forgets a station's window (:meth:`RangeMonitor.forget_before`) once the station has not
been heard for its lag.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

WINDOW = 10  # a station's last updates tested together
MIN_UPDATES = 3  # a station's test starts after this many updates with its ranges
POOL = 500  # recent innovations (all stations) the noise scale is estimated from
MIN_POOL = 30  # below this the scale is 1 (the stated sigmas)
CLIP = 2.5  # a range's innovation is clipped at this many standard deviations
DEFAULT_RISK = 1e-5  # per test: one in 1e5 ranges of a fault-free radio raises an alarm
MAX_EVENTS = 20  # alarm events kept (the latest); ``alarm_count`` is complete


@dataclass
class AlarmEvent:
    """A station's test above its threshold from ``first_t`` to ``last_t`` (s)."""

    station_id: str
    first_t: float
    last_t: float
    statistic: float  # the largest while it lasted
    mean_innovation_m: float  # the window's mean of the updates' median innovations, metres

    def to_dict(self) -> dict[str, Any]:
        return {
            "station_id": self.station_id,
            "first_t": self.first_t,
            "last_t": self.last_t,
            "statistic": self.statistic,
            "mean_innovation_m": self.mean_innovation_m,
        }


class RangeMonitor:
    """The per-station innovation tests of the module docstring.

    Call :meth:`observe` with each range's innovation before the smoother takes it in; read
    :meth:`alarm_since` and :meth:`summary`.
    """

    def __init__(self, risk: float = DEFAULT_RISK) -> None:
        self.risk = risk
        self.threshold = float(stats.chi2.isf(risk, 1))
        self.windows: dict[str, deque[tuple[float, float]]] = {}  # (z, innovation m)
        self.last_t: dict[str, float] = {}  # each window's newest range, s
        self.pool: deque[float] = deque(maxlen=POOL)  # |nu| / sqrt(var) of recent ranges
        self.events: deque[AlarmEvent] = deque(maxlen=MAX_EVENTS)
        self.alarm_count = 0
        self.tested = 0
        self._open: dict[str, AlarmEvent] = {}

    def scale(self) -> float:
        """The robust scale of the recent standardised ranges (1 with too few)."""
        if len(self.pool) < MIN_POOL:
            return 1.0
        return max(1.4826 * float(np.median(self.pool)), 1e-3)

    def observe(
        self,
        t: float,
        station_id: str,
        innovations_m: ArrayLike,
        sigmas_m: ArrayLike,
        common_m2: float,
    ) -> bool:
        """Test one update's ranges to one station (module docstring): their innovations
        (n,) metres, their sigmas (n,) metres and the shared predicted variance ``c`` m^2 along
        the line of sight; ``t`` the newest range's time, s. True when the station's test is
        above its threshold after it."""
        nu = np.asarray(innovations_m, dtype=float).reshape(-1)
        var = np.maximum(common_m2 + np.asarray(sigmas_m, dtype=float).reshape(-1) ** 2, 1e-12)
        self.pool.extend(np.abs(nu) / np.sqrt(var))
        scale = self.scale()
        bound = CLIP * scale * np.sqrt(var)
        mean_nu = float(np.mean(np.clip(nu, -bound, bound)))
        z = mean_nu / scale / np.sqrt(common_m2 + float(np.mean(var - common_m2)) / len(nu))
        win = self.windows.setdefault(station_id, deque(maxlen=WINDOW))
        win.append((z, float(np.median(nu))))  # reported: the size of a fault, unclipped
        self.last_t[station_id] = float(t)
        if len(win) < MIN_UPDATES:
            return False
        self.tested += 1
        zs = np.array([w[0] for w in win])
        stat = float(zs.sum() ** 2 / len(zs))
        if stat <= self.threshold:
            self._open.pop(station_id, None)
            return False
        self._raise(t, station_id, stat, float(np.mean([w[1] for w in win])))
        return True

    def _raise(self, t: float, station_id: str, stat: float, mean_nu: float) -> None:
        event = self._open.get(station_id)
        if event is None:
            event = AlarmEvent(station_id, t, t, stat, mean_nu)
            self._open[station_id] = event
            self.events.append(event)
            self.alarm_count += 1
        event.last_t = t
        if stat > event.statistic:
            event.statistic, event.mean_innovation_m = stat, mean_nu

    def forget_before(self, t: float) -> None:
        """Drop the windows (and open alarms) of stations not heard since ``t`` s: a station's
        test is over its current pass, and the state stays O(stations heard recently), not
        O(stations heard in the drive). Raised events are kept."""
        for sid in [s for s, last in self.last_t.items() if last < t]:
            del self.last_t[sid]
            self.windows.pop(sid, None)
            self._open.pop(sid, None)

    def alarm_since(self, t: float) -> bool:
        """Whether any station's test was above its threshold at a range after ``t`` s."""
        return any(e.last_t >= t for e in self.events)

    def summary(self) -> dict[str, Any]:
        """JSON-safe: the tests run, the alarms raised (latest ``MAX_EVENTS``), the scale."""
        return {
            "kind": "range_innovations",
            "risk": self.risk,
            "threshold": self.threshold,
            "tested": self.tested,
            "alarm_count": self.alarm_count,
            "events": [e.to_dict() for e in self.events],
            "noise_scale": self.scale(),
            "stations_alarmed": sorted(self._open),
        }

    def state(self) -> dict[str, Any]:
        """JSON-able state; :meth:`from_state` restores an identical monitor."""
        return {
            "risk": self.risk,
            "windows": {k: [list(x) for x in v] for k, v in self.windows.items()},
            "last_t": dict(self.last_t),
            "pool": list(self.pool),
            "events": [e.to_dict() for e in self.events],
            "open": sorted(self._open),
            "alarm_count": self.alarm_count,
            "tested": self.tested,
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> RangeMonitor:
        m = cls(float(state["risk"]))
        m.windows = {
            k: deque([(float(z), float(n)) for z, n in v], maxlen=WINDOW)
            for k, v in state["windows"].items()
        }
        last_t = state.get("last_t", {})  # absent in older states: forgotten at the next update
        m.last_t = {k: float(last_t.get(k, -np.inf)) for k in m.windows}
        m.pool = deque([float(x) for x in state["pool"]], maxlen=POOL)
        m.events = deque([AlarmEvent(**e) for e in state["events"]], maxlen=MAX_EVENTS)
        by_station = {e.station_id: e for e in m.events}
        m._open = {s: by_station[s] for s in state["open"] if s in by_station}
        m.alarm_count = int(state["alarm_count"])
        m.tested = int(state["tested"])
        return m
