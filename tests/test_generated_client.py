"""A client generated from openapi/openapi.json by openapi-python-client drives the service:
stations, a session, uploads and the pose, and errors parsed into the spec's Problem model."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from singlelink.app import replay
from singlelink.app.server import BackgroundServer
from singlelink.app.settings import DEFAULT_DEV_KEY, Settings
from singlelink.factors import simulation

ROOT = Path(__file__).resolve().parents[1]
GENERATOR = Path(sys.executable).with_name("openapi-python-client")


@pytest.fixture(scope="module")
def client_package(tmp_path_factory: pytest.TempPathFactory):
    if not GENERATOR.exists():
        pytest.fail("openapi-python-client (a dev dependency) is not installed")
    out = tmp_path_factory.mktemp("generated")
    env = {**os.environ, "PATH": f"{GENERATOR.parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    cmd = [str(GENERATOR), "generate", "--path", str(ROOT / "openapi" / "openapi.json")]
    cmd += ["--meta", "none", "--output-path", str(out / "slclient")]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0 and "Warning" not in done.stdout, done.stdout + done.stderr
    sys.path.insert(0, str(out))
    try:
        yield importlib.import_module("slclient")
    finally:
        sys.path.remove(str(out))


def test_generated_client_round_trip(client_package, tmp_path) -> None:
    from slclient import AuthenticatedClient
    from slclient.api.batches import post_keyframes, post_ranges
    from slclient.api.sessions import get_session
    from slclient.api.stations import put_station
    from slclient.api.vehicles import create_session, get_vehicle_pose
    from slclient.models import (
        PoseKeyframeBatch,
        Problem,
        RangeBatch,
        SessionCreate,
        StationIn,
    )

    drive = simulation.two_station_drive(2)
    rows = [(t, s, r, g) for (t, s, r), g in zip(drive.range_rows, drive.range_sigmas, strict=True)]
    settings = Settings(data_dir=tmp_path / "db", worker_threads=0)  # the test drains
    with BackgroundServer(settings) as server:
        api = AuthenticatedClient(base_url=server.url, token=DEFAULT_DEV_KEY)
        for sid, (x, y) in drive.stations_w.items():
            r = put_station.sync_detailed(sid, client=api, body=StationIn(x=x, y=y))
            assert r.status_code == 200
        created = create_session.sync_detailed(
            "car", client=api, body=SessionCreate(session_id="gen")
        )
        assert created.status_code == 201 and created.parsed.session_id == "gen"
        seq = 0
        for b in replay.batches(drive.times, drive.vo_n, rows):
            if "keyframes" in b.body:
                ack = post_keyframes.sync(
                    "gen", client=api, body=PoseKeyframeBatch.from_dict(b.body)
                )
            else:
                ack = post_ranges.sync("gen", client=api, body=RangeBatch.from_dict(b.body))
            seq = ack.log_seq
        server.app.state.worker.drain()
        pose = get_vehicle_pose.sync("car", client=api)
        assert pose.log_seq == seq and pose.status.value == "resolved"
        assert np.hypot(*(np.asarray(pose.pose[:2]) - drive.truth_w[-1, :2])) < 1.0
        missing = get_session.sync_detailed("nope", client=api)
        assert missing.status_code == 404 and isinstance(missing.parsed, Problem)
        assert missing.parsed.status == 404
        bad = put_station.sync_detailed("Z", client=api, body=StationIn(x=1e308, y=0.0))
        assert bad.status_code == 422 and isinstance(bad.parsed, Problem)
        assert bad.parsed.errors[0].loc == ["body", "x"]
