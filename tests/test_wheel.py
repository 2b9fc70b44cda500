"""A wheel built from the checkout runs `jaxcal demo` and `jaxcal paper-example` from a folder
that is not the checkout: the bundled robots and data travel as package data."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(tmp / "dist"), str(ROOT)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert built.returncode == 0, built.stderr
    (wheel,) = (tmp / "dist").glob("jaxcal-*.whl")
    target = tmp / "site"
    done = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target),
         str(wheel)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return wheel, target, tmp


def _jaxcal(args, target: Path, cwd: Path):
    # PYTHONPATH puts the installed wheel ahead of the editable checkout on sys.path.
    env = dict(os.environ, PYTHONPATH=str(target), JAXCAL_CACHE_DIR="off")
    return subprocess.run(
        [sys.executable, "-m", "jaxcal.cli", *args],
        capture_output=True, text=True, cwd=cwd, env=env, timeout=600,
    )  # fmt: skip


def test_wheel_holds_the_bundled_files(installed):
    wheel, _, _ = installed
    names = zipfile.ZipFile(wheel).namelist()
    for robot in ("puma560", "rx90", "stanford", "iiwa7"):
        assert f"jaxcal/robots/{robot}.toml" in names


def test_installed_wheel_runs_the_paper_example_and_the_demo(installed):
    _, target, tmp = installed
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    where = _jaxcal(["--help"], target, elsewhere)
    assert where.returncode == 0, where.stderr
    probe = subprocess.run(
        [sys.executable, "-c", "import jaxcal; print(jaxcal.__file__)"],
        capture_output=True, text=True, cwd=elsewhere,
        env=dict(os.environ, PYTHONPATH=str(target)),
    )  # fmt: skip
    assert probe.stdout.strip().startswith(str(target)), probe.stdout
    paper = _jaxcal(["paper-example"], target, elsewhere)
    assert paper.returncode == 0, paper.stderr
    assert "count" in paper.stdout and "known plane" in paper.stdout
    demo = _jaxcal(["demo", "--out", str(elsewhere / "out")], target, elsewhere)
    assert demo.returncode == 0, demo.stderr
    assert "converged" in demo.stdout
    assert (elsewhere / "out" / "demo_residuals.png").exists()
