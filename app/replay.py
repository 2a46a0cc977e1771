"""Replay a drive over HTTP as a fleet backend would: stations, a session, then keyframe and
range batches of ``batch_s`` seconds each. Used by the demo, the tests and the benchmark."""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np

from singlelink.app.client import Client


@dataclass(frozen=True)
class Batch:
    """One upload: ``path`` relative to the session, JSON ``body``, and its last time, s."""

    path: str
    body: dict[str, Any]
    t_last: float


def keyframe_rows(times: np.ndarray, poses_n: np.ndarray) -> list[dict[str, float]]:
    """Keyframe JSON rows from times (K,) s and poses (K, 3) ``(x, y, phi)`` in N."""
    return [
        {"t": float(t), "x": float(p[0]), "y": float(p[1]), "phi": float(p[2])}
        for t, p in zip(times, poses_n, strict=True)
    ]


def range_rows(rows: Sequence[Sequence[Any]]) -> list[dict[str, Any]]:
    """Range JSON rows from ``(t, station_id, range_m[, sigma_m])`` tuples."""
    out = []
    for row in rows:
        item: dict[str, Any] = {
            "t": float(row[0]),
            "station_id": str(row[1]),
            "range": float(row[2]),
        }
        if len(row) > 3 and row[3] is not None and np.isfinite(row[3]):
            item["sigma"] = float(row[3])
        out.append(item)
    return out


def batches(
    times: np.ndarray,
    poses_n: np.ndarray,
    ranges: Sequence[Sequence[Any]],
    batch_s: float = 1.0,
    prefix: str = "b",
) -> Iterator[Batch]:
    """Time-ordered batches: for each ``batch_s`` window, its keyframes then its ranges."""
    kf = keyframe_rows(times, poses_n)
    rr = range_rows(ranges)
    if not kf:
        return
    t0 = float(times[0])
    windows = int(np.floor((float(times[-1]) - t0) / batch_s)) + 1
    kf_win = np.floor((np.array([k["t"] for k in kf]) - t0) / batch_s).astype(int)
    r_win = np.floor((np.array([r["t"] for r in rr], dtype=float) - t0) / batch_s).astype(int)
    by_kf: dict[int, list[dict[str, Any]]] = {}
    by_r: dict[int, list[dict[str, Any]]] = {}
    for k, i in zip(kf, kf_win, strict=True):
        by_kf.setdefault(int(i), []).append(k)
    for r, i in zip(rr, r_win, strict=True):
        by_r.setdefault(int(i), []).append(r)
    for w in range(max(windows, 1)):
        ks, rs = by_kf.get(w, []), by_r.get(w, [])
        if ks:
            yield Batch("keyframes", {"batch_id": f"{prefix}k{w}", "keyframes": ks}, ks[-1]["t"])
        if rs:
            yield Batch("ranges", {"batch_id": f"{prefix}r{w}", "ranges": rs}, rs[-1]["t"])


def _api(client: Client | httpx.Client) -> Client:
    return client if isinstance(client, Client) else Client(http=client)


def put_stations(
    client: Client | httpx.Client,
    stations_w: Mapping[str, Sequence[float]],
    coverage_radius: float | None = None,
    range_sigma: float | None = None,
) -> None:
    """Every station of ``{station_id: (x, y)}`` (metres in W), with the optional fields."""
    fields = {"coverage_radius": coverage_radius, "range_sigma": range_sigma}
    _api(client).put_stations(
        stations_w, **{k: float(v) for k, v in fields.items() if v is not None}
    )


def upload(
    client: Client | httpx.Client,
    vehicle_id: str,
    times: np.ndarray,
    poses_n: np.ndarray,
    ranges: Sequence[Sequence[Any]],
    batch_s: float = 1.0,
    session_body: dict[str, Any] | None = None,
) -> tuple[str, int]:
    """Create a session and upload everything in batches. Returns (session_id, last log_seq)."""
    api = _api(client)
    session_id = api.create_session(vehicle_id, **(session_body or {})).session_id
    seq = 0
    for b in batches(times, poses_n, ranges, batch_s):
        seq = api.post_batch(session_id, b.path, b.body).log_seq
    return session_id, seq
