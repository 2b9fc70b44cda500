"""Bugs found by the property tests (``test_props_*.py``), each pinned by its minimal
reproduction so it stays fixed; named ``test_fixed_*``."""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path

import numpy as np
import numpy_oracle as oracle
import pytest
from props_support import (
    N_ROWS,
    QUAD_TOML,
    assert_holds,
    assert_robot_means_doc,
    assert_user_error,
    cli,
    doc_joint_types,
    doc_values,
    fresh_dir,
    simulate_argv,
    toml_document,
)

import jaxcal
from jaxcal._data import load_data
from jaxcal._so3 import log_so3
from jaxcal._sweep import load_study


def _quad(work) -> Path:
    path = fresh_dir(work) / "quad.toml"
    path.write_text(QUAD_TOML)
    return path


def _simulate_quad(work, method: str, *options) -> tuple[int, str, str]:
    robot = _quad(work)
    folder = robot.parent
    return cli(*simulate_argv(robot, method, folder / "d.csv", folder / "t.toml"), *options)


@pytest.mark.parametrize("value", ["0", "-2"])
def test_fixed_identifiable_planes_not_positive(value, work):
    code, _, err = cli("identifiable", _quad(work), "--method", "plane-unknown", "--planes", value)
    assert_user_error(code, err, "--planes")


@pytest.mark.parametrize("command", ["identifiable", "calibrate", "simulate"])
def test_fixed_negative_seed_message(command, bases, work):
    robot = _quad(work)
    folder = robot.parent
    argv = {
        "identifiable": ["identifiable", robot, "--method", "position"],
        "calibrate": ["calibrate", robot, bases["position"].path, "--method", "position",
                      "--out", folder / "c.toml"],
        "simulate": simulate_argv(robot, "position", folder / "d.csv", folder / "t.toml"),
    }[command]  # fmt: skip
    code, _, err = cli(*argv, "--seed", -1)
    assert_user_error(code, err, "--seed")


def test_fixed_identifiable_absurd_configs(work):
    code, _, err = cli("identifiable", _quad(work), "--method", "position", "--configs", 10**30)
    assert_user_error(code, err, "--configs")


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_fixed_simulate_joint_noise_not_finite(value, work):
    code, _, err = _simulate_quad(work, "position", "--joint-noise", value)
    assert_user_error(code, err, "--joint-noise")


@pytest.mark.parametrize("value", ["0", "1", "-1"])
def test_fixed_simulate_group_size(value, work):
    code, _, err = _simulate_quad(work, "point", "--group-size", value)
    assert_user_error(code, err, "--group-size")


@pytest.mark.parametrize("value", ["nan", "inf", "0"])
def test_fixed_calibrate_weight_not_checked(value, bases, quad_dir, work):
    folder = fresh_dir(work)
    code, _, err = cli(
        "calibrate", quad_dir / "quad.toml", bases["position"].path, "--method", "position",
        "--out", folder / "c.toml", "--weight", value,
    )  # fmt: skip
    assert_user_error(code, err, "--weight")


@pytest.mark.parametrize("jtype", ["revolute", "prismatic"])
def test_fixed_huge_joint_range_overflows(jtype, work):
    path = fresh_dir(work) / "r.toml"
    path.write_text(f'[[joint]]\ntype = "{jtype}"\nd = 0.2\nqmin = -1e308\nqmax = 1e308\n')
    code, _, err = cli("identifiable", path, "--method", "position")
    # A range beyond 8 pi rad (100 m) is a unit mistake (see test_implausible_sizes_are_refused).
    assert_user_error(code, err, str(path), "[[joint]] 1", "joint range beyond", "qmin")


def test_fixed_huge_length_silently_rank_zero(work):
    path = fresh_dir(work) / "r.toml"
    path.write_text("[[joint]]\nalpha = 1.0\nd = 0.3\n[[joint]]\nalpha = 1.0\nd = 0.3\n"
                    "[tool]\nd = 1e300\n")  # fmt: skip
    code, out, err = cli("identifiable", path, "--method", "position", "--json")
    # A length beyond 1000 m is a unit mistake (see test_implausible_sizes_are_refused).
    assert_user_error(code, err, str(path), "[tool]", "d3", "1000 m")
    assert out == ""


@pytest.mark.parametrize("scale", [1e200, 1e-200])
def test_fixed_rank_analysis_scale(scale):
    w = scale * np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    base = jaxcal.identify_base_parameters(w, ("a", "b"))
    assert (base.rank, base.identifiable, base.non_identifiable, base.no_effect) == (
        2,
        ("a", "b"),
        (),
        (),
    )
    # Columns of equal norm: the scaled W is W / (scale sqrt 2), W^T W = scale^2 [[2, 1], [1, 2]]
    # with eigenvalues 3 and 1: a condition number of sqrt 3 whatever the scale.
    assert math.isclose(base.condition_number, math.sqrt(3.0), rel_tol=1e-12)


def test_fixed_robot_file_with_bom_loads(work):
    path = fresh_dir(work) / "r.toml"
    path.write_bytes(b"\xef\xbb\xbf" + QUAD_TOML.encode())
    assert_robot_means_doc(jaxcal.load_robot(path), tomllib.loads(QUAD_TOML))


def test_fixed_data_file_with_bom_loads(bases, quad, work):
    path = fresh_dir(work) / "bom.csv"
    base = bases["position"]
    path.write_bytes(b"\xef\xbb\xbf" + base.path.read_bytes())
    dataset = load_data(path, quad, "position")
    assert dataset.n_configs == N_ROWS
    assert_holds(dataset, "position", base.columns, base.rows)


@pytest.mark.parametrize("method", ["point", "plane-unknown"])
def test_fixed_huge_ids_overflow(method, quad, work):
    column = "point" if method == "point" else "plane"
    path = fresh_dir(work) / "ids.csv"
    path.write_text(
        f"q1,q2,q3,q4,{column}\n0.1,0.2,0.3,0.4,1e19\n0.2,0.1,0.3,0.4,1e19\n"
        "0.3,0.2,0.1,0.4,2e19\n0.4,0.3,0.2,0.1,2e19\n"
    )
    with pytest.raises(ValueError, match=f"{column} id .* too large"):
        load_data(path, quad, method)


@pytest.mark.parametrize("method", ["point", "plane-unknown"])
def test_fixed_data_errors_after_loading_name_the_file(method, quad_dir, work):
    folder = fresh_dir(work)
    column = "point" if method == "point" else "plane"
    path = folder / "d.csv"
    path.write_text(f"q1,q2,q3,q4,{column}\n0.1,0.2,0.3,0.4,0\n0.2,0.1,0.3,0.4,0\n"
                    "0.3,0.2,0.1,0.4,1\n")  # fmt: skip
    code, _, err = cli("calibrate", quad_dir / "quad.toml", path, "--method", method, "--out",
                       folder / "c.toml")  # fmt: skip
    assert_user_error(code, err, str(path))


def test_fixed_line_numbers_with_odd_separators(quad, work):
    path = fresh_dir(work) / "d.csv"
    path.write_text("# a\x0c# b\u2028# c\nq1,q2,q3,q4,x,y,z\n0,0,0,0,1,2,x\n")
    with pytest.raises(ValueError, match=re.escape(f"{path}:3:")):
        load_data(path, quad, "position")


@pytest.mark.parametrize("phi", [0.0, 0.3])
def test_fixed_log_so3_at_pi(phi):
    c, s = math.cos(phi), math.sin(phi)
    rotation = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])  # tool z down: angle pi
    rotvec = np.asarray(log_so3(rotation))
    # R = 2 u u^T - I: the half turn about u = (cos phi/2, sin phi/2, 0), either sign.
    u = np.array([math.cos(phi / 2), math.sin(phi / 2), 0.0])
    sign = 1.0 if rotvec @ u > 0 else -1.0
    np.testing.assert_allclose(rotvec, sign * math.pi * u, atol=1e-9)
    np.testing.assert_allclose(oracle.rotation_matrix(rotvec), rotation, atol=1e-9)


def test_fixed_pose_residual_of_a_flipped_tool(quad):
    joints = np.random.default_rng(0).uniform(-1, 1, (3, 4))
    doc = tomllib.loads(QUAD_TOML)
    frames = oracle.dgm(doc_values(doc), doc_joint_types(doc), joints)
    rotation, position = frames[:, :3, :3], frames[:, :3, 3]
    flipped = rotation @ np.diag([1.0, -1.0, -1.0])  # 180 deg about the tool's x axis
    # Rotation vectors of the flipped frames by the oracle (their angles are below pi).
    targets = np.array([oracle.rotation_vector(f) for f in flipped])
    assert np.all(np.linalg.norm(targets, axis=1) < math.pi - 1e-3)
    np.testing.assert_allclose([oracle.rotation_matrix(t) for t in targets], flipped, atol=1e-9)
    term = jaxcal.pose_term(quad, joints, np.hstack([position, targets]))
    problem = jaxcal.Problem(quad.structure, (term,))
    residuals = np.asarray(jaxcal.residuals(problem, problem.initial_vector(quad))).reshape(3, 6)
    np.testing.assert_allclose(residuals[:, :3], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(residuals[:, 3:], axis=1), math.pi, atol=1e-6)


def _study(work, **keys) -> Path:
    folder = fresh_dir(work)
    (folder / "quad.toml").write_text(QUAD_TOML)
    doc = {"robot": "quad.toml", "methods": ["position"], "error_levels": [0.001], **keys}
    path = folder / "study.toml"
    path.write_text(toml_document(doc))
    return path


def test_fixed_study_empty_noise(work):
    with pytest.raises(ValueError, match="noise"):
        load_study(_study(work, noise=[]))


@pytest.mark.parametrize(
    "keys",
    [{"error_levels": [math.nan]}, {"error_levels": [math.inf]}, {"noise": [math.inf]},
     {"noise": [[0.0, math.inf]]}],
)  # fmt: skip
def test_fixed_study_non_finite_numbers(keys, work):
    with pytest.raises(ValueError, match="finite|noise|error_levels"):
        load_study(_study(work, **keys))


def test_fixed_study_huge_seed(work):
    with pytest.raises(ValueError, match="seed"):
        load_study(_study(work, seed=2**64))


def test_fixed_study_plane_message_names_file(work):
    path = _study(work, methods=["plane-known"], planes=["1,2"])
    with pytest.raises(ValueError) as info:
        load_study(path)
    assert str(path) in str(info.value) and "planes" in str(info.value)


def test_fixed_study_negative_seed_override(work):
    path = _study(work, methods=["plane-known"])
    with pytest.raises(ValueError, match="seed"):
        load_study(path, seed=-1)


def test_fixed_study_robot_path_with_nul(work):
    path = _study(work, robot="quad\x00.toml")
    with pytest.raises(ValueError) as info:
        load_study(path)
    assert str(path) in str(info.value)
