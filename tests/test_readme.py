"""The ```python examples of the README and of docs/*.md run as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```python\n(.*?)^```", flags=re.S | re.M)


def _blocks() -> list[tuple[Path, int, str]]:
    out = []
    for path in DOCUMENTS:
        for i, code in enumerate(FENCE.findall(path.read_text(encoding="utf-8"))):
            out.append((path, i, code))
    return out


BLOCKS = _blocks()


@pytest.mark.parametrize(
    ("path", "code"),
    [(p, c) for p, _, c in BLOCKS],
    ids=[f"{p.relative_to(ROOT)}-block{i}" for p, i, _ in BLOCKS],
)
def test_example_runs(
    path: Path, code: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # examples that write files write them here
    exec(compile(code, str(path), "exec"), {"__name__": "readme"})


def test_readme_has_examples() -> None:
    assert any(p.name == "README.md" for p, _, _ in BLOCKS)
