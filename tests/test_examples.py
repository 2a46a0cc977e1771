"""The scripts in examples/ run and find what they claim."""

from __future__ import annotations

import runpy
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_single_link_drive_locates_both_stations(capsys) -> None:
    module = runpy.run_path(str(EXAMPLES / "single_link_drive.py"))
    module["main"](["--seed", "3"])
    lines = capsys.readouterr().out.splitlines()
    rows = {line.split()[0]: line.split() for line in lines[2:]}
    assert set(rows) == {"A", "B"}
    for row in rows.values():
        error, sigma = float(row[-2]), float(row[-1])
        assert error < 0.5  # metres; the drive's VO drifts a few centimetres
        assert sigma > 0.0
