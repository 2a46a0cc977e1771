"""Every runnable bench answers ``--help`` without running anything or writing a file."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: what the benches write with ``--write``: nothing of it may change on ``--help``
WRITTEN = (ROOT / "bench" / "results", ROOT / "docs")


def _runnable() -> list[str]:
    found = []
    for path in sorted((ROOT / "bench").glob("*.py")):
        text = path.read_text()
        if re.search(r'^if __name__ == "__main__":', text, re.M) or re.search(
            r"^def main\(", text, re.M
        ):
            found.append(path.stem)
    return found


def _snapshot() -> dict[str, tuple[int, int]]:
    return {
        str(p.relative_to(ROOT)): (p.stat().st_mtime_ns, p.stat().st_size)
        for top in WRITTEN
        if top.exists()
        for p in top.rglob("*")
        if p.is_file()
    }


BENCHES = _runnable()


def test_benches_found() -> None:
    assert {"plaza", "fig10", "factors", "longdrive", "service"} <= set(BENCHES)
    assert "cli" not in BENCHES and "__init__" not in BENCHES


@pytest.mark.parametrize("name", BENCHES)
def test_help_runs_nothing(name: str) -> None:
    before = _snapshot()
    proc = subprocess.run(
        [sys.executable, "-m", f"bench.{name}", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"usage: python -m bench.{name}"), proc.stdout[:200]
    assert "--write" in proc.stdout
    assert _snapshot() == before, "--help wrote files"
