"""Command line: stereo VO over an image folder or a KITTI-style sequence, TUM poses out.

Usage::

    python -m singlelink.frontend_vo SEQUENCE --rig rig.yaml [--out poses.tum] [--dt 0.1]
        [--max-frames N]

``SEQUENCE`` is either

* a KITTI-style sequence: ``image_0/`` (left) and ``image_1/`` (right) grey images, or
  ``image_2/`` and ``image_3/`` colour ones, with optional ``times.txt`` (one time in s per
  line); or
* an image folder with ``left/`` and ``right/`` sub-folders holding rectified images with the
  same file names, optional ``times.txt``.

Without ``times.txt``, frame i is at ``i * dt`` seconds. The output is TUM trajectory format
(``t x y z qx qy qz qw``, one keyframe per line, metres, quaternion of the yaw about z) in each
session's navigation frame N; a line ``# session k`` starts every session (after a lost track).
A summary goes to stderr. Exit status 0 on success, 2 on bad input.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from singlelink.factors import trajectory_io

from .rig import StereoRig
from .vo import StereoVO, TrackStatus

__all__ = ["main", "find_stereo_pairs", "write_tum"]

_EXT = {".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff"}


def find_stereo_pairs(root: str | Path) -> tuple[list[Path], list[Path], np.ndarray | None]:
    """Left/right image paths (sorted, paired by file name) and the times if ``times.txt``."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root} is not a directory")
    for lname, rname in (("image_0", "image_1"), ("image_2", "image_3"), ("left", "right")):
        ld, rd = root / lname, root / rname
        if ld.is_dir() and rd.is_dir():
            break
    else:
        raise ValueError(
            f"{root}: expected sub-folders image_0/ and image_1/ (KITTI) or left/ and right/"
        )
    lefts = sorted(p for p in ld.iterdir() if p.suffix.lower() in _EXT)
    rights = {p.name: p for p in rd.iterdir() if p.suffix.lower() in _EXT}
    missing = [p.name for p in lefts if p.name not in rights]
    if missing:
        raise ValueError(f"{len(missing)} left images have no right image, e.g. {missing[0]}")
    if not lefts:
        raise ValueError(f"no images in {ld}")
    times = None
    tf = root / "times.txt"
    if tf.exists():
        times = np.loadtxt(tf, ndmin=1, usecols=0)
        if len(times) != len(lefts):
            raise ValueError(f"times.txt has {len(times)} lines for {len(lefts)} image pairs")
    return lefts, [rights[p.name] for p in lefts], times


def write_tum(vo: StereoVO, out) -> int:
    """Write ``vo.keyframes`` in TUM format to a text stream; returns the number of poses."""
    for session, group in itertools.groupby(vo.keyframes, key=lambda kf: kf.session):
        kfs = list(group)
        times, poses = [kf.t for kf in kfs], [kf.pose_n for kf in kfs]
        trajectory_io.write_tum(out, times, poses, header=f"session {session}")
    return len(vo.keyframes)


def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot read image {path}")
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    return img


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    ap = argparse.ArgumentParser(
        prog="python -m singlelink.frontend_vo",
        description="Planar stereo visual odometry (TUM poses out)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("sequence", help="KITTI-style sequence or folder with left/ and right/")
    ap.add_argument("--rig", required=True, help="rig calibration (YAML or JSON)")
    ap.add_argument("--out", default="-", help="TUM output file ('-' = stdout)")
    ap.add_argument("--dt", type=float, default=0.1, help="frame period (s) without times.txt")
    ap.add_argument(
        "--max-frames", type=int, default=None, help="stop after this many frames (None: all)"
    )
    args = ap.parse_args(argv)
    try:
        rig = StereoRig.load(args.rig)
        lefts, rights, times = find_stereo_pairs(args.sequence)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    vo = StereoVO(rig)
    n = len(lefts) if args.max_frames is None else min(len(lefts), args.max_frames)
    lost = skipped = 0
    # a progress bar on a terminal only (disable=None), on stderr beside the summary
    for i in tqdm(range(n), desc="VO", unit="frame", disable=None, file=sys.stderr):
        t = float(times[i]) if times is not None else i * args.dt
        try:
            res = vo.track(_read(lefts[i]), _read(rights[i]), t)
        except ValueError as exc:
            print(f"error: frame {i} ({lefts[i].name}): {exc}", file=sys.stderr)
            return 2
        if res.status is TrackStatus.LOST:
            lost += 1
            tqdm.write(f"frame {i}: lost: {res.reason}", file=sys.stderr)
        elif res.status is TrackStatus.SKIPPED:
            skipped += 1
    if args.out == "-":
        k = write_tum(vo, sys.stdout)
    else:
        with open(args.out, "w") as fh:
            k = write_tum(vo, fh)
    print(
        f"{n} frames, {k} keyframes, {vo.session + 1} sessions, {skipped} skipped, {lost} lost",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
