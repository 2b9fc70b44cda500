"""The command line: outputs that follow INTERFACE.md, and one-line errors with exit status 2."""

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import numpy_oracle
import pytest
from props_support import assert_user_error, cli

import jaxcal

ROOT = Path(__file__).resolve().parents[1]
PUMA = str(ROOT / "configs" / "puma560.toml")


def test_identifiable_json_keys(capsys):
    code, out, _ = cli(*["identifiable", PUMA, "--method", "position", "--json"])
    assert code == 0
    doc = json.loads(out)
    for key in (
        "method",
        "parameters",
        "identifiable",
        "non_identifiable",
        "rank",
        "regrouping",
        "condition_number",
    ):
        assert key in doc
    robot = jaxcal.load_robot(PUMA)
    assert doc["parameters"] == list(robot.parameter_names)
    assert doc["rank"] == len(doc["identifiable"])
    assert set(doc["identifiable"]) | set(doc["non_identifiable"]) == set(doc["parameters"])


def test_simulate_then_calibrate_position(tmp_path, capsys):
    data, truth = tmp_path / "pos.csv", tmp_path / "true.toml"
    code, _, err = cli(
        *[
            "simulate",
            PUMA,
            "--method",
            "position",
            "--configs",
            60,
            "--out",
            data,
            "--truth",
            truth,
            "--error-scale",
            "0.005",
            "--seed",
            3,
        ]
    )
    assert code == 0, err
    cal, report = tmp_path / "cal.toml", tmp_path / "report.json"
    code, _, err = cli(
        *["calibrate", PUMA, data, "--method", "position", "--out", cal, "--report", report]
    )
    assert code == 0, err
    doc = json.loads(report.read_text())
    for key in (
        "method",
        "solver",
        "status",
        "iterations",
        "rms_before",
        "rms_after",
        "identified",
        "non_identifiable",
        "planes",
    ):
        assert key in doc
    assert doc["status"] == "converged"
    for entry in doc["identified"].values():
        assert set(entry) >= {"nominal", "estimate", "std"}
    # Outputs are readable as any new file would be (0o666 less the umask), not private to
    # the writer as the atomic write's temporary file is.
    mask = os.umask(0o022)
    os.umask(mask)
    for path in (data, truth, cal, report):
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask, path
    # Held-out positions of the written robot, by the NumPy oracle, against the truth file.
    calibrated, real = jaxcal.load_robot(cal), jaxcal.load_robot(truth)
    rng = np.random.default_rng(0)
    types = real.structure.joint_types
    for q in rng.uniform(-2, 2, size=(20, 6)):
        a = numpy_oracle.dgm_one(calibrated.as_dict(), types, q)[:3, 3]
        b = numpy_oracle.dgm_one(real.as_dict(), types, q)[:3, 3]
        assert np.abs(a - b).max() < 1e-9


def test_simulate_and_calibrate_plane_known_with_negative_coefficients(tmp_path, capsys):
    data, truth = tmp_path / "touch.csv", tmp_path / "true.toml"
    plane = "--plane=0.3,0.2,-1.5"
    code, _, err = cli(
        *[
            "simulate",
            PUMA,
            "--method",
            "plane-known",
            "--configs",
            60,
            "--out",
            data,
            "--truth",
            truth,
            plane,
            "--seed",
            4,
        ]
    )
    assert code == 0, err
    cal, report = tmp_path / "cal.toml", tmp_path / "r.json"
    code, out, err = cli(
        *[
            "calibrate",
            PUMA,
            data,
            "--method",
            "plane-known",
            plane,
            "--out",
            cal,
            "--report",
            report,
        ]
    )
    assert code == 0, err
    doc = json.loads(report.read_text())
    assert doc["planes"][0]["a"] == pytest.approx(0.3)
    assert doc["status"] == "converged" and doc["rms_after"] < 1e-12


def test_paper_example_runs(capsys):
    code, out, _ = cli(*["paper-example"])
    assert code == 0
    assert "unknown plane coefficients plane0.a, plane0.b, plane0.c: identifiable" in out


@pytest.fixture
def inputs(tmp_path):
    robot = tmp_path / "robot.toml"
    shutil.copy(PUMA, robot)
    data = tmp_path / "data.csv"
    rows = ["q1,q2,q3,q4,q5,q6,x,y,z"]
    rng = np.random.default_rng(1)
    for q in rng.uniform(-1, 1, size=(40, 6)):
        rows.append(",".join(str(v) for v in list(q) + [0.1, 0.2, 0.3]))
    data.write_text("\n".join(rows) + "\n")
    return robot, data


def _mutate(path: Path, old: str, new: str) -> Path:
    """Replace the first occurrence of ``old`` on a line that is not a comment."""
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if old in line and not line.lstrip().startswith("#"):
            lines[i] = line.replace(old, new, 1)
            path.write_text("\n".join(lines) + "\n")
            return path
    raise AssertionError(f"{old!r} not in {path}")


def _rewrite(path: Path, row: str) -> Path:
    path.write_text("q1,q2,q3,q4,q5,q6,x,y,z\n" + (row + "\n") * 40)
    return path


CASES = {
    "missing robot": (lambda r, d: ["calibrate", r.parent / "nope.toml", d], "not found"),
    "missing data": (lambda r, d: ["calibrate", r, d.parent / "nope.csv"], "not found"),
    "toml syntax": (lambda r, d: ["calibrate", _mutate(r, "[base]", "[base"), d], "TOML"),
    "misspelt key": (
        lambda r, d: ["calibrate", _mutate(r, "alpha = 5.0", "alpah = 5.0"), d],
        "did you mean 'alpha'",
    ),
    "joint type": (
        lambda r, d: ["calibrate", _mutate(r, '"revolute"', '"revolut"'), d],
        "did you mean 'revolute'",
    ),
    "column count": (
        lambda r, d: ["calibrate", r, _mutate(d, "q6,x", "x")],
        "missing column",
    ),
    "nan": (lambda r, d: ["calibrate", r, _mutate(d, "0.1,0.2,0.3", "nan,0.2,0.3")], "finite"),
    "text": (lambda r, d: ["calibrate", r, _mutate(d, "0.1,0.2,0.3", "abc,0.2,0.3")], "abc"),
    "short row": (lambda r, d: ["calibrate", r, _mutate(d, "0.1,0.2,0.3", "0.1,0.2")], "values"),
    "unknown column": (
        lambda r, d: ["calibrate", r, _mutate(d, "q6,x,y,z", "q6,x,y,zz")],
        "did you mean 'z'",
    ),
    "degrees as radians": (
        lambda r, d: ["calibrate", r, _rewrite(d, "90,0,0,0,0,0,1,1,1")],
        "--joint-unit deg",
    ),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_user_mistakes_are_one_line_and_exit_2(case, inputs, tmp_path, capsys):
    robot, data = inputs
    build, fragment = CASES[case]
    argv = build(robot, data)
    before = {p: p.read_bytes() for p in (robot, data) if p.exists()}
    code, _, err = cli(*argv + ["--method", "position", "--out", tmp_path / "out.toml"])
    assert_user_error(code, err, fragment)
    assert {p: p.read_bytes() for p in before} == before
    assert not (tmp_path / "out.toml").exists()


def test_unknown_method_and_solver(inputs, tmp_path, capsys):
    robot, data = inputs
    code, _, err = cli(
        *["calibrate", robot, data, "--method", "plane", "--out", tmp_path / "o.toml"]
    )
    assert_user_error(code, err, "method")
    code, _, err = cli(
        *[
            "calibrate",
            robot,
            data,
            "--method",
            "position",
            "--solver",
            "bfgs",
            "--out",
            tmp_path / "o.toml",
        ]
    )
    assert_user_error(code, err, "solver")


def test_too_few_configurations(inputs, tmp_path, capsys):
    robot, data = inputs
    lines = data.read_text().splitlines()
    data.write_text("\n".join(lines[:6]) + "\n")
    code, _, err = cli(
        *["calibrate", robot, data, "--method", "position", "--out", tmp_path / "o.toml"]
    )
    assert_user_error(code, err, "too few measurements")


def test_degenerate_plane(inputs, tmp_path, capsys):
    robot, _ = inputs
    code, _, err = cli(
        *[
            "simulate",
            robot,
            "--method",
            "plane-known",
            "--configs",
            10,
            "--out",
            tmp_path / "d.csv",
            "--truth",
            tmp_path / "t.toml",
            "--plane",
            "0,0,0",
        ]
    )
    assert_user_error(code, err, "degenerate")


def test_outputs_never_overwrite_inputs_or_existing_files(inputs, tmp_path, capsys):
    robot, data = inputs
    original = data.read_bytes()
    code, _, err = cli(*["calibrate", robot, data, "--method", "position", "--out", data])
    assert_user_error(code, err, "input")
    assert data.read_bytes() == original
    existing = tmp_path / "existing.toml"
    existing.write_text("keep me")
    code, _, err = cli(*["calibrate", robot, data, "--method", "position", "--out", existing])
    assert_user_error(code, err, "--force")
    assert existing.read_text() == "keep me"


def test_console_script_exit_status():
    script = Path(sys.executable).parent / "jaxcal"
    done = subprocess.run(
        [str(script), "identifiable", "no-such.toml", "--method", "position"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    assert done.stderr.strip().startswith("jaxcal: error:")
    assert "Traceback" not in done.stderr
