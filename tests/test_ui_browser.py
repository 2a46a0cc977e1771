"""The operator map ``/ui`` in a real headless Chromium, against the service on 127.0.0.1 with a
replayed drive: stations, vehicles, trajectories, ellipses and the side panel are in the DOM (by
test id, not pixels); a marker moves when a new estimate arrives; the page loads nothing from
outside the host; a screenshot is kept as an artefact. The event-stream reader and the one
fleet request per update for 100 vehicles are checked against intercepted responses.

Needs Playwright (``[dev]``) and a Chromium of the system (README "Testing in a browser"):
without them the tests skip, with ``SINGLELINK_REQUIRE_BROWSER=1`` they fail."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

from singlelink.app import replay
from singlelink.app.server import BackgroundServer
from singlelink.app.settings import DEFAULT_DEV_KEY, Settings
from singlelink.factors import simulation

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
TIMEOUT_MS = 30_000
LOOPBACK = "127.0.0.1"


def find_chromium() -> str | None:
    """``SINGLELINK_CHROMIUM``, else the first Chromium or Chrome on ``PATH``."""
    given = os.environ.get("SINGLELINK_CHROMIUM")
    if given:
        return given
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


def _unavailable(reason: str) -> None:
    if os.environ.get("SINGLELINK_REQUIRE_BROWSER") == "1":
        pytest.fail(f"{reason} and SINGLELINK_REQUIRE_BROWSER=1")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _unavailable("playwright is not installed (pip install '.[dev]')")
    executable = find_chromium()
    if executable is None:
        _unavailable("no Chromium found (install the chromium package or set SINGLELINK_CHROMIUM)")
    with sync_playwright() as pw:
        try:
            chromium = pw.chromium.launch(executable_path=executable, headless=True)
        except Exception as exc:  # the browser is there but does not start
            _unavailable(f"Chromium at {executable} did not start: {exc}")
        yield chromium
        chromium.close()


# ---------------------------------------------------------------- the service and a drive


class Drive:
    """The simulated two-station drive, replayed batch by batch for one vehicle."""

    def __init__(self, client: httpx.Client, vehicle_id: str, seed: int) -> None:
        self.client = client
        self.drive = simulation.two_station_drive(rng=seed)
        ranges = [
            (t, s, r, sg)
            for (t, s, r), sg in zip(self.drive.range_rows, self.drive.range_sigmas, strict=True)
        ]
        self.batches = list(replay.batches(self.drive.times, self.drive.vo_n, ranges, 1.0))
        self.sent = 0
        body = {"session_id": f"{vehicle_id}-drive"}
        created = client.post(f"/v1/vehicles/{vehicle_id}/sessions", json=body)
        assert created.status_code in (200, 201), created.text
        self.session_id = created.json()["session_id"]

    def replay_until(self, t: float) -> None:
        """Upload the batches up to time ``t`` and wait until the estimate reflects them."""
        seq = None
        while self.sent < len(self.batches) and self.batches[self.sent].t_last <= t:
            b = self.batches[self.sent]
            answer = self.client.post(f"/v1/sessions/{self.session_id}/{b.path}", json=b.body)
            assert answer.status_code == 202, answer.text
            seq = answer.json()["log_seq"]
            self.sent += 1
        if seq is None:
            return
        deadline = time.monotonic() + 60.0
        while self.client.get(f"/v1/sessions/{self.session_id}").json()["estimated_seq"] < seq:
            assert time.monotonic() < deadline, "the estimate did not catch up"
            time.sleep(0.05)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The service on 127.0.0.1 with stations A, B (coverage 10 m) and C (no radius: the page's
    default), car-1 resolved (both stations heard) and car-2 ambiguous (only A)."""
    settings = Settings(data_dir=tmp_path_factory.mktemp("ui-db"), worker_threads=1)
    with BackgroundServer(settings, host=LOOPBACK) as server:
        headers = {"X-API-Key": DEFAULT_DEV_KEY}
        with httpx.Client(base_url=server.url, headers=headers, timeout=30.0) as client:
            car1 = Drive(client, "car-1", seed=7)
            replay.put_stations(
                client, car1.drive.stations_w, coverage_radius=car1.drive.coverage_radius
            )
            assert client.put("/v1/stations/C", json={"x": 40.0, "y": 120.0}).status_code == 200
            car1.replay_until(30.0)
            car2 = Drive(client, "car-2", seed=8)
            car2.replay_until(15.0)
            assert client.get("/v1/vehicles/car-1/pose").json()["status"] == "resolved"
            assert client.get("/v1/vehicles/car-2/pose").json()["status"] == "ambiguous"
            paths = client.get("/openapi.json").json()["paths"]
            yield {"url": server.url, "client": client, "car1": car1, "paths": paths}


@pytest.fixture
def page(browser: Any, service: dict[str, Any]) -> Iterator[Any]:
    """A fresh browser context (empty localStorage) whose every request is recorded."""
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    context.set_default_timeout(TIMEOUT_MS)
    tab = context.new_page()
    tab.requests = []  # type: ignore[attr-defined]
    tab.console_errors = []  # type: ignore[attr-defined]
    tab.on("request", lambda r: tab.requests.append(r.url))
    tab.on("pageerror", lambda e: tab.console_errors.append(str(e)))
    yield tab
    context.close()


def tid(name: str) -> str:
    return f'[data-testid="{name}"]'


def expected_mode(paths: dict[str, Any]) -> str:
    if "/v1/events/poses" in paths:
        return "stream"
    return "poll-fleet" if "/v1/poses" in paths else "poll-vehicles"


def wait_vehicle(page: Any, vehicle_id: str, status: str) -> Any:
    marker = page.locator(tid(f"vehicle-row-{vehicle_id}"))
    marker.wait_for()
    page.wait_for_function(
        "([id, s]) => document.querySelector(`[data-testid='vehicle-row-${id}']`)"
        "?.dataset.status === s",
        arg=[vehicle_id, status],
    )
    return marker


def artefact_dir(tmp_path: Path) -> Path:
    """``SINGLELINK_TEST_ARTIFACTS`` (CI keeps it), else the test's temporary directory."""
    given = os.environ.get("SINGLELINK_TEST_ARTIFACTS")
    out = Path(given) if given else tmp_path
    out.mkdir(parents=True, exist_ok=True)
    return out


# ---------------------------------------------------------------- the tests


def test_ui_shows_stations_and_vehicles(page: Any, service: dict[str, Any]) -> None:
    page.goto(service["url"] + "/ui")
    stations = service["client"].get("/v1/stations").json()["stations"]
    assert {s["station_id"] for s in stations} == {"A", "B", "C"}
    for s in stations:
        page.locator(tid(f"station-{s['station_id']}")).wait_for()
        circle = page.locator(tid(f"coverage-{s['station_id']}"))
        assert float(circle.get_attribute("cx")) == pytest.approx(s["x"])
        assert float(circle.get_attribute("cy")) == pytest.approx(s["y"])
        radius = s["coverage_radius"] if s["coverage_radius"] is not None else 30.0
        assert float(circle.get_attribute("r")) == pytest.approx(radius)
    assert page.locator(tid("station-count")).inner_text() == "3"

    wait_vehicle(page, "car-1", "resolved")
    wait_vehicle(page, "car-2", "ambiguous")
    assert page.locator(tid("mode")).get_attribute("data-mode") == expected_mode(service["paths"])

    # car-1: marker at the served pose, its 95 % ellipse from the 2x2 covariance, a trajectory
    pose = service["client"].get("/v1/vehicles/car-1/pose").json()
    marker = page.locator(tid("vehicle-car-1"))
    assert marker.get_attribute("data-status") == "resolved"
    assert float(marker.get_attribute("data-x")) == pytest.approx(pose["pose"][0], abs=1e-3)
    assert float(marker.get_attribute("data-y")) == pytest.approx(pose["pose"][1], abs=1e-3)
    cov = [row[:2] for row in pose["covariance"][:2]]
    eig = sorted(
        (
            (cov[0][0] + cov[1][1]) / 2 + sign * math.hypot((cov[0][0] - cov[1][1]) / 2, cov[0][1])
            for sign in (1, -1)
        ),
        reverse=True,
    )
    ellipse = page.locator(tid("ellipse-car-1"))
    assert float(ellipse.get_attribute("rx")) == pytest.approx(math.sqrt(5.991 * eig[0]), rel=1e-3)
    assert float(ellipse.get_attribute("ry")) == pytest.approx(math.sqrt(5.991 * eig[1]), rel=1e-3)
    page.wait_for_function(
        "() => document.querySelector(`[data-testid='trajectory-car-1']`).dataset.points > 10"
    )
    trajectory = service["client"].get(f"/v1/sessions/{service['car1'].session_id}/trajectory")
    points = int(page.locator(tid("trajectory-car-1")).get_attribute("data-points"))
    assert points == len(trajectory.json()["times"])
    assert page.locator(tid("age-car-1")).inner_text().endswith("s")

    # car-2: ambiguous, the circle of possible positions about the one station heard
    amb = service["client"].get("/v1/vehicles/car-2/pose").json()["ambiguity"]
    circle = page.locator(tid("ambiguity-car-2"))
    assert circle.get_attribute("display") is None
    assert float(circle.get_attribute("cx")) == pytest.approx(amb["center_w"][0])
    assert float(circle.get_attribute("r")) == pytest.approx(amb["radius"])

    # the side panel: anchors and the N->W transform of car-1's session
    marker.locator(".body").click()
    page.locator(tid("panel")).wait_for(state="visible")
    page.locator(tid("anchor-row-A")).wait_for()
    page.locator(tid("anchor-row-B")).wait_for()
    assert page.locator(tid("transform-status")).inner_text() == "resolved"
    tf = service["client"].get(f"/v1/sessions/{service['car1'].session_id}/transform").json()
    rotation = page.locator(tid("transform-rotation")).inner_text()
    assert rotation.startswith(f"{math.degrees(tf['rotation']):.3f}")
    assert page.locator(tid("panel-session")).inner_text() == service["car1"].session_id
    assert page.locator('[data-testid^="anchor-mark-"]').count() == 2
    assert page.console_errors == []


def test_marker_moves_when_a_new_estimate_arrives(page: Any, service: dict[str, Any]) -> None:
    page.goto(service["url"] + "/ui?poll_ms=300&trajectory_ms=300")
    wait_vehicle(page, "car-1", "resolved")
    marker = page.locator(tid("vehicle-car-1"))
    before = (marker.get_attribute("data-x"), marker.get_attribute("data-y"))
    points = int(page.locator(tid("trajectory-car-1")).get_attribute("data-points") or 0)
    service["car1"].replay_until(math.inf)  # the rest of the drive
    page.wait_for_function(
        "([x, y]) => { const m = document.querySelector(`[data-testid='vehicle-car-1']`);"
        " return m.dataset.x !== x || m.dataset.y !== y; }",
        arg=list(before),
    )
    pose = service["client"].get("/v1/vehicles/car-1/pose").json()
    page.wait_for_function(
        "x => Math.abs(document.querySelector(`[data-testid='vehicle-car-1']`).dataset.x - x)"
        " < 1e-3",
        arg=pose["pose"][0],
    )
    page.wait_for_function(
        "n => document.querySelector(`[data-testid='trajectory-car-1']`).dataset.points > n",
        arg=points,
    )
    assert page.console_errors == []


def test_screenshot_and_no_request_leaves_the_host(
    page: Any, service: dict[str, Any], tmp_path: Path
) -> None:
    page.goto(service["url"] + "/ui")
    wait_vehicle(page, "car-1", "resolved")
    page.locator(tid("vehicle-car-1")).locator(".body").click()
    page.locator(tid("anchor-row-B")).wait_for()
    page.wait_for_timeout(500)
    shot = artefact_dir(tmp_path) / "ui.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 10_000
    if os.environ.get("SINGLELINK_UPDATE_SCREENSHOT") == "1":
        (ROOT / "docs" / "img").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, ROOT / "docs" / "img" / "ui.png")
    hosts = {urlsplit(u).hostname for u in page.requests if not u.startswith("data:")}
    assert hosts == {LOOPBACK}, sorted(u for u in page.requests if LOOPBACK not in u)
    assert any("/ui/ui.js" in u for u in page.requests)
    assert any("/v1/stations" in u for u in page.requests)


def test_docs_render_offline(page: Any, service: dict[str, Any]) -> None:
    docs = httpx.get(service["url"] + "/docs")
    if docs.status_code != 200 or re.search(r"""src=["'](https?:)?//[^"']*swagger""", docs.text):
        pytest.skip("/docs is not served offline by this version (Swagger UI from a CDN)")
    page.goto(service["url"] + "/docs")
    page.locator("#operations-vehicles-get_vehicle_pose").wait_for()
    hosts = {urlsplit(u).hostname for u in page.requests if not u.startswith("data:")}
    assert hosts == {LOOPBACK}, sorted(u for u in page.requests if LOOPBACK not in u)


# ---------------------------------------------------------------- intercepted fleet endpoints


def _pose(vehicle_id: str, x: float, y: float, log_seq: int, **fields: Any) -> dict[str, Any]:
    return {
        "session_id": f"{vehicle_id}-s",
        "log_seq": log_seq,
        "latest_log_seq": log_seq,
        "computed_at": time.time(),
        "age_s": 0.5,
        "vehicle_id": vehicle_id,
        "status": "resolved",
        "t": 10.0,
        "pose": [x, y, 0.3],
        "covariance": [[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 1e-4]],
        "pose_n": [x, y, 0.3],
        "ambiguity": None,
        "coverage": "range",
        "last_range_t": 10.0,
        "since_range_s": 0.0,
        "protection_level": 1.2,
        "alarm": False,
        **fields,
    }


def test_event_stream_reader_and_one_fleet_request_for_100_vehicles(
    page: Any, service: dict[str, Any]
) -> None:
    """GET /v1/poses (two pages) and GET /v1/events/poses answered by the test: 100 vehicles
    from one fleet request per page, updates from the stream (CRLF, comments, multi-line data),
    the reconnection with Last-Event-ID, and no per-vehicle pose request."""
    fleet = [_pose(f"v{i:03d}", 60.0 + i % 10 * 3.0, 60.0 + i // 10 * 3.0, 5) for i in range(100)]
    fleet[3]["alarm"] = True
    fleet[4].update(status="no_fix", pose=None, covariance=None)
    stream_requests: list[dict[str, str]] = []

    def poses(route: Any) -> None:
        query = urlsplit(route.request.url).query
        page_of = fleet[50:] if "cursor=" in query else fleet[:50]
        body = {"poses": page_of, "next_cursor": None if "cursor=" in query else "page-2"}
        route.fulfill(status=200, content_type="application/json", body=json.dumps(body))

    def events(route: Any) -> None:
        stream_requests.append(route.request.headers)
        n = len(stream_requests)
        moved = json.dumps(_pose("v000", 100.0 + n, 50.0, 5 + n))
        split = moved.index(",") + 1  # one event's data over two data lines
        text = (
            ": keep-alive\r\n"
            "retry: 200\r\n"
            f"event: pose\r\nid: c{n}\r\ndata: {moved[:split]}\r\ndata: {moved[split:]}\r\n\r\n"
            "event: other\ndata: {}\n\n"  # another type: not a pose
        )
        route.fulfill(status=200, content_type="text/event-stream", body=text)

    def trajectory(route: Any) -> None:
        body = {"log_seq": 5, "times": [0.0, 1.0], "poses": [[60, 60, 0], [61, 60, 0]]}
        body.update(status="resolved", next_cursor=None)
        route.fulfill(status=200, content_type="application/json", body=json.dumps(body))

    page.route("**/v1/poses*", poses)
    page.route("**/v1/events/poses", events)
    page.route("**/v1/sessions/*/trajectory*", trajectory)
    page.goto(service["url"] + "/ui?poll_ms=300")
    page.wait_for_function(
        "() => document.querySelectorAll('#layer-vehicles .vehicle').length >= 100"
    )
    page.wait_for_function(
        "() => document.querySelector('[data-testid=mode]').dataset.mode === 'stream'"
    )
    page.wait_for_function(
        "() => document.querySelector(`[data-testid='vehicle-v000']`)?.dataset.x >= 102"
    )
    assert len(stream_requests) >= 2
    assert "last-event-id" not in stream_requests[0]
    assert stream_requests[1]["last-event-id"] == "c1"
    assert stream_requests[1]["x-api-key"] == DEFAULT_DEV_KEY
    assert page.locator(tid("vehicle-v003")).get_attribute("data-status") == "alarm"
    assert page.locator(tid("vehicle-row-v004")).get_attribute("data-status") == "no_fix"
    assert page.locator(tid("vehicle-v004")).get_attribute("display") == "none"
    assert page.locator(tid("vehicle-count")).inner_text() == "100"
    per_vehicle = [u for u in page.requests if "/v1/vehicles/" in u and u.endswith("/pose")]
    assert per_vehicle == []
    assert page.console_errors == []


def test_api_key_field_is_stored(page: Any, service: dict[str, Any]) -> None:
    page.goto(service["url"] + "/ui")
    field = page.locator(tid("api-key"))
    assert field.input_value() == DEFAULT_DEV_KEY
    field.fill("not-a-key")
    page.locator(tid("apply")).click()
    page.locator(tid("error")).wait_for(state="visible")
    assert "rejected" in page.locator(tid("error")).inner_text()
    page.reload()
    assert page.locator(tid("api-key")).input_value() == "not-a-key"
    field = page.locator(tid("api-key"))
    field.fill(DEFAULT_DEV_KEY)
    page.locator(tid("apply")).click()
    wait_vehicle(page, "car-1", "resolved")
    assert page.evaluate("localStorage.getItem('singlelink.apiKey')") == DEFAULT_DEV_KEY


def test_an_unsurveyed_station_is_listed_not_drawn(page: Any, service: dict[str, Any]) -> None:
    client = service["client"]
    assert client.put("/v1/stations/U", json={}).status_code == 200
    try:
        page.goto(service["url"] + "/ui")
        row = page.locator(tid("station-row-U"))
        row.wait_for()
        assert "unsurveyed" in row.inner_text()
        assert page.locator(tid("station-U")).get_attribute("data-source") == "unsurveyed"
        assert not page.locator(tid("station-U")).is_visible()
        assert page.locator(tid("station-A")).is_visible()
        assert not page.console_errors  # type: ignore[attr-defined]
    finally:
        assert client.delete("/v1/stations/U").status_code == 204


# ---------------------------------------------------------------- the README's Plaza picture


@pytest.mark.skipif(
    os.environ.get("SINGLELINK_UPDATE_SCREENSHOT") != "1",
    reason="writes docs/img/ui-plaza.png; SINGLELINK_UPDATE_SCREENSHOT=1 to run",
)
def test_plaza_screenshot(browser: Any, tmp_path: Path) -> None:
    """Plaza1 single-link (R = 30 m) replayed through the service as tests/test_service_plaza.py
    does, and /ui photographed for the README."""
    from singlelink.factors.datasets.plaza import load_plaza, single_link_mask
    from tests.test_service_plaza import BATCH_S, ODO_SIGMAS, RADIUS, SIGMA_RANGE

    data = load_plaza("Plaza1")
    rows = [(t, str(b), r) for t, b, r in data.range_rows(single_link_mask(data, RADIUS))]
    poses = data.dead_reckoning()
    settings = Settings(data_dir=tmp_path / "db", worker_threads=1)
    with BackgroundServer(settings, host=LOOPBACK) as server:
        headers = {"X-API-Key": DEFAULT_DEV_KEY}
        with httpx.Client(base_url=server.url, headers=headers, timeout=60.0) as client:
            for sid, xy in sorted(data.beacons.items()):
                body = {"x": float(xy[0]), "y": float(xy[1]), "coverage_radius": RADIUS}
                body["range_sigma"] = SIGMA_RANGE
                assert client.put(f"/v1/stations/{sid}", json=body).status_code == 200
            options = {"estimate_scale": True, "lag_s": 120.0}
            created = client.post("/v1/vehicles/plaza1/sessions", json={"options": options})
            session_id = created.json()["session_id"]
            cov = [[s * s if i == j else 0.0 for j, s in enumerate(ODO_SIGMAS)] for i in range(3)]
            seq = 0
            for b in replay.batches(data.times, poses, rows, BATCH_S):
                for k in b.body.get("keyframes", []):
                    k["covariance"] = cov
                answer = client.post(f"/v1/sessions/{session_id}/{b.path}", json=b.body)
                assert answer.status_code == 202, answer.text
                seq = answer.json()["log_seq"]
            deadline = time.monotonic() + 300.0
            while client.get(f"/v1/sessions/{session_id}").json()["estimated_seq"] < seq:
                assert time.monotonic() < deadline, "the estimate did not catch up"
                time.sleep(0.2)
            context = browser.new_context(viewport={"width": 1400, "height": 860})
            page = context.new_page()
            page.goto(server.url + "/ui")
            page.locator(tid("vehicle-plaza1")).locator(".body").click()
            page.locator('[data-testid^="anchor-row-"]').first.wait_for()
            page.wait_for_function(
                "() => document.querySelector(`[data-testid='trajectory-plaza1']`)"
                ".dataset.points > 100"
            )
            page.wait_for_timeout(500)
            shot = artefact_dir(tmp_path) / "ui-plaza.png"
            page.screenshot(path=str(shot))
            context.close()
    (ROOT / "docs" / "img").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(shot, ROOT / "docs" / "img" / "ui-plaza.png")
