"""python -m singlelink.frontend_vo on an image folder and a KITTI-style sequence."""

import cv2
import numpy as np
import pytest

pytest.importorskip("skimage")

from singlelink.frontend_vo.cli import find_stereo_pairs, main  # noqa: E402
from singlelink.frontend_vo.render import (  # noqa: E402
    SequenceSpec,
    build_street_scene,
    path_straight,
    render_sequence,
)
from singlelink.frontend_vo.rig import wvga_rig  # noqa: E402

RIG = wvga_rig().scaled(0.5)


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    root = tmp_path_factory.mktemp("seq")
    path = path_straight(length=8.0)
    frames = list(
        render_sequence(build_street_scene(path, seed=4), RIG, path, SequenceSpec(step=0.5))
    )
    (root / "image_0").mkdir()
    (root / "image_1").mkdir()
    for f in frames:
        cv2.imwrite(str(root / "image_0" / f"{f.index:06d}.png"), f.left)
        cv2.imwrite(str(root / "image_1" / f"{f.index:06d}.png"), f.right)
    (root / "times.txt").write_text("".join(f"{f.t:.3f}\n" for f in frames))
    RIG.save(root / "rig.yaml")
    return root, frames


def test_cli_kitti_layout_writes_tum(sequence, capsys):
    root, frames = sequence
    out = root / "poses.tum"
    assert main([str(root), "--rig", str(root / "rig.yaml"), "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "# session 0"
    rows = np.array([[float(v) for v in ln.split()] for ln in lines[1:]])
    assert rows.shape[1] == 8 and len(rows) >= 2
    assert rows[0, 1:].tolist() == [0, 0, 0, 0, 0, 0, 1]
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-6)
    # Straight 8 m drive along x; allow the drift of a half-resolution rig.
    assert abs(rows[-1, 1] - frames[int(round(rows[-1, 0] / 0.1))].pose[0]) < 0.2
    assert "sessions" in capsys.readouterr().err


def test_cli_left_right_folder_and_errors(sequence, tmp_path, capsys):
    root, _ = sequence
    (tmp_path / "left").mkdir()
    (tmp_path / "right").mkdir()
    for p in sorted((root / "image_0").iterdir())[:3]:
        (tmp_path / "left" / p.name).write_bytes(p.read_bytes())
        (tmp_path / "right" / p.name).write_bytes((root / "image_1" / p.name).read_bytes())
    lefts, rights, times = find_stereo_pairs(tmp_path)
    assert len(lefts) == len(rights) == 3 and times is None
    assert main([str(tmp_path), "--rig", str(root / "rig.yaml"), "--out", str(tmp_path / "o")]) == 0
    assert main([str(tmp_path / "left"), "--rig", str(root / "rig.yaml")]) == 2
    assert "expected sub-folders" in capsys.readouterr().err
