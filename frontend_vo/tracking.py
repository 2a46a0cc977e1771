"""Pyramidal Lucas-Kanade (KLT) feature tracking between frames."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["KltConfig", "build_pyramid", "klt_track"]


@dataclass(frozen=True)
class KltConfig:
    """KLT settings: window (px), pyramid levels, and the forward-backward tolerance (px)."""

    window: int = 11
    levels: int = 3
    iterations: int = 20
    epsilon: float = 0.01
    max_error: float = 30.0
    fb_tolerance: float = 0.0  # 0 disables the forward-backward check


def build_pyramid(img: np.ndarray, cfg: KltConfig) -> np.ndarray:
    """Image prepared for :func:`klt_track` (OpenCV builds the pyramid inside the call)."""
    del cfg
    return np.ascontiguousarray(img)


def klt_track(
    src: np.ndarray,
    dst: np.ndarray,
    pts: np.ndarray,
    guess: np.ndarray | None = None,
    cfg: KltConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Track (n, 2) pixel positions from the ``src`` image to the ``dst`` image.

    ``guess`` (n, 2) optional initial positions in ``dst`` (e.g. predicted by a motion model).
    Returns the tracked (n, 2) float32 positions and a boolean mask of successful tracks.
    """
    cfg = cfg or KltConfig()
    p0 = np.ascontiguousarray(np.asarray(pts, np.float32).reshape(-1, 1, 2))
    n = len(p0)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.iterations, cfg.epsilon)
    flags = 0
    init = None
    if guess is not None:
        init = np.ascontiguousarray(np.asarray(guess, np.float32).reshape(-1, 1, 2))
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st, err = cv2.calcOpticalFlowPyrLK(
        src, dst, p0, init, winSize=(cfg.window, cfg.window), maxLevel=cfg.levels,
        criteria=crit, flags=flags,
    )  # fmt: skip
    ok = (st.ravel() == 1) & (err.ravel() < cfg.max_error)
    out = p1.reshape(-1, 2)
    if cfg.fb_tolerance > 0 and ok.any():
        back, st2, _ = cv2.calcOpticalFlowPyrLK(
            dst, src, p1, p0.copy(), winSize=(cfg.window, cfg.window), maxLevel=cfg.levels,
            criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )  # fmt: skip
        fb = np.linalg.norm(back.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
        ok &= (st2.ravel() == 1) & (fb < cfg.fb_tolerance)
    shape = dst.shape
    ok &= (out[:, 0] >= 0) & (out[:, 0] <= shape[1] - 1) & (out[:, 1] >= 0)
    ok &= out[:, 1] <= shape[0] - 1
    return out.astype(np.float32), ok
