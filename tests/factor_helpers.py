"""Shared test helpers: numeric-derivative reference factors, small seeded graphs, and the
95 % ellipse count of a solution."""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np

# 1e-6 by default; 1e-8 where the curvature is large (a 1 mm range seen from 30 m in bearing:
# r^2 / d). GTSAM's Pose2 Expmap/Logmap lose precision below ~1e-8 rad, so not smaller.
STEP = 1e-6


def _perturbed(values: gtsam.Values, key: int, delta: np.ndarray) -> gtsam.Values:
    out = gtsam.Values(values)
    if _is_pose2(values, key):
        out.update(key, values.atPose2(key).retract(delta))
    else:
        out.update(key, values.atVector(key) + delta)
    return out


def _is_pose2(values: gtsam.Values, key: int) -> bool:
    return values.zeroVectors().at(key).shape[0] == 3


def _diff(a: np.ndarray, b: np.ndarray, angle_rows: tuple[int, ...]) -> np.ndarray:
    d = a - b
    for i in angle_rows:
        d[i] = (d[i] + np.pi) % (2 * np.pi) - np.pi
    return d


def numeric_jacobians(
    error: Callable[[gtsam.Values], np.ndarray],
    values: gtsam.Values,
    keys: list[int],
    angle_rows: tuple[int, ...] = (),
    step: float = STEP,
) -> list[np.ndarray]:
    """Central-difference Jacobians of ``error`` through ``retract`` (Pose2) or ``+`` (vectors).

    Differences of error rows listed in ``angle_rows`` are wrapped to (-pi, pi] so that a
    residual crossing the +-pi seam is differentiated as the angle it is.
    """
    out = []
    for key in keys:
        dim = values.zeroVectors().at(key).shape[0]
        cols = []
        for d in range(dim):
            dv = np.zeros(dim)
            dv[d] = step
            hi = error(_perturbed(values, key, dv))
            lo = error(_perturbed(values, key, -dv))
            cols.append(_diff(hi, lo, angle_rows) / (2 * step))
        out.append(np.column_stack(cols))
    return out


def numeric_factor(
    noise: gtsam.noiseModel.Base,
    keys: list[int],
    error: Callable[[gtsam.Values], np.ndarray],
    angle_rows: tuple[int, ...] = (),
    step: float = STEP,
) -> gtsam.CustomFactor:
    """A ``CustomFactor`` with the same error as a factor under test, differentiated numerically."""

    def fn(_: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        if H is not None:
            for i, J in enumerate(numeric_jacobians(error, values, keys, angle_rows, step)):
                H[i] = J
        return error(values)

    return gtsam.CustomFactor(noise, keys, fn)


def random_pose(rng: np.random.Generator, scale: float = 10.0) -> gtsam.Pose2:
    return gtsam.Pose2(*(rng.uniform(-scale, scale, 2)), rng.uniform(-np.pi, np.pi))


def noise_models(dim: int, sigma: float) -> dict[str, gtsam.noiseModel.Base]:
    """Gaussian, Huber and Cauchy versions of an isotropic model."""
    base = gtsam.noiseModel.Isotropic.Sigma(dim, sigma)
    return {
        "gaussian": base,
        "huber": gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(1.345), base
        ),
        "cauchy": gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Cauchy.Create(0.5), base
        ),
    }


CHI2_2_95 = 5.991464547107979  # scipy.stats.chi2.ppf(0.95, 2)


def inside95(err: np.ndarray, covariances: np.ndarray) -> int:
    """How many of the (K, 2) errors lie inside the 95 % ellipses of (K, 3, 3) covariances."""
    m2 = np.einsum("ki,kij,kj->k", err, np.linalg.inv(covariances[:, :2, :2]), err)
    return int(np.sum(m2 <= CHI2_2_95))
