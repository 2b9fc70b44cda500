"""Robot files (INTERFACE.md section 2) and parameter names (section 3)."""

from __future__ import annotations

import copy
import math
import tomllib

import numpy as np
import pytest

import jaxcal


def assert_same_robot(a: jaxcal.Robot, b: jaxcal.Robot, atol: float = 1e-15) -> None:
    """Same structure, and parameters and joint ranges equal up to the last bit or two (a
    degree file's radians -> degrees -> radians can move a value by an ulp)."""
    assert a.structure == b.structure
    assert (a.name, a.angle_unit) == (b.name, b.angle_unit)
    np.testing.assert_allclose(a.joint_ranges, b.joint_ranges, rtol=0, atol=atol)
    assert a.parameter_names == b.parameter_names
    np.testing.assert_allclose(np.asarray(a.params), np.asarray(b.params), rtol=0, atol=atol)


# --- round trips ---------------------------------------------------------------------------


def test_round_trip_through_file(zoo, tmp_path, perturb):
    for robot in (zoo, perturb(zoo, 1)):
        path = tmp_path / "robot.toml"
        jaxcal.save_robot(robot, path)
        assert_same_robot(jaxcal.load_robot(path), robot)


def test_round_trip_through_text(zoo, perturb):
    for robot in (zoo, perturb(zoo, 2, scale=10.0)):
        text = jaxcal.robot_to_toml(robot)
        again = jaxcal.robot_from_dict(tomllib.loads(text))
        assert_same_robot(again, robot)
        if robot.angle_unit == "rad":
            # No unit conversion: the text read back writes the same text, bit for bit.
            assert jaxcal.robot_to_toml(again) == text
            np.testing.assert_array_equal(again.params, robot.params)


def test_written_file_is_explicit(zoo):
    """A calibrated robot is written with its unit kept and beta and gains explicit."""
    doc = tomllib.loads(jaxcal.robot_to_toml(zoo))
    s = zoo.structure
    assert doc["angle_unit"] == zoo.angle_unit
    assert doc["gains"] is s.gains
    assert len(doc["joint"]) == s.n_joints
    for j, joint in enumerate(doc["joint"]):
        assert joint["type"] == s.joint_types[j]
        assert ("beta" in joint) is s.has_beta[j]
        assert joint.get("parallel") is (None if s.has_beta[j] else False)
        assert ("k" in joint) is s.gains
    assert ("gamma" in doc["tool"]) is s.general_tool


def test_file_values_by_hand(puma):
    """The PUMA file's numbers, converted by hand from degrees."""
    v = puma.as_dict()
    assert v["theta0"] == pytest.approx(math.radians(10.0), abs=1e-15)
    assert v["r0"] == 0.30
    assert v["alpha1"] == pytest.approx(math.radians(5.0), abs=1e-15)
    assert v["alpha2"] == pytest.approx(-math.pi / 2, abs=1e-15)
    assert v["d3"] == 0.4318 and v["r3"] == 0.15005 and v["d4"] == 0.0203
    assert v["beta3"] == 0.0
    assert v["d7"] == 0.05 and v["r7"] == 0.12
    lo, hi = puma.joint_ranges[1]
    assert lo == pytest.approx(math.radians(-225.0)) and hi == pytest.approx(math.radians(45.0))
    assert puma.angle_unit == "deg"


# Angle-valued keys of each table; qmin, qmax are angles for revolute joints only.
_ANGLE_KEYS = {"theta", "alpha", "beta", "gamma"}


def _to_radians(doc: dict) -> dict:
    doc = copy.deepcopy(doc)
    doc["angle_unit"] = "rad"
    tables = [(doc.get("base", {}), False), (doc.get("tool", {}), False)]
    tables += [(joint, joint.get("type", "revolute") == "revolute") for joint in doc["joint"]]
    for table, revolute in tables:
        for key, value in table.items():
            if key in _ANGLE_KEYS or (revolute and key in ("qmin", "qmax")):
                table[key] = math.radians(value)
    return doc


@pytest.mark.parametrize("name", ["puma560", "rx90", "stanford", "iiwa7"])
def test_degree_and_radian_files_agree(configs_dir, name, tmp_path):
    doc = tomllib.loads((configs_dir / f"{name}.toml").read_text())
    deg = jaxcal.robot_from_dict(doc)
    rad = jaxcal.robot_from_dict(_to_radians(doc))
    assert rad.angle_unit == "rad" and deg.angle_unit == "deg"
    assert rad.parameter_names == deg.parameter_names
    assert rad.structure.has_beta == deg.structure.has_beta
    np.testing.assert_allclose(rad.params, deg.params, rtol=0, atol=1e-15)
    np.testing.assert_allclose(rad.joint_ranges, deg.joint_ranges, rtol=0, atol=1e-15)
    # The radian robot written and read back keeps radians.
    path = tmp_path / "rad.toml"
    jaxcal.save_robot(rad, path)
    assert tomllib.loads(path.read_text())["angle_unit"] == "rad"
    assert_same_robot(jaxcal.load_robot(path), rad)


# --- beta ----------------------------------------------------------------------------------


def _betas(robot):
    return [n for n in robot.parameter_names if n.startswith("beta")]


def test_beta_detection_in_configs(puma, rx90, stanford, iiwa7):
    # Axis j parallel to axis j-1 (alpha_j = 0 or 180 deg); for j = 1 the axis before is z0.
    assert _betas(puma) == ["beta3"]  # alpha1 = 5 deg: base tilted, not parallel
    assert _betas(rx90) == ["beta1", "beta3"]
    assert _betas(stanford) == ["beta1", "beta4"]
    assert _betas(iiwa7) == ["beta1"]


def _one_joint_doc(**joint):
    return {"joint": [{"alpha": 0.3}, {"type": "revolute", **joint}, {"alpha": 1.0}]}


@pytest.mark.parametrize(
    ("joint", "unit", "expected"),
    [
        ({"alpha": 0.0}, "rad", 0.0),
        ({"alpha": math.pi}, "rad", 0.0),  # antiparallel is parallel
        ({"alpha": 180.0}, "deg", 0.0),
        ({"alpha": -180.0}, "deg", 0.0),
        ({"alpha": 0.0, "parallel": True}, "rad", 0.0),
        ({"alpha": 0.4, "parallel": True}, "rad", 0.0),  # forced on
        ({"alpha": 0.4, "beta": 0.01}, "rad", 0.01),  # given: on, with that nominal
        ({"alpha": 0.0, "beta": 0.01}, "deg", math.radians(0.01)),
        ({"alpha": 0.0, "beta": -0.02}, "rad", -0.02),
        ({"alpha": 0.0, "parallel": False}, "rad", None),  # forced off
        ({"alpha": 0.4}, "rad", None),
        ({"alpha": 90.0}, "deg", None),
        ({"alpha": 1e-3}, "rad", None),
    ],
)
def test_beta_switches(joint, unit, expected):
    doc = _one_joint_doc(**joint)
    doc["angle_unit"] = unit
    if unit == "deg":
        doc["joint"][0]["alpha"] = 20.0
        doc["joint"][2]["alpha"] = 60.0
    robot = jaxcal.robot_from_dict(doc)
    if expected is None:
        assert _betas(robot) == []
        assert robot.structure.has_beta == (False, False, False)
    else:
        assert _betas(robot) == ["beta2"]
        assert robot.structure.has_beta == (False, True, False)
        assert robot.param("beta2") == pytest.approx(expected, abs=1e-17)
        # Order: beta before alpha of the same frame.
        names = robot.parameter_names
        assert names.index("beta2") + 1 == names.index("alpha2")


def test_parallel_false_removes_config_beta(configs_dir):
    doc = tomllib.loads((configs_dir / "puma560.toml").read_text())
    doc["joint"][2]["parallel"] = False
    robot = jaxcal.robot_from_dict(doc)
    assert _betas(robot) == []
    assert len(robot.parameter_names) == 30
    doc["joint"][2]["parallel"] = True
    doc["joint"][3]["beta"] = 0.5
    robot = jaxcal.robot_from_dict(doc)
    assert _betas(robot) == ["beta3", "beta4"]
    assert robot.param("beta4") == pytest.approx(math.radians(0.5), abs=1e-17)


# --- parameter names -----------------------------------------------------------------------


def test_parameter_names_follow_the_contract():
    doc = {
        "gains": True,
        "joint": [
            {"type": "revolute", "alpha": 0.0},  # parallel to z0: beta1
            {"type": "prismatic", "alpha": -1.5707963267948966},
            {"type": "revolute", "alpha": 0.0, "parallel": False},
        ],
        "tool": {"gamma": 0.1, "b": 0.2, "d": 0.05},
    }
    expected = [
        "theta0", "r0",
        "beta1", "alpha1", "d1", "theta1", "r1", "k1",
        "alpha2", "d2", "theta2", "r2", "k2",
        "alpha3", "d3", "theta3", "r3", "k3",
        "gamma4", "b4", "alpha4", "d4", "theta4", "r4",
    ]  # fmt: skip
    robot = jaxcal.robot_from_dict(doc)
    assert list(robot.parameter_names) == expected
    assert robot.params.shape == (len(expected),)
    assert robot.structure.gains and robot.structure.general_tool
    assert robot.structure.joint_types == ("revolute", "prismatic", "revolute")
    v = robot.as_dict()
    assert v["gamma4"] == 0.1 and v["b4"] == 0.2 and v["d4"] == 0.05
    assert all(v[f"k{j}"] == 0.0 for j in (1, 2, 3))


def test_parameter_names_plain_robot():
    doc = {"joint": [{"alpha": 0.5}, {"alpha": 0.5}], "tool": {"r": 0.1}}
    expected = ["theta0", "r0"]
    expected += ["alpha1", "d1", "theta1", "r1", "alpha2", "d2", "theta2", "r2"]
    expected += ["alpha3", "d3", "theta3", "r3"]
    assert list(jaxcal.robot_from_dict(doc).parameter_names) == expected


def test_tool_b_alone_makes_a_general_tool():
    robot = jaxcal.robot_from_dict({"joint": [{"alpha": 0.5}], "tool": {"b": 0.2}})
    assert robot.parameter_names[-6:] == ("gamma2", "b2", "alpha2", "d2", "theta2", "r2")
    assert robot.param("gamma2") == 0.0 and robot.param("b2") == 0.2


def test_problem_names_put_unknowns_first(puma, sample_joints):
    q = sample_joints(puma, 6, 0)
    term = jaxcal.plane_term(puma, q, {2: (np.array([0.0, 0.0, 1.0]), 0.5)}, True, [2] * 6)
    problem = jaxcal.Problem(puma.structure, (term,))
    assert problem.parameter_names == ("plane2.a", "plane2.b", "plane2.c") + puma.parameter_names


# --- malformed files -----------------------------------------------------------------------

GOOD = """
name = "two axes"
angle_unit = "deg"
gains = false

[base]
theta = 0.0
r = 0.1

[[joint]]
type = "revolute"
alpha = 10.0
d = 0.0
theta = 0.0
r = 0.2

[[joint]]
type = "revolute"
alpha = 90.0
d = 0.3
theta = 0.0
r = 0.0

[tool]
d = 0.1
"""


def test_good_file_loads(tmp_path):
    path = tmp_path / "good.toml"
    path.write_text(GOOD)
    robot = jaxcal.load_robot(path)
    assert robot.name == "two axes" and robot.n_joints == 2


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ("alpha = 10.0", "alpah = 10.0", r"unknown key 'alpah'.*did you mean 'alpha'"),
        ('type = "revolute"', 'type = "revolut"', r"did you mean 'revolute'"),
        ('type = "revolute"', 'type = "spherical"', r"'spherical'.*revolute.*prismatic"),
        ("r = 0.1", "rr = 0.1", r"unknown key 'rr' in \[base\].*did you mean 'r'"),
        ("gains = false", "gain = false", r"unknown key 'gain'.*did you mean 'gains'"),
        ("[tool]\nd = 0.1", "[tool]\ngama = 0.1", r"'gama' in \[tool\].*did you mean 'gamma'"),
        ("d = 0.3", 'd = "0.3"', r"\[\[joint\]\] 2\.d must be a number"),
        ("d = 0.3", "d = true", r"d must be a number"),
        ("d = 0.3", "d = nan", r"finite"),
        ("r = 0.2", "r = 0.2\nk = 0.01", r"k but gains = false.*gains = true"),
        ("alpha = 10.0", "alpha = 10.0\nbeta = 1.0\nparallel = false", r"beta.*parallel"),
        ("alpha = 10.0", "alpha = 10.0\nparallel = 1", r"parallel must be true or false"),
        ('angle_unit = "deg"', 'angle_unit = "degrees"', r"angle_unit"),
        ("gains = false", 'gains = "no"', r"gains must be true or false"),
        ("alpha = 10.0", "alpha = 10.0\nqmin = 1.0\nqmax = -1.0", r"qmin"),
        ("alpha = 10.0", "alpha = 10.0 = 3", r"TOML syntax error"),
        ("[tool]", "[tool", r"TOML syntax error"),
    ],
)
def test_malformed_file(tmp_path, old, new, match):
    assert old in GOOD
    path = tmp_path / "bad.toml"
    path.write_text(GOOD.replace(old, new, 1))
    with pytest.raises(ValueError, match=match) as info:
        jaxcal.load_robot(path)
    # Every message names the file and fits one line.
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value).strip() or "TOML syntax error" in str(info.value)


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        jaxcal.load_robot(tmp_path / "nope.toml")
    with pytest.raises(ValueError, match="directory"):
        jaxcal.load_robot(tmp_path)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00name")
    with pytest.raises(ValueError, match="bad|text|syntax"):
        jaxcal.load_robot(binary)


def test_no_joints():
    with pytest.raises(ValueError, match=r"no joints.*\[\[joint\]\]"):
        jaxcal.robot_from_dict({"name": "empty"})
    with pytest.raises(ValueError, match="no joints"):
        jaxcal.robot_from_dict({"joint": []})


# --- bugs found by these tests, fixed ------------------------------------------------------


def test_huge_integer_is_a_value_error(tmp_path):
    path = tmp_path / "big.toml"
    path.write_text(GOOD.replace("d = 0.3", "d = " + "9" * 400, 1))
    with pytest.raises(ValueError, match=r"\[\[joint\]\] 2\.d"):
        jaxcal.load_robot(path)


def test_name_with_control_character_round_trips(tmp_path):
    path = tmp_path / "ctl.toml"
    path.write_text(GOOD.replace('name = "two axes"', 'name = "two\\u0001axes"', 1))
    robot = jaxcal.load_robot(path)
    assert robot.name == "two\x01axes"
    jaxcal.save_robot(robot, tmp_path / "out.toml")
    assert jaxcal.load_robot(tmp_path / "out.toml").name == robot.name


def test_atomic_write_keeps_the_mode_of_the_file_it_replaces(tmp_path):
    """Rewriting a file the user made group-writable (or private) keeps its permissions."""
    import stat

    from jaxcal._files import write_text_atomic

    path = tmp_path / "robot.toml"
    path.write_text("old\n")
    for mode in (0o640, 0o664):
        path.chmod(mode)
        write_text_atomic(path, "new\n")
        assert path.read_text() == "new\n"
        assert stat.S_IMODE(path.stat().st_mode) == mode
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot.toml"]  # no temporary left
