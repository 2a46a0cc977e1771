"""Trajectory, ranges and stations files: round trips, malformed rows, evo reading our files."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

from singlelink.factors import ranging_io
from singlelink.factors import trajectory_io as tio


def _trajectory(seed: int = 0, k: int = 50) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.05, 0.5, k)) + 1.7e9  # epoch seconds keep their digits
    poses = np.column_stack(
        [rng.uniform(-500, 500, k), rng.uniform(-500, 500, k), rng.uniform(-np.pi, np.pi, k)]
    )
    a = rng.normal(size=(k, 3, 3))
    covs = a @ a.transpose(0, 2, 1) * 1e-3
    return times, poses, covs


def _wrapped(yaw: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(yaw), np.cos(yaw))


def test_tum_round_trip(tmp_path) -> None:
    times, poses, _ = _trajectory(1)
    path = tmp_path / "traj.tum"
    assert tio.write_tum(path, times, poses, header="world frame\nsecond line") == len(times)
    text = path.read_text().splitlines()
    assert text[:2] == ["# world frame", "# second line"]
    assert len(text[2].split()) == 8
    back = tio.read_trajectory(path)
    assert back.covariances is None
    np.testing.assert_array_equal(back.times, times)
    np.testing.assert_allclose(back.poses[:, :2], poses[:, :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(back.poses[:, 2], _wrapped(poses[:, 2]), rtol=0, atol=1e-9)


def test_tum_yaw_of_a_3d_quaternion_and_unwrapped_yaw() -> None:
    # roll 0.3, pitch -0.2, yaw 1.1 (z-y-x): the reader keeps the yaw
    roll, pitch, yaw = 0.3, -0.2, 1.1
    cr, sr, cp, sp = (
        math.cos(roll / 2),
        math.sin(roll / 2),
        math.cos(pitch / 2),
        math.sin(pitch / 2),
    )
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    qw = cr * cp * cy + sr * sp * sy
    qx = sr * cp * cy - cr * sp * sy
    qy = cr * sp * cy + sr * cp * sy
    qz = cr * cp * sy - sr * sp * cy
    text = f"# t x y z qx qy qz qw\n\n5.0 1 2 3 {2 * qx} {2 * qy} {2 * qz} {2 * qw}\n"  # not unit
    back = tio.read_tum(io.StringIO(text))
    assert back.times.tolist() == [5.0]
    assert back.poses[0, :2].tolist() == [1.0, 2.0]
    assert back.poses[0, 2] == pytest.approx(yaw, abs=1e-12)
    # a yaw beyond pi comes back wrapped
    out = io.StringIO()
    tio.write_tum(out, [0.0], [[0.0, 0.0, 3 * math.pi / 2]])
    assert tio.read_tum(io.StringIO(out.getvalue())).poses[0, 2] == pytest.approx(-math.pi / 2)


def test_kitti_round_trip_with_and_without_times(tmp_path) -> None:
    times, poses, _ = _trajectory(2)
    path, tpath = tmp_path / "traj.kitti", tmp_path / "times.txt"
    tio.write_trajectory(path, times, poses, times_path=tpath)
    rows = np.loadtxt(path)
    assert rows.shape == (len(times), 12)
    r = rows[:, [0, 1, 2, 4, 5, 6, 8, 9, 10]].reshape(-1, 3, 3)
    np.testing.assert_allclose(
        r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-12
    )
    assert np.all(rows[:, 11] == 0.0) and np.all(rows[:, 10] == 1.0)
    back = tio.read_trajectory(path, times=tpath)
    np.testing.assert_array_equal(back.times, times)
    np.testing.assert_allclose(back.poses[:, :2], poses[:, :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(back.poses[:, 2], _wrapped(poses[:, 2]), rtol=0, atol=1e-9)
    no_times = tio.read_kitti(path)
    assert no_times.times is None
    np.testing.assert_array_equal(no_times.poses, back.poses)
    # .txt files: KITTI or TUM by their column count
    (tmp_path / "00.txt").write_text(path.read_text())
    assert tio.trajectory_format(tmp_path / "00.txt") == "kitti"
    (tmp_path / "gt.txt").write_text(tio.format_tum(times, poses))
    assert tio.trajectory_format(tmp_path / "gt.txt") == "tum"
    with pytest.raises(ValueError, match="has 49 times for 50 poses"):
        tio.write_times(tpath, times[:-1])
        tio.read_kitti(path, tpath)


def test_csv_round_trip_exact_with_covariances(tmp_path) -> None:
    times, poses, covs = _trajectory(3)
    poses[:, 2] *= 3.0  # CSV keeps yaws as written, unwrapped
    path = tmp_path / "traj.csv"
    tio.write_trajectory(path, times, poses, covariances=covs)
    assert path.read_text().splitlines()[0] == "t,x,y,yaw," + ",".join(tio.CSV_COVARIANCE_COLUMNS)
    back = tio.read_trajectory(path)
    np.testing.assert_array_equal(back.times, times)
    np.testing.assert_array_equal(back.poses, poses)
    assert back.covariances is not None
    np.testing.assert_array_equal(back.covariances, covs)
    tio.write_csv(path, times, poses)
    plain = tio.read_csv(path)
    assert plain.covariances is None
    np.testing.assert_array_equal(plain.poses, poses)
    # free column order, phi for yaw, comments
    other = tmp_path / "other.csv"
    other.write_text("# a comment\nyaw,t,y,x\n0.5,1.0,2.0,3.0\n")
    got = tio.read_csv(other)
    assert got.times.tolist() == [1.0] and got.poses.tolist() == [[3.0, 2.0, 0.5]]
    other.write_text("t,x,y,phi\n1,2,3,0.25\n")
    assert tio.read_csv(other).poses.tolist() == [[2.0, 3.0, 0.25]]


@pytest.mark.parametrize(
    ("suffix", "text", "match"),
    [
        (".tum", "# header\n0 0 0 0 0 0 0 1\n1 2 3 0 0 0 1\n", r"bad\.tum, line 3: expected 8"),
        (".tum", "0 0 0 0 0 0 0 1\n\n1 2 x 0 0 0 0 1\n", r"bad\.tum, line 3: not a number"),
        (".tum", "0 0 0 0 0 0 0 1\n1 2 nan 0 0 0 0 1\n", r"bad\.tum, line 2: not a finite"),
        (".tum", "0 0 0 0 0 0 0 0\n", r"bad\.tum, line 1: zero quaternion"),
        (".kitti", "1 0 0 0 0 1 0 0 0 0 1\n", r"bad\.kitti, line 1: expected 12 numbers"),
        (".csv", "t,x,y\n1,2,3\n", r"bad\.csv, line 1: header 't,x,y' lacks yaw"),
        (".csv", "t,x,y,yaw\n1,2,3,0\n2,3,4\n", r"bad\.csv, line 3: 3 fields for 4 columns"),
        (".csv", "t,x,y,yaw\n1,2,3,0\n2,3,4,east\n", r"bad\.csv, line 3: not a number"),
        (".csv", "t,x,y,yaw,cov_xx\n1,2,3,0,1\n", r"bad\.csv, line 1: covariance columns lack"),
        (".txt", "1 2 3\n", r"bad\.txt, line 1: 3 numbers, neither TUM"),
    ],
)
def test_malformed_trajectory_names_file_and_line(tmp_path, suffix, text, match) -> None:
    path = tmp_path / f"bad{suffix}"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        tio.read_trajectory(path)


def test_unknown_formats_and_bad_arrays(tmp_path) -> None:
    with pytest.raises(ValueError, match="cannot tell the trajectory format of t.dat"):
        tio.read_trajectory(tmp_path / "t.dat")
    with pytest.raises(ValueError, match="unknown trajectory format 'g2o'"):
        tio.write_trajectory(tmp_path / "t.tum", [0.0], [[0, 0, 0]], "g2o")
    with pytest.raises(ValueError, match="cannot tell"):
        tio.write_trajectory(tmp_path / "t.txt", [0.0], [[0, 0, 0]])
    with pytest.raises(ValueError, match="pose 1 is not finite"):
        tio.format_tum([0.0, 1.0], [[0, 0, 0], [np.nan, 0, 0]])
    with pytest.raises(ValueError, match=r"poses must be \(K, 3\)"):
        tio.format_tum([0.0], [[0, 0]])
    with pytest.raises(ValueError, match=r"times must be \(2,\)"):
        tio.write_csv(io.StringIO(), [0.0], [[0, 0, 0], [1, 1, 1]])


def test_ranges_and_stations_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(4)
    times, ranges = np.cumsum(rng.uniform(0.1, 1, 20)), rng.uniform(1, 30, 20)
    rows = [(float(times[i]), "AB"[i % 2], float(ranges[i])) for i in range(20)]
    rows[3] = (*rows[3], 0.25)
    ranging_io.write_ranges(tmp_path / "r.csv", rows)
    back = ranging_io.read_ranges(tmp_path / "r.csv")
    assert back == rows  # exact; rows without sigma_m stay 3-tuples
    stations = {"A": (1.5, -2.25), "17": (1e5 + 0.1, 3.0)}
    ranging_io.write_stations(tmp_path / "s.csv", stations)
    assert ranging_io.read_stations(tmp_path / "s.csv") == stations
    (tmp_path / "s.yaml").write_text("A: [1.5, -2.25]\n17: {x: 100000.1, y: 3}\n")
    assert ranging_io.read_stations(tmp_path / "s.yaml") == stations
    (tmp_path / "s2.yml").write_text(
        "stations:\n  - {station_id: A, x: 1.5, y: -2.25}\n"
        "  - {station_id: 17, x: 100000.1, y: 3}\n"
    )
    assert ranging_io.read_stations(tmp_path / "s2.yml") == stations


@pytest.mark.parametrize(
    ("name", "text", "match"),
    [
        ("r.csv", "t,station,range_m\n", r"r\.csv, line 1: header .* lacks station_id"),
        ("r.csv", "t,station_id,range_m\n1,A,5\n2,A,-1\n", r"r\.csv, line 3: range_m '-1'"),
        ("r.csv", "t,station_id,range_m\n1,,5\n", r"r\.csv, line 2: empty station_id"),
        ("r.csv", "t,station_id,range_m\n#x\nnow,A,5\n", r"r\.csv, line 3: t 'now' is not"),
        ("s.csv", "station_id,x,y\nA,1,2\nA,3,4\n", r"s\.csv, line 3: station 'A' appears twice"),
        ("s.csv", "station_id,x,y\nA,1,north\n", r"s\.csv, line 2: y 'north' is not a number"),
        ("s.yaml", "A: [1, 2]\nB: [1]\n", r"s\.yaml: station 'B' \(key 'B'\): expected x, y"),
        ("s.yaml", "A: [1, 2\n", r"s\.yaml, line \d+: not valid YAML"),
    ],
)
def test_malformed_ranges_and_stations(tmp_path, name, text, match) -> None:
    path = tmp_path / name
    path.write_text(text)
    read = ranging_io.read_ranges if name.startswith("r") else ranging_io.read_stations
    with pytest.raises(ValueError, match=match):
        read(path)


def _evo_ape_rmse(ref, est) -> float:
    from evo.core import metrics

    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))


def test_evo_reads_our_tum_and_kitti(tmp_path) -> None:
    from evo.core import sync
    from evo.tools import file_interface

    from singlelink.factors.trajectory import ate_statistics

    times, truth, _ = _trajectory(5, k=40)
    rng = np.random.default_rng(6)
    est = truth + rng.normal(0.0, [0.3, 0.3, 0.02], truth.shape)
    ours = ate_statistics(times, est, times, truth)
    tio.write_tum(tmp_path / "truth.tum", times, truth)
    tio.write_tum(tmp_path / "est.tum", times, est)
    ref_t = file_interface.read_tum_trajectory_file(str(tmp_path / "truth.tum"))
    est_t = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
    np.testing.assert_allclose(est_t.positions_xyz[:, :2], est[:, :2], atol=1e-9)
    ref_t, est_t = sync.associate_trajectories(ref_t, est_t)
    assert ours["n"] == len(times)
    assert _evo_ape_rmse(ref_t, est_t) == pytest.approx(ours["rmse"], abs=1e-6)
    tio.write_kitti(tmp_path / "truth.kitti", truth)
    tio.write_kitti(tmp_path / "est.kitti", est)
    ref_k = file_interface.read_kitti_poses_file(str(tmp_path / "truth.kitti"))
    est_k = file_interface.read_kitti_poses_file(str(tmp_path / "est.kitti"))
    assert _evo_ape_rmse(ref_k, est_k) == pytest.approx(ours["rmse"], abs=1e-6)
    # evo's yaw (about z) is ours
    yaw = np.array([np.arctan2(m[1, 0], m[0, 0]) for m in est_k.poses_se3])
    np.testing.assert_allclose(yaw, _wrapped(est[:, 2]), atol=1e-12)
