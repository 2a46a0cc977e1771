"""Image validation, photometric normalisation and evenly distributed corner detection."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["as_grey_u8", "normalise", "detect_features", "image_is_blank", "image_sharpness"]


def as_grey_u8(img: np.ndarray, name: str = "image") -> np.ndarray:
    """Validate an image and return it as a C-contiguous 8-bit grey array (H, W).

    Accepts uint8 / uint16 / float (0..1 or 0..255) arrays, grey (H, W) or colour (H, W, 3|4,
    RGB order). Raises ``ValueError`` with a clear message on anything else.
    """
    if not isinstance(img, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(img).__name__}")
    if img.ndim == 3 and img.shape[2] in (3, 4):
        if img.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
            raise ValueError(f"{name} has unsupported dtype {img.dtype}")
        src = img[..., :3]
        if src.dtype == np.float64:
            src = src.astype(np.float32)
        img = cv2.cvtColor(np.ascontiguousarray(src), cv2.COLOR_RGB2GRAY)
    if img.ndim != 2:
        raise ValueError(f"{name} must be (H, W) grey or (H, W, 3) colour, got shape {img.shape}")
    if img.shape[0] < 32 or img.shape[1] < 32:
        raise ValueError(f"{name} is too small ({img.shape[1]}x{img.shape[0]} px)")
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    if img.dtype == np.uint16:
        return (img // 256).astype(np.uint8)
    if img.dtype in (np.float32, np.float64):
        if not np.all(np.isfinite(img)):
            raise ValueError(f"{name} contains NaN or infinite pixels")
        scale = 255.0 if float(img.max(initial=0.0)) <= 1.0 else 1.0
        return np.clip(img * scale, 0, 255).astype(np.uint8)
    raise ValueError(f"{name} has unsupported dtype {img.dtype} (use uint8, uint16 or float)")


def image_is_blank(img: np.ndarray, min_std: float = 2.0) -> bool:
    """True if the image carries (almost) no texture: grey-level std below ``min_std``."""
    small = img[::4, ::4]
    return float(small.std()) < min_std


def image_sharpness(img: np.ndarray) -> float:
    """Mean absolute Laplacian of the half-resolution image (grey levels); drops with blur."""
    small = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
    return float(np.mean(np.abs(cv2.Laplacian(small, cv2.CV_16S, ksize=3))))


def normalise(img: np.ndarray, target_std: float = 45.0) -> np.ndarray:
    """Global gain/offset normalisation (zero-mean, fixed std around 128).

    Removes global exposure differences between frames and between the two cameras before
    brightness-constancy tracking (KLT) and matching. Input and output are uint8 (H, W).
    """
    small = img[::4, ::4].astype(np.float32)
    mean, std = float(small.mean()), float(small.std())
    a = target_std / max(std, 1e-3)
    return cv2.convertScaleAbs(img, alpha=a, beta=128.0 - a * mean)


def detect_features(
    img: np.ndarray,
    max_features: int,
    existing: np.ndarray | None = None,
    grid: tuple[int, int] = (12, 4),
    min_distance: int = 10,
    fast_threshold: int = 12,
    border: int = 12,
    method: str = "gftt",
) -> np.ndarray:
    """Corners bucketed on a ``grid`` (columns, rows) for an even spatial distribution.

    ``method``: ``"gftt"`` (Shi-Tomasi minimum-eigenvalue corners, the ones KLT tracks best) or
    ``"fast"`` (FAST-9 with non-maximum suppression, cheaper).

    ``existing`` (n, 2) pixel positions of features already tracked: new corners closer than
    ``min_distance`` to them are dropped, and cells are filled up to an equal share of
    ``max_features``. Returns (m, 2) float32 pixel coordinates (u right, v down).
    """
    h, w = img.shape
    if method == "gftt":
        c = cv2.goodFeaturesToTrack(
            img, maxCorners=max(6 * max_features, 1000), qualityLevel=0.002,
            minDistance=max(min_distance // 2, 1), blockSize=5,
        )  # fmt: skip
        if c is None:
            return np.zeros((0, 2), np.float32)
        pts = c.reshape(-1, 2).astype(np.float32)
        resp = -np.arange(len(pts), dtype=np.float32)  # returned strongest first
    elif method == "fast":
        create = cv2.FastFeatureDetector_create  # type: ignore[attr-defined]
        fast = create(threshold=fast_threshold, nonmaxSuppression=True)
        kps = fast.detect(img, None)
        if not kps:
            return np.zeros((0, 2), np.float32)
        pts = np.array([k.pt for k in kps], np.float32)
        resp = np.array([k.response for k in kps], np.float32)
    else:
        raise ValueError(f"unknown corner detector {method!r} (use 'gftt' or 'fast')")
    keep = (
        (pts[:, 0] >= border)
        & (pts[:, 0] < w - border)
        & (pts[:, 1] >= border)
        & (pts[:, 1] < h - border)
    )
    pts, resp = pts[keep], resp[keep]
    gx, gy = grid
    cell_w, cell_h = w / gx, h / gy
    md = max(int(min_distance), 1)
    fh, fw = h // md + 1, w // md + 1
    occ = np.zeros(gx * gy, np.int64)
    blocked = np.zeros((fh, fw), np.uint8)
    if existing is not None and len(existing):
        e = np.asarray(existing, np.float32)
        ok = np.isfinite(e).all(axis=1) & (e[:, 0] >= 0) & (e[:, 0] < w) & (e[:, 1] >= 0)
        ok &= e[:, 1] < h
        e = e[ok]
        ce = np.clip((e[:, 1] / cell_h).astype(int), 0, gy - 1) * gx + np.clip(
            (e[:, 0] / cell_w).astype(int), 0, gx - 1
        )
        np.add.at(occ, ce, 1)
        blocked[(e[:, 1] // md).astype(int), (e[:, 0] // md).astype(int)] = 1
        blocked = cv2.dilate(blocked, np.ones((3, 3), np.uint8))
    fi = (pts[:, 1] // md).astype(int)
    fj = (pts[:, 0] // md).astype(int)
    free = blocked[fi, fj] == 0
    pts, resp, fi, fj = pts[free], resp[free], fi[free], fj[free]
    # Strongest corner per min_distance cell.
    order = np.argsort(-resp, kind="stable")
    _, first = np.unique((fi * fw + fj)[order], return_index=True)
    sel = order[first]
    pts, resp = pts[sel], resp[sel]
    cell = np.clip((pts[:, 1] / cell_h).astype(int), 0, gy - 1) * gx + np.clip(
        (pts[:, 0] / cell_w).astype(int), 0, gx - 1
    )
    per_cell = max(1, int(np.ceil(max_features / (gx * gy))))
    # Rank corners within their grid cell by response; keep what the cell still has room for.
    order = np.lexsort((-resp, cell))
    cs = cell[order]
    start = np.searchsorted(cs, cs, side="left")
    rank = np.arange(len(cs)) - start
    keep = rank < (per_cell - occ[cs])
    return pts[order[keep]].astype(np.float32)
