"""Shared pieces of the property tests (``test_props_*.py``, ``test_fixed_regressions.py``).

The contract (INTERFACE.md section 5, README "Errors"): a user mistake in a robot file, a data
file, a study file or an option prints ONE line ``jaxcal: error: ...`` on stderr and exits with
status 2, no traceback; the library raises ``ValueError`` with the same message.

Here: the in-process command line runner and its assertions, a TOML writer, the robot document
strategy with what the contract says a document means (structure, parameter values, joint
ranges: computed from the document alone), the 4R "quad" robot and its simulated data files,
and the residuals of every method computed with the NumPy oracle from a robot document.
Everything the CLI runs is in-process (`jaxcal.cli.main`), to avoid process start-up.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import re
import sys
from pathlib import Path

import numpy as np
import numpy_oracle as oracle
from hypothesis import HealthCheck
from hypothesis import strategies as st

import jaxcal
from jaxcal.cli import main

METHODS = ("position", "pose", "plane-known", "plane-unknown", "point")
PLANE_ABC = (0.3, 0.2, -1.5)  # a x + b y + c z + 1 = 0, z ~ 0.67 m: the quad robot reaches it
PLANE_ARG = "--plane=" + ",".join(map(str, PLANE_ABC))
STATUSES = {"converged", "stalled", "diverged", "max_iterations"}
SUPPRESS = [HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large]
# The measurement columns of each method after the joints (INTERFACE.md section 4) and its id
# column (required for the point method, optional for the plane methods).
TARGET_COLUMNS = {
    "position": ("x", "y", "z"),
    "pose": ("x", "y", "z", "wx", "wy", "wz"),
    "plane-known": (),
    "plane-unknown": (),
    "point": (),
}
ID_COLUMNS = {"point": "point", "plane-known": "plane", "plane-unknown": "plane"}

# A small 4R arm (redundant for the point method, reaches z ~ 0.67 m) used for data, studies
# and options: few joints keep every compile short.
QUAD_TOML = """\
name = "quad"

[base]
r = 0.4

[[joint]]
alpha = 0.0

[[joint]]
alpha = 1.5707963267948966
d = 0.05

[[joint]]
alpha = 0.0
d = 0.35

[[joint]]
alpha = -1.5707963267948966
d = 0.05
r = 0.3

[tool]
d = 0.1
r = 0.05
"""
# Rows of every generated data file: the number of configurations of the structural analysis
# (max(60, 2 (n_params + 6)) = 60 for the quad robot), and groups of 4 for the point method as
# there, so the data's observation matrix shares the analysis's compiled code.
N_ROWS = 60
SIM_EXTRA = {"plane-known": (PLANE_ARG,), "point": ("--group-size", "4")}


# ----------------------------------------------------------------------------- the CLI


# A six-axis arm with a general base and three point tools (several tests' robot).
THREE_TOOL_ARM = {
    "name": "three-tool arm",
    "angle_unit": "deg",
    "base": {"xyz": [0.4, -0.2, 0.05], "rpy": [1.0, -2.0, 30.0]},
    "joint": [
        {"alpha": 0.0, "d": 0.0, "r": 0.3, "qmin": -170, "qmax": 170},
        {"alpha": -90.0, "d": 0.05, "theta": -90.0, "qmin": -100, "qmax": 100},
        {"alpha": 0.0, "d": 0.3, "qmin": -150, "qmax": 150},
        {"alpha": -90.0, "d": 0.05, "r": 0.3, "qmin": -170, "qmax": 170},
        {"alpha": 90.0, "qmin": -120, "qmax": 120},
        {"alpha": -90.0, "qmin": -170, "qmax": 170},
    ],
    "tool": [
        {"name": "p1", "point": [0.012, 0.011, 0.084]},
        {"name": "p2", "point": [0.013, -0.0004, 0.098]},
        {"name": "probe", "point": [-0.01, -0.011, 0.08]},
    ],
}


def cli(*argv) -> tuple[int, str, str]:
    """`jaxcal ARGV` in-process: (exit status, stdout, stderr). Any exception propagates (and
    fails the test): the contract allows none."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def with_values(robot, **values):
    """``robot`` with the named parameters set to ``values`` (names as in the contract)."""
    params = np.asarray(robot.params).copy()
    for name, value in values.items():
        params[robot.structure.index[name]] = value
    return robot.with_params(params)


def simulate_argv(robot, method: str, data, truth, *extra) -> list:
    """``jaxcal simulate`` of ``N_ROWS`` configurations, with the method's usual options."""
    return [
        "simulate", robot, "--method", method, "--configs", N_ROWS, "--out", data,
        "--truth", truth, *SIM_EXTRA.get(method, ()), *extra,
    ]  # fmt: skip


def one_line(message: str) -> str:
    """The CLI's form of a library message: whitespace runs folded to one space."""
    return "jaxcal: error: " + " ".join(str(message).split())


def assert_user_error(code: int, err: str, *fragments: str, message=None) -> str:
    """Exit 2, exactly one stderr line ``jaxcal: error: ...`` (the library message, when
    given), no traceback; returns the line."""
    assert code == 2, (code, err)
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("jaxcal: error: "), err
    if message is not None:
        assert lines[0] == one_line(message), (lines[0], message)
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def _no_constants(token):
    raise AssertionError(f"non-standard JSON constant {token!r}")


def strict_json(text: str):
    """Standard JSON only: NaN, Infinity and -Infinity are refused."""
    return json.loads(text, parse_constant=_no_constants)


_COUNTER = [0]


def fresh_dir(root: Path) -> Path:
    """A new empty folder under ``root`` (hypothesis examples cannot use tmp_path)."""
    _COUNTER[0] += 1
    path = root / f"ex{_COUNTER[0]}"
    path.mkdir()
    return path


def misspell(key: str, how: int, extra: str) -> str:
    """One of eight misspellings of ``key``."""
    variants = [
        key + key[-1],
        key[:-1] if len(key) > 1 else key + "x",
        key.upper(),
        key + "s",
        "_" + key,
        key[::-1],
        key + extra,
        extra or "unknown",
    ]
    return variants[how % len(variants)]


# ----------------------------------------------------------------------------- TOML writing


class Raw(str):
    """TOML text written as is: literals plain Python values cannot stand for (nan, dates,
    integers beyond any float)."""


_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def toml_string(text: str) -> str:
    out = []
    for ch in text:
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def toml_key(key: str) -> str:
    return key if _BARE.match(key) else toml_string(key)


def toml_value(value) -> str:
    if isinstance(value, Raw):
        return str(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{toml_key(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"no TOML for {value!r}")


def _table_array(value) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def toml_document(doc: dict, newline: str = "\n") -> str:
    """Scalars first, then one [table] per dict and one [[table]] per list of dicts (nested
    dicts inline)."""
    lines = [
        f"{toml_key(k)} = {toml_value(v)}"
        for k, v in doc.items()
        if not isinstance(v, dict) and not _table_array(v)
    ]
    for k, v in doc.items():
        tables = [v] if isinstance(v, dict) else v if _table_array(v) else []
        header = f"[{toml_key(k)}]" if isinstance(v, dict) else f"[[{toml_key(k)}]]"
        for table in tables:
            lines += ["", header] + [f"{toml_key(a)} = {toml_value(b)}" for a, b in table.items()]
    return newline.join(lines) + newline


# ----------------------------------------------------------------------------- robot documents

# jaxcal refuses lengths beyond 1000 m and joint ranges beyond 8 pi rad (or 100 m): those are
# unit mistakes, tested as such in test_implausible_sizes_are_refused.
MAX_LENGTH = 1000.0
EXTREMES = (
    0.0,
    -0.0,
    5e-324,
    -5e-324,
    1e-300,
    1e300,
    -1e300,
    sys.float_info.max,
    -sys.float_info.max,
    2**53 + 1,
    -(10**15),
)
SPECIAL_ANGLES = (0.0, -0.0, math.pi / 2, -math.pi / 2, math.pi, 90.0, -90.0, 180.0)


def _numbers(bound: float, extremes: bool, specials=(), limit: float = math.inf):
    """Floats within ``bound``; with ``extremes`` also integers, extreme floats and any finite
    float, all within ``limit`` (drawn there, not filtered: nothing is thrown away)."""
    parts = [st.floats(-bound, bound, allow_nan=False)]
    if specials:
        parts.append(st.sampled_from(specials))
    if extremes:
        top = min(10**6, limit)
        edges = tuple(v for v in EXTREMES if abs(v) <= limit)
        if limit < math.inf:
            edges += (limit, -limit)
        parts += [
            st.integers(-int(top), int(top)),
            st.sampled_from(edges),
            st.floats(-limit, limit, allow_nan=False, allow_infinity=False),
        ]
    return st.one_of(*parts)


@st.composite
def robot_docs(
    draw,
    min_joints: int = 1,
    max_joints: int = 8,
    length: float = 2.0,
    angle: float = 720.0,
    extremes: bool = True,
    ranges: bool = True,
):
    """A valid robot document (a parsed TOML file), most keys optional."""
    lengths = _numbers(length, extremes, limit=MAX_LENGTH)
    angles = _numbers(angle, extremes, SPECIAL_ANGLES)
    doc: dict = {}
    if draw(st.booleans()):
        doc["name"] = draw(st.text(max_size=12))
    unit = draw(st.sampled_from([None, "rad", "deg"]))
    if unit:
        doc["angle_unit"] = unit
    gains = draw(st.sampled_from([None, False, True]))
    if gains is not None:
        doc["gains"] = gains
    base = {k: draw(s) for k, s in (("theta", angles), ("r", lengths)) if draw(st.booleans())}
    if base or draw(st.booleans()):
        doc["base"] = base
    joints = []
    for _ in range(draw(st.integers(min_joints, max_joints))):
        joint: dict = {}
        jtype = draw(st.sampled_from([None, "revolute", "prismatic"]))
        if jtype:
            joint["type"] = jtype
        for key, s in (("alpha", angles), ("d", lengths), ("theta", angles), ("r", lengths)):
            if draw(st.booleans()):
                joint[key] = draw(s)
        beta = draw(st.sampled_from(["auto", "auto", "given", "on", "off", "given+on"]))
        if beta.startswith("given"):
            joint["beta"] = draw(angles)
        if beta in ("on", "given+on"):
            joint["parallel"] = True
        if beta == "off":
            joint["parallel"] = False
        if gains and draw(st.booleans()):
            joint["k"] = draw(_numbers(0.5, extremes))
        if ranges and draw(st.booleans()):
            low = draw(st.floats(-12.0, 12.0))
            joint["qmin"], joint["qmax"] = low, low + draw(st.floats(1e-3, 12.0))
        joints.append(joint)
    doc["joint"] = joints
    if draw(st.booleans()):
        tool = {}
        for key, s in (
            ("alpha", angles),
            ("d", lengths),
            ("theta", angles),
            ("r", lengths),
            ("gamma", angles),
            ("b", lengths),
        ):
            if draw(st.booleans()):
                tool[key] = draw(s)
        doc["tool"] = tool
    return doc


def _to_rad(doc: dict):
    return math.radians if doc.get("angle_unit", "rad") == "deg" else float


def _parallel(alpha: float) -> bool:
    """Axis j parallel to axis j-1 (alpha a multiple of pi), computed here: the z axis of
    Rot(x, alpha) is (0, -sin alpha, cos alpha)."""
    return abs(math.sin(alpha)) < 1e-9


def expected_structure(doc: dict):
    """What the contract says a document means: (joint types, has_beta, gains, general tool,
    angle unit, parameter names)."""
    unit = doc.get("angle_unit", "rad")
    to_rad = _to_rad(doc)
    gains = doc.get("gains", False)
    types, has_beta = [], []
    names = ["theta0", "r0"]
    for j, joint in enumerate(doc["joint"], start=1):
        types.append(joint.get("type", "revolute"))
        if "beta" in joint:
            beta = True
        elif "parallel" in joint:
            beta = joint["parallel"]
        else:
            beta = _parallel(to_rad(joint.get("alpha", 0.0)))
        has_beta.append(beta)
        names += ([f"beta{j}"] if beta else []) + [f"alpha{j}", f"d{j}", f"theta{j}", f"r{j}"]
        names += [f"k{j}"] if gains else []
    tool = doc.get("tool", {})
    general = "gamma" in tool or "b" in tool
    t = len(doc["joint"]) + 1
    names += ([f"gamma{t}", f"b{t}"] if general else []) + [
        f"alpha{t}",
        f"d{t}",
        f"theta{t}",
        f"r{t}",
    ]
    return tuple(types), tuple(has_beta), gains, general, unit, tuple(names)


_ANGLES = ("beta", "alpha", "theta", "gamma")


def doc_values(doc: dict) -> dict[str, float]:
    """Every parameter of the contract's model (section 1) read from the document: angles in
    radians, lengths in metres, a key the document leaves out is 0 (the oracle's input)."""
    to_rad = _to_rad(doc)

    def read(table: dict, key: str) -> float:
        value = float(table.get(key, 0.0))
        return to_rad(value) if key in _ANGLES else value

    base = doc.get("base", {})
    if "xyz" in base:  # a general base frame (a calibrated file may have one)
        x, y, z = (float(c) for c in base["xyz"])
        roll, pitch, yaw = (to_rad(float(a)) for a in base.get("rpy", (0.0, 0.0, 0.0)))
        values = {"base.x": x, "base.y": y, "base.z": z}
        values.update({"base.roll": roll, "base.pitch": pitch, "base.yaw": yaw})
    else:
        values = {"theta0": read(base, "theta"), "r0": read(base, "r")}
    for j, joint in enumerate(doc["joint"], start=1):
        for key in ("beta", "alpha", "d", "theta", "r", "k"):
            values[f"{key}{j}"] = read(joint, key)
    t = len(doc["joint"]) + 1
    tool = doc.get("tool", {})
    for key in ("gamma", "b", "alpha", "d", "theta", "r"):
        values[f"{key}{t}"] = read(tool, key)
    return values


def doc_joint_types(doc: dict) -> tuple[str, ...]:
    return tuple(joint.get("type", "revolute") for joint in doc["joint"])


def assert_robot_means_doc(robot: jaxcal.Robot, doc: dict) -> None:
    """The robot is what the document says (structure, names, every parameter value, the
    name and the joint ranges it gives), all computed from the document here."""
    types, has_beta, gains, general, unit, names = expected_structure(doc)
    s = robot.structure
    assert (s.joint_types, s.has_beta, s.gains, s.general_tool, robot.angle_unit) == (
        types,
        has_beta,
        gains,
        general,
        unit,
    )
    assert robot.parameter_names == names
    values = doc_values(doc)
    np.testing.assert_array_equal(np.asarray(robot.params), [values[n] for n in names])
    if "name" in doc:
        assert robot.name == doc["name"]
    to_rad = _to_rad(doc)
    assert len(robot.joint_ranges) == len(doc["joint"])
    for joint, jtype, (lo, hi) in zip(doc["joint"], types, robot.joint_ranges, strict=True):
        to_unit = to_rad if jtype == "revolute" else float
        assert lo < hi
        if "qmin" in joint:
            assert lo == to_unit(joint["qmin"]), (lo, joint)
        if "qmax" in joint:
            assert hi == to_unit(joint["qmax"]), (hi, joint)


def assert_same_robot(a: jaxcal.Robot, b: jaxcal.Robot) -> None:
    sa, sb = a.structure, b.structure
    assert a.parameter_names == b.parameter_names
    assert (a.name, sa.joint_types, sa.has_beta, sa.gains, sa.general_tool, a.angle_unit) == (
        b.name,
        sb.joint_types,
        sb.has_beta,
        sb.gains,
        sb.general_tool,
        b.angle_unit,
    )
    np.testing.assert_allclose(np.asarray(a.params), np.asarray(b.params), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.joint_ranges, b.joint_ranges, rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------- data files


def read_table(path: Path) -> tuple[tuple[str, ...], tuple[tuple[float, ...], ...]]:
    """A data file read here (header, then rows of floats), not by jaxcal."""
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    columns = tuple(c.strip() for c in lines[0].split(","))
    return columns, tuple(tuple(float(c) for c in ln.split(",")) for ln in lines[1:])


def method_residuals(method: str, doc: dict, columns, rows, planes=None) -> np.ndarray:
    """The method's residuals of the robot ``doc`` on a data table, by the NumPy oracle:
    position (and pose) rows minus the measurement, orientation error as a rotation vector,
    distances to the planes (``planes``: id -> (a, b, c) of a x + b y + c z + 1 = 0), or each
    point's offset from the mean of its group. (rows, k) array."""
    table = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(columns))
    col = {c: i for i, c in enumerate(columns)}
    n = len(doc["joint"])
    joints = table[:, [col[f"q{j}"] for j in range(1, n + 1)]]
    frames = oracle.dgm(doc_values(doc), doc_joint_types(doc), joints)
    points = frames[:, :3, 3]
    id_col = ID_COLUMNS.get(method)
    ids = table[:, col[id_col]].astype(int) if id_col in col else np.zeros(len(table), int)
    if method in ("position", "pose"):
        out = points - table[:, [col[c] for c in "xyz"]]
        if method == "pose":
            rotvecs = table[:, [col[c] for c in ("wx", "wy", "wz")]]
            errors = [
                oracle.rotation_vector(f[:3, :3] @ oracle.rotation_matrix(w).T)
                for f, w in zip(frames, rotvecs, strict=True)
            ]
            out = np.hstack([out, np.array(errors)])
        return out
    if method.startswith("plane"):
        coeffs = np.array([planes[i] for i in ids], dtype=np.float64)
        norms = np.linalg.norm(coeffs, axis=1)
        return ((np.sum(coeffs * points, axis=1) + 1.0) / norms)[:, None]
    out = np.empty_like(points)
    for i in np.unique(ids):
        out[ids == i] = points[ids == i] - points[ids == i].mean(axis=0)
    return out


def assert_holds(dataset, method: str, columns, values) -> None:
    """The quad dataset is the table ``values`` (columns ``columns``): joints, the method's
    measurement columns and its ids (absent, or all 0, where the file has none)."""
    values = np.asarray(values, dtype=np.float64)
    col = {c: i for i, c in enumerate(columns)}
    joints = values[:, [col[f"q{j}"] for j in range(1, 5)]]
    np.testing.assert_array_equal(dataset.joints, joints)
    targets = values[:, [col[c] for c in TARGET_COLUMNS[method]]]
    np.testing.assert_array_equal(dataset.targets.reshape(targets.shape), targets)
    id_col = ID_COLUMNS.get(method)
    if id_col in col:
        np.testing.assert_array_equal(dataset.ids, values[:, col[id_col]])
    else:
        assert dataset.ids is None or np.all(dataset.ids == 0)


@dataclasses.dataclass(frozen=True)
class Base:
    """One method's valid data file (simulated noise-free from ``truth``): header columns and
    values (ids as ints), its calibration report and the options calibrate needs."""

    method: str
    columns: tuple[str, ...]
    rows: tuple[tuple[float, ...], ...]
    path: Path
    truth: Path
    report: dict
    extra: tuple[str, ...]


def simulate_bases(folder: Path) -> dict[str, Base]:
    """Per method: quad data simulated by ``jaxcal simulate --seed 1`` and the report of its
    calibration (``folder`` holds quad.toml)."""
    robot = folder / "quad.toml"
    out = {}
    for method in METHODS:
        extra = (PLANE_ARG,) if method == "plane-known" else ()
        data, truth = folder / f"{method}.csv", folder / f"{method}.true.toml"
        code, _, err = cli(*simulate_argv(robot, method, data, truth, "--seed", 1))
        assert code == 0, err
        report = folder / f"{method}.json"
        code, _, err = cli(
            "calibrate", robot, data, "--method", method, "--out", folder / f"{method}.cal.toml",
            "--report", report, *extra,
        )  # fmt: skip
        assert code == 0, err
        columns, rows = read_table(data)
        assert len(rows) == N_ROWS
        doc = strict_json(report.read_text())
        out[method] = Base(method, columns, rows, data, truth, doc, extra)
    return out


def mukca_terms(folder_name: str):
    """The bundled MUKCa Panda and a point term (the 50 mm socket distance) for each file of a
    vendored recording, ``tests/data/<folder_name>/<file>``."""
    folder = Path(__file__).parent / "data" / folder_name
    robot = jaxcal.load_robot(jaxcal.bundled_robot_path("panda_mukca"))
    method = jaxcal.get_method("point")
    sockets = jaxcal.Context(distances={(0, 1): 0.05})

    def term(name: str):
        return method.build_term(robot, jaxcal.load_data(folder / name, robot, "point"), sockets)

    return robot, term
