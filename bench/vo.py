"""Stereo VO benchmark: frontend_vo against a plain OpenCV baseline on the same frames.

Writes ``bench/results/vo.md`` with ``--write``. Run from the repository root::

    python -m bench.vo --write         # full benchmark (rendered sequences of >= 300 m)
    python -m bench.vo --quick         # 60-frame sequences, for a smoke test

Everything runs on one core (OpenCV and BLAS threads pinned to 1). Rendered sequences come from
``frontend_vo.render`` (textures from scikit-image, a dev dependency).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "TBB_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import math  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from bench.cli import bench_parser, progress, write_result  # noqa: E402
from singlelink.factors import se2  # noqa: E402
from singlelink.factors.trajectory import drift_metrics  # noqa: E402
from singlelink.frontend_vo.features import as_grey_u8, normalise  # noqa: E402
from singlelink.frontend_vo.render import (  # noqa: E402
    SequenceSpec,
    build_street_scene,
    path_curved,
    path_loop,
    path_straight,
    render_sequence,
)
from singlelink.frontend_vo.rig import StereoRig, kitti_like_rig, wvga_rig  # noqa: E402
from singlelink.frontend_vo.stereo_match import StereoMatchConfig, match_stereo  # noqa: E402
from singlelink.frontend_vo.vo import StereoVO, TrackStatus, VOConfig  # noqa: E402
from singlelink.frontend_vo.window import WindowConfig  # noqa: E402

cv2.setNumThreads(1)


# ----------------------------------------------------------------------------- baseline
def pnp_chain(T_nc: np.ndarray, X_prev: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The camera pose in N after one ``cv2.solvePnPRansac`` step from the previous frame's
    points ``X_prev`` (m, its camera frame) to their pixels ``uv`` now; unchanged on failure."""
    found, rvec, tvec, _ = cv2.solvePnPRansac(
        X_prev, uv, K, None, iterationsCount=100, reprojectionError=2.0,
        confidence=0.99, flags=cv2.SOLVEPNP_ITERATIVE,
    )  # fmt: skip
    if not found:
        return T_nc
    R, _ = cv2.Rodrigues(rvec)
    T_cur_prev = np.eye(4)
    T_cur_prev[:3, :3], T_cur_prev[:3, 3] = R, tvec.ravel()
    return T_nc @ np.linalg.inv(T_cur_prev)


class OpenCVBaseline:
    """What a user writes in an afternoon: GFTT corners, KLT left->right for stereo, KLT to the
    next frame, ``cv2.solvePnPRansac``, chained frame to frame (6-DoF, then projected to the
    plane for evaluation). Keeps the last pose when PnP fails."""

    def __init__(self, rig: StereoRig) -> None:
        self.rig = rig
        self.K = rig.K
        self.prev: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.T_nc = rig.camera_pose_in_n(np.zeros(3))
        self.T_bc_inv = np.linalg.inv(rig.T_BC)
        self.timings: dict[str, float] = {}

    def _t(self, key: str, dt: float) -> None:
        self.timings[key] = self.timings.get(key, 0.0) + dt

    def track(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        lk = {"winSize": (21, 21), "maxLevel": 3}
        t0 = time.perf_counter()
        if self.prev is not None and len(self.prev[2]) >= 6:
            img0, X0, p0 = self.prev
            p1, st, _ = cv2.calcOpticalFlowPyrLK(img0, left, p0, None, **lk)
            ok = st.ravel() == 1
            t1 = time.perf_counter()
            self._t("klt_temporal", t1 - t0)
            if ok.sum() >= 6:
                self.T_nc = pnp_chain(self.T_nc, X0[ok], p1[ok], self.K)
            self._t("pnp", time.perf_counter() - t1)
        t1 = time.perf_counter()
        pts = cv2.goodFeaturesToTrack(left, 800, 0.01, 8)
        t2 = time.perf_counter()
        self._t("features", t2 - t1)
        self.prev = None
        if pts is not None and len(pts):
            pr, st, _ = cv2.calcOpticalFlowPyrLK(left, right, pts, None, **lk)
            d = pts[:, 0, 0] - pr[:, 0, 0]
            ok = (st.ravel() == 1) & (np.abs(pts[:, 0, 1] - pr[:, 0, 1]) < 1.0) & (d > 1.0)
            X = self.rig.triangulate(pts[ok, 0, 0], pr[ok, 0, 0], pts[ok, 0, 1])
            self.prev = (left, X.astype(np.float64), pts[ok].astype(np.float32))
        self._t("klt_stereo", time.perf_counter() - t2)
        T_nb = self.T_nc @ self.T_bc_inv
        return np.array([T_nb[0, 3], T_nb[1, 3], math.atan2(T_nb[1, 0], T_nb[0, 0])])


class OpenCVFeatureBaseline:
    """The same afternoon's work on given feature tracks: triangulate the previous frame's
    stereo rows, match track ids into the current frame, ``cv2.solvePnPRansac``, chain."""

    def __init__(self, rig: StereoRig) -> None:
        self.rig = rig
        self.prev: np.ndarray | None = None
        self.T_nc = rig.camera_pose_in_n(np.zeros(3))
        self.T_bc_inv = np.linalg.inv(rig.T_BC)

    def track(self, rows: np.ndarray) -> np.ndarray:
        if self.prev is not None:
            _, ia, ib = np.intersect1d(self.prev[:, 0], rows[:, 0], return_indices=True)
            if len(ia) >= 6:
                p = self.prev[ia]
                X = self.rig.triangulate(p[:, 1], p[:, 2], p[:, 3]).astype(np.float64)
                uv = rows[ib][:, [1, 3]].astype(np.float64)
                self.T_nc = pnp_chain(self.T_nc, X, uv, self.rig.K)
        self.prev = rows[(rows[:, 1] - rows[:, 2]) > 0.5]
        T_nb = self.T_nc @ self.T_bc_inv
        return np.array([T_nb[0, 3], T_nb[1, 3], math.atan2(T_nb[1, 0], T_nb[0, 0])])


# ----------------------------------------------------------------------------- runs
@dataclass
class RunResult:
    name: str
    est: np.ndarray
    gt: np.ndarray
    frames: int
    seconds: float
    timings: dict[str, float]
    sessions: int = 1
    lost_frames: int = 0
    skipped_frames: int = 0
    bridged: int = 0
    notes: list[str] = field(default_factory=list)
    nees: float = float("nan")


def _stitch(vo: StereoVO, gt_by_t: dict[float, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe poses mapped into the GT frame, each session anchored at its first keyframe and
    re-anchored at each bridged keyframe (a bridged motion is a prediction with its own
    covariance, scored by ``relative_nees``, not as measured drift)."""
    est, gt = [], []
    anchor: dict[int, np.ndarray] = {}
    for kf in vo.keyframes:
        g = gt_by_t[kf.t]
        if kf.session not in anchor or kf.bridged:
            anchor[kf.session] = se2.compose(g, se2.inverse(kf.pose_n))
        est.append(se2.compose(anchor[kf.session], kf.pose_n))
        gt.append(g)
    return np.array(est), np.array(gt)


def relative_nees(vo: StereoVO, gt_by_t: dict[float, np.ndarray]) -> float:
    """Mean normalised estimation error squared of keyframe relative motions, divided by 3
    (1 = the reported covariances match the actual errors)."""
    vals = []
    for a, b in zip(vo.keyframes[:-1], vo.keyframes[1:], strict=False):
        if a.session != b.session:
            continue
        e = b.relative - se2.between(gt_by_t[a.t], gt_by_t[b.t])
        e[2] = se2.wrap_angle(e[2])
        try:
            vals.append(float(e @ np.linalg.solve(b.relative_cov, e)) / 3.0)
        except np.linalg.LinAlgError:
            continue
    return float(np.mean(vals)) if vals else float("nan")


#: Variants run beside ours (the default, 6-DOF motion) on the same frames: the level 3-DOF
#: solver with its 3-keyframe sliding window (the default before), without the window, and with
#: the longer 6-keyframe window it used before (see the note in the results).
VARIANTS = {
    "planar": VOConfig(motion="planar"),
    "planar no-window": VOConfig(motion="planar", use_window=False),
    "planar 6-kf window": VOConfig(motion="planar", window=WindowConfig(size=6)),
}
DEG = math.pi / 180.0
#: Frame-to-frame RMS change of (height m, pitch rad, roll rad) of a car measured on a city
#: street (0.17 / 0.20 deg RMS), and twice that.
CAR_MOTION = {"car pitch/roll": (0.005, 0.17 * DEG, 0.20 * DEG)}
CAR_MOTION["2x car pitch/roll"] = tuple(2.0 * v for v in CAR_MOTION["car pitch/roll"])


def run_sequence(
    rig: StereoRig, path, spec: SequenceSpec, low_texture=None, seed: int = 1, variants=VARIANTS
):
    scene = build_street_scene(path, seed=seed, low_texture=low_texture)
    vo = StereoVO(rig)
    others = {name: StereoVO(rig, cfg) for name, cfg in variants.items()}
    base = OpenCVBaseline(rig)
    ours_t: dict[str, float] = {}
    ours_s = base_s = 0.0
    base_est, gt_all = [], []
    gt_by_t: dict[float, np.ndarray] = {}
    n = lost = skipped = bridged = 0
    render_s = 0.0
    t_r = time.perf_counter()
    for fr in render_sequence(scene, rig, path, spec):
        render_s += time.perf_counter() - t_r
        n += 1
        gt_by_t[fr.t] = fr.pose
        t0 = time.perf_counter()
        res = vo.track(fr.left, fr.right, fr.t)
        ours_s += time.perf_counter() - t0
        for k, v in res.timings.items():
            ours_t[k] = ours_t.get(k, 0.0) + v
        lost += res.status is TrackStatus.LOST
        skipped += res.status is TrackStatus.SKIPPED
        bridged += res.status is TrackStatus.BRIDGED
        for v in others.values():
            v.track(fr.left, fr.right, fr.t)
        t0 = time.perf_counter()
        base_est.append(base.track(fr.left, fr.right))
        base_s += time.perf_counter() - t0
        gt_all.append(fr.pose)
        t_r = time.perf_counter()
    est, gt = _stitch(vo, gt_by_t)
    ours = RunResult("ours", est, gt, n, ours_s, ours_t, vo.session + 1, lost, skipped, bridged)
    ours.nees = relative_nees(vo, gt_by_t)
    for name in VARIANTS:
        if name in others:
            m = drift_metrics(*_stitch(others[name], gt_by_t))
            ours.notes.append(f"{_fmt(m.t_rel)} / {_fmt(m.ate)} / {others[name].session + 1}")
        else:
            ours.notes.append("-")
    bl = RunResult("baseline", np.array(base_est), np.array(gt_all), n, base_s, base.timings)
    return ours, bl, render_s


def _fmt(v: float, nd: int = 2) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.{nd}f}"


def accuracy_table(rows: list[tuple[str, str, RunResult, RunResult]]) -> list[str]:
    out = [
        "| rig | sequence | length m | ours t_rel % | base t_rel % | ours r_rel deg/100m "
        "| base r_rel deg/100m | ours end % | base end % | ours ATE m | base ATE m "
        "| ATE vs base | sessions | skipped/bridged/lost frames "
        + "".join(f"| {name} t_rel % / ATE m / sessions " for name in VARIANTS)
        + "| NEES/3 |",
        "|---" * (15 + len(VARIANTS)) + "|",
    ]
    for rig, seq, o, b in rows:
        mo = drift_metrics(o.est, o.gt)
        mb = drift_metrics(b.est, b.gt)
        red = 100.0 * (1.0 - mo.ate / mb.ate) if mb.ate > 0 else float("nan")
        out.append(
            f"| {rig} | {seq} | {mo.length:.0f} | {_fmt(mo.t_rel)} | {_fmt(mb.t_rel)} "
            f"| {_fmt(mo.r_rel, 3)} | {_fmt(mb.r_rel, 3)} | {_fmt(mo.end_pct)} "
            f"| {_fmt(mb.end_pct)} | {_fmt(mo.ate)} | {_fmt(mb.ate)} | {red:+.0f} % "
            f"| {o.sessions} | {o.skipped_frames}/{o.bridged}/{o.lost_frames} "
            f"| {' | '.join(o.notes)} "
            f"| {_fmt(o.nees)} |"
        )
    return out


def target_lines(acc, hard, speed) -> list[str]:
    """Pass/miss against the issue's targets, computed from the tables above."""
    out: list[str] = []

    def worst(vals) -> float:
        v = [x for x in vals if math.isfinite(x)]
        return max(v) if v else float("nan")

    worst_t = worst(drift_metrics(o.est, o.gt).t_rel for _, _, o, _ in acc)
    worst_r = worst(drift_metrics(o.est, o.gt).r_rel for _, _, o, _ in acc)
    out.append(
        f"- translational drift <= 0.5 % on the clean sequences: "
        f"{'met' if worst_t <= 0.5 else 'MISSED'} (worst t_rel {worst_t:.2f} %)."
    )
    out.append(
        f"- heading drift <= 0.2 deg/100 m: {'met' if worst_r <= 0.2 else 'MISSED'} "
        f"(worst r_rel {worst_r:.3f} deg/100 m)."
    )
    misses = []
    for rig, seq, o, b in acc:
        red = 100.0 * (1.0 - drift_metrics(o.est, o.gt).ate / drift_metrics(b.est, b.gt).ate)
        if red < 30.0:
            misses.append(f"{rig} {seq} ({red:.0f} % below)")
    out.append(
        "- ATE at least 30 % below the baseline's on every clean sequence: "
        + ("met." if not misses else f"MISSED on {', '.join(misses)}; met on the others.")
    )
    worst_h = worst(drift_metrics(o.est, o.gt).t_rel for _, _, o, _ in hard)
    lost = sum(o.lost_frames for _, _, o, _ in hard)
    out.append(
        f"- hard conditions, <= 1 % drift or an honest lost track: "
        f"{'met' if worst_h <= 1.0 else 'MISSED'} (worst t_rel {worst_h:.2f} %; "
        f"{lost} frames reported lost, each restart is a new session; "
        f"{sum(o.bridged for _, _, o, _ in hard)} short losses bridged)."
    )
    for rig, o, b in speed:
        fo, fb = o.frames / o.seconds, b.frames / b.seconds
        goal = " (target >= 25)" if rig == "kitti_like" else ""
        out.append(
            f"- speed {rig}: ours {fo:.1f} frames/s{goal}, baseline {fb:.1f} frames/s: "
            f"{'no slower' if fo >= fb else 'SLOWER'} than the baseline."
        )
    return out


def speed_table(rows: list[tuple[str, RunResult, RunResult]]) -> list[str]:
    stages = ["preprocess", "klt", "pose", "features", "window"]
    bstages = ["features", "klt_stereo", "klt_temporal", "pnp"]
    out = [
        "| rig | ours frames/s | baseline frames/s | ours ms/frame by stage | "
        "baseline ms/frame by stage |",
        "|---|---|---|---|---|",
    ]
    for rig, o, b in rows:
        so = ", ".join(f"{s} {1000 * o.timings.get(s, 0.0) / o.frames:.1f}" for s in stages)
        sb = ", ".join(f"{s} {1000 * b.timings.get(s, 0.0) / b.frames:.1f}" for s in bstages)
        out.append(
            f"| {rig} | {o.frames / o.seconds:.1f} | {b.frames / b.seconds:.1f} | {so} | {sb} |"
        )
    return out


REAL_SEQUENCES = {  # GTSAM's wheel data: calibration, measurements, poses
    "00": ("VO_calibration00.txt", "VO_stereo_factors00.txt", "VO_camera_poses00.txt"),
    "00s": ("VO_calibration00s.txt", "VO_stereo_factors00s.txt", "VO_camera_poses00s.txt"),
    "large": ("VO_calibration.txt", "VO_stereo_factors_large.txt", "VO_camera_poses_large.txt"),
}
REAL_SEGMENTS = (50.0, 100.0)  # m: the sequences are 23-115 m long


def _keyframes_against(vo: StereoVO, tracks, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    at = {round(float(t), 6): i for i, t in enumerate(tracks.times)}
    return _stitch(vo, {kf.t: ref[at[round(kf.t, 6)]] for kf in vo.keyframes})


def real_tracks() -> tuple[list[str], list[str]]:
    """Table and target lines for the real stereo feature tracks in GTSAM's wheel, against
    GTSAM's full stereo bundle adjustment of the same measurements (computed here)."""
    import gtsam

    from singlelink.frontend_vo.stereo_tracks import (
        load_gtsam_stereo_tracks,
        planar_body_poses,
        stereo_bundle_adjustment,
    )

    data = Path(gtsam.__file__).parent / "Data"
    rows, worst_t, worst_r, lost_total, sessions_max = [], [], [], 0, 1
    for name, files in REAL_SEQUENCES.items():
        tracks = load_gtsam_stereo_tracks(*(data / f for f in files))
        t0 = time.perf_counter()
        ba = stereo_bundle_adjustment(tracks)
        ba_s = time.perf_counter() - t0
        ref = planar_body_poses(tracks.rig, np.array([ba[int(f)] for f in tracks.frames]))
        runs = {}
        for label, cfg in (("ours", None), ("planar", VARIANTS["planar"])):
            vo = StereoVO(tracks.rig, cfg)
            t0 = time.perf_counter()
            res = [vo.track_features(r, t) for t, r in zip(tracks.times, tracks.rows, strict=True)]
            secs = time.perf_counter() - t0
            lost = sum(r.status is TrackStatus.LOST for r in res)
            skipped = sum(r.status is TrackStatus.SKIPPED for r in res)
            m = drift_metrics(*_keyframes_against(vo, tracks, ref), REAL_SEGMENTS)
            runs[label] = (m, vo.session + 1, skipped, lost, len(res) / secs)
        base = OpenCVFeatureBaseline(tracks.rig)
        t0 = time.perf_counter()
        best = np.array([base.track(r) for r in tracks.rows])
        base_fps = len(tracks.rows) / (time.perf_counter() - t0)
        mb = drift_metrics(best, ref, REAL_SEGMENTS)
        mo, so, sko, lo, fo = runs["ours"]
        mp, sp, _, lp, _ = runs["planar"]
        lost_total += lo
        sessions_max = max(sessions_max, so)
        worst_t.append(mo.t_rel)
        worst_r.append(mo.r_rel)
        hz = 1.0 / float(np.median(np.diff(tracks.times)))
        rows.append(
            f"| {name} | {len(tracks.frames)} ({hz:.0f} Hz) | {tracks.n_observations} "
            f"| {mo.length:.0f} | {ba_s:.1f} | {so} / {sko} / {lo} | {_fmt(mo.t_rel)} "
            f"| {_fmt(mo.r_rel, 3)} | {_fmt(mo.end_pct)} | {_fmt(mo.ate, 3)} | {fo:.0f} "
            f"| {sp} / {lp} | {_fmt(mp.t_rel)} / {_fmt(mp.ate, 3)} | {_fmt(mb.t_rel)} "
            f"| {_fmt(mb.r_rel, 3)} | {_fmt(mb.ate, 3)} | {base_fps:.0f} |"
        )
    table = [
        "| sequence | frames | observations | length m | BA s | ours sessions / skipped / "
        "lost | ours t_rel % | ours r_rel deg/100m | ours end % | ours ATE m | ours frames/s "
        "| planar sessions / lost | planar t_rel % / ATE m | baseline t_rel % "
        "| baseline r_rel deg/100m | baseline ATE m | baseline frames/s |",
        "|---" * 17 + "|",
        *rows,
    ]

    def worst(v: list[float]) -> float:
        v = [x for x in v if math.isfinite(x)]
        return max(v) if v else float("nan")

    wt, wr = worst(worst_t), worst(worst_r)
    targets = [
        f"- real tracks, zero lost: {'met' if lost_total == 0 and sessions_max == 1 else 'MISSED'}"
        f" ({lost_total} frames lost, at most {sessions_max} session(s) per sequence).",
        f"- real tracks against the bundle adjustment, drift <= 0.5 % and <= 0.2 deg/100 m: "
        f"{'met' if wt <= 0.5 and wr <= 0.2 else 'MISSED'} (worst t_rel {wt:.2f} %, "
        f"r_rel {wr:.3f} deg/100 m over {', '.join(f'{x:g}' for x in REAL_SEGMENTS)} m "
        "segments).",
    ]
    return table, targets


def middlebury() -> list[str]:
    import skimage.data

    left, right, gt = skimage.data.stereo_motorcycle()
    L, R = normalise(as_grey_u8(left)), normalise(as_grey_u8(right))
    pts = cv2.goodFeaturesToTrack(L, 2000, 0.01, 7).reshape(-1, 2)
    pts = np.round(pts).astype(np.float32)
    ui, vi = pts[:, 0].astype(int), pts[:, 1].astype(int)
    g = gt[vi, ui]
    has_gt = np.isfinite(g)
    disp, ok = match_stereo(L, R, pts, StereoMatchConfig(d_min=1.0, d_max=80.0))
    e = np.abs(disp - g)[ok & has_gt]
    lk = {"winSize": (21, 21), "maxLevel": 3}
    pr, st, _ = cv2.calcOpticalFlowPyrLK(
        as_grey_u8(left), as_grey_u8(right), pts.reshape(-1, 1, 2), None, **lk
    )
    pr = pr.reshape(-1, 2)
    bok = (st.ravel() == 1) & (np.abs(pr[:, 1] - pts[:, 1]) < 1.0) & (pts[:, 0] - pr[:, 0] > 0)
    eb = np.abs((pts[:, 0] - pr[:, 0]) - g)[bok & has_gt]
    return [
        "| matcher | features with GT | valid matches | median abs error px "
        "| 90th pct px | share > 2 px |",
        "|---|---|---|---|---|---|",
        f"| ours (ZNCC row search, LR check, sub-px LK) | {int(has_gt.sum())} "
        f"| {100 * (ok & has_gt).sum() / has_gt.sum():.1f} % | {np.median(e):.3f} "
        f"| {np.percentile(e, 90):.2f} | {100 * np.mean(e > 2):.1f} % |",
        f"| baseline (KLT left->right) | {int(has_gt.sum())} "
        f"| {100 * (bok & has_gt).sum() / has_gt.sum():.1f} % | {np.median(eb):.3f} "
        f"| {np.percentile(eb, 90):.2f} | {100 * np.mean(eb > 2):.1f} % |",
    ]


def main(argv: list[str] | None = None) -> int:
    ap = bench_parser(__doc__)
    ap.add_argument("--quick", action="store_true", help="60-frame sequences (smoke test)")
    ap.add_argument(
        "--out", default=str(Path(__file__).parent / "results" / "vo.md"), help="file for --write"
    )
    ap.add_argument("--rigs", default="kitti_like,wvga", help="rigs, comma-separated")
    ap.add_argument("--no-hard", action="store_true", help="skip the hard-condition runs")
    args = ap.parse_args(argv)
    max_frames = 60 if args.quick else None
    rigs = {"kitti_like": kitti_like_rig(), "wvga": wvga_rig()}
    paths = {"straight": path_straight(), "curved": path_curved(), "loop": path_loop()}
    clean = SequenceSpec(step=1.0, dt=0.1, noise_sigma=1.0, max_frames=max_frames)
    hard = SequenceSpec(
        step=1.0, dt=0.1, noise_sigma=4.0, exposure_jitter=0.3, blur_fraction=0.05,
        seed=7, max_frames=max_frames,
    )  # fmt: skip
    acc, hard_rows, moving, speed = [], [], [], []
    render_total = 0.0
    t_start = time.perf_counter()
    for rname in progress(args.rigs.split(","), desc="rigs"):
        rig = rigs[rname]
        for pname, path in paths.items():
            o, b, rs = run_sequence(rig, path, clean)
            render_total += rs
            acc.append((rname, pname, o, b))
            if pname == "straight":
                speed.append((rname, o, b))
            print(accuracy_table([acc[-1]])[-1], flush=True)
        for pname in () if args.no_hard else ("curved", "loop"):
            o, b, rs = run_sequence(
                rig, paths[pname], hard, low_texture=(150.0, 190.0), seed=3,
                variants={"planar": VARIANTS["planar"]},
            )  # fmt: skip
            render_total += rs
            hard_rows.append((rname, pname + " (hard)", o, b))
            print(accuracy_table([hard_rows[-1]])[-1], flush=True)
        for mname, rms in CAR_MOTION.items():
            spec = SequenceSpec(
                step=1.0, dt=0.1, noise_sigma=1.0, max_frames=max_frames, motion_rms=rms
            )
            o, b, rs = run_sequence(
                rig, paths["curved"], spec, variants={"planar": VARIANTS["planar"]}
            )  # fmt: skip
            render_total += rs
            moving.append((rname, f"curved ({mname})", o, b))
            print(accuracy_table([moving[-1]])[-1], flush=True)
    real_table, real_targets = real_tracks()
    print("\n".join(real_table), flush=True)
    lines = [
        "# Stereo visual odometry benchmark (`frontend_vo`)",
        "",
        "Produced by `python -m bench.vo`" + (" --quick" if args.quick else "") + ", one core.",
        "",
        "Metrics: `t_rel` and `r_rel` are KITTI-style mean errors over all sub-segments of "
        "100, 200 and 300 m (translation in % of the segment, heading in deg per 100 m); "
        "`end` is the final position error over the distance travelled; ATE is the position "
        "RMSE after a rigid SE(2) alignment. Ours (6-DOF motion, `frontend_vo.motion6`) and the "
        "level solver are evaluated at their keyframes, the baseline at every frame. A session "
        "restart (lost "
        "track) is anchored at the ground truth of its first keyframe, and so is each bridged "
        "keyframe (a short loss bridged by constant velocity: a prediction whose inflated "
        "covariance enters NEES/3, not measured drift).",
        "",
        "## Drift on rendered sequences (clean: sensor noise 1 grey level)",
        "",
        *accuracy_table(acc),
        "",
        "## Hard conditions",
        "",
        "Exposure gain drawn independently per camera and frame in +-30 %, sensor noise "
        "sigma = 4 grey levels, 5 % of frames motion-blurred (21 px), and a 40 m stretch "
        "(150-190 m) without façades over a nearly uniform road.",
        "",
        *accuracy_table(hard_rows),
        "",
        "## A body that pitches, rolls and bounces",
        "",
        "The curved sequence with the body's height, pitch and roll changing from frame to "
        "frame by a car's measured RMS (0.5 cm, 0.17 deg, 0.20 deg; `SequenceSpec.motion_rms`, "
        "a mean-reverting random walk) and twice that. Ours is the default 6-DOF motion; the "
        '`planar` column is the level 3-DOF solver (`VOConfig(motion="planar")`) on the same '
        "frames.",
        "",
        *accuracy_table(moving),
        "",
        "## Real stereo feature tracks (GTSAM's KITTI sequences, the features path)",
        "",
        "The stereo feature tracks GTSAM ships (`Data/VO_stereo_factors*.txt` with "
        "`VO_calibration*.txt`: a car in a city street, KITTI rig; `00` is 10 Hz for its "
        "first 94 frames and 5 Hz after) fed to `StereoVO.track_features` as per-frame "
        "`(track id, u_L, u_R, v)` rows. There is no ground truth: the reference is GTSAM's "
        "full stereo bundle adjustment of the same measurements (`GenericStereoFactor3D`, "
        "Huber, every pose and landmark, Levenberg-Marquardt from the files' poses; "
        "`frontend_vo.stereo_tracks`), computed in this run, its planar projection compared "
        "at our keyframes. Segment errors over 50 and 100 m (the sequences are 23-115 m). "
        "The baseline is `cv2.solvePnPRansac` frame to frame on the same tracks; `planar` the "
        "level 3-DOF solver. Frames/s here exclude image work (the tracks are given).",
        "",
        *real_table,
        "",
        "## Stereo matching on the Middlebury motorcycle pair (`skimage.data.stereo_motorcycle`)",
        "",
        *middlebury(),
        "",
        "## Speed (one core, straight sequence, mean over all frames)",
        "",
        *speed_table(speed),
        "",
        "## Targets",
        "",
        *target_lines(acc, hard_rows, speed),
        *real_targets,
        "",
        "Robust scale and window length. The two-view motion and the sliding window weight "
        "the reprojection residuals at their own robust scale (median residual norm / 1.5382) "
        "under a Cauchy kernel. KLT errors on these images are heavy-tailed (0.1-0.4 px "
        "typically, with a tail of 0.5-2 px from patches tracked across perspective changes) "
        "and the residual scale is 2-3 times below the rig's nominal `pixel_sigma` of 0.5 px, "
        "so a Huber kernel at the nominal scale (as before) left that tail at full weight; "
        "that tail was the main source of the keyframe heading random walk, with or without "
        "the window. The window holds 3 keyframes: a track chained frame to frame by KLT "
        "drifts (in a diagnostic run against the rendered ground truth, the error of one "
        "track between keyframes k and k+n grew from 0.20 px at n = 1 to 0.45 px at n = 6), "
        "so observations of one track several keyframes apart are not independent "
        "measurements of one fixed point, as the bundle adjustment assumes. The window "
        "length matters less than the kernel: no variant is best on every sequence "
        "(`planar no-window` and `planar 6-kf window` columns: the level front end without the "
        "window and with the previous 6-keyframe window); 3 keyframes "
        "gave the largest worst-case margin over the baseline and the cheapest window.",
        "",
        "The speed figures were taken on a machine shared with other jobs; both methods ran "
        "interleaved in one process, so the ratio is the robust figure.",
        "",
        f"Total wall time {time.perf_counter() - t_start:.0f} s, of which rendering "
        f"{render_total:.0f} s.",
        "",
    ]
    write_result(args.out, "\n".join(lines), args.write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
