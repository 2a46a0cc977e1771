"""iSAM2 for graphs holding Python factors, without the per-call copy of the Values.

``gtsam.ISAM2`` linearises new and relinearised factors at its own linearisation point. When
Python holds no reference to that ``Values``, pybind11 copies it for every ``CustomFactor``
call (O(N) per call; docs/design.md, "GTSAM pitfalls"). :class:`IncrementalSmoother` keeps a
Python reference to ``isam.getLinearizationPoint()`` for its whole life, so each call sees the
same object and costs O(1). Everything else is plain ``gtsam.ISAM2``.
"""

from __future__ import annotations

import gtsam
import numpy as np


class IncrementalSmoother:
    """A thin wrapper over ``gtsam.ISAM2`` that is fast with Python factors.

    Args:
        params: ``gtsam.ISAM2Params``; ``None`` uses GTSAM's defaults (Gauss-Newton,
            relinearisation threshold 0.1, every 10 updates).

    Example:
        >>> smoother = IncrementalSmoother()
        >>> smoother.update(new_factors, new_values)      # doctest: +SKIP
        >>> pose = smoother.estimate().atPose2(key)       # doctest: +SKIP
    """

    def __init__(self, params: gtsam.ISAM2Params | None = None) -> None:
        self.isam = gtsam.ISAM2(params) if params is not None else gtsam.ISAM2()
        # the held reference that makes CustomFactor calls O(1); ISAM2 updates it in place
        self._theta = self.isam.getLinearizationPoint()
        self._marginals: dict[int, np.ndarray] = {}  # since the last update

    def update(
        self,
        new_factors: gtsam.NonlinearFactorGraph | None = None,
        new_values: gtsam.Values | None = None,
        extra_iterations: int = 0,
    ) -> gtsam.ISAM2Result:
        """Add factors and the initial values of new variables, and update the estimate.

        ``extra_iterations`` runs that many further ``update()`` calls without new data (more
        relinearisation/solution steps, as GTSAM's examples do after a large change).
        """
        factors_ = new_factors if new_factors is not None else gtsam.NonlinearFactorGraph()
        values_ = new_values if new_values is not None else gtsam.Values()
        result = self.isam.update(factors_, values_)
        for _ in range(extra_iterations):
            result = self.isam.update()
        self._theta = self.isam.getLinearizationPoint()
        self._marginals.clear()
        return result

    def estimate(self) -> gtsam.Values:
        """The current estimate of every variable (``ISAM2.calculateEstimate``)."""
        return self.isam.calculateEstimate()

    def marginal_covariance(self, key: int) -> np.ndarray:
        """Marginal covariance of one variable, in its tangent space (e.g. x, y, phi for Pose2);
        kept until the next update (a session's pose read and the next batch's range tests
        ask for the same one)."""
        if key not in self._marginals:
            self._marginals[key] = np.asarray(self.isam.marginalCovariance(key))
        return self._marginals[key].copy()

    def linearization_point(self) -> gtsam.Values:
        """ISAM2's current linearisation point (the held ``Values``)."""
        return self._theta
