"""Input validation shared by the factor constructors."""

from __future__ import annotations

import math
from collections.abc import Sequence

import gtsam


def finite_range(value: float, name: str = "measured_range") -> float:
    """Return ``value`` as a float, or raise ``ValueError`` if it is NaN, infinite or negative."""
    try:
        r = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(r):
        raise ValueError(f"{name} must be finite, got {r}")
    if r < 0.0:
        raise ValueError(f"{name} must be non-negative, got {r}")
    return r


def finite_xy(value: Sequence[float], name: str) -> tuple[float, float]:
    """Return a finite 2-vector as a tuple of floats, or raise ``ValueError``."""
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a 2-vector of numbers, got {value!r}") from exc
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"{name} must be finite, got ({x}, {y})")
    return x, y


def noise_of_dim(noise_model: gtsam.noiseModel.Base, dim: int, factor: str) -> None:
    """Raise ``ValueError`` unless ``noise_model`` is a GTSAM noise model of dimension ``dim``."""
    if not isinstance(noise_model, gtsam.noiseModel.Base):
        raise ValueError(f"{factor}: noise_model must be a gtsam noise model, got {noise_model!r}")
    if noise_model.dim() != dim:
        raise ValueError(
            f"{factor}: noise_model must have dimension {dim}, not {noise_model.dim()}"
        )


def distinct_keys(keys: Sequence[int], factor: str) -> None:
    """Raise ``ValueError`` if a factor would connect the same variable twice."""
    if len(set(keys)) != len(keys):
        raise ValueError(f"{factor}: keys must be distinct, got {list(keys)}")


def picklable_noise(noise_model: gtsam.noiseModel.Base, where: str) -> gtsam.noiseModel.Base:
    """Return ``noise_model``, or raise ``TypeError`` for one GTSAM does not pickle faithfully:
    its ``mEstimator.Tukey`` comes back with another threshold (GTSAM 4.3: the loss at 3 sigma
    of a c = 4 Tukey reads 2.91 after a round trip instead of 2.44)."""
    if isinstance(noise_model, gtsam.noiseModel.Robust) and isinstance(
        noise_model.robust(), gtsam.noiseModel.mEstimator.Tukey
    ):
        raise TypeError(f"{where}: GTSAM does not pickle a Tukey noise model faithfully")
    return noise_model
