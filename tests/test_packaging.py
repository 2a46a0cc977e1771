"""The built wheel installs under the ``singlelink`` namespace only, next to a user's own ``app``
package, and its CLI and library work from there."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("app", "factors", "frontend_vo")


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_package_folder_is_listed_under_the_namespace() -> None:
    setup = _pyproject()["tool"]["setuptools"]
    assert setup["package-dir"] == {f"singlelink.{f}": f for f in FOLDERS}
    found = {
        "singlelink." + ".".join(init.parent.relative_to(ROOT).parts)
        for folder in FOLDERS
        for init in (ROOT / folder).rglob("__init__.py")
    }
    assert set(setup["packages"]) == found


def _run(cmd: list[str], cwd: Path, **kw) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, **kw)
    assert out.returncode == 0, f"{cmd}\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
    return out


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    dist = tmp_path_factory.mktemp("dist")
    pip = [sys.executable, "-m", "pip"]
    _run([*pip, "wheel", "-q", "--no-deps", "-w", str(dist), str(ROOT)], ROOT)
    (path,) = dist.glob("singlelink-*.whl")
    return path


def test_the_wheel_holds_only_the_namespace(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"singlelink"}
    for folder in FOLDERS:
        assert f"singlelink/{folder}/py.typed" in names
    assert "singlelink/app/migrations/script.py.mako" in names
    ui = {f"singlelink/app/ui/{p.name}" for p in (ROOT / "app" / "ui").iterdir() if p.is_file()}
    assert {"singlelink/app/ui/index.html", "singlelink/app/ui/ui.js"} <= ui <= set(names)
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    sources = {
        "singlelink/" + p.relative_to(ROOT).as_posix()
        for f in FOLDERS
        for p in (ROOT / f).rglob("*.py")
        if "__pycache__" not in p.parts
    }
    assert sources <= set(names)


def test_installed_next_to_a_users_app_package(wheel: Path, tmp_path: Path) -> None:
    """A fresh environment, in a project whose own ``app`` package shadows nothing of ours."""
    project = tmp_path / "project"
    (project / "app").mkdir(parents=True)
    (project / "app" / "__init__.py").write_text('WHO = "the user\'s app"\n')
    (project / "app" / "main.py").write_text("raise SystemExit('the user app was imported')\n")
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], project)
    py, bin_ = venv / "bin" / "python", venv / "bin"
    _run([str(py), "-m", "pip", "install", "-q", str(wheel)], project, timeout=1200)

    version = _run([str(bin_ / "singlelink"), "--version"], project).stdout
    assert version.startswith("singlelink ")
    _run([str(bin_ / "singlelink"), "openapi", "--output", "spec.json"], project)
    assert '"openapi"' in (project / "spec.json").read_text()
    check = (
        "import importlib.util, gtsam, app\n"
        'assert app.WHO == "the user\'s app"\n'
        "for name in ('factors', 'frontend_vo'):\n"
        "    assert importlib.util.find_spec(name) is None, name\n"
        "from singlelink.factors import FactorGraph, SingleRangeFactor, optimize\n"
        "g = FactorGraph()\n"
        "g.add(SingleRangeFactor(1, (3.0, 4.0), 5.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))\n"
        "g.add(gtsam.PriorFactorPose2(1, gtsam.Pose2(), gtsam.noiseModel.Unit.Create(3)))\n"
        "v = gtsam.Values(); v.insert(1, gtsam.Pose2(0.1, 0.0, 0.0))\n"
        "print(optimize(g, v).error)\n"
    )
    assert float(_run([str(py), "-c", check], project).stdout) < 1e-6
    demo = _run([str(bin_ / "singlelink"), "demo"], project, timeout=300).stdout
    assert "resolved" in demo
    _run([str(py), "-m", "singlelink.frontend_vo", "--help"], project)
