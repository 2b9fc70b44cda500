"""Monte Carlo sweeps: outputs, determinism, resumption, and the same numbers on 1 or 2 devices."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest
from small_study import study_text

from jaxcal._sweep import load_study, run_study

ROOT = Path(__file__).resolve().parents[1]


def _study(tmp_path, chunk=2, name="study.toml", strategy="plain"):
    path = tmp_path / name
    path.write_text(study_text(chunk=chunk, strategy=strategy))
    return path


def _rows(folder):
    with open(folder / "trials.csv", newline="") as handle:
        return list(csv.DictReader(handle))


NUMBERS = ("initial_error_median_m", "final_rms_m", "base_error_max", "z_rms", "shape_error_m")


def assert_same_rows(one, two):
    """Same trials, same outcomes, numbers equal to rounding (a different batch size may sum
    in another order, and solutions agree to the solver tolerance)."""
    assert len(one) == len(two)
    for a, b in zip(one, two, strict=True):
        for key in a:
            if key in NUMBERS:
                assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-4, abs=1e-9), key
            elif key != "iterations":
                assert a[key] == b[key], key


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    out = tmp / "out"
    summary = run_study(load_study(_study(tmp)), out, quiet=True)
    return tmp, out, summary


def test_outputs_and_summary_keys(first_run):
    _, out, summary = first_run
    for name in (
        "trials.csv",
        "summary.json",
        "convergence.png",
        "accuracy_noise.png",
        "accuracy_configs.png",
    ):
        assert (out / name).exists(), name
    assert len(_rows(out)) == 2 * 4
    cells = json.loads((out / "summary.json").read_text())
    assert len(cells) == 2
    for cell in cells:
        for key in (
            "method",
            "solver",
            "error_level",
            "n_configs",
            "noise",
            "trials",
            "converged_rate",
            "initial_error_median_m",
            "final_rms_median_m",
            "std_ratio",
        ):
            assert key in cell
        # 2 mm / 2 mrad errors with realistic noise: every trial must converge, to the noise.
        assert cell["converged_rate"] == 1.0
        assert cell["final_rms_median_m"] < 1e-4
        assert 0.001 < cell["initial_error_median_m"] < 0.05
    assert summary == cells


def test_robust_strategy_in_the_traced_trial(tmp_path):
    """The default strategy of a study (the robust planar solve, `_basin`, inside the traced
    trial): trials from the nominal's neighbourhood converge to the noise with the plain pass
    kept, and the shape check passes."""
    path = _study(tmp_path, strategy="robust")
    path.write_text(
        path.read_text()
        .replace('"plane-known", "position"', '"plane-known"')
        .replace("trials = 4", "trials = 2")
    )
    study = load_study(path)
    assert study.strategy == "robust"
    (cell,) = run_study(study, tmp_path / "out", quiet=True)
    assert cell["converged_rate"] == 1.0 and cell["final_rms_median_m"] < 1e-4
    rows = _rows(tmp_path / "out")
    assert all(float(r["shape_error_m"]) < 1e-3 for r in rows)


def test_chunking_and_resuming_give_the_same_rows(first_run, tmp_path):
    tmp, out, _ = first_run
    reference = _rows(out)
    other = tmp_path / "chunks"
    run_study(load_study(_study(tmp_path, chunk=3)), other, quiet=True)
    assert_same_rows(_rows(other), reference)
    # Interrupted after some trials: the rerun keeps them and recomputes the rest identically.
    lines = (other / "trials.csv").read_text().splitlines()
    (other / "trials.csv").write_text("\n".join(lines[:4]) + "\n")
    run_study(load_study(_study(tmp_path, chunk=3)), other, quiet=True)
    assert_same_rows(_rows(other), reference)


def test_other_study_in_the_same_folder_is_refused(first_run, tmp_path):
    _, out, _ = first_run
    path = tmp_path / "other.toml"
    path.write_text(_study(tmp_path).read_text().replace("seed = 3", "seed = 4"))
    with pytest.raises(ValueError, match="another study"):
        run_study(load_study(path), out, quiet=True)


def test_two_host_devices_give_the_same_numbers(first_run, tmp_path):
    """The study of this process (one device per core, `configure_runtime`) rerun on another
    number of host devices: 1 where this process has several, else 2."""
    tmp, out, _ = first_run
    other = 1 if len(jax.devices()) > 1 else 2
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={other}")
    target = tmp_path / "two"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxcal.cli",
            "sweep",
            str(_study(tmp_path)),
            "--out",
            str(target),
            "--quiet",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    assert f"on {other} device(s)" in done.stdout
    assert_same_rows(_rows(out), _rows(target))


def test_a_robot_edited_between_runs_is_not_mixed(tmp_path):
    """The resume digest covers the robot file: results of the old robot are refused."""
    robot = tmp_path / "robot.toml"
    robot.write_text((ROOT / "configs" / "puma560.toml").read_text())
    study = tmp_path / "study.toml"
    text = study_text(robot=robot).replace('"plane-known", "position"', '"position"')
    study.write_text(text.replace("trials = 4", "trials = 2"))
    out = tmp_path / "out"
    run_study(load_study(study), out, quiet=True)
    robot.write_text(robot.read_text().replace("r = 0.30", "r = 0.31", 1))
    with pytest.raises(ValueError, match="another study or robot file"):
        run_study(load_study(study), out, quiet=True)
