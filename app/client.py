"""A typed Python client of the singlelink REST API, on httpx.

It returns the service's own response models (:mod:`singlelink.app.schemas`), raises
:class:`ApiError` with the RFC 9457 problem for every error status, and follows cursor
pagination for lists::

    with Client("http://127.0.0.1:8000", api_key="singlelink-dev-key") as api:
        api.put_station("A", 79.4, 55.1, range_sigma=0.1)
        session = api.create_session("car-1")
        ack = api.post_keyframes(session.session_id, "kf-1", [{"t": 0.0, "x": 0.0, ...}])
        api.wait_estimated(session.session_id, ack.log_seq)
        pose = api.vehicle_pose("car-1")  # PoseOut: status, pose in W, covariance, ...

Times follow the API: measurement times ``t`` in seconds on the vehicle's clock, ``computed_at``
and ``received_at`` Unix time in seconds.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, TypeVar

import httpx
from pydantic import BaseModel

from singlelink.app.schemas import (
    AnchorsOut,
    BatchAck,
    EstimateSummaryOut,
    PoseOut,
    SessionOut,
    StationOut,
    TrajectoryOut,
    TransformOut,
    VehicleOut,
)

__all__ = ["ApiError", "Client"]

M = TypeVar("M", bound=BaseModel)


class ApiError(Exception):
    """An error response: ``status`` and the problem document (``title``, ``detail``, ...)."""

    def __init__(self, status: int, problem: Mapping[str, Any]) -> None:
        self.status = status
        self.problem = dict(problem)
        detail = self.problem.get("detail") or self.problem.get("title") or "error"
        super().__init__(f"{status}: {detail}")


class Client:
    """The API at ``base_url`` with ``api_key`` (header ``X-API-Key``), or over a given
    ``httpx.Client`` (e.g. FastAPI's ``TestClient``) with ``http=``; ``timeout`` in seconds."""

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        api_key: str | None = None,
        *,
        http: httpx.Client | None = None,
        timeout: float = 30.0,
    ) -> None:
        headers = {"X-API-Key": api_key} if api_key else {}
        self._owned = http is None
        self.http = http or httpx.Client(base_url=base_url, headers=headers, timeout=timeout)
        if http is not None and api_key:
            self.http.headers["X-API-Key"] = api_key

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._owned:
            self.http.close()

    # ---------------------------------------------------------------- transport

    def request(self, method: str, path: str, **kw: Any) -> httpx.Response:
        """One request; an error status raises :class:`ApiError`."""
        response = self.http.request(method, path, **kw)
        if response.status_code >= 400:
            try:
                problem = response.json()
            except ValueError:
                problem = {"title": response.reason_phrase, "detail": response.text[:200]}
            raise ApiError(response.status_code, problem)
        return response

    def _get(self, model: type[M], path: str, **params: Any) -> M:
        params = {k: v for k, v in params.items() if v is not None}
        return model.model_validate(self.request("GET", path, params=params).json())

    def _pages(self, path: str, key: str, **params: Any) -> Iterator[dict[str, Any]]:
        """The items of a list, page by page (``next_cursor``), as JSON objects."""
        cursor = None
        while True:
            query = {k: v for k, v in {**params, "cursor": cursor}.items() if v is not None}
            page = self.request("GET", path, params=query).json()
            yield from page[key]
            cursor = page.get("next_cursor")
            if not cursor:
                return

    # ---------------------------------------------------------------- stations

    def put_station(
        self, station_id: str, x: float | None = None, y: float | None = None, **fields: Any
    ) -> StationOut:
        """Create or replace a station at ``(x, y)`` metres in W, or unsurveyed (no
        coordinates: the fleet locates it); ``fields``: the optional station fields
        (``covariance`` of a rough survey, m², ``range_sigma``, ``coverage_radius``, ...)."""
        xy = {} if x is None and y is None else {"x": x, "y": y}
        body = {**xy, **fields}
        return StationOut.model_validate(
            self.request("PUT", f"/v1/stations/{station_id}", json=body).json()
        )

    def put_stations(self, stations_w: Mapping[str, Sequence[float]], **fields: Any) -> None:
        """Every station of ``{station_id: (x, y)}`` (metres in W) with the same ``fields``."""
        for sid, xy in stations_w.items():
            self.put_station(str(sid), xy[0], xy[1], **fields)

    def station(self, station_id: str) -> StationOut:
        return self._get(StationOut, f"/v1/stations/{station_id}")

    def stations(self) -> list[StationOut]:
        return [StationOut.model_validate(s) for s in self._pages("/v1/stations", "stations")]

    # ---------------------------------------------------------------- vehicles and sessions

    def vehicles(self) -> list[VehicleOut]:
        return [VehicleOut.model_validate(v) for v in self._pages("/v1/vehicles", "vehicles")]

    def create_session(self, vehicle_id: str, **body: Any) -> SessionOut:
        """A new session (navigation frame N) of the vehicle; ``body``: ``session_id``,
        ``t_start``, ``rig``, ``options`` as the API takes them."""
        response = self.request("POST", f"/v1/vehicles/{vehicle_id}/sessions", json=body)
        return SessionOut.model_validate(response.json())

    def session(self, session_id: str) -> SessionOut:
        return self._get(SessionOut, f"/v1/sessions/{session_id}")

    def sessions(self, vehicle_id: str) -> list[SessionOut]:
        path = f"/v1/vehicles/{vehicle_id}/sessions"
        return [SessionOut.model_validate(s) for s in self._pages(path, "sessions")]

    # ---------------------------------------------------------------- batches

    def post_batch(self, session_id: str, kind: str, body: Mapping[str, Any]) -> BatchAck:
        """Upload one batch (``kind``: ``keyframes``, ``features``, ``ranges``); retries with
        the same ``batch_id`` are applied once."""
        response = self.request("POST", f"/v1/sessions/{session_id}/{kind}", json=dict(body))
        return BatchAck.model_validate(response.json())

    def post_keyframes(
        self, session_id: str, batch_id: str, keyframes: Sequence[Mapping[str, Any]]
    ) -> BatchAck:
        """Keyframe rows ``{"t": s, "x": m, "y": m, "phi": rad, ...}`` in N."""
        body = {"batch_id": batch_id, "keyframes": list(keyframes)}
        return self.post_batch(session_id, "keyframes", body)

    def post_ranges(
        self, session_id: str, batch_id: str, ranges: Sequence[Mapping[str, Any]]
    ) -> BatchAck:
        """Range rows ``{"t": s, "station_id": ..., "range": m[, "sigma": m]}``."""
        return self.post_batch(session_id, "ranges", {"batch_id": batch_id, "ranges": ranges})

    def batch(self, session_id: str, batch_id: str) -> BatchAck:
        return self._get(BatchAck, f"/v1/sessions/{session_id}/batches/{batch_id}")

    # ---------------------------------------------------------------- estimates

    def estimate(self, session_id: str) -> EstimateSummaryOut:
        return self._get(EstimateSummaryOut, f"/v1/sessions/{session_id}/estimate")

    def anchors(self, session_id: str) -> AnchorsOut:
        return self._get(AnchorsOut, f"/v1/sessions/{session_id}/anchors")

    def transform(self, session_id: str) -> TransformOut:
        return self._get(TransformOut, f"/v1/sessions/{session_id}/transform")

    def trajectory(self, session_id: str, frame: str = "world") -> TrajectoryOut:
        """The whole trajectory (every page) in ``frame`` (``world`` or ``nav``)."""
        path = f"/v1/sessions/{session_id}/trajectory"
        first = self.request("GET", path, params={"frame": frame}).json()
        page = first
        while page.get("next_cursor"):
            params = {"frame": frame, "cursor": page["next_cursor"]}
            page = self.request("GET", path, params=params).json()
            for key in ("times", "poses", "covariances", "protection_levels"):
                if first.get(key) is not None and page.get(key) is not None:
                    first[key].extend(page[key])
        first["next_cursor"] = None
        return TrajectoryOut.model_validate(first)

    def vehicle_pose(self, vehicle_id: str) -> PoseOut:
        """The vehicle's current world pose (its newest session)."""
        return self._get(PoseOut, f"/v1/vehicles/{vehicle_id}/pose")

    def poses(self, vehicle_ids: Sequence[str] | None = None) -> list[PoseOut]:
        """Every vehicle's current pose (``GET /v1/poses``, every page), or those of
        ``vehicle_ids``."""
        items = self._pages("/v1/poses", "poses", vehicle_id=list(vehicle_ids or []) or None)
        return [PoseOut.model_validate(p) for p in items]

    def pose_events(
        self,
        vehicle_id: str | None = None,
        since: int | None = None,
        timeout_s: float | None = None,
    ) -> Iterator[tuple[int, PoseOut]]:
        """``(event id, pose)`` of each estimate stored from now on (after event ``since``),
        fleet-wide or for ``vehicle_id``, from the Server-Sent Events stream; the stream ends
        after ``timeout_s`` seconds (the server's limit) or when the caller stops iterating."""
        path = f"/v1/vehicles/{vehicle_id}/events" if vehicle_id else "/v1/events/poses"
        params = {
            k: v for k, v in {"since": since, "timeout_s": timeout_s}.items() if v is not None
        }
        with self.http.stream("GET", path, params=params, timeout=None) as response:
            if response.status_code >= 400:
                response.read()
                raise ApiError(response.status_code, response.json())
            yield from _sse_poses(response.iter_lines())

    def wait_estimated(
        self, session_id: str, log_seq: int, timeout_s: float = 60.0, poll_s: float = 0.05
    ) -> SessionOut:
        """Poll until the session's estimate reflects log entry ``log_seq``; ``TimeoutError``
        after ``timeout_s`` seconds."""
        deadline = time.monotonic() + timeout_s
        while True:
            session = self.session(session_id)
            if session.estimated_seq >= log_seq:
                return session
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"session {session_id}: estimate at log entry {session.estimated_seq}, "
                    f"not {log_seq}, after {timeout_s:g} s"
                )
            time.sleep(poll_s)


def _sse_poses(lines: Iterator[str]) -> Iterator[tuple[int, PoseOut]]:
    """Parse ``event: pose`` frames (``id:``, one or more ``data:`` lines, a blank line)."""
    event_id, kind = 0, "message"
    data: list[str] = []
    for line in lines:
        if not line:
            if kind == "pose" and data:
                yield event_id, PoseOut.model_validate_json("\n".join(data))
            data, kind = [], "message"
        elif line.startswith("id:"):
            event_id = int(line[3:].strip())
        elif line.startswith("event:"):
            kind = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].lstrip())
