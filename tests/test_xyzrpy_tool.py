"""Tools as xyz/rpy frames for pose data: a KK tool frame on the last joint's axis (alpha = 0,
the usual flange tool) cannot tilt about y_n or move along y_n (theta_n, gamma and theta are
one rotation there, r_n, b and r one translation), so a real tool a few milliradians off
cannot be fitted from poses; `calibrate` also fits the tools as xyz/rpy frames in frame n
and keeps them where the data need them. Judged against the NumPy oracle's poses of the
robot that made the data, on configurations the calibration never saw."""

from __future__ import annotations

import json
import math

import numpy as np
import numpy_oracle as oracle
import pytest
from props_support import cli, with_values

import jaxcal
from jaxcal._calibrate import TOOL_SCORE_SCREEN, singular_pose_tools, tool_tilt_score
from jaxcal._robot import TOOL_LEVER_TOL, kk_tool_lever, with_point_tools, with_xyzrpy_tools
from jaxcal._simulate import ErrorScale, perturb
from jaxcal._so3 import log_so3


def _oracle_poses(robot, q) -> np.ndarray:
    """World-to-tool transforms (k, 4, 4) from the contract's products (`numpy_oracle`)."""
    return oracle.dgm(robot.as_dict(), robot.structure.joint_types, q)


def test_the_xyzrpy_tool_is_the_same_transform(puma, get_robot):
    q = np.random.default_rng(2).uniform(-1.0, 1.0, (5, 6))
    for robot in (puma, get_robot("synthetic_gains")):  # a KK tool, a general (gamma, b) one
        tilted = perturb(robot, ErrorScale(0.01, 0.2), np.random.default_rng(5))
        frames = with_xyzrpy_tools(tilted)
        assert frames.structure.tools[0].kind == "xyzrpy"
        q_robot = q[:, : robot.n_joints]
        np.testing.assert_allclose(
            _oracle_poses(frames, q_robot), _oracle_poses(tilted, q_robot), atol=1e-14
        )
        rotation, position = (np.asarray(a) for a in jaxcal.tool_frame(frames, q_robot))
        expected = _oracle_poses(tilted, q_robot)
        np.testing.assert_allclose(rotation, expected[:, :3, :3], atol=1e-14)
        np.testing.assert_allclose(position, expected[:, :3, 3], atol=1e-14)
        # The point form of an xyz/rpy tool is its xyz.
        points = with_point_tools(frames)
        np.testing.assert_allclose(
            np.asarray(jaxcal.terminal_point(points, q_robot)), expected[:, :3, 3], atol=1e-14
        )


def test_the_kk_tool_lever(puma, rx90):
    """Tool z along joint n's axis: singular (0), whatever d is (the PUMA's d7 = 5 cm);
    tilted 0.3 rad with an offset the frame moves every way; a point has no frame."""
    assert kk_tool_lever(rx90) == pytest.approx(0.0, abs=1e-9)
    assert kk_tool_lever(puma) == pytest.approx(0.0, abs=1e-9)
    assert kk_tool_lever(with_values(puma, alpha7=0.3)) > TOOL_LEVER_TOL
    assert kk_tool_lever(with_point_tools(puma)) == math.inf
    assert kk_tool_lever(with_xyzrpy_tools(puma)) == math.inf


@pytest.fixture(scope="module")
def tilted_tool(puma):
    """Pose data (60 configurations, 10 um / 10 urad noise) of a PUMA 0.5 mm / 0.5 mrad off
    nominal whose tool is also tilted 3 mrad about y6 and 2 mm off along y6; 40 other
    configurations with the oracle's poses of that robot."""
    rng = np.random.default_rng(4)
    real = with_xyzrpy_tools(perturb(puma, ErrorScale(5e-4, 5e-4), rng))
    v = real.as_dict()
    real = with_values(real, pitch7=v["pitch7"] + 0.003, y7=v["y7"] + 0.002)
    low, high = (np.asarray(b) for b in puma.joint_bounds())
    fit, held = rng.uniform(low, high, (60, 6)), rng.uniform(low, high, (40, 6))
    frames = _oracle_poses(real, fit)
    noise = rng.normal(0.0, 1e-5, (60, 6))
    poses = np.concatenate([frames[:, :3, 3], np.asarray(log_so3(frames[:, :3, :3]))], axis=1)
    return jaxcal.pose_term(puma, fit, poses + noise), held, _oracle_poses(real, held)


def _pose_errors(robot, held, truth) -> tuple[float, float]:
    """Largest position (m) and orientation (rad) error over the held-out configurations."""
    got = _oracle_poses(robot, held)
    position = np.linalg.norm(got[:, :3, 3] - truth[:, :3, 3], axis=1)
    relative = np.einsum("kji,kjl->kil", got[:, :3, :3], truth[:, :3, :3])
    angle = np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    return float(position.max()), float(angle.max())


def test_a_tilted_tool_is_calibrated_as_an_xyzrpy_frame(puma, tilted_tool):
    term, held, truth = tilted_tool
    assert singular_pose_tools(puma, (term,)) == (0,)
    result = jaxcal.calibrate(puma, term)
    assert result.status == "converged" and result.tool_form == "xyzrpy"
    assert result.robot.structure.tools[0].kind == "xyzrpy" and "xyz/rpy" in result.message
    position, angle = _pose_errors(result.robot, held, truth)
    assert position < 5e-5 and angle < 5e-5  # noise 1e-5
    # The file's KK tool cannot tilt about y6: it converges, the tilt's 3 mrad still off
    # (and 0.5 mm, where the arm's other parameters took up what they could).
    kk = jaxcal.calibrate(puma, term, regular_tools=False)
    assert kk.status == "converged" and kk.tool_form == "file"
    position, angle = _pose_errors(kk.robot, held, truth)
    assert position > 2e-4 and angle > 2e-3
    # Its residuals ask for the missing tilt: the score statistic is far above the screen.
    assert tool_tilt_score(kk, (0,)) > 10 * TOOL_SCORE_SCREEN


def test_naming_the_tool_keeps_its_form_and_says_what_the_data_ask(puma, tilted_tool):
    """A prior on alpha7 keeps the file's KK tool (the user's names), but the calibration
    reports the score of the tilt it cannot take, and the command line warns."""
    term, _, _ = tilted_tool
    result = jaxcal.calibrate(puma, term, prior={"alpha7": 0.01})
    assert result.tool_form == "file" and result.held_tool_tilt > 10 * TOOL_SCORE_SCREEN
    assert result.report("pose")["held_tool_tilt_score"] == result.held_tool_tilt


def test_a_kk_tool_that_fits_keeps_the_file_form(puma):
    """A real tool the file's form represents: the xyz/rpy frames explain no more (the F test
    of their two more directions), so the file's form and names are kept."""
    rng = np.random.default_rng(6)
    real = perturb(puma, ErrorScale(5e-4, 5e-4), rng)
    low, high = (np.asarray(b) for b in puma.joint_bounds())
    fit = rng.uniform(low, high, (60, 6))
    frames = _oracle_poses(real, fit)
    poses = np.concatenate([frames[:, :3, 3], np.asarray(log_so3(frames[:, :3, :3]))], axis=1)
    term = jaxcal.pose_term(puma, fit, poses + rng.normal(0.0, 1e-5, (60, 6)))
    result = jaxcal.calibrate(puma, term)
    assert result.status == "converged" and result.tool_form == "file"
    assert "alpha7" in result.report("pose")["identified"]
    assert tool_tilt_score(result, (0,)) < TOOL_SCORE_SCREEN  # the xyz/rpy fit was skipped
    # Naming the tool's parameters keeps the file's form too, and position data never
    # switch (they do not see the tool's orientation).
    assert singular_pose_tools(puma, (term,), patterns=["alpha*"]) == ()
    assert singular_pose_tools(puma, (term,), prior={"theta6": 0.01}) == ()
    position = jaxcal.position_term(puma, fit, frames[:, :3, 3])
    assert singular_pose_tools(puma, (position,)) == ()


def test_the_command_line_writes_and_reads_xyzrpy_tools(tmp_path, puma, tilted_tool):
    term, held, truth = tilted_tool
    data = tmp_path / "pose.csv"
    jaxcal.save_data(data, puma, "pose", np.asarray(term.joints), np.asarray(term.targets))
    robot_path = jaxcal.bundled_robot_path("puma560")
    # identifiable says so beforehand: the PUMA's d7 = 5 cm lets theta6 move the tool along
    # y6, so the xyz/rpy frame adds one direction (the tilt about y6).
    code, out, _ = cli("identifiable", robot_path, "--method", "pose", "--json")
    doc = json.loads(out)
    assert code == 0 and doc["xyzrpy_tools"]["rank"] == doc["rank"] + 1
    code, out, _ = cli("identifiable", robot_path, "--method", "position", "--json")
    assert code == 0 and "xyzrpy_tools" not in json.loads(out)
    cal, report = tmp_path / "cal.toml", tmp_path / "cal.json"
    code, out, err = cli("calibrate", robot_path, data, "--method", "pose", "--out", cal,
                         "--report", report)  # fmt: skip
    assert code == 0, err
    assert "ask for a tool tilt" not in out
    assert json.loads(report.read_text())["tool_form"] == "xyzrpy" and "[tool] xyz/rpy" in out
    text = cal.read_text()
    assert "xyz = [" in text.split("[tool]")[1] and "rpy = [" in text.split("[tool]")[1]
    position, angle = _pose_errors(jaxcal.load_robot(cal), held, truth)
    assert position < 5e-5 and angle < 5e-5
    held_cal, held_report = tmp_path / "held.toml", tmp_path / "held.json"
    code, out, err = cli("calibrate", robot_path, data, "--method", "pose", "--out", held_cal,
                         "--report", held_report, "--fix", "alpha7")  # fmt: skip
    assert code == 0, err
    assert json.loads(held_report.read_text())["tool_form"] == "file"
    assert "ask for a tool tilt about y_n" in out and "xyz/rpy frame" in out


@pytest.mark.parametrize(
    "tool, message",
    [
        ("xyz = [0.0, 0.0, 0.1]\nalpha = 0.0", "gives xyz/rpy and 'alpha'; use one form"),
        ("xyz = [0.0, 0.1]", "xyz must be a list of three numbers"),
        ("rpy = [0.0, 'a', 0.0]", "must be a number"),
    ],
)
def test_bad_xyzrpy_tools_are_one_line_errors(tmp_path, tool, message):
    doc = tmp_path / "robot.toml"
    source = jaxcal.bundled_robot_path("puma560").read_text()
    head = source.split("[tool]")[0]
    doc.write_text(f"{head}[tool]\n{tool}\n")
    code, _, err = cli("identifiable", doc, "--method", "pose")
    assert code == 2 and len(err.strip().splitlines()) == 1 and message in err, err
