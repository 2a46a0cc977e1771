"""Short rendered sequences (the >= 300 m drift benchmark lives in bench/vo.py)."""

import numpy as np
import pytest

pytest.importorskip("skimage")

from singlelink.factors import se2  # noqa: E402
from singlelink.factors.trajectory import drift_metrics  # noqa: E402
from singlelink.frontend_vo import StereoVO, TrackStatus, VOConfig, wvga_rig  # noqa: E402
from singlelink.frontend_vo.render import (  # noqa: E402
    SequenceSpec,
    build_street_scene,
    path_curved,
    render_sequence,
)

RIG = wvga_rig().scaled(0.5)  # 376x240: keeps rendering cheap in CI


@pytest.fixture(scope="module")
def frames():
    path = path_curved(length=40.0)
    scene = build_street_scene(path, seed=2)
    spec = SequenceSpec(step=0.5, dt=0.1, noise_sigma=1.0, seed=1)
    return list(render_sequence(scene, RIG, path, spec))


def _stitched(vo, frames):
    gt = {f.t: f.pose for f in frames}
    est, ref = [], []
    anchor = {}
    for kf in vo.keyframes:
        anchor.setdefault(kf.session, gt[kf.t])
        est.append(se2.compose(anchor[kf.session], kf.pose_n))
        ref.append(gt[kf.t])
    return np.array(est), np.array(ref)


def test_rendered_sequence_drift(frames):
    vo = StereoVO(RIG)
    for f in frames:
        res = vo.track(f.left, f.right, f.t)
        assert res.status is not TrackStatus.LOST, res.reason
    assert vo.session == 0
    est, gt = _stitched(vo, frames)
    m = drift_metrics(est, gt, segment_lengths=(20.0,))
    assert m.end_pct < 2.0  # 40 m at half resolution; seeded
    assert m.ate < 0.3


def test_a_short_loss_is_bridged_in_the_same_session(frames):
    """Four blank frames (0.4 s): skipped, then tracking goes on (re-tracked or bridged by
    constant velocity) in the same session and N."""
    vo = StereoVO(RIG)
    blank = np.zeros_like(frames[0].left)
    statuses = []
    for i, f in enumerate(frames[:40]):
        res = vo.track(blank, blank, f.t) if 15 <= i < 19 else vo.track(f.left, f.right, f.t)
        statuses.append(res.status)
    assert statuses[15:19] == [TrackStatus.SKIPPED] * 4
    assert statuses[19] in (TrackStatus.TRACKING, TrackStatus.KEYFRAME, TrackStatus.BRIDGED)
    assert TrackStatus.LOST not in statuses and vo.session == 0
    assert not any(15 <= kf.frame_index < 19 for kf in vo.keyframes)
    est, gt = _stitched(vo, frames[:40])
    assert drift_metrics(est, gt, (10.0,)).ate < 0.3


def test_lost_track_restarts_new_session(frames):
    vo = StereoVO(RIG, VOConfig(bridge_s=0.0))  # no bridging: the loss ends the session
    blank = np.zeros_like(frames[0].left)
    statuses = []
    for i, f in enumerate(frames[:40]):
        if 15 <= i < 19:
            res = vo.track(blank, blank, f.t)
        else:
            res = vo.track(f.left, f.right, f.t)
        statuses.append(res.status)
    assert statuses[15] is TrackStatus.SKIPPED  # a single bad frame is skipped, no motion
    assert TrackStatus.LOST in statuses[15:19]
    assert statuses[19] is TrackStatus.INITIALISED
    assert vo.session == 1
    first = [kf for kf in vo.keyframes if kf.session == 1][0]
    assert first.pose_n.tolist() == [0.0, 0.0, 0.0] and first.frame_index == 19
    # No keyframe was made from the blank frames.
    assert not any(15 <= kf.frame_index < 19 for kf in vo.keyframes)
    est, gt = _stitched(vo, frames[:40])
    assert drift_metrics(est, gt, (10.0,)).ate < 0.3


def test_motion_blurred_frame_is_skipped_not_used(frames):
    import cv2

    vo = StereoVO(RIG)
    for f in frames[:10]:
        assert vo.track(f.left, f.right, f.t).ok
    f = frames[10]
    res = vo.track(cv2.blur(f.left, (21, 1)), cv2.blur(f.right, (21, 1)), f.t)
    assert res.status is TrackStatus.SKIPPED and "blur" in res.reason and res.pose_n is None
    res = vo.track(frames[11].left, frames[11].right, frames[11].t)
    assert res.ok and res.session == 0
    np.testing.assert_allclose(res.pose_n[:2], frames[11].pose[:2], atol=0.1)
