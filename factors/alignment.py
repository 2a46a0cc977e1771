"""Navigation-to-world frame alignment from station anchors (Eq. 13–16).

A station's position is estimated in the vehicle's navigation frame N (its *anchor*, Eq. 12) and
known in the world frame W. Two or more stations fix the rigid transform ``T_NW``
(``x_W = R(theta) x_N + t``, Eq. 14); one station leaves the rotation about it unobservable
(Fig. 6): the vehicle is then somewhere on a circle around the station, and we say so instead of
guessing a rotation.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping
from dataclasses import dataclass, field
from math import atan2, cos, pi, sin, sqrt
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from singlelink.factors.se2 import rotation, wrap_angle

Status = Literal["resolved", "ambiguous", "no_fix"]

# A rotation known worse than this (1 sigma, radians) is no better than "ambiguous": the world
# positions it gives are off by tens of percent of the distance to the stations.
MAX_SIGMA_THETA = 0.3


def beacon_azimuth_from_heading(heading: float) -> float:
    """Eq. 13: the beacon direction angle ``varphi`` in N from the heading angle ``theta`` of [14]
    (``varphi = 3 pi / 2 - theta``), wrapped to [-pi, pi)."""
    return float(wrap_angle(1.5 * pi - heading))


@dataclass(frozen=True)
class FrameTransform:
    """The rigid transform ``T_NW`` of Eq. 14: ``x_W = R(theta) x_N + t``.

    Attributes:
        theta: rotation angle, radians (the heading of N's x axis in W).
        translation: ``t`` (2,), metres in W (where N's origin lies in W).
        covariance: (3, 3) covariance of ``(t_x, t_y, theta)`` (m², m·rad, rad²).
    """

    theta: float
    translation: np.ndarray
    covariance: np.ndarray

    @property
    def rotation(self) -> np.ndarray:
        """``R(theta)``, (2, 2)."""
        return rotation(self.theta)

    def apply_points(self, points_n: ArrayLike) -> np.ndarray:
        """Eq. 15: positions (K, 2) in N → (K, 2) in W."""
        p = np.asarray(points_n, dtype=float).reshape(-1, 2)
        return p @ self.rotation.T + self.translation

    def apply_poses(self, poses_n: ArrayLike) -> np.ndarray:
        """Eq. 15–16: poses (K, 3) ``(x, y, phi)`` in N → (K, 3) in W (``phi_W = phi_N + theta``,
        wrapped to [-pi, pi))."""
        p = np.asarray(poses_n, dtype=float).reshape(-1, 3)
        out = np.empty_like(p)
        out[:, :2] = self.apply_points(p[:, :2])
        out[:, 2] = wrap_angle(p[:, 2] + self.theta)
        return out

    def inverse_poses(self, poses_w: ArrayLike) -> np.ndarray:
        """The inverse of :meth:`apply_poses`: poses (K, 3) in W → (K, 3) in N."""
        p = np.asarray(poses_w, dtype=float).reshape(-1, 3)
        out = np.empty_like(p)
        out[:, :2] = (p[:, :2] - self.translation) @ self.rotation
        out[:, 2] = wrap_angle(p[:, 2] - self.theta)
        return out

    def pose_covariances(
        self, poses_n: ArrayLike, covariances_n: ArrayLike | None = None
    ) -> np.ndarray:
        """First-order covariances (K, 3, 3) of :meth:`apply_poses`, in W axes ``(x, y, phi)``.

        ``covariances_n``: optional (K, 3, 3) covariances of the N poses in N axes (the transform
        and the poses are taken as independent; they are not when both come from the same ranges,
        which is why the fusion smoother recomputes covariances from its own graph).
        """
        p = np.asarray(poses_n, dtype=float).reshape(-1, 3)
        c, s = cos(self.theta), sin(self.theta)
        jt = np.zeros((len(p), 3, 3))
        jt[:, 0, 0] = jt[:, 1, 1] = jt[:, 2, 2] = 1.0
        jt[:, 0, 2] = -s * p[:, 0] - c * p[:, 1]
        jt[:, 1, 2] = c * p[:, 0] - s * p[:, 1]
        out = jt @ self.covariance @ jt.transpose(0, 2, 1)
        if covariances_n is not None:
            jp = np.zeros((3, 3))
            jp[:2, :2] = self.rotation
            jp[2, 2] = 1.0
            out = out + jp @ np.asarray(covariances_n, dtype=float) @ jp.T
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable form."""
        return {
            "theta": float(self.theta),
            "translation": [float(v) for v in self.translation],
            "covariance": np.asarray(self.covariance, dtype=float).tolist(),
        }


@dataclass(frozen=True)
class AmbiguityCircle:
    """One station heard (Fig. 6): the vehicle lies on a circle around the station in W.

    Attributes:
        station_id: the station.
        center_w: (2,) the station's world position, metres.
        anchor_n: (2,) the station's estimated position in N, metres.
    """

    station_id: Hashable
    center_w: np.ndarray
    anchor_n: np.ndarray

    def radii(self, positions_n: ArrayLike) -> np.ndarray:
        """Per pose, the radius (metres) of the circle of its possible world positions."""
        p = np.asarray(positions_n, dtype=float).reshape(-1, 2)
        return np.hypot(*(p - self.anchor_n).T)

    def to_dict(self) -> dict[str, Any]:
        return {
            "station_id": str(self.station_id),
            "center_w": [float(v) for v in self.center_w],
            "anchor_n": [float(v) for v in self.anchor_n],
        }


@dataclass(frozen=True)
class Alignment:
    """What :func:`align_frames` found.

    Attributes:
        status: ``resolved`` (``transform`` set), ``ambiguous`` (one usable station, or a rotation
            too uncertain to use; ``ambiguity`` set when one station) or ``no_fix`` (no station).
        transform: ``T_NW`` when resolved, else ``None``.
        stations: the station ids used, in input order.
        residuals_w: per station, ``R x_N + t - x_W`` (2,), metres in W.
        chi2: sum of the Mahalanobis squared residuals; ``dof = 2 n - 3`` (0 with two stations
            only in the degenerate sense: two stations leave one, the distance between them).
        message: why, in words.
    """

    status: Status
    transform: FrameTransform | None
    stations: tuple[Hashable, ...]
    residuals_w: dict[Hashable, np.ndarray] = field(default_factory=dict)
    chi2: float = 0.0
    dof: int = 0
    ambiguity: AmbiguityCircle | None = None
    message: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "status": self.status,
            "transform": self.transform.to_dict() if self.transform else None,
            "stations": [str(s) for s in self.stations],
            "residuals_w": {str(k): [float(x) for x in v] for k, v in self.residuals_w.items()},
            "chi2": float(self.chi2),
            "dof": int(self.dof),
            "ambiguity": self.ambiguity.to_dict() if self.ambiguity else None,
            "message": self.message,
        }


def _weighted_procrustes(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> tuple[float, np.ndarray]:
    """Closed-form weighted 2-D rigid fit ``b ≈ R a + t`` by SVD (Eq. 14, [15])."""
    wn = w / w.sum()
    ca, cb = wn @ a, wn @ b
    h = ((a - ca) * wn[:, None]).T @ (b - cb)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, d]) @ u.T
    theta = atan2(r[1, 0], r[0, 0])
    return theta, cb - rotation(theta) @ ca


def align_frames(
    anchors_n: Mapping[Hashable, ArrayLike],
    stations_w: Mapping[Hashable, ArrayLike],
    covariances_n: Mapping[Hashable, ArrayLike] | None = None,
    *,
    station_sigma: float = 0.0,
    max_sigma_theta: float = MAX_SIGMA_THETA,
    iterations: int = 10,
) -> Alignment:
    """Estimate ``T_NW`` from station anchors (Eq. 14), weighted by their covariances.

    Args:
        anchors_n: station id → its estimated position in N, (2,) metres.
        stations_w: station id → its known position in W, (2,) metres; stations absent here are
            ignored (they cannot be aligned).
        covariances_n: station id → the anchor's (2, 2) covariance in N (m²); ``None`` weights all
            anchors equally with 1 m² (the transform is then exact, its covariance nominal).
        station_sigma: standard deviation of the known world coordinates, metres.
        max_sigma_theta: a rotation with a larger 1-sigma (radians) is reported ``ambiguous``.
        iterations: Gauss-Newton refinements of the SVD solution with the full covariances.

    Returns:
        :class:`Alignment`. Every usable station is used (more than two over-determine the fit).
        The SVD solution (weights ``2 / trace(cov)``) initialises a Gauss-Newton refinement on
        ``(t_x, t_y, theta)`` with the per-station residual covariance ``R cov R^T + s^2 I``; the
        transform's covariance is the inverse of its normal matrix.

    Raises:
        ValueError: a non-finite anchor, station or covariance (naming the station), or a
            covariance that is not symmetric positive definite.
    """
    ids = [k for k in anchors_n if k in stations_w]
    a = np.array([_finite_xy(anchors_n[k], f"anchor of station {k!r}") for k in ids]).reshape(-1, 2)
    b = np.array([_finite_xy(stations_w[k], f"station {k!r}") for k in ids]).reshape(-1, 2)
    covs = np.array([_covariance(covariances_n, k) for k in ids]).reshape(-1, 2, 2)
    if not ids:
        return Alignment("no_fix", None, (), message="no anchored station with known coordinates")
    if len(ids) == 1:
        circle = AmbiguityCircle(ids[0], b[0].copy(), a[0].copy())
        return Alignment(
            "ambiguous",
            None,
            (ids[0],),
            ambiguity=circle,
            message=f"one station ({ids[0]!r}): rotation about it unobservable (Fig. 6)",
        )
    w = 2.0 / np.trace(covs, axis1=1, axis2=2)
    theta, t = _weighted_procrustes(a, b, w)
    s2 = station_sigma**2
    info = np.zeros((3, 3))
    for _ in range(max(iterations, 1)):
        r_mat = rotation(theta)
        dr = np.array([[0.0, -1.0], [1.0, 0.0]]) @ r_mat
        info = np.zeros((3, 3))
        grad = np.zeros(3)
        for ai, bi, ci in zip(a, b, covs, strict=True):
            res = r_mat @ ai + t - bi
            wi = np.linalg.inv(r_mat @ ci @ r_mat.T + s2 * np.eye(2))
            j = np.hstack([np.eye(2), (dr @ ai)[:, None]])
            info += j.T @ wi @ j
            grad += j.T @ wi @ res
        try:
            step = np.linalg.solve(info, -grad)
        except np.linalg.LinAlgError:
            break
        t = t + step[:2]
        theta = float(wrap_angle(theta + step[2]))
        if np.max(np.abs(step)) < 1e-12:
            break
    stations = tuple(ids)
    cond = np.linalg.cond(info)
    cov = np.linalg.inv(info) if np.isfinite(cond) and cond < 1e14 else None
    if cov is None or sqrt(max(cov[2, 2], 0.0)) > max_sigma_theta:
        sig = float("inf") if cov is None else sqrt(cov[2, 2])
        return Alignment(
            "ambiguous",
            None,
            stations,
            message=f"rotation not observable from these anchors (sigma_theta = {sig:.3g} rad)",
        )
    transform = FrameTransform(theta, t, 0.5 * (cov + cov.T))
    fitted = transform.apply_points(a)
    residuals = {k: fitted[i] - b[i] for i, k in enumerate(ids)}
    chi2 = 0.0
    for i in range(len(ids)):
        wi = np.linalg.inv(transform.rotation @ covs[i] @ transform.rotation.T + s2 * np.eye(2))
        chi2 += float(residuals[ids[i]] @ wi @ residuals[ids[i]])
    return Alignment(
        "resolved",
        transform,
        stations,
        residuals_w=residuals,
        chi2=chi2,
        dof=2 * len(ids) - 3,
        message=f"{len(ids)} stations aligned",
    )


def _finite_xy(value: ArrayLike, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be a finite 2-vector, got {value!r}")
    return v


def _covariance(covariances_n: Mapping[Hashable, ArrayLike] | None, key: Hashable) -> np.ndarray:
    if covariances_n is None or key not in covariances_n:
        return np.eye(2)
    c = np.asarray(covariances_n[key], dtype=float)
    if c.shape != (2, 2) or not np.all(np.isfinite(c)):
        raise ValueError(f"covariance of station {key!r} must be a finite 2x2 matrix")
    c = 0.5 * (c + c.T)
    if np.linalg.eigvalsh(c)[0] <= 0.0:
        raise ValueError(f"covariance of station {key!r} is not positive definite")
    return c
