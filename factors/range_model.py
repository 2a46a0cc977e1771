"""A station's radio as the fleet calibrated it, applied to the ranges a session takes to it.

The fleet's station survey (:mod:`factors.station_survey`) finds, per station, the offset ``b``
and scale error ``k`` of its ranges, ``rho = (1 + k) d + b + e``, with their uncertainty. A
session that uses the station then solves with the corrected range ``(rho - b) / (1 + k)`` and
its sigma ``sqrt(sigma^2 + extra^2) / (1 + k)``, ``extra`` what the station's estimate adds
(its offset's sigma and, for a position the fleet found, its largest position sigma: its
uncertainty along any line of sight).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class RangeModel:
    """``offset`` metres, ``scale`` (dimensionless, ``k``), ``extra_sigma`` metres (module
    docstring). The identity model changes nothing."""

    offset: float = 0.0
    scale: float = 0.0
    extra_sigma: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.offset) and math.isfinite(self.scale) and self.scale > -1.0):
            raise ValueError(f"range model needs a finite offset and scale > -1, got {self}")
        if not (math.isfinite(self.extra_sigma) and self.extra_sigma >= 0.0):
            raise ValueError(f"range model's extra sigma must be finite and >= 0, got {self}")

    def correct(self, range_m: float, sigma_m: float) -> tuple[float, float]:
        """``(range, sigma)`` metres as a session should use them: the offset and scale taken
        out (a corrected range stays a range: not below 0) and the model's uncertainty added."""
        gain = 1.0 + self.scale
        corrected = max((range_m - self.offset) / gain, 0.0)
        return corrected, math.hypot(sigma_m, self.extra_sigma) / gain
