"""Synthetic rectified stereo sequences with exact ground truth (test and benchmark data).

The scene is a textured ground plane (z = 0 in N, tiled) plus textured planar quads (façades,
billboards, a low-texture road patch). Every plane is drawn exactly by its plane-to-image
homography ``H = K [R e1 | R e2 | R o + t]`` with trilinear mip-mapping (per-pixel level of detail
from the homography's Jacobian) and a per-pixel z-buffer, so the only departures from the pinhole
model of Eq. 1-2 are the ones we add on purpose: sensor noise, exposure (gain) changes per camera
and frame, motion blur and 8-bit quantisation.

Textures are real photographs from ``skimage.data`` (brick, gravel, grass, astronaut, coffee, ...).
scikit-image is a *dev* dependency of singlelink: it is imported lazily, only when a scene is
built with the default textures; pass your own ``textures`` to avoid it.

Ground-truth poses are planar body poses ``(x, y, phi)`` in N (see :mod:`frontend_vo.rig`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np

from .rig import StereoRig, planar_to_pose3

__all__ = [
    "Quad",
    "Scene",
    "SequenceSpec",
    "RenderedFrame",
    "default_textures",
    "path_straight",
    "path_curved",
    "path_loop",
    "build_street_scene",
    "render_sequence",
    "Renderer",
]

_TEX_SIZE = 512
_LEVELS = 6


def default_textures() -> dict[str, np.ndarray]:
    """Grey 512x512 float32 textures (0..1) made from ``skimage.data`` photographs (dev extra)."""
    try:
        import skimage.data as data
    except ImportError as exc:  # pragma: no cover - exercised only without the dev extra
        raise ImportError(
            "frontend_vo.render needs scikit-image for its default textures "
            "(pip install 'singlelink[dev]'), or pass textures= explicitly"
        ) from exc

    def grey(img: np.ndarray) -> np.ndarray:
        if img.ndim == 3:
            img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
        img = cv2.resize(img, (_TEX_SIZE, _TEX_SIZE), interpolation=cv2.INTER_AREA)
        return img.astype(np.float32) / 255.0

    names = ["brick", "gravel", "grass", "astronaut", "coffee", "rocket", "camera", "chelsea"]
    names += ["hubble_deep_field", "immunohistochemistry", "moon"]
    return {n: grey(getattr(data, n)()) for n in names}


def _pyramid(tex: np.ndarray) -> list[np.ndarray]:
    levels: list[np.ndarray] = [tex.astype(np.float32)]
    for _ in range(1, _LEVELS):
        levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_WRAP))
    return levels


@dataclass
class Quad:
    """A textured planar rectangle in N: ``P(a, b) = origin + a*e1 + b*e2``, 0<=a<=size[0] etc.

    ``texel`` is the texture sample spacing in metres (the texture tiles); ``gain`` and ``offset``
    scale its radiance (0..1).
    """

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    size: tuple[float, float]
    texture: str
    texel: float = 0.01
    gain: float = 1.0
    offset: float = 0.0

    def corners(self) -> np.ndarray:
        a, b = self.size
        o, e1, e2 = self.origin, self.e1, self.e2
        return np.array([o, o + a * e1, o + a * e1 + b * e2, o + b * e2])


@dataclass
class Scene:
    """Ground plane texture plus quads; ``sky`` is the radiance where nothing is hit."""

    textures: dict[str, np.ndarray]
    quads: list[Quad]
    ground_texture: str = "gravel"
    ground_texel: float = 0.008
    ground_gain: float = 1.0
    max_range: float = 90.0
    sky: float = 0.75
    pyramids: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def pyramid(self, name: str) -> list[np.ndarray]:
        if name not in self.pyramids:
            self.pyramids[name] = _pyramid(self.textures[name])
        return self.pyramids[name]


# ---------------------------------------------------------------------------- paths


def _integrate_path(kappa: Callable[[np.ndarray], np.ndarray], length: float, ds: float) -> tuple:
    s = np.arange(0.0, length + ds / 2, ds)
    k = kappa(s)
    phi = np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * ds)])
    x = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(phi[1:]) + np.cos(phi[:-1])) * ds)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(phi[1:]) + np.sin(phi[:-1])) * ds)])
    return s, np.stack([x, y, phi], axis=1)


def path_straight(length: float = 320.0, ds: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Straight road along N's x: arc length (m) and poses (x, y, phi)."""
    return _integrate_path(lambda s: np.zeros_like(s), length, ds)


def path_curved(length: float = 320.0, ds: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """S-curves: curvature 1/35 m^-1 * sin(2 pi s / 160 m); heading swings by about +-65 deg."""
    return _integrate_path(lambda s: np.sin(2 * math.pi * s / 160.0) / 35.0, length, ds)


def path_loop(ds: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Closed rounded rectangle, 80 m and 40 m straights, 15 m corner radius: 334.2 m, ends at 0."""
    r = 15.0
    seg = [(80.0, 0.0), (math.pi * r / 2, 1 / r), (40.0, 0.0), (math.pi * r / 2, 1 / r)] * 2
    bounds = np.cumsum([L for L, _ in seg])

    def kappa(s: np.ndarray) -> np.ndarray:
        idx = np.minimum(np.searchsorted(bounds, s, side="right"), len(seg) - 1)
        return np.array([seg[i][1] for i in idx])

    return _integrate_path(kappa, float(bounds[-1]), ds)


# ---------------------------------------------------------------------------- scene


def build_street_scene(
    path: tuple[np.ndarray, np.ndarray],
    *,
    textures: dict[str, np.ndarray] | None = None,
    seed: int = 0,
    half_width: float = 7.0,
    low_texture: tuple[float, float] | None = None,
) -> Scene:
    """A street along ``path``: façade segments on both sides with gaps and a few billboards.

    ``low_texture = (s0, s1)`` (metres of arc length) removes façades there and covers the road
    with a nearly uniform patch, for the low-texture hard case.
    """
    tex = textures if textures is not None else default_textures()
    rng = np.random.default_rng(seed)
    s, poses = path
    facade_tex = [n for n in tex if n not in ("gravel", "grass")] or list(tex)
    quads: list[Quad] = []
    up = np.array([0.0, 0.0, 1.0])

    def at(si: float) -> np.ndarray:
        return np.array([np.interp(si, s, poses[:, j]) for j in range(3)])

    for side in (+1.0, -1.0):
        si = -20.0
        while si < s[-1] + 40.0:
            seg_len = float(rng.uniform(4.0, 9.0))
            in_low = low_texture is not None and low_texture[0] - 30 < si < low_texture[1]
            if rng.random() < 0.15 or in_low:
                si += seg_len
                continue
            offset = half_width + float(rng.uniform(-0.5, 2.0))
            p0, p1 = _extrapolated(at, s, poses, si), _extrapolated(at, s, poses, si + seg_len)
            n0 = np.array([-math.sin(p0[2]), math.cos(p0[2])])
            n1 = np.array([-math.sin(p1[2]), math.cos(p1[2])])
            a = np.array([*(p0[:2] + side * offset * n0), 0.0])
            b = np.array([*(p1[:2] + side * offset * n1), 0.0])
            length = float(np.linalg.norm(b - a))
            height = float(rng.uniform(3.0, 12.0))
            name = str(rng.choice(facade_tex))
            quads.append(
                Quad(
                    origin=a + height * up,
                    e1=(b - a) / length,
                    e2=-up,
                    size=(length, height),
                    texture=name,
                    texel=float(rng.uniform(0.008, 0.02)),
                    gain=float(rng.uniform(0.6, 1.0)),
                    offset=float(rng.uniform(0.0, 0.2)),
                )
            )
            si += seg_len
    # Billboards facing the road, set back behind the façade line.
    for si in np.arange(25.0, s[-1], 45.0):
        if low_texture is not None and low_texture[0] - 40 < si < low_texture[1]:
            continue
        p = at(float(si))
        side = float(rng.choice([-1.0, 1.0]))
        n = np.array([-math.sin(p[2]), math.cos(p[2])])
        fwd = np.array([math.cos(p[2]), math.sin(p[2])])
        c = p[:2] + side * (half_width + 3.0) * n
        w = 4.0
        a = np.array([*(c - side * 0.5 * w * n), 5.0])
        quads.append(
            Quad(
                origin=a,
                e1=np.array([*(side * n), 0.0]),
                e2=-up,
                size=(w, 3.0),
                texture=str(rng.choice(facade_tex)),
                texel=0.01,
                gain=0.9,
            )
        )
        del fwd
    if low_texture is not None:
        s0, s1 = low_texture
        si = s0
        while si < s1:
            p0, p1 = at(si), at(min(si + 5.0, s1))
            fwd = np.array([*(p1[:2] - p0[:2]), 0.0])
            L = float(np.linalg.norm(fwd))
            if L < 1e-6:
                break
            fwd /= L
            left = np.array([-fwd[1], fwd[0], 0.0])
            o = np.array([*p0[:2], 0.002]) - 12.0 * left
            quads.append(
                Quad(
                    origin=o, e1=fwd, e2=left, size=(L + 0.05, 24.0), texture="grass",
                    texel=0.2, gain=0.04, offset=0.45,
                )
            )  # fmt: skip
            si += 5.0
        if "grass" not in tex:
            tex = {**tex, "grass": np.full((_TEX_SIZE, _TEX_SIZE), 0.5, np.float32)}
    return Scene(textures=tex, quads=quads)


def _extrapolated(at: Callable[[float], np.ndarray], s: np.ndarray, poses: np.ndarray, si: float):
    if si < s[0]:
        p = poses[0]
        return np.array(
            [p[0] + (si - s[0]) * math.cos(p[2]), p[1] + (si - s[0]) * math.sin(p[2]), p[2]]
        )
    if si > s[-1]:
        p = poses[-1]
        d = si - s[-1]
        return np.array([p[0] + d * math.cos(p[2]), p[1] + d * math.sin(p[2]), p[2]])
    return at(si)


# ---------------------------------------------------------------------------- renderer


def _clip_near(pts_c: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (camera frame) against z >= near."""
    out = []
    n = len(pts_c)
    for i in range(n):
        p, q = pts_c[i], pts_c[(i + 1) % n]
        pin, qin = p[2] >= near, q[2] >= near
        if pin:
            out.append(p)
        if pin != qin:
            t = (near - p[2]) / (q[2] - p[2])
            out.append(p + t * (q - p))
    return np.array(out) if out else np.zeros((0, 3))


class Renderer:
    """Renders the scene's radiance (0..1, float32) seen by the left or right camera."""

    def __init__(self, scene: Scene, rig: StereoRig) -> None:
        self.scene = scene
        self.rig = rig
        self.K = rig.K
        self.Kinv = np.linalg.inv(self.K)
        w, h = rig.width, rig.height
        self._u, self._v = np.meshgrid(
            np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)
        )

    def render(
        self, xi: np.ndarray, right: bool = False, attitude: np.ndarray | None = None
    ) -> np.ndarray:
        """Radiance image of the left (or right) camera for body pose ``xi`` in N, with the
        body raised, pitched and rolled by ``attitude`` = (dz m, pitch rad, roll rad)."""
        return self.render_with_depth(xi, right, attitude)[0]

    def render_with_depth(
        self, xi: np.ndarray, right: bool = False, attitude: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Radiance image and per-pixel depth (m, inf where nothing is hit) of one camera."""
        rig = self.rig
        T_nc = rig.camera_pose_in_n(xi)
        if attitude is not None:
            T_nc = planar_to_pose3(xi) @ attitude_pose(attitude) @ rig.T_BC
        if right:
            T_nc = T_nc @ np.array(
                [[1, 0, 0, rig.baseline], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float
            )
        R_cn = T_nc[:3, :3].T
        t_cn = -R_cn @ T_nc[:3, 3]
        h, w = rig.height, rig.width
        img = np.full((h, w), self.scene.sky, np.float32)
        zbuf = np.full((h, w), 1.0 / self.scene.max_range, np.float64)
        cam_pos = T_nc[:3, 3]
        # Ground plane z = 0: origin 0, e1 = x, e2 = y.
        self._draw_plane(
            img, zbuf, R_cn, t_cn, np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
            self.scene.ground_texture, self.scene.ground_texel, self.scene.ground_gain, 0.0, None,
        )  # fmt: skip
        for q in self.scene.quads:
            c = q.corners()
            if np.min(np.linalg.norm(c[:, :2] - cam_pos[:2], axis=1)) > self.scene.max_range + 15:
                continue
            pc = (R_cn @ c.T).T + t_cn
            if np.all(pc[:, 2] < 0.2):
                continue
            poly = _clip_near(pc, 0.2)
            if len(poly) < 3:
                continue
            self._draw_plane(
                img, zbuf, R_cn, t_cn, q.origin, q.e1, q.e2, q.texture, q.texel, q.gain, q.offset,
                poly,
            )  # fmt: skip
        depth = np.where(zbuf > 1.0 / self.scene.max_range, 1.0 / zbuf, np.inf)
        return img, depth

    def _draw_plane(
        self, img, zbuf, R_cn, t_cn, o, e1, e2, texname, texel, gain, offset, poly_c
    ) -> None:
        h, w = img.shape
        K = self.K
        H = K @ np.column_stack([R_cn @ e1, R_cn @ e2, R_cn @ o + t_cn])  # plane (m) -> image
        n_c = R_cn @ np.cross(e1, e2)
        d_c = float(n_c @ (R_cn @ o + t_cn))
        if abs(d_c) < 1e-9:
            return
        # Inverse depth of the plane at pixel (u, v): (n_c . K^-1 [u, v, 1]) / d_c.
        g = (self.Kinv.T @ n_c) / d_c
        if poly_c is None:
            x0, y0, x1, y1 = 0, 0, w, h
            # Rows where the ground is in front: inverse depth > 1/max_range somewhere.
            rows = np.nonzero(
                np.maximum(
                    g[0] * 0 + g[1] * np.arange(h) + g[2],
                    g[0] * (w - 1) + g[1] * np.arange(h) + g[2],
                )
                > 1.0 / self.scene.max_range
            )[0]
            if len(rows) == 0:
                return
            y0, y1 = int(rows[0]), int(rows[-1]) + 1
        else:
            uv = (K @ poly_c.T).T
            uv = uv[:, :2] / uv[:, 2:3]
            x0 = max(int(math.floor(uv[:, 0].min())), 0)
            x1 = min(int(math.ceil(uv[:, 0].max())) + 1, w)
            y0 = max(int(math.floor(uv[:, 1].min())), 0)
            y1 = min(int(math.ceil(uv[:, 1].max())) + 1, h)
            if x1 <= x0 or y1 <= y0:
                return
        uu = self._u[y0:y1, x0:x1]
        vv = self._v[y0:y1, x0:x1]
        invd = g[0] * uu + g[1] * vv + g[2]
        mask = invd > zbuf[y0:y1, x0:x1]
        if poly_c is not None:
            pm = np.zeros(mask.shape, np.uint8)
            pts = np.round((uv - [x0, y0]) * 16).astype(np.int32)
            cv2.fillConvexPoly(pm, pts, 1, lineType=cv2.LINE_AA, shift=4)
            mask &= pm.astype(bool)
        if not mask.any():
            return
        # Image -> texel (level 0) homography and the level of detail from its Jacobian,
        # evaluated on a 4-px grid (it varies slowly) and interpolated.
        Hinv = np.linalg.inv(H)
        Hinv = np.diag([1.0 / texel, 1.0 / texel, 1.0]) @ Hinv
        st = 4
        uc, vc = uu[::st, ::st], vv[::st, ::st]
        p3 = Hinv[2, 0] * uc + Hinv[2, 1] * vc + Hinv[2, 2]
        a = (Hinv[0, 0] * uc + Hinv[0, 1] * vc + Hinv[0, 2]) / p3
        b = (Hinv[1, 0] * uc + Hinv[1, 1] * vc + Hinv[1, 2]) / p3
        fu = np.hypot((Hinv[0, 0] - a * Hinv[2, 0]) / p3, (Hinv[1, 0] - b * Hinv[2, 0]) / p3)
        fv = np.hypot((Hinv[0, 1] - a * Hinv[2, 1]) / p3, (Hinv[1, 1] - b * Hinv[2, 1]) / p3)
        # Geometric mean of the footprint axes, biased toward the larger one (less aliasing).
        foot = np.maximum(fu, fv) ** 0.75 * np.minimum(fu, fv) ** 0.25
        lod_c = np.clip(np.log2(np.maximum(foot, 1e-6)), 0.0, _LEVELS - 1.001).astype(np.float32)
        lod = cv2.resize(lod_c, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
        lod = lod.reshape(y1 - y0, x1 - x0)
        lm = lod[mask]
        lmin, lmax = int(lm.min()), min(int(lm.max()) + 1, _LEVELS - 1)
        pyr = self.scene.pyramid(texname)
        acc = np.zeros(lod.shape, np.float32)
        shift_inv = np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1.0]])
        for lev in range(lmin, lmax + 1):
            wgt = np.clip(1.0 - np.abs(lod - lev), 0.0, 1.0)
            s = 2.0**-lev
            # cv2.pyrDown centres level-k texel i on level-0 texel 2^k i: x_k = x_0 / 2^k.
            M = np.diag([s, s, 1.0]) @ Hinv @ shift_inv  # ROI pixel -> level texel
            warped = cv2.warpPerspective(
                pyr[lev], M, (x1 - x0, y1 - y0),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_WRAP,
            )  # fmt: skip
            acc += wgt * warped
        np.copyto(img[y0:y1, x0:x1], gain * acc + offset, where=mask)
        np.copyto(zbuf[y0:y1, x0:x1], invd, where=mask)


# ---------------------------------------------------------------------------- sequences


@dataclass
class SequenceSpec:
    """How to sample and degrade a rendered sequence.

    ``step`` is the distance between frames (m); ``dt`` the frame period (s). ``noise_sigma`` is
    additive Gaussian sensor noise in grey levels (0..255); ``exposure_jitter`` the half-range of
    the random gain applied independently to each camera and frame (0.3 = +-30 %);
    ``blur_fraction`` the share of frames blurred by a linear motion blur of ``blur_length`` px.
    ``motion_rms`` is the frame-to-frame RMS change of the body's height (m), pitch and roll
    (rad) from suspension, bumps and braking (:func:`body_attitudes`); zeros give the exactly
    planar motion.
    """

    step: float = 1.0
    dt: float = 0.1
    noise_sigma: float = 1.0
    exposure_jitter: float = 0.0
    blur_fraction: float = 0.0
    blur_length: int = 21
    seed: int = 0
    max_frames: int | None = None
    motion_rms: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class RenderedFrame:
    """One stereo frame: 8-bit grey images, time (s), the true body pose (x, y, phi) in N and
    the body's attitude (dz m, pitch rad, roll rad) about it."""

    index: int
    t: float
    left: np.ndarray
    right: np.ndarray
    pose: np.ndarray
    blurred: bool = False
    attitude: np.ndarray = field(default_factory=lambda: np.zeros(3))


def attitude_pose(attitude: np.ndarray) -> np.ndarray:
    """4x4 pose of the sprung body in the ground-level body frame: raised by ``dz`` and
    rotated by ``Ry(pitch) Rx(roll)`` (pitch positive nose down, as the mount's)."""
    dz, pitch, roll = (float(v) for v in attitude)
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    T = np.eye(4)
    T[:3, :3] = np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])
    T[2, 3] = dz
    return T


def body_attitudes(n: int, rms: tuple[float, float, float], rng: np.random.Generator) -> np.ndarray:
    """(n, 3) attitudes (dz m, pitch rad, roll rad): a mean-reverting random walk per axis
    (``a_k = 0.8 a_(k-1) + w_k``) whose frame-to-frame change has about ``rms`` RMS, the
    suspension's response to road bumps and braking."""
    out = np.zeros((n, 3))
    w = rng.normal(0.0, 1.0, (n, 3)) * np.asarray(rms, dtype=float) / math.sqrt(1.11)
    for k in range(1, n):
        out[k] = 0.8 * out[k - 1] + w[k]
    return out


def render_sequence(
    scene: Scene,
    rig: StereoRig,
    path: tuple[np.ndarray, np.ndarray],
    spec: SequenceSpec | None = None,
) -> Iterator[RenderedFrame]:
    """Yield frames along ``path`` every ``spec.step`` metres (poses relative to the path start).

    The path's first pose is N's origin only if it is (0, 0, 0), which is true of the paths above.
    """
    spec = spec or SequenceSpec()
    rng = np.random.default_rng(spec.seed)
    s, poses = path
    ren = Renderer(scene, rig)
    n = int(math.floor(s[-1] / spec.step)) + 1
    if spec.max_frames is not None:
        n = min(n, spec.max_frames)
    phi_u = np.unwrap(poses[:, 2])
    attitudes = body_attitudes(n, spec.motion_rms, np.random.default_rng(spec.seed + 7919))
    for k in range(n):
        sk = k * spec.step
        xi = np.array([np.interp(sk, s, poses[:, 0]), np.interp(sk, s, poses[:, 1]), 0.0])
        xi[2] = math.atan2(math.sin(np.interp(sk, s, phi_u)), math.cos(np.interp(sk, s, phi_u)))
        blurred = bool(rng.random() < spec.blur_fraction)
        imgs = []
        for right in (False, True):
            rad = ren.render(xi, right=right, attitude=attitudes[k])
            gain = 1.0 + (
                rng.uniform(-spec.exposure_jitter, spec.exposure_jitter)
                if spec.exposure_jitter
                else 0.0
            )
            im = rad * (230.0 * gain)
            if blurred:
                L = spec.blur_length
                line = np.zeros((L, L), np.float32)
                line[L // 2, :] = 1.0 / L
                ker: np.ndarray = cv2.warpAffine(
                    line, cv2.getRotationMatrix2D((L / 2 - 0.5, L / 2 - 0.5), 20.0, 1.0), (L, L)
                )
                ker /= ker.sum()
                im = np.asarray(cv2.filter2D(im, -1, ker), np.float64)
            if spec.noise_sigma > 0:
                im = im + rng.normal(0.0, spec.noise_sigma, im.shape).astype(np.float32)
            imgs.append(np.clip(np.round(im), 0, 255).astype(np.uint8))
        yield RenderedFrame(k, k * spec.dt, imgs[0], imgs[1], xi, blurred, attitudes[k].copy())
