"""Sparse stereo matching along rectified epipolar rows (Eq. 2: ``v_R = v_L``, ``u_R = u_L - d``).

For each left feature, the zero-mean normalised cross-correlation (ZNCC, invariant to gain and
offset between the two cameras) is evaluated at every integer disparity in ``[d_min, d_max]``;
the best peak must be unique and pass a left-right consistency check; the disparity is refined to
sub-pixel precision by a parabola through the ZNCC peak and then by a one-dimensional
Lucas-Kanade step on gain/offset normalised patches.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["StereoMatchConfig", "match_stereo", "refine_disparity"]


@dataclass(frozen=True)
class StereoMatchConfig:
    """Stereo matcher settings; disparities in px."""

    d_min: float = 1.0
    d_max: float = 128.0
    patch: int = 9
    refine_patch: int = 13
    min_zncc: float = 0.75
    uniqueness: float = 0.03
    lr_tolerance: float = 1.0
    lk_iterations: int = 3


def _zncc_rows(
    src: np.ndarray,
    dst: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    r: int,
    d_lo: int,
    d_hi: int,
    sel: np.ndarray,
    backward: bool,
) -> np.ndarray:
    """ZNCC score (n, d_hi - d_lo + 1) of the src patch at (u, v) against dst along row v.

    Column k is disparity ``d_lo + k``: dst column ``u - d`` (forward, left -> right) or
    ``u + d`` (backward, right -> left). Scores outside the image are -1.
    """
    h, w = src.shape
    nd = d_hi - d_lo + 1
    out = np.full((len(u), nd), -1.0, np.float32)
    for i in np.nonzero(sel)[0]:
        ui, vi = int(u[i]), int(v[i])
        tpl = src[vi - r : vi + r + 1, ui - r : ui + r + 1]
        if backward:
            c0, c1 = ui + d_lo - r, min(ui + d_hi + r + 1, w)
        else:
            c0, c1 = max(ui - d_hi - r, 0), ui - d_lo + r + 1
        if c1 - c0 < 2 * r + 1:
            continue
        res = cv2.matchTemplate(dst[vi - r : vi + r + 1, c0:c1], tpl, cv2.TM_CCOEFF_NORMED)[0]
        if backward:
            # window j starts at c0 + j, centre c0 + j + r = ui + d  ->  d = d_lo + j
            out[i, : len(res)] = res
        else:
            # window j centre c0 + j + r = ui - d  ->  d = ui - c0 - r - j
            d = ui - c0 - r - np.arange(len(res))
            out[i, d - d_lo] = res
    return out


def match_stereo(
    left: np.ndarray,
    right: np.ndarray,
    pts: np.ndarray,
    config: StereoMatchConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Match left features to the right image along their rows.

    ``left``, ``right``: rectified 8-bit grey images of equal shape. ``pts``: (n, 2) left pixel
    positions (u, v). Returns ``(disparity, valid)``: (n,) float disparities ``u_L - u_R`` in px
    (NaN where invalid) and a boolean mask. The right feature is at ``(u - d, v)``.
    """
    cfg = config or StereoMatchConfig()
    pts = np.asarray(pts, np.float32).reshape(-1, 2)
    n = len(pts)
    disp = np.full(n, np.nan)
    if n == 0:
        return disp, np.zeros(0, bool)
    h, w = left.shape
    r = cfg.patch // 2
    u = np.round(pts[:, 0]).astype(np.int64)
    v = np.round(pts[:, 1]).astype(np.int64)
    inside = (u >= r) & (u < w - r) & (v >= r) & (v < h - r)
    d_lo = max(int(np.floor(cfg.d_min)), 0)
    d_hi = int(np.ceil(cfg.d_max))
    nd = d_hi - d_lo + 1
    score = _zncc_rows(left, right, u, v, r, d_lo, d_hi, inside, backward=False)
    # Disparities that would fall outside the right image are invalid.
    best = np.argmax(score, axis=1)
    sbest = score[np.arange(n), best]
    # Uniqueness: best peak must beat every score outside its +-2 neighbourhood.
    far = np.abs(np.arange(nd)[None, :] - best[:, None]) > 2
    second = np.where(far, score, -1.0).max(axis=1)
    ok = inside & (sbest >= cfg.min_zncc) & (sbest - second >= cfg.uniqueness)
    ok &= (best > 0) & (best < nd - 1)
    # Parabola sub-pixel refinement.
    idx = np.arange(n)
    b0 = np.clip(best, 1, nd - 2)
    s_m, s_0, s_p = score[idx, b0 - 1], score[idx, b0], score[idx, b0 + 1]
    den = s_m - 2 * s_0 + s_p
    off = np.where(den < -1e-9, 0.5 * (s_m - s_p) / np.where(den < -1e-9, den, -1.0), 0.0)
    d_sub = d_lo + b0 + np.clip(off, -0.5, 0.5)
    # Left-right check: from the right match, search back along the left row.
    ur = u - (d_lo + b0)
    back = _zncc_rows(right, left, ur, v, r, d_lo, d_hi, inside & ok, backward=True)
    bb = np.argmax(back, axis=1)
    ok &= np.abs(bb - b0) <= cfg.lr_tolerance
    # 1-D Lucas-Kanade refinement of the disparity on gain/offset-normalised patches.
    d_ref = _lk_refine(left, right, pts, d_sub, ok, cfg.refine_patch // 2, cfg.lk_iterations)
    ok &= np.abs(d_ref - d_sub) < 1.0
    ok &= (d_ref >= cfg.d_min) & (d_ref <= cfg.d_max)
    disp[ok] = d_ref[ok]
    return disp, ok


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float32 image at (x, y) arrays of equal shape (edge-replicated)."""
    mx = np.ascontiguousarray(x, dtype=np.float32)  # (n, p*p): rows and cols < 32767
    my = np.ascontiguousarray(y, dtype=np.float32)
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.astype(np.float64)


def _lk_refine(
    left: np.ndarray,
    right: np.ndarray,
    pts: np.ndarray,
    d0: np.ndarray,
    ok: np.ndarray,
    r: int,
    iters: int,
) -> np.ndarray:
    """Gauss-Newton on the horizontal shift, patches normalised to zero mean and unit std."""
    d, _ = _lk_refine_zncc(left, right, pts, d0, ok, r, iters, 0.5)
    return d


def _lk_refine_zncc(
    left: np.ndarray,
    right: np.ndarray,
    pts: np.ndarray,
    d0: np.ndarray,
    ok: np.ndarray,
    r: int,
    iters: int,
    max_step: float,
) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(d0, float).copy()
    zn = np.full(len(d), -1.0)
    sel = np.nonzero(ok)[0]
    if len(sel) == 0 or iters <= 0:
        return d, zn
    # Only the rows the patches touch are converted to float (fast for sparse features).
    h = right.shape[0]
    y_lo = max(int(np.floor(pts[sel, 1].min())) - r - 2, 0)
    y_hi = min(int(np.ceil(pts[sel, 1].max())) + r + 3, h)
    lf = left[y_lo:y_hi].astype(np.float32)
    rf = right[y_lo:y_hi].astype(np.float32)
    rgx = cv2.Sobel(rf, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE)
    rboth = cv2.merge([rf, rgx])
    offs = np.arange(-r, r + 1, dtype=np.float32)
    gx_, gy_ = np.meshgrid(offs, offs)
    ox, oy = gx_.ravel(), gy_.ravel()
    xl = pts[sel, 0, None].astype(np.float32) + ox[None, :]
    yl = pts[sel, 1, None].astype(np.float32) - y_lo + oy[None, :]
    L = _sample32(lf, xl, yl)
    L = (L - L.mean(axis=1, keepdims=True)) / (L.std(axis=1, keepdims=True) + 1e-6)
    ds = d[sel].astype(np.float32)
    npx = np.float32(L.shape[1])
    for _ in range(iters):
        both = _sample32(rboth, xl - ds[:, None], yl)
        R, gx = both[..., 0], both[..., 1]
        mu = R.mean(axis=1, keepdims=True)
        sd = np.sqrt(np.maximum((R * R).mean(axis=1, keepdims=True) - mu * mu, 0)) + 1e-6
        Rn = (R - mu) / sd
        G = gx / sd
        G = G - G.mean(axis=1, keepdims=True)
        e = Rn - L
        # d(Rn)/d(ds) = -G  =>  step = sum(G e) / sum(G G)
        step = np.einsum("ij,ij->i", G, e) / np.maximum(np.einsum("ij,ij->i", G, G), 1e-9)
        ds = ds + np.clip(step, -max_step, max_step)
    R = _sample32(rf, xl - ds[:, None], yl)
    mu = R.mean(axis=1, keepdims=True)
    sd = np.sqrt(np.maximum((R * R).mean(axis=1, keepdims=True) - mu * mu, 0)) + 1e-6
    d[sel] = ds
    zn[sel] = np.einsum("ij,ij->i", (R - mu) / sd, L) / npx
    return d, zn


def _sample32(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear float32 samples (edge-replicated); x, y are (n, p*p) float32 maps."""
    return cv2.remap(img, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def refine_disparity(
    left: np.ndarray,
    right: np.ndarray,
    pts: np.ndarray,
    d0: np.ndarray,
    config: StereoMatchConfig | None = None,
    iterations: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine known approximate disparities ``d0`` (px) of left features ``pts`` (n, 2).

    One-dimensional Lucas-Kanade along the rectified row on gain/offset-normalised patches
    (converges from about +-2 px). Returns ``(d, valid)``: valid where the refined patch ZNCC
    is at least ``min_zncc``, the shift stayed within 3 px of ``d0`` and ``d`` is in range.
    """
    cfg = config or StereoMatchConfig()
    pts = np.asarray(pts, np.float32).reshape(-1, 2)
    d0 = np.asarray(d0, float)
    h, w = left.shape
    r = cfg.refine_patch // 2
    ok = np.isfinite(d0) & (pts[:, 0] >= r) & (pts[:, 0] < w - r) & (pts[:, 1] >= r)
    ok &= pts[:, 1] < h - r
    d, zn = _lk_refine_zncc(left, right, pts, np.where(ok, d0, 0.0), ok, r, iterations, 1.0)
    ok &= (zn >= cfg.min_zncc) & (np.abs(d - d0) < 3.0)
    ok &= (d >= cfg.d_min) & (d <= cfg.d_max) & (pts[:, 0] - d >= r)
    return d, ok
