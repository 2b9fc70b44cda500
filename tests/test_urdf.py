"""URDF import and export against an independent URDF forward kinematics.

The reference below is written from the URDF specification only: ElementTree for the XML (not
jaxcal's expat reader), one 4x4 matrix product per joint, origin = Trans(xyz) Rz(yaw) Ry(pitch)
Rx(roll), motion = Rodrigues' rotation about the normalised axis or a translation along it.
"""

from __future__ import annotations

import math
import re
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from props_support import assert_user_error, cli

import jaxcal
from jaxcal import _urdf

DATA = Path(__file__).resolve().parent / "data" / "urdf"
TOL = 1e-9

# ----------------------------------------------------------------------------- reference FK


def rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    t = np.eye(4)
    t[i, i], t[i, j], t[j, i], t[j, j] = c, -s, s, c
    return t


def trans(v) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = v
    return t


def rodrigues(axis, q: float) -> np.ndarray:
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    t = np.eye(4)
    t[:3, :3] = np.eye(3) + math.sin(q) * skew + (1 - math.cos(q)) * skew @ skew
    return t


def floats(text: str | None, default: str) -> list[float]:
    return [float(v) for v in (text if text is not None else default).split()]


class Reference:
    """URDF forward kinematics from the specification, one configuration at a time."""

    def __init__(self, data: bytes):
        self.root = ET.fromstring(data)
        self.joints = self.root.findall("joint")  # direct children: not transmission joints
        self.above = {j.find("child").get("link"): j for j in self.joints}

    def path(self, base: str, tip: str) -> list:
        out, link = [], tip
        while link != base:
            joint = self.above[link]
            out.append(joint)
            link = joint.find("parent").get("link")
        return out[::-1]

    def moving(self, base: str, tip: str) -> list:
        return [j for j in self.path(base, tip) if j.get("type") != "fixed"]

    def limits(self, base: str, tip: str) -> np.ndarray:
        out = []
        for joint in self.moving(base, tip):
            limit = joint.find("limit")
            if joint.get("type") == "continuous" or limit is None:
                out.append((-math.pi, math.pi))
            else:
                out.append((float(limit.get("lower", 0)), float(limit.get("upper", 0))))
        return np.array(out)

    def poses(self, base: str, tip: str, q) -> list[np.ndarray]:
        """Base link -> each path link (base first) at joint values q."""
        t, out, k = np.eye(4), [np.eye(4)], 0
        for joint in self.path(base, tip):
            origin = joint.find("origin")
            attrs = origin.attrib if origin is not None else {}
            xyz = floats(attrs.get("xyz"), "0 0 0")
            roll, pitch, yaw = floats(attrs.get("rpy"), "0 0 0")
            t = t @ trans(xyz) @ rot("z", yaw) @ rot("y", pitch) @ rot("x", roll)
            kind = joint.get("type")
            if kind != "fixed":
                axis_element = joint.find("axis")
                axis = floats(
                    axis_element.get("xyz") if axis_element is not None else None, "1 0 0"
                )
                if kind == "prismatic":
                    t = t @ trans(q[k] * np.asarray(axis) / np.linalg.norm(axis))
                else:
                    t = t @ rodrigues(axis, q[k])
                k += 1
            out.append(t)
        return out


def random_readings(limits: np.ndarray, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(limits[:, 0], limits[:, 1], size=(n, len(limits)))


def rotation_error(a: np.ndarray, b: np.ndarray) -> float:
    m = a[:3, :3].T @ b[:3, :3]
    return float(np.linalg.norm(m - np.eye(3)))  # ~ the angle for small angles


def assert_robot_matches(robot, ref: Reference, base, tip, point, n=40, seed=0):
    limits = ref.limits(base, tip)
    q = random_readings(limits, n, seed)
    ours = np.asarray(jaxcal.dgm(robot, q))
    for i in range(n):
        expected = ref.poses(base, tip, q[i])[-1] @ trans(point)
        assert np.linalg.norm(ours[i, :3, 3] - expected[:3, 3]) < TOL
        assert rotation_error(ours[i], expected) < TOL


# ----------------------------------------------------------------------------- test URDFs


def joint_xml(name, kind, parent, child, xyz=None, rpy=None, axis=None, limit=None, extra=""):
    origin = ""
    if xyz is not None or rpy is not None:
        parts = [f'xyz="{" ".join(map(repr, xyz))}"' if xyz is not None else ""]
        parts.append(f'rpy="{" ".join(map(repr, rpy))}"' if rpy is not None else "")
        origin = f"\n    <origin {' '.join(p for p in parts if p)}/>"
    axis_xml = f'\n    <axis xyz="{" ".join(map(repr, axis))}"/>' if axis is not None else ""
    limit_xml = (
        f'\n    <limit lower="{limit[0]}" upper="{limit[1]}" effort="1" velocity="1"/>'
        if limit is not None
        else ""
    )
    return (
        f'  <joint name="{name}" type="{kind}">\n    <parent link="{parent}"/>\n'
        f'    <child link="{child}"/>{origin}{axis_xml}{limit_xml}{extra}\n  </joint>\n'
    )


def urdf_xml(joints: list[str], links: list[str], name="test") -> str:
    body = "".join(f'  <link name="{link}"/>\n' for link in links) + "".join(joints)
    return f'<?xml version="1.0"?>\n<!-- a test robot -->\n<robot name="{name}">\n{body}</robot>\n'


TILTED = (0.3, -0.5, 0.8)
R = "revolute"
ZOO_LINKS = ["world", "base", "l1", "l2", "l2b", "l3", "l4", "l5", "l6", "l7", "tip"]
ZOO_LINKS += ["sensor", "finger"]
ZOO_JOINTS = [
    joint_xml("to_base", "fixed", "world", "base", xyz=(0.5, -0.2, 0.1), rpy=(0.0, 0.0, 0.7)),
    # axis along -y, with a general origin
    joint_xml("j1", R, "base", "l1", (0.1, 0.2, 0.3), (0.1, -0.2, 0.3), (0, -1, 0), (-2, 2)),
    # anti-parallel to j1 (+y), 0.4 m away; origin without rpy
    joint_xml("j2", "revolute", "l1", "l2", (0.0, 0.4, 0.05), None, (0, 1, 0), (-2.5, 2.5)),
    # a fixed joint between moving joints
    joint_xml("f1", "fixed", "l2", "l2b", (0.05, 0.0, 0.1), (0.3, 0.2, 0.1)),
    # prismatic, non-unit axis (0.6, 0.8 direction)
    joint_xml("j3", "prismatic", "l2b", "l3", (0.1, 0.0, 0.0), (0.0, 0.5, 0), (0, 3, 4), (0, 0.3)),
    # continuous, tilted non-unit axis
    joint_xml("j4", "continuous", "l3", "l4", (0.0, 0.0, 0.2), (0.0, 0.0, 0.0), TILTED),
    # parallel to j4 (same axis in the same orientation), 0.1 m off; no <origin> at all
    joint_xml("j5", "revolute", "l4", "l5", None, None, TILTED, (-3, 3)),
    # nearly parallel to j5: tilted by 1e-6 rad, 0.2 m away
    joint_xml("j6", "revolute", "l5", "l6", (0.2, 0.0, 0.0), (1e-6, 0.0, 0.0), TILTED, (-3, 3)),
    # non-unit axis along z
    joint_xml("j7", "revolute", "l6", "l7", (0.0, 0.0, 0.1), (0.0, 0.0, 0.0), (0, 0, 2.5), (-3, 3)),
    joint_xml("tool", "fixed", "l7", "tip", (0.01, 0.02, 0.15), (0.2, 0.1, -0.3)),
    # branches off the chain (a mimic joint off the path is fine)
    joint_xml("to_sensor", "fixed", "l3", "sensor", (0.0, 0.1, 0.0), (0.0, 0.0, 0.0)),
    joint_xml(
        "finger", "revolute", "l5", "finger", (0, 0, 0.1), None, (1, 0, 0), (0, 1),
        extra='\n    <mimic joint="j5"/>',
    ),
]  # fmt: skip


def write(tmp_path: Path, text: str, name="robot.urdf") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def zoo_urdf(tmp_path_factory) -> Path:
    return write(tmp_path_factory.mktemp("zoo"), urdf_xml(ZOO_JOINTS, ZOO_LINKS, "zoo"))


# ----------------------------------------------------------------------------- import


@pytest.mark.parametrize(
    "base, tip, point",
    [
        ("base", "tip", (0.0, 0.0, 0.0)),
        ("world", "tip", (0.03, -0.05, 0.2)),
        ("l2", "l6", (0.1, 0.0, 0.0)),  # a base link in the middle of the arm
        ("base", "l3", (0.0, 0.0, 0.0)),  # ends on the prismatic joint
    ],
)
@pytest.mark.parametrize("unit", ["rad", "deg"])
def test_import_matches_reference_fk(zoo_urdf, base, tip, point, unit):
    result = _urdf.import_urdf(zoo_urdf, base, tip, point, unit)
    ref = Reference(zoo_urdf.read_bytes())
    assert [j.name for j in result.chain.moving] == [j.get("name") for j in ref.moving(base, tip)]
    assert_robot_matches(result.robot, ref, base, tip, point)
    table = result.robot.info.tables["urdf"]
    assert table["max_point_difference_m"] <= TOL
    assert table["max_orientation_difference_rad"] <= TOL
    # values stay physical: no long common normals at the (nearly) parallel axes
    values = result.robot.as_dict()
    lengths = [abs(values[n]) for n in values if n[0] in "dr" or n[:6] in ("base.x", "base.y")]
    assert max(lengths) < 1.5


def test_import_structure_and_limits(zoo_urdf):
    robot = _urdf.import_urdf(zoo_urdf, "base", "tip").robot
    s = robot.structure
    assert s.joint_types == ("revolute",) * 2 + ("prismatic",) + ("revolute",) * 4
    assert s.base == "frame" and s.tools[0].kind == "general"
    # beta where consecutive axes are (anti-, nearly) parallel: j2 after j1, j5 after j4,
    # j6 after j5; the tilted j4 after the prismatic j3 (a 39 degree angle) too
    has_beta = dict(zip(["j1", "j2", "j3", "j4", "j5", "j6", "j7"], s.has_beta, strict=True))
    assert has_beta["j2"] and has_beta["j5"] and has_beta["j6"] and not has_beta["j1"]
    assert abs(robot.param("alpha2")) == pytest.approx(math.pi)  # anti-parallel
    # the 1e-6 tilt is carried exactly by small beta / alpha, not by a far common normal
    assert 0 < math.hypot(robot.param("beta6"), robot.param("alpha6")) < 1e-5
    lo, hi = np.array(robot.joint_ranges).T
    assert robot.info.ranges_given == (True, True, True, False, True, True, True)
    assert (lo[0], hi[0]) == (-2.0, 2.0) and (lo[2], hi[2]) == (0.0, 0.3)


def test_readings_mean_the_same(zoo_urdf):
    """Same zero and same sense: turning one joint moves the tool as in the URDF."""
    result = _urdf.import_urdf(zoo_urdf, "base", "tip")
    ref = Reference(zoo_urdf.read_bytes())
    for k in range(7):
        q = np.zeros(7)
        q[k] = 0.1
        expected = ref.poses("base", "tip", q)[-1]
        ours = np.asarray(jaxcal.dgm(result.robot, q))
        assert np.allclose(ours, expected, atol=TOL)


@pytest.mark.parametrize("tilt", [0.0, 1e-9, 1e-6, 1e-3, 0.2])
def test_nearly_parallel_axes_are_exact_and_short(tmp_path, tilt):
    """Two parallel axes 0.5 m apart, the second tilted by ``tilt`` towards the first."""
    joints = [
        joint_xml("a", "revolute", "b", "l1", (0, 0, 0.3), None, (0, 0, 1), (-3, 3)),
        joint_xml("c", "revolute", "l1", "l2", (0.5, 0, 0.2), (0, tilt, 0), (0, 0, 1), (-3, 3)),
        joint_xml("e", "revolute", "l2", "l3", (0.4, 0, 0), (0, -tilt, 0), (0, 0, 1), (-3, 3)),
        joint_xml("t", "fixed", "l3", "tip", (0.1, 0, 0.05)),
    ]
    path = write(tmp_path, urdf_xml(joints, ["b", "l1", "l2", "l3", "tip"]))
    robot = _urdf.import_urdf(path, "b", "tip").robot
    assert_robot_matches(robot, Reference(path.read_bytes()), "b", "tip", (0, 0, 0))
    assert robot.structure.has_beta[1:] == (True, True)
    values = robot.as_dict()
    assert max(abs(values[n]) for n in values if n[0] in "dr") < 1.0


def test_slightly_tilted_tool_off_its_plane_is_refused(tmp_path, capsys):
    """The tool frame has no beta: a tip z axis 1e-5 rad from the last axis with the point
    5 cm off their plane would need a 5 km common normal."""
    joints = [
        joint_xml("a", "revolute", "b", "l1", (0, 0, 0.3), None, (0, 0, 1), (-3, 3)),
        joint_xml("t", "fixed", "l1", "tip", (0, 0.05, 0.1), (1e-5, 0, 0)),
    ]
    path = write(tmp_path, urdf_xml(joints, ["b", "l1", "tip"]))
    argv = ["import-urdf", path, "--base", "b", "--tip", "tip", "--out", tmp_path / "o.toml"]
    code, _, err = cli(*argv)
    assert_user_error(code, err, "common normal", "tip link")
    # exactly parallel, or clearly tilted, is fine
    for rpy in ((0, 0, 0), (0.3, 0, 0)):
        text = path.read_text().replace('rpy="1e-05 0 0"', f'rpy="{rpy[0]} 0 0"')
        other = write(tmp_path, text, f"tool{rpy[0]}.urdf")
        robot = _urdf.import_urdf(other, "b", "tip").robot
        assert_robot_matches(robot, Reference(other.read_bytes()), "b", "tip", (0, 0, 0))


VENDORED = [
    ("ur5_robot.urdf", "base_link", "tool0", (0.0, 0.0, 0.0)),
    ("ur5_robot.urdf", "world", "ee_link", (0.0, 0.01, 0.0)),
    ("panda.urdf", "panda_link0", "panda_hand_tcp", (0.0, 0.0, 0.0)),
    ("panda.urdf", "panda_link0", "panda_leftfinger", (0.0, 0.01, 0.05)),  # + prismatic
    ("kinova.urdf", "base", "j2s6s200_end_effector", (0.0, 0.0, 0.0)),
    ("panda_mukca.urdf", "panda_link0", "ball_link", (0.0, 0.0, 0.0)),
]
_IMPORTED: dict = {}


def imported(name, base, tip, point):
    key = (name, base, tip, point)
    if key not in _IMPORTED:
        _IMPORTED[key] = _urdf.import_urdf(DATA / name, base, tip, point)
    return _IMPORTED[key]


@pytest.mark.parametrize("name, base, tip, point", VENDORED)
def test_real_robots_import(name, base, tip, point):
    result = imported(name, base, tip, point)
    ref = Reference((DATA / name).read_bytes())
    assert_robot_matches(result.robot, ref, base, tip, point, n=60, seed=1)
    assert result.point_error <= TOL and result.orientation_error <= TOL
    # joint ranges from the URDF limits
    lo, hi = np.array(result.robot.joint_ranges).T
    limits = ref.limits(base, tip)
    given = np.array(result.robot.info.ranges_given)
    assert np.array_equal(lo[given], limits[given, 0])
    assert np.array_equal(hi[given], limits[given, 1])


def test_panda_matches_the_hand_transcription():
    """MUKCa's panda imports to the KK parameters of panda_ball.toml (joints 1-7)."""
    robot = imported("panda_mukca.urdf", "panda_link0", "ball_link", (0.0, 0.0, 0.0)).robot
    values = robot.as_dict()
    transcription = {
        2: (-90, 0, 0),
        3: (90, 0, 0.316),
        4: (90, 0.0825, 0),
        5: (-90, -0.0825, 0.384),
        6: (90, 0, 0),
        7: (90, 0.088, 0),
    }
    for j, (alpha, d, r) in transcription.items():
        assert math.degrees(values[f"alpha{j}"]) == pytest.approx(alpha, abs=1e-12)
        assert values[f"d{j}"] == pytest.approx(d, abs=1e-12)
        if j < 7:  # r7 and theta7 move with the tool's common normal (the ball is off-axis)
            assert values[f"r{j}"] == pytest.approx(r, abs=1e-12)
    assert values["base.z"] == pytest.approx(0.333)


def test_urdf_table_round_trips(tmp_path):
    result = imported(*VENDORED[0])
    path = tmp_path / "ur5.toml"
    jaxcal.save_robot(result.robot, path)
    table = tomllib.loads(path.read_text())["urdf"]
    assert table["source"] == "ur5_robot.urdf"
    assert table["base_link"] == "base_link" and table["tip_link"] == "tool0"
    assert table["joints"][0] == "shoulder_pan_joint" and len(table["joints"]) == 6
    assert table["links"][0] == "base_link" and table["links"][-1] == "tool0"
    assert table["point"] == [0.0, 0.0, 0.0]
    assert table["max_point_difference_m"] <= TOL
    assert jaxcal.load_robot(path).info.tables["urdf"] == table


# ----------------------------------------------------------------------------- export


def link_offsets(nominal, ref: Reference, base, tip, n_moving_before):
    """C_L = F_m(0)^-1 W_L(0): each link's pose relative to its joint's KK frame (F_0: the
    world, for links before the first moving joint)."""
    frames = np.asarray(jaxcal.link_frames(nominal, np.zeros(nominal.n_joints)))
    poses = ref.poses(base, tip, np.zeros(nominal.n_joints))
    return [
        w if m == 0 else np.linalg.inv(frames[m]) @ w
        for m, w in zip(n_moving_before, poses, strict=True)
    ]


def moving_before(ref: Reference, base, tip) -> list[int]:
    out, m = [0], 0
    for joint in ref.path(base, tip):
        m += joint.get("type") != "fixed"
        out.append(m)
    return out


def assert_export_matches(exported: bytes, original: bytes, nominal, robot, base, tip, tool):
    """Every chain link of the exported URDF at W_L'(q) = F_m^robot(q) C_L, the tool link at
    the robot's terminal frame, at random readings."""
    ref, new = Reference(original), Reference(exported)
    stage = moving_before(ref, base, tip)
    offsets = link_offsets(nominal, ref, base, tip, stage)
    q = random_readings(ref.limits(base, tip), 25, 3)
    frames = np.asarray(jaxcal.link_frames(robot, q))
    for i in range(len(q)):
        poses = new.poses(base, tip, q[i])
        for pose, m, c in zip(poses, stage, offsets, strict=True):
            expected = c if m == 0 else frames[i, m] @ c
            assert np.linalg.norm(pose[:3, 3] - expected[:3, 3]) < TOL
            assert rotation_error(pose, expected) < TOL
        tool_pose = new.poses(base, tool, q[i])[-1]
        assert np.linalg.norm(tool_pose[:3, 3] - frames[i, -1, :3, 3]) < TOL
        assert rotation_error(tool_pose, frames[i, -1]) < TOL


def assert_only_chain_origins_changed(original: bytes, exported: bytes, moving: list[str]):
    """Raw bytes: lines outside the chain joints' <origin> are identical, those differ only in
    xyz / rpy values; the new link and joint are one block before </robot>. Parsed trees:
    equal once those values and the new elements are taken out."""
    old_lines = original.decode().splitlines(keepends=True)
    new_lines = exported.decode().splitlines(keepends=True)
    k = next(i for i, line in enumerate(old_lines) if line.strip() == "</robot>")
    extra = len(new_lines) - len(old_lines)
    block = new_lines[k : k + extra]
    assert new_lines[k + extra :] == old_lines[k:]
    assert any("<link name=" in line for line in block) and block[-1].strip() == "</joint>"
    changed, joint = set(), None
    for old, new in zip(old_lines[:k], new_lines[:k], strict=True):
        if m := re.search(r'<joint name="([^"]+)"', old):
            joint = m.group(1)
        if old != new:
            assert joint in moving and "<origin" in old, (old, new)
            blank = r'\1=""'
            assert re.sub(r'(xyz|rpy)="[^"]*"', blank, old) == re.sub(
                r'(xyz|rpy)="[^"]*"', blank, new
            )
            changed.add(joint)
        if "</joint>" in old:
            joint = None
    assert changed == set(moving)

    def canonical(data: bytes, drop_new: bool) -> bytes:
        root = ET.fromstring(data)
        for element in root.findall("joint"):
            if element.get("name") in moving and element.find("origin") is not None:
                element.find("origin").attrib.clear()
        if drop_new:
            root.remove(root.findall("link")[-1])
            root.remove(root.findall("joint")[-1])
        for element in root.iter():  # whitespace: covered by the raw-line comparison above
            element.text = (element.text or "").strip() or None
            element.tail = (element.tail or "").strip() or None
        return ET.tostring(root)

    assert canonical(original, False) == canonical(exported, True)


def perturbed(robot, seed=4, length=1e-3, angle=1e-3):
    rng = np.random.default_rng(seed)
    s = robot.structure
    sigma = np.where(s.angle_mask, angle, np.where(s.length_mask, length, 1e-3))
    return robot.with_params(np.asarray(robot.params) + sigma * rng.normal(size=s.n_params))


@pytest.mark.parametrize("name, base, tip, point", VENDORED)
def test_real_robots_round_trip(tmp_path, name, base, tip, point):
    nominal = imported(name, base, tip, point).robot
    path = tmp_path / "perturbed.toml"
    jaxcal.save_robot(perturbed(nominal), path)
    robot = jaxcal.load_robot(path)
    original = (DATA / name).read_bytes()
    result = _urdf.export_urdf(robot, _urdf.read_urdf(DATA / name), source=str(path))
    assert result.position_error <= TOL and result.orientation_error <= TOL
    assert_export_matches(result.data, original, nominal, robot, base, tip, "calibrated_tool")
    moving = [j.name for j in imported(name, base, tip, point).chain.moving]
    assert_only_chain_origins_changed(original, result.data, moving)


def test_export_of_joints_without_origin_or_rpy(tmp_path, zoo_urdf):
    """j5 has no <origin> (one is inserted), j2 no rpy attribute (one is appended)."""
    nominal = _urdf.import_urdf(zoo_urdf, "world", "tip").robot
    robot = perturbed(nominal, seed=5)
    result = _urdf.export_urdf(robot, _urdf.read_urdf(zoo_urdf), "cal_tool", source="zoo")
    original = zoo_urdf.read_bytes()
    assert_export_matches(result.data, original, nominal, robot, "world", "tip", "cal_tool")
    new = ET.fromstring(result.data)
    by_name = {j.get("name"): j for j in new.findall("joint")}
    assert set(by_name["j2"].find("origin").attrib) == {"xyz", "rpy"}
    assert by_name["j5"].find("origin") is not None
    # the branch joints and links are untouched
    old = {j.get("name"): j for j in ET.fromstring(original).findall("joint")}
    for name in ("to_sensor", "finger", "to_base", "f1", "tool"):
        by_name[name].tail = old[name].tail = None  # the new block follows the last one
        assert ET.tostring(by_name[name]) == ET.tostring(old[name])


def test_reimport_of_an_export_gives_the_calibrated_robot(tmp_path):
    """The exported URDF, imported again up to the new tool link, has the calibrated FK:
    its once parallel axes are now slightly tilted (beta keeps them short and exact)."""
    nominal = imported(*VENDORED[0]).robot
    robot = perturbed(nominal, seed=6)
    result = _urdf.export_urdf(robot, _urdf.read_urdf(DATA / "ur5_robot.urdf"))
    path = write(tmp_path, result.data.decode(), "exported.urdf")
    again = _urdf.import_urdf(path, "base_link", "calibrated_tool").robot
    q = random_readings(Reference(result.data).limits("base_link", "tool0"), 30, 8)
    assert np.allclose(np.asarray(jaxcal.dgm(again, q)), np.asarray(jaxcal.dgm(robot, q)), atol=TOL)
    values = again.as_dict()
    assert max(abs(values[n]) for n in values if n[0] in "dr") < 1.0


# ----------------------------------------------------------------------------- command line


def test_cli_end_to_end_calibration(tmp_path, capsys):
    """import-urdf -> simulate (a perturbed 'true' robot) -> calibrate -> export-urdf: the
    exported URDF's FK is the calibrated robot file's."""
    urdf = DATA / "ur5_robot.urdf"
    robot, data, truth = tmp_path / "ur5.toml", tmp_path / "pos.csv", tmp_path / "true.toml"
    cal, new = tmp_path / "cal.toml", tmp_path / "ur5_cal.urdf"
    code, out, _ = cli(
        *["import-urdf", urdf, "--base", "base_link", "--tip", "tool0", "--point=0,0,0.05"]
        + ["--angle-unit", "deg", "--out", robot]
    )
    assert code == 0 and "FK check" in out
    argv = ["simulate", robot, "--method", "position", "--configs", "40", "--out", data]
    code, _, _ = cli(*argv + ["--truth", truth, "--seed", "2"])
    assert code == 0
    code, _, err = cli(*["calibrate", robot, data, "--method", "position", "--out", cal])
    assert code == 0, err
    calibrated = jaxcal.load_robot(cal)
    assert calibrated.info.tables["urdf"] == jaxcal.load_robot(robot).info.tables["urdf"]
    code, out, err = cli(*["export-urdf", cal, "--urdf", urdf, "--out", new])
    assert code == 0, err
    assert "calibrated_tool" in out
    ref = Reference(new.read_bytes())
    q = random_readings(ref.limits("base_link", "tool0"), 20, 9)
    ours = np.asarray(jaxcal.dgm(calibrated, q))
    truth_fk = np.asarray(jaxcal.dgm(jaxcal.load_robot(truth), q))
    for i in range(len(q)):
        pose = ref.poses("base_link", "calibrated_tool", q[i])[-1]
        assert np.allclose(pose, ours[i], atol=TOL)
        # calibrated: 2 mm before, a few um after (what regrouping at the nominal leaves)
        assert np.linalg.norm(pose[:3, 3] - truth_fk[i, :3, 3]) < 1e-5


def test_cli_gains_are_reported_and_written(tmp_path, capsys):
    urdf = DATA / "panda.urdf"
    nominal = imported(*VENDORED[2]).robot
    path = tmp_path / "robot.toml"
    text = jaxcal.robot_to_toml(nominal).replace("gains = false", "gains = true")
    path.write_text(text)
    robot = jaxcal.load_robot(path)
    values = np.asarray(robot.params).copy()
    gains = {f"panda_joint{j}": 1e-3 * j for j in range(1, 8)}
    for j in range(1, 8):
        values[robot.structure.index[f"k{j}"]] = gains[f"panda_joint{j}"]
    jaxcal.save_robot(robot.with_params(values), path)
    out_path = tmp_path / "new.urdf"
    code, out, err = cli(*["export-urdf", path, "--urdf", urdf, "--out", out_path])
    assert code == 0, err
    assert "panda_joint3: 0.003" in out
    yaml_text = (tmp_path / "new.gains.yaml").read_text()
    read = dict(
        line.split(": ") for line in yaml_text.splitlines() if line and not line.startswith("#")
    )
    assert {k.strip('"'): float(v) for k, v in read.items()} == pytest.approx(gains)
    # the geometry is exported with k = 0; the gains file is an output (--force to replace)
    geometry = robot.with_params(np.where(robot.structure.gain_mask, 0.0, values))
    assert_export_matches(
        out_path.read_bytes(), urdf.read_bytes(), nominal, geometry, "panda_link0",
        "panda_hand_tcp", "calibrated_tool",
    )  # fmt: skip
    code, _, err = cli(*["export-urdf", path, "--urdf", urdf, "--out", out_path])
    assert_user_error(code, err, "already exists", "--force")


def _bad(tmp_path, text: str, name="bad.urdf") -> Path:
    return write(tmp_path, text, name)


IMPORT_ERRORS = {
    "malformed XML": ("<robot><link name='a'></robot>", "base", "tip", "malformed XML"),
    "not a URDF": ("<sdf/>", "base", "tip", "not a URDF"),
    "unknown link": (None, "base", "tpi", "no link 'tpi'"),
    "not below": (None, "l3", "l1", "is not below"),
    "same link": (None, "l3", "l3", "two different links"),
    "mimic": (None, "base", "finger", "mimics 'j5'"),
    "floating": ("floating", "base", "tip", "is floating"),
    "planar": ("planar", "base", "tip", "is planar"),
    "zero axis": ("zero-axis", "base", "tip", "zero axis"),
    "xacro": ("xacro", "base", "tip", "not 3 numbers"),
    "fixed only": (None, "l7", "tip", "only fixed joints"),
}


@pytest.mark.parametrize("case", sorted(IMPORT_ERRORS))
def test_cli_import_errors(tmp_path, capsys, case):
    text, base, tip, fragment = IMPORT_ERRORS[case]
    zoo = urdf_xml(ZOO_JOINTS, ZOO_LINKS, "zoo")
    if text in ("floating", "planar"):
        text = zoo.replace('name="j3" type="prismatic"', f'name="j3" type="{text}"')
    elif text == "zero-axis":
        text = zoo.replace('<axis xyz="0 3 4"/>', '<axis xyz="0 0 0"/>')
    elif text == "xacro":
        text = zoo.replace('xyz="0.1 0.0 0.0"', 'xyz="${x} 0 0"')
    elif text is None:
        text = zoo
    path = _bad(tmp_path, text)
    argv = ["import-urdf", path, "--base", base, "--tip", tip, "--out", tmp_path / "o.toml"]
    code, _, err = cli(*argv)
    assert_user_error(code, err, fragment)
    assert not (tmp_path / "o.toml").exists()


def test_cli_import_option_errors(tmp_path, capsys, zoo_urdf):
    out = tmp_path / "o.toml"
    base = ["import-urdf", zoo_urdf, "--base", "base", "--tip", "tip"]
    code, _, err = cli(*base + ["--point", "1,2", "--out", out])
    assert_user_error(code, err, "--point")
    code, _, err = cli(*base + ["--out", zoo_urdf])
    assert_user_error(code, err, "also an input")
    code, _, err = cli(*["import-urdf", tmp_path / "none.urdf", "--base", "a", "--tip", "b"]
                       + ["--out", out])  # fmt: skip
    assert_user_error(code, err, "not found")
    out.write_text("")
    code, _, err = cli(*base + ["--out", out])
    assert_user_error(code, err, "already exists")
    code, _, _ = cli(*base + ["--out", out, "--force"])
    assert code == 0


def test_cli_export_errors(tmp_path, capsys):
    urdf = DATA / "ur5_robot.urdf"
    robot = tmp_path / "ur5.toml"
    jaxcal.save_robot(imported(*VENDORED[0]).robot, robot)
    out = tmp_path / "new.urdf"
    puma = Path(__file__).resolve().parents[1] / "configs" / "puma560.toml"
    code, _, err = cli(*["export-urdf", puma, "--urdf", urdf, "--out", out])
    assert_user_error(code, err, "no [urdf] table")
    code, _, err = cli(*["export-urdf", robot, "--urdf", DATA / "panda.urdf", "--out", out])
    assert_user_error(code, err, "no link 'base_link'")
    renamed = _bad(tmp_path, urdf.read_text().replace('"elbow_joint"', '"elbow"'), "renamed.urdf")
    code, _, err = cli(*["export-urdf", robot, "--urdf", renamed, "--out", out])
    assert_user_error(code, err, "does not match")
    moved = _bad(tmp_path, urdf.read_text().replace("0.0 -0.1197 0.425", "0.0 -0.1197 0.43"))
    code, _, err = cli(*["export-urdf", robot, "--urdf", moved, "--out", out])
    assert_user_error(code, err, "not the one", "differs")
    code, _, err = cli(
        *["export-urdf", robot, "--urdf", urdf, "--out", out, "--tool-link", "ee_link"]
    )
    assert_user_error(code, err, "already has a link 'ee_link'")
    code, _, err = cli(*["export-urdf", robot, "--urdf", urdf, "--out", urdf])
    assert_user_error(code, err, "also an input")
    assert not out.exists()
