"""Real stereo feature tracks (GTSAM's KITTI sequence in its wheel): the reader, the full
bundle-adjustment reference, the 6-DOF front end on them, tracks that begin between
keyframes, and losses that are bridged or linked."""

from __future__ import annotations

import math
from pathlib import Path

import gtsam
import numpy as np
import pytest

from singlelink.factors import se2
from singlelink.factors.trajectory import drift_metrics
from singlelink.frontend_vo import (
    StereoVO,
    TrackStatus,
    VOConfig,
    load_gtsam_stereo_tracks,
    planar_body_poses,
    stereo_bundle_adjustment,
)

DATA = Path(gtsam.__file__).parent / "Data"


def _load(name: str):
    cal = "VO_calibration.txt" if name == "_large" else f"VO_calibration{name}.txt"
    return load_gtsam_stereo_tracks(
        DATA / cal, DATA / f"VO_stereo_factors{name}.txt", DATA / f"VO_camera_poses{name}.txt"
    )


@pytest.fixture(scope="module")
def seq():
    """The 77-frame sequence (10 Hz, 68 m) and its full stereo bundle adjustment (planar)."""
    tracks = _load("00s")
    ba = stereo_bundle_adjustment(tracks)
    ref = planar_body_poses(tracks.rig, np.array([ba[int(f)] for f in tracks.frames]))
    return tracks, ref


def _run(tracks, config: VOConfig | None = None, fed=None):
    vo = StereoVO(tracks.rig, config)
    results = []
    for i, (t, rows) in enumerate(zip(tracks.times, tracks.rows, strict=True)):
        results.append(vo.track_features(rows if fed is None else fed(i, rows), t))
    return vo, results


def _at(tracks, t: float) -> int:
    return int(np.argmin(np.abs(tracks.times - t)))


def test_reader_gives_frames_rows_and_first_seen_landmarks() -> None:
    tracks = _load("00")
    assert len(tracks.frames) == 135 and tracks.n_observations == 88781
    assert tracks.rig.fx == pytest.approx(718.856)
    assert tracks.rig.baseline == pytest.approx(0.5371657189)
    np.testing.assert_allclose(tracks.times, tracks.frames * 0.1)
    assert all(r.shape[1] == 4 for r in tracks.rows)
    # a landmark's point is its first observation's stereo triangulation, in that camera
    for tid in list(tracks.landmarks)[:50]:
        frame, xyz = tracks.landmarks[tid]
        rows = tracks.rows[int(np.searchsorted(tracks.frames, frame))]
        _, ul, ur, v = rows[rows[:, 0] == tid][0].reshape(4, 1)
        np.testing.assert_allclose(tracks.rig.triangulate(ul, ur, v)[0], xyz, rtol=2e-3)


def test_reader_names_the_bad_line(tmp_path: Path) -> None:
    bad = tmp_path / "m.txt"
    bad.write_text("0 1 10 5 3 1 2 3\n0 2 10 x 3 1 2 3\n")
    with pytest.raises(ValueError, match=r"m.txt:2: not a number"):
        load_gtsam_stereo_tracks(DATA / "VO_calibration00.txt", bad)
    bad.write_text("0 1 10 5 3\n")
    with pytest.raises(ValueError, match=r"m.txt:1: expected 8 numbers, got 5"):
        load_gtsam_stereo_tracks(DATA / "VO_calibration00.txt", bad)


def test_planar_body_poses_of_known_camera_motions() -> None:
    rig = _load("_large").rig
    cams = np.tile(np.eye(4), (3, 1, 1))
    cams[1, 2, 3] = 2.0  # 2 m along the optical axis: 2 m forward
    yaw = 0.3  # turning left is a rotation about the camera's -y (down is +y)
    c, s = math.cos(yaw), math.sin(yaw)
    cams[2, :3, :3] = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    np.testing.assert_allclose(
        planar_body_poses(rig, cams), [[0, 0, 0], [2, 0, 0], [0, 0, yaw]], atol=1e-12
    )


def test_bundle_adjustment_fits_the_measurements() -> None:
    tracks = _load("_large")
    ba = stereo_bundle_adjustment(tracks)
    np.testing.assert_allclose(ba[int(tracks.frames[0])], np.eye(4), atol=1e-9)
    # the file's poses are a VO solution of the same measurements: close, not equal
    first = np.linalg.inv(tracks.poses[int(tracks.frames[0])])
    diff = [
        np.linalg.norm(ba[int(f)][:3, 3] - (first @ tracks.poses[int(f)])[:3, 3])
        for f in tracks.frames
    ]
    assert 1e-4 < max(diff) < 0.1
    assert ba[int(tracks.frames[-1])][2, 3] > 20.0  # 23 m forward along the optical axis


def test_real_tracks_one_session_and_drift_against_the_bundle_adjustment(seq) -> None:
    tracks, ref = seq
    vo, results = _run(tracks)
    assert {r.status for r in results} <= {
        TrackStatus.INITIALISED,
        TrackStatus.TRACKING,
        TrackStatus.KEYFRAME,
    }
    kfs = vo.keyframes
    assert {k.session for k in kfs} == {0}
    idx = [_at(tracks, k.t) for k in kfs]
    m = drift_metrics(np.array([k.pose_n for k in kfs]), ref[idx], (50.0,))
    # measured 0.12 % and 0.13 deg/100 m over 50 m segments of the 68 m
    assert m.t_rel < 0.5 and m.r_rel < 0.5


def test_tracks_that_begin_after_a_keyframe_carry_the_tracking(seq) -> None:
    """Real tracks are short (median 2 frames): between keyframes a frame is tracked on more
    tracks than its reference keyframe had (those that began after it)."""
    tracks, _ = seq
    _, results = _run(tracks)
    kf_ids: set[int] = set()
    tracking = carried = 0
    for rows, r in zip(tracks.rows, results, strict=True):
        if r.keyframe is not None or r.status is TrackStatus.INITIALISED:
            kf_ids = set(rows[:, 0].astype(int))
        elif r.status is TrackStatus.TRACKING:
            tracking += 1
            carried += r.n_tracks > len(kf_ids & set(rows[:, 0].astype(int))) + 50
    assert tracking >= 20 and carried >= tracking // 3


def _gap(start: int, renumber: bool = True):
    """Three frames without features from ``start``, and new track ids after them."""

    def fed(i: int, rows: np.ndarray) -> np.ndarray:
        if start <= i < start + 3:
            return np.empty((0, 4))
        out = rows.copy()
        if renumber and i >= start + 3:
            out[:, 0] += 10**6
        return out

    return fed


def test_a_short_loss_is_bridged_and_the_session_goes_on(seq) -> None:
    tracks, ref = seq
    vo, results = _run(tracks, fed=_gap(40))
    assert [r.status for r in results].count(TrackStatus.BRIDGED) == 1
    assert TrackStatus.LOST not in {r.status for r in results}
    kfs = vo.keyframes
    assert {k.session for k in kfs} == {0}
    i = next(j for j, k in enumerate(kfs) if k.bridged)
    bridged, before = kfs[i], kfs[i - 1]
    true_motion = se2.between(ref[_at(tracks, before.t)], ref[_at(tracks, bridged.t)])
    err = se2.between(true_motion, bridged.relative)
    sig = np.sqrt(np.diag(bridged.relative_cov))
    assert np.all(np.abs(err) < 3.0 * sig)  # the covariance covers the prediction's error
    assert sig[0] > 0.1  # and says it is a prediction, not a measurement
    end = se2.between(ref[_at(tracks, kfs[-1].t)], kfs[-1].pose_n)
    assert math.hypot(end[0], end[1]) < 0.5  # over 68 m, the gap included


def test_a_longer_loss_starts_a_linked_session(seq) -> None:
    tracks, ref = seq
    vo, results = _run(tracks, VOConfig(bridge_s=0.0), fed=_gap(40))
    assert TrackStatus.LOST in {r.status for r in results}
    kfs = vo.keyframes
    first = next(k for k in kfs if k.session == 1)
    link = first.link
    assert link is not None and link.from_session == 0
    last = [k for k in kfs if k.session == 0][-1]
    assert link.from_t == last.t
    true_motion = se2.between(ref[_at(tracks, last.t)], ref[_at(tracks, first.t)])
    err = se2.between(true_motion, link.motion)
    assert np.all(np.abs(err) < 3.0 * np.sqrt(np.diag(link.covariance)))
    # no link after a loss longer than link_s
    vo, _ = _run(tracks, VOConfig(bridge_s=0.0, link_s=0.2), fed=_gap(40))
    assert next(k for k in vo.keyframes if k.session == 1).link is None
