"""Property tests (hypothesis) of the error contract and of the numerics.

The contract (INTERFACE.md section 5, README "Errors"): a user mistake in a robot file, a data
file, a study file or an option prints ONE line ``jaxcal: error: ...`` on stderr and exits with
status 2, no traceback; the library raises ``ValueError`` with the same message. Generated
here, on purpose malformed or not:

1. robot files (1..8 joints, both joint types and angle units, extreme numbers, optional keys,
   gains, general tool): valid ones load and round-trip; malformed ones are a ValueError from
   `load_robot` and one line with exit 2 from ``jaxcal identifiable``;
2. data files for every method (valid ones reformatted, and malformed ones) through `load_data`
   and ``jaxcal calibrate``;
3. study files through `load_study` and ``jaxcal sweep`` (no sweep is run);
4. numerics over random robots, configurations and planes: finite kinematics and observation
   matrices, consistent rank analysis, determinism for a seed, no NaN in a report;
5. bad option values on the command line.

Everything the CLI runs is in-process (`jaxcal.cli.main`), to avoid process start-up. Known
bugs found this way are pinned at the end of the file, each named ``test_fixed_*`` with its
minimal reproduction, so they stay fixed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import re
import shutil
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, note, settings
from hypothesis import strategies as st

import jaxcal
from jaxcal._calibrate import analysis_configs
from jaxcal._data import load_data
from jaxcal._robot import axes_parallel
from jaxcal._so3 import exp_so3, log_so3
from jaxcal._sweep import load_study
from jaxcal.cli import main

METHODS = ("position", "pose", "plane-known", "plane-unknown", "point")
PLANE_ARG = "--plane=0.3,0.2,-1.5"  # a x + b y + c z + 1 = 0, z ~ 0.67 m: the quad robot reaches it
STATUSES = {"converged", "stalled", "diverged", "max_iterations"}
SUPPRESS = [HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large]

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


# ----------------------------------------------------------------------------- helpers


def cli(*argv) -> tuple[int, str, str]:
    """`jaxcal ARGV` in-process: (exit status, stdout, stderr). Any exception propagates (and
    fails the test): the contract allows none."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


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


def assert_finite_tree(value, where="report"):
    """Every number in a (JSON-like) tree is finite; None is allowed (it means 'not
    available'); bools and strings pass."""
    if isinstance(value, dict):
        for k, v in value.items():
            assert_finite_tree(v, f"{where}.{k}")
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            assert_finite_tree(v, f"{where}[{i}]")
    elif isinstance(value, bool) or value is None or isinstance(value, str):
        return
    elif isinstance(value, int | float | np.floating | np.integer):
        assert math.isfinite(float(value)), f"{where} is {value}"
    elif isinstance(value, np.ndarray):
        assert np.all(np.isfinite(value)), f"{where} has non-finite entries"
    else:
        raise AssertionError(f"{where}: unexpected type {type(value).__name__}")


_COUNTER = [0]


def fresh_dir(root: Path) -> Path:
    """A new empty folder under ``root`` (hypothesis examples cannot use tmp_path)."""
    _COUNTER[0] += 1
    path = root / f"ex{_COUNTER[0]}"
    path.mkdir()
    return path


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("props")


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


def _numbers(bound: float, extremes: bool, specials=()):
    parts = [st.floats(-bound, bound, allow_nan=False)]
    if specials:
        parts.append(st.sampled_from(specials))
    if extremes:
        parts += [
            st.integers(-(10**6), 10**6),
            st.sampled_from(EXTREMES),
            st.floats(allow_nan=False, allow_infinity=False),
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
    # jaxcal refuses lengths beyond 1000 m and joint ranges beyond 8 pi rad (or 100 m): those
    # are unit mistakes, tested as such in test_implausible_sizes_are_refused.
    lengths = _numbers(length, extremes).filter(lambda v: abs(v) <= 1000.0)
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


def expected_structure(doc: dict):
    """What the contract says a document means: (joint types, has_beta, gains, general tool,
    angle unit, parameter names)."""
    unit = doc.get("angle_unit", "rad")
    to_rad = math.radians if unit == "deg" else float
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
            beta = axes_parallel(to_rad(joint.get("alpha", 0.0)))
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


# ----------------------------------------------------------------------------- 1. robot files


@settings(max_examples=60, suppress_health_check=SUPPRESS)
@given(doc=robot_docs(), newline=st.sampled_from(["\n", "\r\n"]))
def test_valid_robot_files_load_and_round_trip(doc, newline, work):
    note(toml_document(doc))
    robot = jaxcal.robot_from_dict(doc)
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
    assert np.all(np.isfinite(np.asarray(robot.params)))
    assert all(lo < hi for lo, hi in robot.joint_ranges)
    # The file (LF or CRLF) reads as the parsed document does.
    path = fresh_dir(work) / "robot.toml"
    path.write_bytes(toml_document(doc, newline).encode("utf-8"))
    assert_same_robot(jaxcal.load_robot(path), robot)
    # Written back and read again: same names, same parameters.
    text = jaxcal.robot_to_toml(robot)
    again = jaxcal.robot_from_dict(tomllib.loads(text))
    assert_same_robot(again, robot)
    # ... and through a file, twice: a fixed point.
    jaxcal.save_robot(again, path)
    assert jaxcal.robot_to_toml(jaxcal.load_robot(path)) == jaxcal.robot_to_toml(again)


_ALLOWED = {
    "top": ("name", "angle_unit", "gains", "base", "joint", "tool"),
    "base": ("theta", "r"),
    "joint": ("type", "alpha", "d", "theta", "r", "beta", "parallel", "k", "qmin", "qmax"),
    "tool": ("alpha", "d", "theta", "r", "gamma", "b"),
}
_NUMERIC = {
    "base": ("theta", "r"),
    "joint": ("alpha", "d", "theta", "r", "beta", "qmin", "qmax"),
    "tool": ("alpha", "d", "theta", "r", "gamma", "b"),
}
WRONG_NUMBERS = (
    "1.0",
    "",
    True,
    False,
    [1.0],
    [],
    {"value": 1.0},
    Raw("1979-05-27"),
    Raw("07:32:00"),
    Raw("1979-05-27T07:32:00Z"),
)
NON_FINITE = (Raw("nan"), Raw("+nan"), Raw("-nan"), Raw("inf"), Raw("+inf"), Raw("-inf"))
HUGE = (Raw("1e400"), Raw("-1e999"), Raw("9" * 400), Raw("-" + "1" * 330))
WRONG_OTHER = {
    ("top", "name"): (5, 1.5, True, ["robot"], {"n": "robot"}),
    ("top", "angle_unit"): ("degrees", "DEG", "radian", "", 1, True, ["deg"], {"u": "deg"}),
    ("top", "gains"): ("yes", "true", 1, 0, 1.0, [True], {"g": True}),
    ("joint", "type"): ("Revolute", "rotary", "linear", "", 1, True, ["revolute"], {"t": 1}),
    ("joint", "parallel"): ("no", "false", 1, 0, 0.0, [False], {"p": False}),
}
TYPOS = [  # (table, written key, suggestion difflib gives)
    ("top", "joints", "joint"),
    ("top", "angle_units", "angle_unit"),
    ("top", "gain", "gains"),
    ("top", "Tool", "tool"),
    ("top", "bases", "base"),
    ("base", "theat", "theta"),
    ("joint", "aplha", "alpha"),
    ("joint", "typ", "type"),
    ("joint", "paralel", "parallel"),
    ("joint", "q_min", "qmin"),
    ("joint", "betta", "beta"),
    ("tool", "gama", "gamma"),
    ("tool", "thetta", "theta"),
]


def _misspell(key: str, how: int, extra: str) -> str:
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


def _table_of(doc: dict, where: str, j: int) -> dict:
    if where == "top":
        return doc
    if where == "joint":
        return doc["joint"][j]
    return doc.setdefault(where, {})


@dataclasses.dataclass
class BadFile:
    """A file that should be refused (``must_fail``), with fragments its message must hold."""

    kind: str
    content: bytes
    fragments: tuple[str, ...] = ()
    must_fail: bool = True


ROBOT_KINDS = (
    "no_joints",
    "empty_joints",
    "misspell",
    "typo",
    "wrong_number",
    "wrong_other",
    "non_finite",
    "huge",
    "unknown_table",
    "garbage",
    "not_utf8",
    "truncated",
    "qmin_qmax",
    "k_without_gains",
    "beta_and_not_parallel",
    "duplicate_key",
    "control_char",
    "tables_not_tables",
    "joint_not_table",
)


@st.composite
def malformed_robot_files(draw, kind: str):
    doc = draw(robot_docs(1, 4, extremes=False))
    fragments: tuple[str, ...] = ()
    j = draw(st.integers(0, len(doc["joint"]) - 1))
    if kind == "no_joints":
        del doc["joint"]
        fragments = ("joint",)
    elif kind == "empty_joints":
        doc["joint"] = []
        fragments = ("joint",)
    elif kind == "misspell":
        where = draw(st.sampled_from(["top", "base", "joint", "tool"]))
        table = _table_of(doc, where, j)
        key = draw(st.sampled_from(list(table) or list(_ALLOWED[where])))
        extra = draw(st.text(st.characters(codec="ascii", exclude_categories=["Cc"]), max_size=3))
        bad = _misspell(key, draw(st.integers(0, 7)), extra)
        assume(bad and bad not in _ALLOWED[where] and bad not in table)
        table[bad] = table.pop(key, 1.0)
        fragments = (repr(bad),)
    elif kind == "typo":
        where, bad, right = draw(st.sampled_from(TYPOS))
        table = _table_of(doc, where, j)
        table[bad] = table.pop(right, 1.0) if where != "top" else 1.0
        fragments = (repr(bad), f"did you mean {right!r}")
    elif kind in ("wrong_number", "non_finite", "huge"):
        where = draw(st.sampled_from(["base", "joint", "tool"]))
        key = draw(st.sampled_from(_NUMERIC[where]))
        pool = {"wrong_number": WRONG_NUMBERS, "non_finite": NON_FINITE, "huge": HUGE}[kind]
        table = _table_of(doc, where, j)
        table[key] = draw(st.sampled_from(pool))
        if key in ("qmin", "qmax"):  # the other end must be a number
            table.setdefault("qmin" if key == "qmax" else "qmax", 0.0)
        if key == "beta":
            table.pop("parallel", None)
        fragments = (key,)
    elif kind == "wrong_other":
        where, key = draw(st.sampled_from(sorted(WRONG_OTHER)))
        _table_of(doc, where, j)[key] = draw(st.sampled_from(WRONG_OTHER[(where, key)]))
        if key == "parallel":
            doc["joint"][j].pop("beta", None)
        fragments = (key,)
    elif kind == "unknown_table":
        name = draw(st.sampled_from(["extra", "joints", "links", "Tool", "world", "frame"]))
        doc[name] = draw(st.sampled_from([{"x": 1.0}, {}, [{"d": 0.1}]]))
        fragments = (repr(name),)
    elif kind == "qmin_qmax":
        value = draw(st.floats(-10, 10))
        doc["joint"][j]["qmin"] = value
        doc["joint"][j]["qmax"] = value - draw(st.sampled_from([0.0, 1.0]))
        fragments = ("qmin",)
    elif kind == "k_without_gains":
        doc["gains"] = False
        doc["joint"][j]["k"] = 0.01
        fragments = ("k", "gains")
    elif kind == "beta_and_not_parallel":
        doc["joint"][j]["beta"] = 0.0
        doc["joint"][j]["parallel"] = False
        fragments = ("beta", "parallel")
    elif kind == "tables_not_tables":
        key = draw(st.sampled_from(["base", "tool"]))
        doc[key] = draw(st.sampled_from([1.0, "x", [1.0], [{"d": 0.1}], True]))
        fragments = (key,)
    elif kind == "joint_not_table":
        doc["joint"] = draw(st.sampled_from([[1.0, 2.0], "revolute", 1.0, [[{"d": 0.1}]]]))
        fragments = ("joint",)
    text = toml_document(doc)
    content = text.encode("utf-8")
    must_fail = True
    if kind == "garbage":
        content = draw(st.binary(max_size=60))
        assume(b"joint" not in content)
    elif kind == "not_utf8":
        cut = draw(st.integers(0, len(content)))
        invalid = draw(st.sampled_from([b"\xff", b"\xc3\x28", b"\xed\xa0\x80"]))
        content = content[:cut] + invalid + content[cut:]
    elif kind == "truncated":
        content = content[: draw(st.integers(0, max(0, len(content) - 1)))]
        must_fail = False  # a cut at a line end can leave a valid robot
    elif kind == "duplicate_key":
        content = text.replace("[[joint]]\n", "[[joint]]\nd = 0.1\nd = 0.2\n", 1).encode()
        fragments = ("TOML",)
    elif kind == "control_char":  # raw control characters are not allowed in TOML strings
        content = b'name = "a\x01b"\n' + text.encode()
        fragments = ("TOML",)
    return BadFile(kind, content, fragments, must_fail)


def _expect_load_error(path: Path, bad: BadFile) -> str | None:
    """The load's message, or None when the file loaded (allowed only if not must_fail)."""
    try:
        jaxcal.load_robot(path)
    except ValueError as err:
        message = str(err)
        for fragment in bad.fragments:
            assert fragment in message, (fragment, message)
        assert str(path) in message, message  # names the file
        return message
    assert not bad.must_fail, f"{bad.kind}: loaded without error"
    return None


@pytest.mark.parametrize("kind", ROBOT_KINDS)
@settings(max_examples=10, suppress_health_check=SUPPRESS)
@given(data=st.data())
def test_malformed_robot_files_are_one_value_error(kind, data, work):
    bad = data.draw(malformed_robot_files(kind))
    note(bad.content)
    path = fresh_dir(work) / "robot.toml"
    path.write_bytes(bad.content)
    message = _expect_load_error(path, bad)
    event(f"{bad.kind}: {'refused' if message else 'loaded'}")


@pytest.mark.parametrize("kind", ROBOT_KINDS)
@settings(max_examples=3, suppress_health_check=SUPPRESS)
@given(data=st.data())
def test_malformed_robot_files_through_cli(kind, data, work):
    bad = data.draw(malformed_robot_files(kind))
    note(bad.content)
    path = fresh_dir(work) / "robot.toml"
    path.write_bytes(bad.content)
    message = _expect_load_error(path, bad)
    if message is None:
        return  # a valid robot: the identifiability run is covered elsewhere
    code, out, err = cli("identifiable", path, "--method", "position")
    assert_user_error(code, err, message=message)
    assert out == ""
    assert path.read_bytes() == bad.content  # the input is never touched


@pytest.mark.parametrize("where, bad, right", TYPOS)
def test_misspelt_robot_keys_suggest_the_right_one(where, bad, right, work):
    doc = {"joint": [{"d": 0.1}], "tool": {"d": 0.1}}
    table = _table_of(doc, where, 0)
    table[bad] = {} if bad.lower() in ("tool", "bases") else 1.0
    path = fresh_dir(work) / "robot.toml"
    path.write_text(toml_document(doc))
    code, _, err = cli("identifiable", path, "--method", "position")
    assert_user_error(code, err, str(path), repr(bad), f"did you mean {right!r}")


def test_missing_and_unreadable_robot_files(work):
    folder = fresh_dir(work)
    for target, fragment in ((folder / "nope.toml", "not found"), (folder, "directory")):
        with pytest.raises(ValueError, match=re.escape(fragment)):
            jaxcal.load_robot(target)
        code, _, err = cli("identifiable", target, "--method", "position")
        assert_user_error(code, err, str(target), fragment)


# ----------------------------------------------------------------------------- 2. data files


@dataclasses.dataclass(frozen=True)
class Base:
    """One method's valid data file: header columns and values (ids as ints)."""

    method: str
    columns: tuple[str, ...]
    rows: tuple[tuple[float, ...], ...]
    path: Path
    report: dict
    extra: tuple[str, ...]


@pytest.fixture(scope="module")
def quad_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("quad")
    (folder / "quad.toml").write_text(QUAD_TOML)
    return folder


def _read_table(path: Path) -> tuple[tuple[str, ...], tuple[tuple[float, ...], ...]]:
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    columns = tuple(c.strip() for c in lines[0].split(","))
    return columns, tuple(tuple(float(c) for c in ln.split(",")) for ln in lines[1:])


@pytest.fixture(scope="module")
def bases(quad_dir) -> dict[str, Base]:
    """Per method: data simulated by ``jaxcal simulate`` and its calibration report."""
    robot = quad_dir / "quad.toml"
    out = {}
    for method in METHODS:
        extra = (PLANE_ARG,) if method == "plane-known" else ()
        data, truth = quad_dir / f"{method}.csv", quad_dir / f"{method}.true.toml"
        code, _, err = cli(
            "simulate", robot, "--method", method, "--configs", N_ROWS, "--out", data,
            "--truth", truth, "--seed", 1, *SIM_EXTRA.get(method, ()),
        )  # fmt: skip
        assert code == 0, err
        report = quad_dir / f"{method}.json"
        code, _, err = cli(
            "calibrate", robot, data, "--method", method, "--out", quad_dir / f"{method}.cal.toml",
            "--report", report, *extra,
        )  # fmt: skip
        assert code == 0, err
        columns, rows = _read_table(data)
        assert len(rows) == N_ROWS
        out[method] = Base(method, columns, rows, data, strict_json(report.read_text()), extra)
    return out


@pytest.fixture(scope="module")
def quad(quad_dir) -> jaxcal.Robot:
    return jaxcal.load_robot(quad_dir / "quad.toml")


def _id_column(method):
    return {"point": "point", "plane-known": "plane", "plane-unknown": "plane"}.get(method)


FLOAT_FORMATS = (repr, "{:.17g}".format, "{:.17e}".format, "{:.17E}".format)
ID_FORMATS = (str, "{}.0".format, "{:+d}".format, "{}e0".format)
COMMENTS = ("# a comment", "#", "   # indented, with, commas", "#q1,q2,x", "", "   ", "\t")
BAD_TOKENS = (
    "nan",
    "NaN",
    "-nan",
    "inf",
    "-inf",
    "Infinity",
    "1e400",
    "-1e999",
    "",
    " ",
    "abc",
    "1.2.3",
    "0x10",
    "--1",
    "None",
    "1;5",
    "1 2",
    "e",
    ".",
    "\x00",
    "1e5e5",
    "true",
)
DATA_KINDS = (
    "valid",
    "drop_required",
    "drop_optional",
    "rename",
    "duplicate_column",
    "extra_column",
    "extra_joint",
    "row_short",
    "row_long",
    "bad_cell",
    "fractional_id",
    "lonely_id",
    "unknown_plane_id",
    "no_rows",
    "empty",
    "comments_only",
    "header_commented",
    "degrees",
    "few_rows",
    "not_utf8",
    "float32",
    "trailing_comma",
)


_ONLY = {
    "fractional_id": ("point", "plane-known", "plane-unknown"),
    "lonely_id": ("point",),
    "unknown_plane_id": ("plane-known",),
    "drop_optional": ("plane-known", "plane-unknown"),
}
DATA_CASES = [(m, k) for m in METHODS for k in DATA_KINDS if m in _ONLY.get(k, METHODS)]


@dataclasses.dataclass
class DataCase:
    kind: str
    content: bytes
    # "same": loads to the base values; "load": load_data refuses it; "cli": load_data may
    # accept it but calibrate refuses it (exit 2); "any": exit 0, 1 or 2.
    expect: str
    fragments: tuple[str, ...] = ()
    order: tuple[int, ...] = ()
    bad_row: int | None = None  # index of the row a line-numbered error must name


@st.composite
def data_cases(draw, base: Base, kind: str, n_joints: int = 4):
    method = base.method
    id_col = _id_column(method)
    columns = list(base.columns)
    rows = [list(r) for r in base.rows]
    expect, fragments, bad_row = "same", (), None
    # Valid-preserving reformatting: row order, column order, number formats, padding.
    order = list(range(len(rows)))
    if draw(st.booleans()):
        order = draw(st.permutations(order))
    rows = [rows[i] for i in order]
    perm = draw(st.permutations(range(len(columns)))) if draw(st.booleans()) else None
    if perm is not None:
        columns = [columns[i] for i in perm]
        rows = [[r[i] for i in perm] for r in rows]
    fmt = draw(st.sampled_from(FLOAT_FORMATS))
    id_fmt = draw(st.sampled_from(ID_FORMATS))
    pad = draw(st.sampled_from(["", " ", "\t", "  "]))

    def cell(name, value):
        if name == id_col:
            return pad + id_fmt(int(value)) + pad
        return pad + fmt(float(value)) + pad

    cells = [[cell(c, v) for c, v in zip(columns, r, strict=True)] for r in rows]
    header = [pad + c + pad for c in columns]
    required = [c for c in columns if c != id_col or method == "point"]
    pick_row = draw(st.integers(0, len(rows) - 1))
    if kind == "drop_required":
        victim = draw(st.sampled_from(required))
        k = columns.index(victim)
        header.pop(k)
        for r in cells:
            r.pop(k)
        expect, fragments = "load", (victim,)
    elif kind == "drop_optional":
        if id_col and method != "point":
            k = columns.index(id_col)
            header.pop(k)
            for r in cells:
                r.pop(k)
    elif kind == "rename":
        k = draw(st.integers(0, len(columns) - 1))
        allowed = set(base.columns)
        name = columns[k]
        candidates = [name.upper(), name + "_", name + "1", name[::-1] + "z", "Q" + name, "q5"]
        new = draw(st.sampled_from([c for c in candidates if c not in allowed]))
        header[k] = pad + new + pad
        expect, fragments = "load", (repr(new),)
    elif kind == "duplicate_column":
        k = draw(st.integers(0, len(columns) - 1))
        header.append(header[k])
        for r in cells:
            r.append(r[k])
        expect, fragments = "load", (repr(columns[k]), "twice")
    elif kind == "extra_column":
        others = {"position": "wx", "pose": "plane", "point": "plane"}.get(method, "point")
        new = draw(st.sampled_from(["temp", "time", "x2", "q0", "", others]))
        header.append(new)
        for r in cells:
            r.append("0.5")
        expect, fragments = "load", (repr(new),)
    elif kind == "extra_joint":
        header.append(f"q{n_joints + 1}")
        for r in cells:
            r.append("0.1")
        expect, fragments = "load", (f"q{n_joints + 1}", f"{n_joints} joints")
    elif kind in ("row_short", "row_long"):
        if kind == "row_short":
            cells[pick_row].pop(draw(st.integers(0, len(columns) - 1)))
        else:
            cells[pick_row].append(draw(st.sampled_from(["0", "", "1.5"])))
        expect, bad_row = "load", pick_row
    elif kind == "bad_cell":
        k = draw(st.integers(0, len(columns) - 1))
        cells[pick_row][k] = draw(st.sampled_from(BAD_TOKENS))
        expect, bad_row, fragments = "load", pick_row, (columns[k],)
    elif kind == "fractional_id" and id_col and id_col in columns:
        k = columns.index(id_col)
        cells[pick_row][k] = draw(st.sampled_from(["1.5", "0.25", "-0.5", "1e-3"]))
        expect, bad_row, fragments = "load", pick_row, ("not an integer",)
    elif kind == "lonely_id" and method == "point":
        k = columns.index(id_col)
        cells[pick_row][k] = "999"
        expect, fragments = "cli", ("999",)
    elif kind == "unknown_plane_id" and method == "plane-known":
        k = columns.index(id_col)
        for r in cells:
            r[k] = "3"
        expect, fragments = "cli", ("plane 3", "--plane")
    elif kind == "no_rows":
        cells = []
        expect, fragments = "load", ("no data rows",)
    elif kind == "few_rows":
        cells = cells[:3]
        expect = "cli"
    elif kind == "degrees":
        k = columns.index(f"q{draw(st.integers(1, n_joints))}")
        for r, values in zip(cells, rows, strict=True):
            r[k] = repr(math.degrees(values[k]))
        expect = "any"
    elif kind == "float32":
        for i, values in enumerate(rows):
            cells[i] = [
                cell(c, v) if c == id_col else repr(float(np.float32(v)))
                for c, v in zip(columns, values, strict=True)
            ]
        expect = "any"
    elif kind == "trailing_comma":
        header.append("")
        for r in cells:
            r.append("")
        expect, fragments = "load", ("''",)
    # Lines, then comment and blank lines in odd places, then line endings.
    logical = [",".join(header)] + [",".join(r) for r in cells]
    if kind == "header_commented":
        logical[0] = "#" + logical[0]
        expect = "load"
    if kind in ("empty", "comments_only"):
        logical = [] if kind == "empty" else ["# only a comment", ""]
        expect, fragments = "load", ("header",)
    inserts = draw(
        st.lists(st.tuples(st.integers(0, len(logical)), st.sampled_from(COMMENTS)), max_size=4)
    )
    physical = [(line, i) for i, line in enumerate(logical)]
    for position, text in sorted(inserts, reverse=True):
        physical.insert(position, (text, None))
    newline = draw(st.sampled_from(["\n", "\r\n"]))
    text = newline.join(line for line, _ in physical)
    if draw(st.booleans()) or not physical:
        text += newline
    if bad_row is not None:
        line_no = 1 + next(k for k, (_, i) in enumerate(physical) if i == bad_row + 1)
        fragments = (*fragments, f":{line_no}:")
    content = text.encode("utf-8")
    if kind == "not_utf8":
        cut = draw(st.integers(0, len(content)))
        content = content[:cut] + b"\xff\xfe" + content[cut:]
        expect, fragments = "load", ("not a text file",)
    return DataCase(kind, content, expect, tuple(fragments), tuple(order), bad_row)


def _assert_same_dataset(dataset, base: Base, case: DataCase, quad) -> None:
    """The reformatted file reads as the original, rows in the case's order."""
    original = load_data(base.path, quad, base.method)
    order = list(case.order)
    np.testing.assert_array_equal(dataset.joints, original.joints[order])
    np.testing.assert_array_equal(dataset.targets, original.targets[order])
    if original.ids is None:
        assert dataset.ids is None
    elif base.method == "point" or case.kind != "drop_optional":
        np.testing.assert_array_equal(dataset.ids, original.ids[order])
    else:
        assert dataset.ids is None or np.all(dataset.ids == 0)


def _load_case(folder: Path, case: DataCase, base: Base, quad):
    """load_data on the case: (path, message or None); checks what the case expects."""
    path = folder / "data.csv"
    path.write_bytes(case.content)
    try:
        dataset = load_data(path, quad, base.method)
    except ValueError as err:
        message = str(err)
        assert case.expect in ("load", "any", "cli"), f"{case.kind}: refused: {message}"
        assert str(path) in message, message
        if case.expect == "load":
            for fragment in case.fragments:
                assert fragment in message, (fragment, message)
        return path, message
    assert case.expect != "load", f"{case.kind}: accepted"
    assert dataset.joints.shape[1] == 4
    assert np.all(np.isfinite(dataset.joints)) and np.all(np.isfinite(dataset.targets))
    assert dataset.joints.shape[0] == dataset.targets.shape[0] >= 1
    if case.expect == "same":
        _assert_same_dataset(dataset, base, case, quad)
    return path, None


@pytest.mark.parametrize("method, kind", DATA_CASES)
@settings(max_examples=6, suppress_health_check=SUPPRESS)
@given(data=st.data())
def test_data_files_load_or_fail_with_one_value_error(method, kind, data, bases, quad, work):
    case = data.draw(data_cases(bases[method], kind))
    note(case.content)
    _, message = _load_case(fresh_dir(work), case, bases[method], quad)
    event(f"{case.kind}: {'refused' if message else 'loaded'}")


def _assert_outputs(folder: Path, base: Base, case: DataCase) -> dict:
    out, report = folder / "cal.toml", folder / "report.json"
    assert out.is_file() and report.is_file()
    calibrated = jaxcal.load_robot(out)
    assert np.all(np.isfinite(np.asarray(calibrated.params)))
    doc = strict_json(report.read_text())
    for key in ("method", "solver", "status", "iterations", "rms_before", "rms_after"):
        assert key in doc
    for key in ("identified", "non_identifiable", "planes"):
        assert key in doc
    assert doc["status"] in STATUSES
    if doc["status"] == "converged":
        assert math.isfinite(doc["rms_after"]) and math.isfinite(doc["rms_before"])
        for entry in doc["identified"].values():
            assert math.isfinite(entry["estimate"])
    return doc


@pytest.mark.parametrize("method, kind", DATA_CASES)
@settings(max_examples=2, suppress_health_check=SUPPRESS)
@given(data=st.data())
def test_data_files_through_calibrate(method, kind, data, bases, quad, quad_dir, work):
    base = bases[method]
    case = data.draw(data_cases(base, kind))
    note(case.content)
    folder = fresh_dir(work)
    path, message = _load_case(folder, case, base, quad)
    out, report = folder / "cal.toml", folder / "report.json"
    code, _, err = cli(
        "calibrate", quad_dir / "quad.toml", path, "--method", method, "--out", out,
        "--report", report, *base.extra,
    )  # fmt: skip
    assert path.read_bytes() == case.content
    event(f"{case.kind}: exit {code}")
    assert code in (0, 1, 2), (code, err)
    assert "Traceback" not in err
    if message is not None:
        assert_user_error(code, err, message=message)
    if code == 2:
        assert_user_error(code, err, *(case.fragments if case.expect == "cli" else ()))
        assert case.expect in ("load", "cli", "any"), err
        assert not out.exists() and not report.exists()  # nothing half-written
        return
    assert case.expect in ("same", "any"), f"{case.kind}: exit {code}"
    doc = _assert_outputs(folder, base, case)
    if case.expect == "same":
        # A reformatted file calibrates as the original (rows in another order at most).
        assert code == 0 and doc["status"] == "converged", err
        assert doc["identified"].keys() == base.report["identified"].keys()
        for name, entry in doc["identified"].items():
            assert abs(entry["estimate"] - base.report["identified"][name]["estimate"]) < 1e-6


@pytest.mark.parametrize("method", METHODS)
def test_crlf_data_is_accepted(method, bases, quad, work):
    path = fresh_dir(work) / "crlf.csv"
    path.write_bytes(bases[method].path.read_bytes().replace(b"\n", b"\r\n"))
    dataset = load_data(path, quad, method)
    original = load_data(bases[method].path, quad, method)
    np.testing.assert_array_equal(dataset.joints, original.joints)


def test_missing_data_file_and_bad_method(bases, quad, quad_dir, work):
    folder = fresh_dir(work)
    robot = quad_dir / "quad.toml"
    missing = folder / "nope.csv"
    code, _, err = cli("calibrate", robot, missing, "--method", "position", "--out", folder / "o")
    assert_user_error(code, err, str(missing), "not found")
    with pytest.raises(ValueError, match="did you mean 'position'"):
        load_data(bases["position"].path, quad, "positon")
    with pytest.raises(ValueError, match="grad"):
        load_data(bases["position"].path, quad, "position", joint_unit="grad")


def test_joint_readings_in_degrees_are_refused_with_the_fix(bases, quad, quad_dir, work):
    base = bases["position"]
    lines = base.path.read_text().splitlines()
    data = [ln for ln in lines if not ln.startswith("#")]
    rows = [[float(c) for c in ln.split(",")] for ln in data[1:]]
    text = (
        data[0]
        + "\n"
        + "\n".join(
            ",".join(repr(math.degrees(v)) if k < 4 else repr(v) for k, v in enumerate(r))
            for r in rows
        )
    )
    path = fresh_dir(work) / "deg.csv"
    path.write_text(text + "\n")
    with pytest.raises(ValueError, match="--joint-unit deg"):
        load_data(path, quad, "position")
    dataset = load_data(path, quad, "position", joint_unit="deg")
    np.testing.assert_allclose(dataset.joints, load_data(base.path, quad, "position").joints)


# ----------------------------------------------------------------------------- 3. study files

STUDY_KEYS = (
    "robot",
    "methods",
    "solvers",
    "error_levels",
    "noise",
    "n_configs",
    "trials",
    "held_out",
    "seed",
    "chunk",
    "max_iterations",
    "planes",
    "group_size",
    "name",
    "description",
)


def _one_or_list(draw, strategy, max_size=3):
    if draw(st.booleans()):
        return draw(strategy)
    return draw(st.lists(strategy, min_size=1, max_size=max_size))


@st.composite
def study_docs(draw):
    doc = {"robot": "quad.toml"}
    doc["methods"] = (
        draw(st.sampled_from(METHODS))
        if draw(st.booleans())
        else draw(st.lists(st.sampled_from(METHODS), min_size=1, max_size=3, unique=True))
    )
    if draw(st.booleans()):
        doc["solvers"] = (
            draw(st.sampled_from(["lm", "gn"]))
            if draw(st.booleans())
            else draw(st.lists(st.sampled_from(["lm", "gn"]), min_size=1, max_size=2, unique=True))
        )
    doc["error_levels"] = _one_or_list(draw, st.one_of(st.floats(0, 0.01), st.integers(0, 1)))
    if draw(st.booleans()):
        number = st.floats(0, 1e-3)
        doc["noise"] = _one_or_list(
            draw, st.one_of(number, st.lists(number, min_size=2, max_size=2))
        )
    if draw(st.booleans()):
        doc["n_configs"] = _one_or_list(draw, st.integers(10, 500))
    for key, low in (
        ("trials", 1),
        ("held_out", 10),
        ("seed", 0),
        ("chunk", 1),
        ("max_iterations", 1),
        ("group_size", 2),
    ):
        if draw(st.booleans()):
            doc[key] = draw(st.integers(low, low + 1000))
    if draw(st.booleans()):
        doc["planes"] = draw(
            st.lists(st.sampled_from(["0.3,0.2,-1.5", "0,0,1,0.6", "1:0.3,0.2,-1.5"]), max_size=1)
        )
    if draw(st.booleans()):
        doc["name"] = draw(st.text(max_size=10))
    return doc


def _n_cells(doc) -> int:
    def count(key, default):
        value = doc.get(key, default)
        return len(value) if isinstance(value, list) else 1

    return (
        count("methods", None)
        * count("solvers", ["lm"])
        * count("error_levels", None)
        * count("noise", [0.0])
        * count("n_configs", [100])
    )


@settings(max_examples=30, suppress_health_check=SUPPRESS)
@given(doc=study_docs())
def test_valid_study_files_load(doc, quad_dir, work):
    folder = fresh_dir(work)
    shutil.copy(quad_dir / "quad.toml", folder / "quad.toml")
    path = folder / "study.toml"
    path.write_text(toml_document(doc))
    study = load_study(path)
    assert len(study.cells()) == _n_cells(doc)
    assert all(math.isfinite(v) and v >= 0 for v in study.error_levels)
    assert all(n >= 10 for n in study.n_configs)
    assert study.trials == doc.get("trials", 40)
    assert load_study(path).digest == study.digest  # a pure function of the file
    if any(m.startswith("plane") for m in study.methods):
        assert study.planes
    assert load_study(path, trials=3, seed=5).trials == 3


STUDY_WRONG = {
    "robot": (5, ["quad.toml"], {"p": "quad.toml"}, "missing.toml", "bad_robot.toml", ""),
    "methods": (5, [1], [["position"]], {"m": 1}, "positon", ["position", "Pose"], [], "plane"),
    "solvers": (3, "LM", ["lm", "newton"], [True], []),
    "error_levels": ("x", [True], ["0.1"], [], -0.001, [0.001, -1], {"e": 1}),
    "noise": ("x", [[1.0]], [[1.0, 2.0, 3.0]], [-1.0], [True], [[0.0, -1.0]], {"n": 1}),
    "n_configs": (1.5, [10.5], ["100"], [], 9, [100, 5], 0, -10, True),
    "trials": (0, -1, 1.5, "10", True, [10]),
    "held_out": (9, 0, 1.5, "x"),
    "seed": (-1, 1.5, "7", True),
    "chunk": (0, -5, 2.5),
    "max_iterations": (0, -1, "60"),
    "group_size": (1, 0, 2.5),
    "planes": ("0.3,0.2,-1.5", [1.0], ["1,2"], ["0,0,0"], ["a,b,c"], ["x:1,2,3"], [["1,2,3"]]),
}


@st.composite
def malformed_studies(draw, kind: str, key: str | None):
    doc = draw(study_docs())
    if kind == "wrong":
        doc[key] = draw(st.sampled_from(STUDY_WRONG[key]))
        if key == "planes":  # ... only matters with a plane method
            doc["methods"] = ["plane-known"]
    elif kind == "missing":
        del doc[key]
    elif kind == "misspell":
        key = draw(st.sampled_from(list(doc)))
        bad = _misspell(key, draw(st.integers(0, 6)), "")
        assume(bad not in STUDY_KEYS and bad not in doc)
        doc[bad] = doc.pop(key)
        key = bad
    text = toml_document(doc)
    if kind == "syntax":
        text = draw(st.sampled_from(["methods = [", "= 1", "a = 1\na = 2", "[x\n", "\x00"]))
    return kind, key, text


STUDY_CASES = (
    [("wrong", key) for key in sorted(STUDY_WRONG)]
    + [("missing", key) for key in ("robot", "methods", "error_levels")]
    + [("misspell", None), ("syntax", None)]
)


@pytest.mark.parametrize("kind, key", STUDY_CASES)
@settings(max_examples=6, suppress_health_check=SUPPRESS)
@given(data=st.data())
def test_malformed_study_files_are_one_line_errors(kind, key, data, quad_dir, work):
    kind, key, text = data.draw(malformed_studies(kind, key))
    note(text)
    event(f"{kind} {key}")
    folder = fresh_dir(work)
    shutil.copy(quad_dir / "quad.toml", folder / "quad.toml")
    (folder / "bad_robot.toml").write_text("[[joint]]\nd = nan\n")
    path = folder / "study.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        load_study(path)
    message = str(info.value)
    assert any(str(p) in message for p in (path, folder, folder.resolve())), message
    if kind in ("wrong", "missing", "misspell") and key not in ("robot", "planes"):
        assert key.rstrip("s") in message, (key, message)
    code, out, err = cli("sweep", path, "--out", folder / "results", "--quiet")
    assert_user_error(code, err, message=message)
    assert not (folder / "results").exists()
    assert path.read_text() == text


def test_study_overrides_and_missing_file(quad_dir, work):
    folder = fresh_dir(work)
    shutil.copy(quad_dir / "quad.toml", folder / "quad.toml")
    path = folder / "study.toml"
    path.write_text(toml_document({"robot": "quad.toml", "methods": "position", "error_levels": 0}))
    with pytest.raises(ValueError, match="--trials"):
        load_study(path, trials=0)
    code, _, err = cli("sweep", path, "--out", folder / "r", "--trials", "0")
    assert_user_error(code, err, "--trials")
    code, _, err = cli("sweep", folder / "nope.toml", "--out", folder / "r")
    assert_user_error(code, err, "nope.toml", "not found")


# ----------------------------------------------------------------------------- 4. numerics

_SMALL = dict(length=1.0, angle=100.0, extremes=False, ranges=False)


@st.composite
def unit_vectors(draw):
    v = np.array(draw(st.lists(st.floats(-1, 1), min_size=3, max_size=3)))
    assume(np.linalg.norm(v) > 1e-3)
    return v / np.linalg.norm(v)


N_CONFIGS = 6


def _configs(data, n):
    row = st.lists(st.floats(-10, 10), min_size=n, max_size=n)
    return np.array(data.draw(st.lists(row, min_size=N_CONFIGS, max_size=N_CONFIGS)))


def _check_rank_analysis(w: np.ndarray, names: tuple[str, ...]) -> None:
    assert w.shape[1] == len(names)
    assert np.all(np.isfinite(w))
    base = jaxcal.identify_base_parameters(w, names)
    assert base.rank == len(base.identifiable) > 0
    assert set(base.identifiable).isdisjoint(base.non_identifiable)
    assert tuple(sorted(base.identifiable + base.non_identifiable, key=names.index)) == names
    assert [n for n in names if n in base.identifiable] == list(base.identifiable)
    assert set(base.no_effect) <= set(base.non_identifiable)
    assert not math.isnan(base.condition_number)


def _w(robot, term) -> np.ndarray:
    problem = jaxcal.Problem(robot.structure, (term,))
    assert problem.parameter_names == robot.parameter_names
    w = np.asarray(jaxcal.observation_matrix(problem, problem.initial_vector(robot)))
    assert w.shape == (term.n_rows, robot.structure.n_params)
    return w


def _variants(robot, seed):
    """The robot and a perturbed copy: the same compiled code at other parameter values."""
    rng = np.random.default_rng(seed)
    return robot, robot.with_params(robot.params + 0.05 * rng.normal(size=robot.params.shape))


# The most expensive compiles are the observation matrices of position and pose terms (seconds
# for 7 joints), so the plane test covers 2..7 joints and the position / pose test 2..4.
@settings(max_examples=4, suppress_health_check=SUPPRESS)
@given(doc=robot_docs(2, 7, **_SMALL), data=st.data())
def test_terminal_point_and_plane_observation_matrix_are_finite(doc, data):
    robot = jaxcal.robot_from_dict(doc)
    joints = _configs(data, robot.n_joints)
    normal, offset = data.draw(unit_vectors()), data.draw(st.floats(-2, 2))
    for r in _variants(robot, data.draw(st.integers(0, 2**16))):
        points = np.asarray(jaxcal.terminal_point(r, joints))
        assert points.shape == (N_CONFIGS, 3) and np.all(np.isfinite(points))
        term = jaxcal.plane_term(r, joints, {0: (normal, offset)}, unknown=False)
        _check_rank_analysis(_w(r, term), r.parameter_names)


@settings(max_examples=2, suppress_health_check=SUPPRESS)
@given(doc=robot_docs(2, 4, **_SMALL), data=st.data())
def test_position_and_pose_observation_matrices_are_finite(doc, data):
    robot = jaxcal.robot_from_dict(doc)
    joints = _configs(data, robot.n_joints)
    row = st.lists(st.floats(-1.8, 1.8), min_size=3, max_size=3)
    rotvecs = np.array(data.draw(st.lists(row, min_size=N_CONFIGS, max_size=N_CONFIGS)))
    for r in _variants(robot, data.draw(st.integers(0, 2**16))):
        rotation, points = (np.asarray(a) for a in jaxcal.tool_frame(r, joints))
        assert np.all(np.isfinite(rotation)) and np.all(np.isfinite(points))
        w_position = _w(r, jaxcal.position_term(r, joints, points + 1e-3))
        assert np.all(np.isfinite(w_position))
        # Orientation measured at the model's (the usual case) and anywhere (up to ~pi away).
        for targets in (np.asarray(log_so3(rotation)), rotvecs):
            w_pose = _w(r, jaxcal.pose_term(r, joints, np.hstack([points, targets])))
            assert np.all(np.isfinite(w_pose))
            # The pose rows hold the position rows.
            np.testing.assert_allclose(
                w_pose.reshape(N_CONFIGS, 6, -1)[:, :3].reshape(-1, w_pose.shape[1]),
                w_position,
                rtol=0,
                atol=1e-12,
            )
            _check_rank_analysis(np.vstack([w_position, w_pose]), r.parameter_names)


@settings(max_examples=3, suppress_health_check=SUPPRESS)
@given(doc=robot_docs(2, 4, **_SMALL), seed=st.integers(0, 2**31))
def test_structural_identifiability_is_deterministic(doc, seed):
    robot = jaxcal.robot_from_dict(doc)
    term = jaxcal.position_term(robot, np.zeros((2, robot.n_joints)), np.zeros((2, 3)))
    problem = jaxcal.Problem(robot.structure, (term,))
    a = jaxcal.structural_identifiability(robot, problem, seed=seed)
    b = jaxcal.structural_identifiability(robot, problem, seed=seed)
    assert (a.identifiable, a.non_identifiable, a.no_effect, a.rank) == (
        b.identifiable,
        b.non_identifiable,
        b.no_effect,
        b.rank,
    )
    assert a.regrouping == b.regrouping
    assert a.rank == len(a.identifiable) > 0
    assert tuple(sorted(a.identifiable + a.non_identifiable, key=a.parameters.index)) == (
        a.parameters
    )


@settings(max_examples=2, suppress_health_check=SUPPRESS)
@given(doc=robot_docs(3, 4, length=1.0, angle=math.pi, extremes=False, ranges=False))
def test_noise_free_calibration_report_has_no_nan(doc):
    robot = jaxcal.robot_from_dict(doc)
    rng = np.random.default_rng(0)
    errors = 1e-3 * rng.normal(size=robot.structure.n_params)
    real = robot.with_params(np.asarray(robot.params) + errors)
    low, high = np.array(robot.joint_ranges).T
    # As many configurations as the structural analysis uses: its compile is shared.
    joints = rng.uniform(low, high, size=(analysis_configs(robot), robot.n_joints))
    term = jaxcal.position_term(robot, joints, np.asarray(jaxcal.terminal_point(real, joints)))
    try:
        result = jaxcal.calibrate(robot, term)
    except ValueError as err:  # documented refusals (weak data, too few measurements)
        event("refused")
        note(f"refused: {err}")
        return
    event(f"status {result.status}")
    report = result.report("position")
    assert report["status"] in STATUSES
    assert_finite_tree(report)
    assert np.all(np.isfinite(np.asarray(result.robot.params)))
    if result.converged:
        assert result.rms_after <= result.rms_before


@pytest.mark.parametrize("method", METHODS)
def test_simulate_is_deterministic_for_a_seed(method, bases, quad_dir, work):
    """The fixture's ``simulate --seed 1`` again: the same bytes."""
    folder = fresh_dir(work)
    data, truth = folder / "data.csv", folder / "true.toml"
    code, _, err = cli(
        "simulate", quad_dir / "quad.toml", "--method", method, "--configs", N_ROWS,
        "--out", data, "--truth", truth, "--seed", 1, *SIM_EXTRA.get(method, ()),
    )  # fmt: skip
    assert code == 0, err
    assert data.read_bytes() == bases[method].path.read_bytes()
    assert truth.read_bytes() == (quad_dir / f"{method}.true.toml").read_bytes()


def test_simulate_depends_on_the_seed(bases, quad_dir, work):
    folder = fresh_dir(work)
    data = folder / "data.csv"
    code, _, err = cli(
        "simulate", quad_dir / "quad.toml", "--method", "position", "--configs", N_ROWS,
        "--out", data, "--truth", folder / "t.toml", "--seed", 2,
    )  # fmt: skip
    assert code == 0, err
    assert data.read_bytes() != bases["position"].path.read_bytes()


# ----------------------------------------------------------------------------- 5. options


def _option_cases(robot, data, plane_data, folder):
    out, truth = folder / "out.toml", folder / "t.csv"
    ident = ["identifiable", robot, "--method", "position"]
    cal = ["calibrate", robot, data, "--method", "position", "--out", out]
    sim = ["simulate", robot, "--method", "position", "--configs", 20, "--out", truth]
    sim += ["--truth", folder / "true.toml"]
    return [
        ([], "no command"),
        (["bogus"], "bogus"),
        (["--bogus"], "--bogus"),
        (["identifiable"], "robot"),
        (["identifiable", robot], "--method"),
        (ident + ["--configs", 0], "--configs"),
        (ident + ["--configs", -3], "--configs"),
        (ident + ["--configs", "x"], "--configs"),
        (ident + ["--plane=1,2"], "--plane"),
        (ident + ["--plane=a,b,c"], "--plane"),
        (ident + ["--plane=0,0,0"], "degenerate"),
        (ident + ["--plane=0,0,0,1"], "normal"),
        (ident + ["--plane=nan,0,1"], "--plane"),
        (ident + ["--plane=1,inf,1"], "--plane"),
        (ident + ["--plane=x:0.3,0.2,-1.5"], "--plane"),
        (ident + ["--plane=0.3,0.2,-1.5", "--plane=0:0.3,0.2,-1.6"], "twice"),
        (["identifiable", robot, "--method", "plane-known", "--plane=0,0,1,1000"], "reach"),
        (["identifiable", robot, "--method", "xx"], "xx"),
        (["identifiable", robot, "--method", "positon"], "positon"),
        (ident + ["--prefer", "r99"], "r99"),
        (ident + ["--prefer", "theta0,theta0"], "twice"),
        (ident + ["--unknown-option"], "--unknown-option"),
        (ident + ["--seed", "x"], "--seed"),
        (cal[:-2], "--out"),
        (cal + ["--solver", "xx"], "xx"),
        (cal + ["--joint-unit", "grad"], "grad"),
        (cal + ["--max-iterations", 0], "--max-iterations"),
        (cal + ["--max-iterations", -5], "--max-iterations"),
        (cal + ["--prefer", "r99"], "r99"),
        (cal + ["--plane=1,2"], "--plane"),
        (cal + ["--add", "position"], "--add"),
        (cal + ["--add", f"position:{data}:-1"], "weight"),
        (cal + ["--add", f"position:{data}:nan"], "--add"),
        (cal + ["--add", f"positon:{data}"], "positon"),
        (cal + ["--add", f"position:{folder / 'nope.csv'}"], "nope.csv"),
        (cal + ["--weight", "x"], "--weight"),
        (["calibrate", robot, data, "--method", "position", "--out", data], "input"),
        (["calibrate", robot, data, "--method", "position", "--out", robot], "input"),
        (["calibrate", robot, data, "--method", "position", "--out", folder], "directory"),
        (cal[:-1] + [folder / "no" / "out.toml"], "does not exist"),
        (cal + ["--report", out], "two outputs"),
        (["calibrate", robot, plane_data, "--method", "plane-known", "--out", out], "--plane"),
        (sim[:4] + sim[6:], "--configs"),
        (sim + ["--configs", 0], "--configs"),
        (sim + ["--configs", -3], "--configs"),
        (sim + ["--error-scale=-1"], "negative"),
        (sim + ["--error-scale=a"], "--error-scale"),
        (sim + ["--error-scale=1,2,3,4"], "--error-scale"),
        (sim + ["--error-scale=nan"], "--error-scale"),
        (sim + ["--noise=x"], "--noise"),
        (sim + ["--noise=-1"], "negative"),
        (sim + ["--noise=1,2,3"], "--noise"),
        (sim + ["--joint-noise", "-1"], "negative"),
        (sim + ["--method", "xx"], "xx"),
        (sim + ["--plane=0,0,0"], "degenerate"),
        (["simulate", robot, "--method", "position", "--configs", 5, "--out", out], "--truth"),
        (["paper-example", "--robot", folder / "nope.toml"], "nope.toml"),
        (["sweep"], "study"),
        (["sweep", folder / "nope.toml"], "--out"),
    ]


def test_bad_options_are_one_line_errors(bases, quad_dir, work):
    folder = fresh_dir(work)
    robot = quad_dir / "quad.toml"
    data = bases["position"].path
    before = {p: p.read_bytes() for p in (robot, data)}
    for argv, fragment in _option_cases(robot, data, bases["plane-known"].path, folder):
        code, out, err = cli(*argv)
        assert_user_error(code, err, fragment)
        assert out == "", argv
        assert sorted(folder.iterdir()) == [], (argv, sorted(folder.iterdir()))
    assert {p: p.read_bytes() for p in before} == before


def test_existing_output_needs_force(bases, quad_dir, work):
    folder = fresh_dir(work)
    out = folder / "out.toml"
    out.write_text("keep me\n")
    robot, data = quad_dir / "quad.toml", bases["position"].path
    code, _, err = cli("calibrate", robot, data, "--method", "position", "--out", out)
    assert_user_error(code, err, "--force")
    assert out.read_text() == "keep me\n"


# ----------------------------------------------------------------------------- known bugs
# Each was a bug, found by the property tests above; the minimal reproduction stays as a test.


def _quad(work) -> Path:
    path = fresh_dir(work) / "quad.toml"
    path.write_text(QUAD_TOML)
    return path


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
        "simulate": ["simulate", robot, "--method", "position", "--configs", N_ROWS,
                     "--out", folder / "d.csv", "--truth", folder / "t.toml"],
    }[command]  # fmt: skip
    code, _, err = cli(*argv, "--seed", -1)
    assert_user_error(code, err, "--seed")


def test_fixed_identifiable_absurd_configs(work):
    code, _, err = cli("identifiable", _quad(work), "--method", "position", "--configs", 10**30)
    assert_user_error(code, err, "--configs")


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_fixed_simulate_joint_noise_not_finite(value, work):
    robot = _quad(work)
    data = robot.parent / "d.csv"
    code, _, err = cli(
        "simulate", robot, "--method", "position", "--configs", N_ROWS, "--out", data,
        "--truth", robot.parent / "t.toml", "--joint-noise", value,
    )  # fmt: skip
    assert_user_error(code, err, "--joint-noise")


@pytest.mark.parametrize("value", ["0", "1", "-1"])
def test_fixed_simulate_group_size(value, work):
    robot = _quad(work)
    code, _, err = cli(
        "simulate", robot, "--method", "point", "--configs", N_ROWS,
        "--out", robot.parent / "d.csv", "--truth", robot.parent / "t.toml", "--group-size", value,
    )  # fmt: skip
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
    assert code in (0, 2)
    if code == 2:
        assert_user_error(code, err, "qmin")


def test_fixed_huge_length_silently_rank_zero(work):
    path = fresh_dir(work) / "r.toml"
    path.write_text("[[joint]]\nalpha = 1.0\nd = 0.3\n[[joint]]\nalpha = 1.0\nd = 0.3\n"
                    "[tool]\nd = 1e300\n")  # fmt: skip
    code, out, err = cli("identifiable", path, "--method", "position", "--json")
    if code == 2:
        assert_user_error(code, err, "tool")
    else:
        assert strict_json(out)["rank"] > 0


@pytest.mark.parametrize("scale", [1e200, 1e-200])
def test_fixed_rank_analysis_scale(scale):
    w = scale * np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    base = jaxcal.identify_base_parameters(w, ("a", "b"))
    assert base.rank == 2
    assert math.isfinite(base.condition_number)


def test_fixed_robot_file_with_bom_loads(work):
    path = fresh_dir(work) / "r.toml"
    path.write_bytes(b"\xef\xbb\xbf" + QUAD_TOML.encode())
    assert jaxcal.load_robot(path).n_joints == 4


def test_fixed_data_file_with_bom_loads(bases, quad, work):
    path = fresh_dir(work) / "bom.csv"
    path.write_bytes(b"\xef\xbb\xbf" + bases["position"].path.read_bytes())
    assert load_data(path, quad, "position").n_configs == N_ROWS


@pytest.mark.parametrize("method", ["point", "plane-unknown"])
def test_fixed_huge_ids_overflow(method, quad, work):
    column = "point" if method == "point" else "plane"
    path = fresh_dir(work) / "ids.csv"
    path.write_text(
        f"q1,q2,q3,q4,{column}\n0.1,0.2,0.3,0.4,1e19\n0.2,0.1,0.3,0.4,1e19\n"
        "0.3,0.2,0.1,0.4,2e19\n0.4,0.3,0.2,0.1,2e19\n"
    )
    with pytest.raises(ValueError, match=column):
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
    assert abs(np.linalg.norm(rotvec) - math.pi) < 1e-9


def test_fixed_pose_residual_of_a_flipped_tool(quad):
    joints = np.random.default_rng(0).uniform(-1, 1, (3, 4))
    rotation, position = (np.asarray(a) for a in jaxcal.tool_frame(quad, joints))
    flipped = rotation @ np.diag([1.0, -1.0, -1.0])  # 180 deg about the tool's x axis
    # Rotation vectors of the flipped frames (angles below pi here: log and exp agree).
    targets = np.asarray(log_so3(flipped))
    np.testing.assert_allclose(np.asarray(exp_so3(targets)), flipped, atol=1e-9)
    term = jaxcal.pose_term(quad, joints, np.hstack([position, targets]))
    problem = jaxcal.Problem(quad.structure, (term,))
    residuals = np.asarray(problem.residuals(problem.initial_vector(quad))).reshape(3, 6)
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


@pytest.mark.parametrize(
    ("table", "key", "value"),
    [("[tool]", "d", 5000.0), ("[[joint]] 1", "r", -1e6), ("[[joint]] 1", "qmax", 1e4)],
)
def test_implausible_sizes_are_refused(table, key, value, tmp_path):
    """A length beyond 1000 m or a joint range beyond 8 pi rad is a unit mistake."""
    doc = {"joint": [{"alpha": 0.5, "d": 0.3}, {"alpha": 1.0}], "tool": {"d": 0.1}}
    if table == "[tool]":
        doc["tool"][key] = value
    elif key == "qmax":
        doc["joint"][0].update(qmin=0.0, qmax=value)
    else:
        doc["joint"][0][key] = value
    with pytest.raises(ValueError, match=re.escape(table)):
        jaxcal.robot_from_dict(doc, source="r.toml")
