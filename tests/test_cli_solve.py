"""``singlelink solve`` on files of a simulated drive, and the CLI's version and errors."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from singlelink.app.cli import main
from singlelink.factors import ranging_io, simulation, solve_session
from singlelink.factors import trajectory_io as tio
from singlelink.factors.solve_files import solve_files

SOLVE_ARGS = ["--sigma-range", "0", "--sigma-fraction", "0.005"]
SOLVE_KW = {"sigma_range": 0.0, "sigma_fraction": 0.005}


@pytest.fixture(scope="module")
def drive() -> simulation.TwoStationDrive:
    return simulation.two_station_drive(3)


@pytest.fixture(scope="module")
def direct(drive):
    """What ``solve_session`` gives on the drive's arrays."""
    result = solve_session(drive.times, drive.vo_n, drive.range_rows, drive.stations_w, **SOLVE_KW)
    assert result.status == "resolved"
    return result


@pytest.fixture
def files(tmp_path, drive) -> dict[str, Path]:
    paths = {
        "tum": tmp_path / "vo.tum",
        "csv": tmp_path / "vo.csv",
        "kitti": tmp_path / "vo.kitti",
        "kitti_times": tmp_path / "vo_times.txt",
        "ranges": tmp_path / "ranges.csv",
        "stations": tmp_path / "stations.csv",
        "truth": tmp_path / "truth.tum",
        "truth_kitti": tmp_path / "truth.kitti",
    }
    tio.write_tum(paths["tum"], drive.times, drive.vo_n, header="VO keyframes in N")
    tio.write_csv(paths["csv"], drive.times, drive.vo_n)
    tio.write_kitti(
        paths["kitti"], drive.vo_n, times=drive.times, times_target=paths["kitti_times"]
    )
    ranging_io.write_ranges(paths["ranges"], drive.range_rows)
    ranging_io.write_stations(paths["stations"], drive.stations_w)
    tio.write_tum(paths["truth"], drive.times, drive.truth_w)
    tio.write_kitti(paths["truth_kitti"], drive.truth_w)
    return paths


def _inputs(files: dict[str, Path], vo: str = "tum") -> list[str]:
    extra = ["--vo-times", str(files["kitti_times"])] if vo == "kitti" else []
    return [str(files[vo]), str(files["ranges"]), str(files["stations"]), *extra]


@pytest.mark.parametrize("vo", ["tum", "csv", "kitti"])
def test_solve_matches_solve_session(tmp_path, files, direct, drive, vo, capsys) -> None:
    out, report = tmp_path / "world.csv", tmp_path / "report.json"
    args = ["solve", *_inputs(files, vo), "--out", str(out), "--report", str(report)]
    assert main([*args, *SOLVE_ARGS, "--truth", str(files["truth"])]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("resolved: resolved from 2 stations") and "ATE rmse" in line
    world = tio.read_trajectory(out)
    np.testing.assert_array_equal(world.times, drive.times)
    np.testing.assert_allclose(world.poses, direct.world_poses, rtol=0, atol=1e-9)
    assert world.covariances is not None
    np.testing.assert_allclose(world.covariances, direct.world_covariances, rtol=0, atol=1e-9)
    rep = json.loads(report.read_text())
    assert rep["status"] == "resolved" and set(rep["anchors"]) == {"A", "B"}
    assert rep["transform"]["theta"] == pytest.approx(direct.transform.theta, abs=1e-9)
    assert rep["integrity"] is not None and rep["inputs"]["keyframes"] == len(drive.times)
    err = np.hypot(*(direct.world_poses[:, :2] - drive.truth_w[:, :2]).T)
    assert rep["ate"]["n"] == len(drive.times)
    assert rep["ate"]["rmse"] == pytest.approx(np.sqrt(np.mean(err**2)), abs=1e-9)


def test_library_call_is_the_command(files, direct) -> None:
    sol = solve_files(files["tum"], files["ranges"], files["stations"], **SOLVE_KW)
    np.testing.assert_allclose(sol.result.world_poses, direct.world_poses, rtol=0, atol=1e-9)


def test_solve_as_a_subprocess_and_evo_agrees_on_the_ate(tmp_path, files, direct) -> None:
    from evo.core import metrics, sync
    from evo.tools import file_interface

    out, report, plot = tmp_path / "world.tum", tmp_path / "report.json", tmp_path / "world.png"
    kitti, kitti_times = tmp_path / "world.kitti", tmp_path / "world_times.txt"
    base = [sys.executable, "-m", "singlelink.app.cli", "solve", *_inputs(files), *SOLVE_ARGS]
    truth = ["--truth", str(files["truth"])]
    run = subprocess.run(
        [*base, *truth, "--out", str(out), "--report", str(report), "--plot", str(plot)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    assert run.stderr == ""  # no status line when stderr is not a terminal
    assert plot.stat().st_size > 1000 and plot.read_bytes()[:4] == b"\x89PNG"
    world = tio.read_trajectory(out)
    np.testing.assert_allclose(world.poses[:, :2], direct.world_poses[:, :2], rtol=0, atol=1e-9)
    ate = json.loads(report.read_text())["ate"]["rmse"]

    def evo_rmse(ref, est) -> float:
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, est))  # no alignment
        return float(ape.get_statistic(metrics.StatisticsType.rmse))

    ref_t = file_interface.read_tum_trajectory_file(str(files["truth"]))
    est_t = file_interface.read_tum_trajectory_file(str(out))
    assert evo_rmse(*sync.associate_trajectories(ref_t, est_t)) == pytest.approx(ate, abs=1e-6)
    # KITTI out (times beside it), and a KITTI truth without times: matched pose by pose
    kitti_args = ["--out", str(kitti), "--out-times", str(kitti_times), "--report", str(report)]
    truth_k = ["--truth", str(files["truth_kitti"])]
    assert main(["solve", *_inputs(files), *SOLVE_ARGS, *kitti_args, *truth_k, "--quiet"]) == 0
    assert json.loads(report.read_text())["ate"]["rmse"] == pytest.approx(ate, abs=1e-12)
    ref_k = file_interface.read_kitti_poses_file(str(files["truth_kitti"]))
    est_k = file_interface.read_kitti_poses_file(str(kitti))
    assert evo_rmse(ref_k, est_k) == pytest.approx(ate, abs=1e-6)
    np.testing.assert_allclose(tio.read_times(kitti_times), tio.read_tum(out).times, atol=0)


def _one_error_line(capsys, command: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith(f"singlelink {command}: error: ")
    return err


def test_solve_errors_are_one_line(tmp_path, files, capsys) -> None:
    bad = tmp_path / "bad.tum"
    bad.write_text("0 0 0 0 0 0 0 1\n1 2 3\n")
    assert main(["solve", str(bad), str(files["ranges"]), str(files["stations"])]) == 2
    assert "bad.tum, line 2: expected 8 numbers" in _one_error_line(capsys, "solve")
    assert main(["solve", str(tmp_path / "none.tum"), *_inputs(files)[1:]]) == 2
    assert "No such file or directory" in _one_error_line(capsys, "solve")
    assert main(["solve", *_inputs(files), "--out", str(tmp_path / "w.dat")]) == 2
    assert "cannot tell the trajectory format of w.dat" in _one_error_line(capsys, "solve")
    assert main(["solve", str(files["kitti"]), *_inputs(files)[1:]]) == 2
    assert "KITTI poses hold no times" in _one_error_line(capsys, "solve")
    with pytest.raises(SystemExit) as exc:
        main(["solve", *_inputs(files), "--bias", "sometimes"])
    assert exc.value.code == 2
    assert "argument --bias: invalid choice" in _one_error_line(capsys, "solve")


def test_unresolved_drive_exits_1_with_a_report(tmp_path, files, drive, capsys) -> None:
    one = tmp_path / "one.csv"
    ranging_io.write_ranges(one, [r for r in drive.range_rows if r[1] == "A"])
    report, out = tmp_path / "report.json", tmp_path / "w.tum"
    args = [str(files["tum"]), str(one), str(files["stations"]), "--report", str(report)]
    assert main(["solve", *args, "--out", str(out)]) == 1
    assert "singlelink solve: ambiguous:" in capsys.readouterr().err
    assert json.loads(report.read_text())["ambiguity"]["station_id"] == "A"
    assert not out.exists()


def test_version(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"singlelink {metadata.version('singlelink')}"


@pytest.fixture
def empty_data_dir(tmp_path, monkeypatch):
    from singlelink.app.settings import get_settings

    data = tmp_path / "data"
    data.mkdir()
    monkeypatch.delenv("SINGLELINK_DATABASE_URL", raising=False)
    monkeypatch.delenv("DATABASE_URL", raising=False)
    monkeypatch.setenv("SINGLELINK_DATA_DIR", str(data))
    get_settings.cache_clear()
    yield data
    get_settings.cache_clear()


def test_rebuild_without_a_database_creates_nothing(
    empty_data_dir, tmp_path, monkeypatch, capsys
) -> None:
    from singlelink.app.settings import get_settings

    assert main(["rebuild", "nope"]) == 2
    assert "no database at" in _one_error_line(capsys, "rebuild")
    assert list(empty_data_dir.iterdir()) == []
    monkeypatch.setenv("SINGLELINK_DATA_DIR", str(tmp_path / "missing"))

    get_settings.cache_clear()
    assert main(["rebuild", "nope"]) == 2
    assert not (tmp_path / "missing").exists()
    capsys.readouterr()


def test_rebuild_of_an_unknown_session_is_one_line(empty_data_dir, capsys) -> None:
    assert main(["migrate"]) == 0
    capsys.readouterr()
    assert main(["rebuild", "nope", "--tenant", "t1"]) == 2
    assert "(tenant 't1')" in _one_error_line(capsys, "rebuild")


def test_every_option_has_help_and_serve_logs_requests_at_info(monkeypatch) -> None:
    import argparse

    from singlelink.app import cli

    parser = cli.build_parser()
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sub in subs.choices.items():
        assert sub.formatter_class is cli._HelpFormatter, name
        for action in sub._actions:
            assert action.help, (name, action.dest)
    calls = {}
    monkeypatch.setattr("uvicorn.run", lambda *a, **kw: calls.update(kw))
    for level, access in [("info", True), ("debug", True), ("warning", False)]:
        assert main(["serve", "--log-level", level]) == 0
        assert calls["access_log"] is access and calls["log_level"] == level


def test_plot_without_matplotlib_is_one_line(tmp_path, files, monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib fails
    assert main(["solve", *_inputs(files), "--plot", str(tmp_path / "p.png")]) == 2
    assert "--plot needs matplotlib" in _one_error_line(capsys, "solve")
    assert not (tmp_path / "p.png").exists()
