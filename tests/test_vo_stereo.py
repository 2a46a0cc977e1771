"""Sparse stereo matching: the real Middlebury pair and an exact synthetic shift."""

import numpy as np
import pytest

from singlelink.frontend_vo import StereoMatchConfig, match_stereo, refine_disparity
from singlelink.frontend_vo.features import as_grey_u8, detect_features, normalise


def test_middlebury_motorcycle_median_error_below_1px():
    skdata = pytest.importorskip("skimage.data")
    left, right, gt = skdata.stereo_motorcycle()
    L, R = normalise(as_grey_u8(left)), normalise(as_grey_u8(right))
    pts = detect_features(L, 800, grid=(12, 8))
    disp, ok = match_stereo(L, R, pts, StereoMatchConfig(d_min=1.0, d_max=80.0))
    g = gt[np.round(pts[:, 1]).astype(int), np.round(pts[:, 0]).astype(int)]
    has_gt = np.isfinite(g)
    valid = ok & has_gt
    assert valid.sum() / has_gt.sum() > 0.6
    err = np.abs(disp[valid] - g[valid])
    assert np.median(err) <= 1.0
    assert np.median(err) < 0.3  # measured 0.13 px; keep headroom


def test_subpixel_shift_and_gain_invariance():
    rng = np.random.default_rng(0)
    base = rng.normal(0, 1, (200, 400)).astype(np.float32)
    import cv2

    tex = cv2.GaussianBlur(base, (0, 0), 1.5)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    d_true = 17.3
    M = np.float32([[1, 0, -d_true], [0, 1, 0]])
    right = cv2.warpAffine(tex, M, (400, 200), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    L = (tex * 200 + 20).astype(np.uint8)
    R = np.clip(right * 200 * 0.7 + 40, 0, 255).astype(np.uint8)  # different gain/offset
    pts = detect_features(L, 200, grid=(8, 4))
    pts = pts[(pts[:, 0] > 60) & (pts[:, 0] < 380)]
    disp, ok = match_stereo(L, R, pts, StereoMatchConfig(d_min=2, d_max=40))
    assert ok.mean() > 0.8
    assert abs(np.median(disp[ok]) - d_true) < 0.05
    d2, ok2 = refine_disparity(L, R, pts, np.full(len(pts), 16.5))
    assert ok2.mean() > 0.8 and abs(np.median(d2[ok2]) - d_true) < 0.05


def test_no_match_on_unrelated_images():
    rng = np.random.default_rng(1)
    L = rng.integers(0, 255, (120, 200), dtype=np.uint8)
    R = rng.integers(0, 255, (120, 200), dtype=np.uint8)
    pts = detect_features(L, 100)
    _, ok = match_stereo(L, R, pts, StereoMatchConfig(d_min=1, d_max=60))
    assert ok.mean() < 0.1
