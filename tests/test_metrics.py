"""GET /metrics: Prometheus text, unauthenticated, not in the OpenAPI document; the request,
ingest, estimate-lag, waiting-sessions and busy-seconds series move as batches are handled."""

from __future__ import annotations

from prometheus_client.parser import text_string_to_metric_families


def _scrape(client) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    r = client.get("/metrics", headers={"Authorization": ""})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    out = {}
    for family in text_string_to_metric_families(r.text):
        for sample in family.samples:
            out[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return out


def _get(samples, name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


def test_metrics_move_after_a_batch(make_client) -> None:
    client = make_client(headers={"X-Other": "1"})  # no key: /metrics needs none
    key = {"X-API-Key": "singlelink-dev-key"}
    assert client.get("/v1/stations").status_code == 401
    client.post("/v1/vehicles/car/sessions", json={"session_id": "s1"}, headers=key)
    before = _scrape(client)
    assert _get(before, "singlelink_sessions_waiting") == 0.0
    kf = [{"t": float(t), "x": float(t), "y": 0.0, "phi": 0.0} for t in range(5)]
    body = {"batch_id": "k1", "keyframes": kf}
    assert client.post("/v1/sessions/s1/keyframes", json=body, headers=key).status_code == 202
    assert client.post("/v1/sessions/s1/keyframes", json=body, headers=key).status_code == 202
    waiting = _scrape(client)
    assert _get(waiting, "singlelink_sessions_waiting") == 1.0
    client.app.state.worker.drain()
    after = _scrape(client)
    route = "/v1/sessions/{session_id}/keyframes"
    assert (
        _get(after, "singlelink_http_requests_total", route=route, method="POST", status="202")
        - _get(before, "singlelink_http_requests_total", route=route, method="POST", status="202")
        == 2.0
    )
    assert (
        _get(after, "singlelink_http_request_duration_seconds_count", route=route, method="POST")
        == 2.0
    )  # noqa: E501
    assert _get(after, "singlelink_batches_accepted_total", kind="poses") == 1.0  # not the replay
    assert _get(after, "singlelink_rows_accepted_total", kind="poses") == 5.0
    assert _get(after, "singlelink_estimate_lag_seconds_count") == 1.0
    assert 0.0 < _get(after, "singlelink_estimate_lag_seconds_sum") < 60.0
    assert _get(after, "singlelink_worker_busy_seconds_total") > 0.0
    assert _get(after, "singlelink_sessions_waiting") == 0.0
    # refused before routing, and unknown routes: one label, not one per path
    unmatched = dict(route="<unmatched>", method="GET", status="401")
    assert _get(after, "singlelink_http_requests_total", **unmatched) == 1.0
    client.get("/no/such/path/1")
    client.get("/no/such/path/2")
    assert (
        _get(
            _scrape(client),
            "singlelink_http_requests_total",
            route="<unmatched>",
            method="GET",
            status="404",
        )
        == 2.0
    )  # noqa: E501
    spec = client.get("/openapi.json").json()
    assert "/metrics" not in spec["paths"]
