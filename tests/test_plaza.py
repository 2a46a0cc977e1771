"""Plaza loader, single-link protocol and a slice of Plaza1 solved single-link."""

from __future__ import annotations

import numpy as np
import pytest

from singlelink.factors import protection_levels, solve_session
from singlelink.factors.datasets.plaza import (
    backward_steps,
    load_plaza,
    range_bias,
    range_error_model,
    single_link_mask,
    with_backward_steps_signed,
)
from singlelink.factors.trajectory import ate
from tests.factor_helpers import inside95


@pytest.fixture(scope="module")
def plaza1():
    return load_plaza("Plaza1")


def test_loader_shapes_and_bias(plaza1) -> None:
    d = plaza1
    assert len(d.times) == 9658 and d.motions.shape == (9657, 3)
    assert len(d.ranges) == 3529 and sorted(d.beacons) == [0, 1, 5, 6]
    path = np.sum(np.hypot(*np.diff(d.gt_xy, axis=0).T))
    assert 1800.0 < path < 1900.0
    bias, std = range_bias(d)
    assert 2.5 < bias < 3.1 and 0.8 < std < 1.6


def test_range_error_is_a_scale_error(plaza1) -> None:
    # the ~2.8 m median "bias" of the Plaza ranges is a ~7 % scale error: the residual about the
    # fit halves
    model = range_error_model(plaza1)
    assert 0.06 < model.scale < 0.08 and abs(model.offset) < 0.3
    assert model.sigma < 0.6 < range_bias(plaza1)[1]
    assert model.inliers > 0.98 * len(plaza1.ranges)
    pos = plaza1.gt_at(plaza1.range_times)
    st = np.array([plaza1.beacons[int(b)] for b in plaza1.range_beacons])
    corrected = model.correct(plaza1.ranges) - np.hypot(*(pos - st).T)
    assert abs(np.median(corrected)) < 0.1


def test_single_link_uses_one_beacon_at_a_time(plaza1) -> None:
    m = single_link_mask(plaza1, 30.0)
    assert 0 < m.sum() < len(m)
    pos = plaza1.gt_at(plaza1.range_times[m])
    st = np.array([plaza1.beacons[int(b)] for b in plaza1.range_beacons[m]])
    # every kept range is to a beacon in coverage (up to the motion within one GT step)
    assert np.max(np.hypot(*(pos - st).T)) < 30.5
    assert np.all(single_link_mask(plaza1, 1.0) == 0)


def test_slice_of_plaza1_single_link(plaza1) -> None:
    d = plaza1.head(3000)
    mask = single_link_mask(d, 30.0)
    result = solve_session(
        d.times,
        d.dead_reckoning(),
        d.range_rows(mask),
        d.beacons,
        sigma_range=1.2,
        odometry_sigmas_n=np.tile([0.02, 0.02, 0.002], (len(d.motions), 1)),
        covariances=False,
    )
    assert result.status == "resolved"
    assert ate(result.world_poses, d.gt_xy) < 1.5


@pytest.mark.parametrize("signed", [False, True], ids=["as recorded", "reversals signed"])
def test_plaza2_with_nothing_given_is_calibrated_and_bounded(signed: bool) -> None:
    """Plaza2 single-link at R = 20 m with no sigma at all (the library's VO model is ~10x too
    tight for this wheel odometry, a fixed point the VCE cannot leave from there): the looser
    start is taken, the VO heading level found is ~10x (the odometry's heading drifts with
    time, 5.3 mrad/s), ATE within 1.15x of the tuned 0.38 m (bench/results/plaza.md), the
    report says its levels are calibrated, and no pose is outside its protection level at 1e-7.

    Stations 1, 5 and 6 are heard again 300 s after their first contact. Located from all
    their ranges, the anchors sat up to 62 m from where T_NW puts the stations, and the
    fusion ended in a 54 m wrong minimum; from their first contact windows, within 5 m."""
    d = load_plaza("Plaza2")
    d = with_backward_steps_signed(d) if signed else d
    res = solve_session(d.times, d.dead_reckoning(), d.range_rows(single_link_mask(d, 20.0)),
                        d.beacons)  # fmt: skip
    assert res.status == "resolved" and res.noise is not None and res.alignment is not None
    assert set(res.alignment.stations) == {0, 1, 5, 6}
    assert max(np.hypot(*r) for r in res.alignment.residuals_w.values()) < 5.0
    assert res.anchors[1].t_last - res.anchors[1].t_first < 30.0  # its first contact
    assert res.noise.vo_heading_status == "calibrated" and 5.0 < res.noise.vo_heading_scale < 20.0
    assert res.integrity is not None and res.integrity.noise_levels == "calibrated"
    assert ate(res.world_poses, d.gt_xy) < 1.15 * 0.38
    err = np.hypot(*(res.world_poses[:, :2] - d.gt_xy).T)
    assert np.all(err <= protection_levels(res.world_covariances, 1e-7))


def test_plaza1_with_nothing_given_calibrates_the_vo_translation(plaza1) -> None:
    """Signed Plaza1 single-link at R = 40 m with no sigma at all: the odometry's translation
    is 4-5x the 1 % model while its heading is not (the ranges barely see it), so the
    translation calibrates alone and ATE is within 1.15x of the tuned 0.35 m
    (bench/results/plaza.md; 0.46 m, 1.31x, when one factor scaled both), no pose beyond its
    1e-7 protection level."""
    d = with_backward_steps_signed(plaza1)
    res = solve_session(d.times, d.dead_reckoning(), d.range_rows(single_link_mask(d, 40.0)),
                        d.beacons)  # fmt: skip
    assert res.status == "resolved" and res.noise is not None
    assert res.noise.vo_status == "calibrated" and 3.0 < res.noise.vo_sigma_scale < 8.0
    assert res.noise.vo_heading_scale < 0.6 * res.noise.vo_sigma_scale
    assert ate(res.world_poses, d.gt_xy) < 1.15 * 0.35
    err = np.hypot(*(res.world_poses[:, :2] - d.gt_xy).T)
    assert np.all(err <= protection_levels(res.world_covariances, 1e-7))


def test_a_vo_level_30_times_the_default_calibrates_to_the_same_answer() -> None:
    """``vo_fraction`` scales the whole VO model, heading too, so that a heading the data do
    not see keeps a level in proportion. With the heading left at the 1 % model's, a 30 %
    level on signed Plaza2 at R = 20 m calibrated to 4.0 m ATE, consistent, with 118 poses
    beyond their 1e-7 level (10.18 m and 480 before the anchors came from their first contact
    windows)."""
    d = with_backward_steps_signed(load_plaza("Plaza2"))
    res = solve_session(d.times, d.dead_reckoning(), d.range_rows(single_link_mask(d, 20.0)),
                        d.beacons, vo_fraction=0.3)  # fmt: skip
    assert res.status == "resolved" and res.noise is not None
    assert res.integrity is not None and res.integrity.noise_levels == "calibrated"
    # the level found, in units of the 1 % model: ~10x as from the default start (above)
    assert 5.0 < res.noise.vo_heading_scale * 30.0 < 20.0
    assert ate(res.world_poses, d.gt_xy) < 1.15 * 0.38
    err = np.hypot(*(res.world_poses[:, :2] - d.gt_xy).T)
    assert np.all(err <= protection_levels(res.world_covariances, 1e-7))


def test_backward_steps_are_the_reversals(plaza1) -> None:
    """The data set's DR distance is never negative; the vehicle backs up at 5 places in
    Plaza1 (20 steps, 1.91 m of unsigned distance) and once, at the end, in Plaza2. Signing
    them negates exactly those distances."""
    assert np.all(plaza1.motions[:, 0] >= 0.0)
    expected = [227, 3526, 7022, 7023, 7024, 7025, 7043, 7044, 7045, 7046, *range(9624, 9634)]
    assert backward_steps(plaza1).tolist() == expected
    assert backward_steps(load_plaza("Plaza2")).tolist() == list(range(4061, 4071))
    signed = with_backward_steps_signed(plaza1)
    flipped = np.flatnonzero(signed.motions[:, 0] != plaza1.motions[:, 0])
    assert flipped.tolist() == expected
    np.testing.assert_array_equal(signed.motions[expected, 0], -plaza1.motions[expected, 0])
    assert signed.motions[:, 0].sum() == pytest.approx(
        plaza1.motions[:, 0].sum() - 2 * 1.9134, abs=1e-3
    )


def test_plaza1_misses_its_ellipses_by_the_reversals(plaza1) -> None:
    """Single link at R = 40 m with the user's odometry sigmas: as recorded, the reversal at
    1406 s (0.68 m integrated forward while GT backs up 0.49 m, only beacon 5 in reach) puts
    the rest of the drive 1.2-2.2 m off and fewer than 88 % of the poses inside their 95 %
    ellipse (83.9 % measured; below 80 % before the VO heading was calibrated apart from
    its translation); with the reversals signed the ellipses hold 93-99 % (98.4 %), ATE
    halves and no error reaches its 1e-5 protection level."""
    sig = np.tile([0.02, 0.02, 0.002], (len(plaza1.motions), 1))

    def coverage_and_ate(d) -> tuple[float, float, float]:
        res = solve_session(d.times, d.dead_reckoning(), d.range_rows(single_link_mask(d, 40.0)),
                            d.beacons, odometry_sigmas_n=sig)  # fmt: skip
        assert res.status == "resolved"
        e = res.world_poses[:, :2] - d.gt_xy
        ratio = np.max(np.hypot(*e.T) / protection_levels(res.world_covariances, 1e-5))
        coverage = inside95(e, res.world_covariances) / len(e)
        return coverage, ate(res.world_poses, d.gt_xy), float(ratio)

    recorded = coverage_and_ate(plaza1)
    signed = coverage_and_ate(with_backward_steps_signed(plaza1))
    assert recorded[0] < 0.88 and 0.93 <= signed[0] <= 0.99
    assert signed[1] < 0.6 * recorded[1] and signed[1] < 0.45
    assert signed[2] < 1.0
