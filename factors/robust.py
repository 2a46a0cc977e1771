"""Robust kernels on whitened residuals: the one implementation the anchor solver, the
vectorised graph path, the range noise models and the VO bundle adjustment share.

Conventions are GTSAM's ``mEstimator``s: the loss is ``0.5 e^2`` at the core, the IRLS weight is
``loss'(e) / e``, and a kernel maps to the matching ``gtsam.noiseModel.Robust``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np

__all__ = ["HUBER_K", "Kernel", "KernelName", "huber_consistency"]

KernelName = Literal["gaussian", "huber", "cauchy"]

# 95 % efficiency at the Gaussian: residuals beyond 1.345 sigma are down-weighted.
HUBER_K = 1.345
_DEFAULT_K = {"gaussian": 0.0, "huber": HUBER_K, "cauchy": 2.3849}


@dataclass(frozen=True)
class Kernel:
    """A robust loss on whitened residuals ``e`` (sigmas).

    ``huber``: quadratic below ``k``, linear above; ``cauchy``: ``0.5 k^2 log(1 + e^2/k^2)``,
    which redescends (a residual of several sigmas has almost no pull); ``gaussian``: ``0.5 e^2``.
    """

    name: KernelName = "gaussian"
    k: float = 0.0

    @classmethod
    def parse(cls, robust: str | tuple[str, float] | Kernel | None) -> Kernel:
        """``None``, ``"huber"``, ``"cauchy"``, ``(name, k)`` or a :class:`Kernel`."""
        if robust is None:
            return cls()
        if isinstance(robust, Kernel):
            return robust
        name, k = (robust, None) if isinstance(robust, str) else robust
        if name not in _DEFAULT_K:
            raise ValueError(f"robust must be None, 'huber' or 'cauchy', got {name!r}")
        k = _DEFAULT_K[name] if k is None else float(k)
        if name != "gaussian" and not k > 0.0:
            raise ValueError(f"robust kernel width must be > 0, got {k}")
        return cls(name, k)  # type: ignore[arg-type]

    def loss(self, e: np.ndarray) -> np.ndarray:
        """The kernel's loss ``rho(e)``."""
        if self.name == "huber":
            a = np.abs(e)
            return np.where(a <= self.k, 0.5 * e * e, self.k * a - 0.5 * self.k**2)
        if self.name == "cauchy":
            return 0.5 * self.k**2 * np.log1p((e / self.k) ** 2)
        return 0.5 * e * e

    def weight(self, e: np.ndarray) -> np.ndarray:
        """IRLS weight ``rho'(e) / e``; zero for a non-finite residual."""
        e = np.asarray(e, dtype=float)
        if self.name == "huber":
            w = np.minimum(1.0, self.k / np.maximum(np.abs(e), 1e-300))
        elif self.name == "cauchy":
            w = 1.0 / (1.0 + (e / self.k) ** 2)
        else:
            w = np.ones_like(e)
        return np.where(np.isfinite(e), w, 0.0)

    def noise_model(self, sigma: float, dim: int = 1) -> gtsam.noiseModel.Base:
        """The GTSAM isotropic noise model of std ``sigma`` (the residual's units) with this
        kernel."""
        base = gtsam.noiseModel.Isotropic.Sigma(dim, float(sigma))
        if self.name == "huber":
            return gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(self.k), base
            )
        if self.name == "cauchy":
            return gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Cauchy.Create(self.k), base
            )
        return base


def huber_consistency(k: float) -> float:
    """``E[w(z) z^2]`` for unit Gaussian ``z`` under a Huber kernel of threshold ``k`` (GTSAM's
    reweighting ``w = min(1, k / |z|)``): ``2 Phi(k) - 1``."""
    return float(math.erf(k / math.sqrt(2.0)))
