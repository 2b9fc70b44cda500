"""Property tests of robot files (INTERFACE.md section 2).

Generated robot files (1..8 joints, both joint types and angle units, extreme numbers, optional
keys, gains, general tool): valid ones mean what the document says (structure, names, values
and ranges, computed from the document here) and round-trip; malformed ones are a ValueError
from `load_robot` and one line with exit 2 from ``jaxcal identifiable``.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path

import pytest
from hypothesis import assume, event, given, note, settings
from hypothesis import strategies as st
from props_support import (
    SUPPRESS,
    Raw,
    assert_robot_means_doc,
    assert_same_robot,
    assert_user_error,
    cli,
    expected_structure,
    fresh_dir,
    misspell,
    robot_docs,
    strict_json,
    toml_document,
)

import jaxcal


@settings(max_examples=60, suppress_health_check=SUPPRESS)
@given(doc=robot_docs(), newline=st.sampled_from(["\n", "\r\n"]))
def test_valid_robot_files_load_and_round_trip(doc, newline, work):
    note(toml_document(doc))
    robot = jaxcal.robot_from_dict(doc)
    assert_robot_means_doc(robot, doc)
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


def _table_of(doc: dict, where: str, j: int) -> dict:
    if where == "top":
        return doc
    if where == "joint":
        return doc["joint"][j]
    return doc.setdefault(where, {})


@dataclasses.dataclass
class BadFile:
    """A file that must be refused (``must_fail``), its message holding ``fragments``; or
    one that may load (a truncated one), and must then be the robot ``meaning`` (the file's
    document, parsed here by tomllib), refused only where ``fragments`` name why."""

    kind: str
    content: bytes
    fragments: tuple[str, ...] = ()
    must_fail: bool = True
    meaning: dict | None = None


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


def _truncated(content: bytes) -> BadFile:
    """What a file cut short must do. Not UTF-8 or not TOML (checked here, with tomllib):
    refused. No joint left: refused, naming the joints. Otherwise it is the robot the
    parsed prefix describes; only when its last joint kept qmin and lost (part of) qmax may
    it be refused instead, naming qmin."""
    try:
        doc = tomllib.loads(content.decode("utf-8"))
    except UnicodeDecodeError:
        return BadFile("truncated", content)
    except tomllib.TOMLDecodeError:
        return BadFile("truncated", content, ("TOML",))
    if not doc.get("joint"):
        return BadFile("truncated", content, ("joint",))
    fragments = ("qmin",) if "qmin" in doc["joint"][-1] else ()
    return BadFile("truncated", content, fragments, must_fail=False, meaning=doc)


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
        bad = misspell(key, draw(st.integers(0, 7)), extra)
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
    if kind == "garbage":
        content = draw(st.binary(max_size=60))
        assume(b"joint" not in content)
    elif kind == "not_utf8":
        cut = draw(st.integers(0, len(content)))
        invalid = draw(st.sampled_from([b"\xff", b"\xc3\x28", b"\xed\xa0\x80"]))
        content = content[:cut] + invalid + content[cut:]
    elif kind == "truncated":
        return _truncated(content[: draw(st.integers(0, max(0, len(content) - 1)))])
    elif kind == "duplicate_key":
        content = text.replace("[[joint]]\n", "[[joint]]\nd = 0.1\nd = 0.2\n", 1).encode()
        fragments = ("TOML",)
    elif kind == "control_char":  # raw control characters are not allowed in TOML strings
        content = b'name = "a\x01b"\n' + text.encode()
        fragments = ("TOML",)
    return BadFile(kind, content, fragments)


def _expect_load_error(path: Path, bad: BadFile) -> str | None:
    """The load's message, or None when the file loaded (allowed only if not must_fail, and
    then the robot is the document the file holds)."""
    try:
        robot = jaxcal.load_robot(path)
    except ValueError as err:
        message = str(err)
        assert bad.must_fail or bad.fragments, f"{bad.kind}: refused: {message}"
        for fragment in bad.fragments:
            assert fragment in message, (fragment, message)
        assert str(path) in message, message  # names the file
        return message
    assert not bad.must_fail, f"{bad.kind}: loaded without error"
    assert_robot_means_doc(robot, bad.meaning)
    return None


def _draw_and_load(data, kind: str, work: Path) -> tuple[BadFile, Path, str | None]:
    """A malformed file of the kind, written to a fresh folder and loaded (see
    `_expect_load_error`): (the file, its path, the load's message or None)."""
    bad = data.draw(malformed_robot_files(kind))
    note(bad.content)
    path = fresh_dir(work) / "robot.toml"
    path.write_bytes(bad.content)
    message = _expect_load_error(path, bad)
    event(f"{bad.kind}: {'refused' if message else 'loaded'}")
    return bad, path, message


@pytest.mark.parametrize("kind", ROBOT_KINDS)
@settings(max_examples=10, suppress_health_check=SUPPRESS)
@given(data=st.data())
def test_malformed_robot_files_are_one_value_error(kind, data, work):
    _draw_and_load(data, kind, work)


@pytest.mark.parametrize("kind", ROBOT_KINDS)
@settings(max_examples=3, suppress_health_check=SUPPRESS)
@given(data=st.data())
def test_malformed_robot_files_through_cli(kind, data, work):
    bad, path, message = _draw_and_load(data, kind, work)
    code, out, err = cli("identifiable", path, "--method", "position", "--json")
    if message is None:
        # A truncated file that is still a robot: the command reads the document's parameters.
        assert code == 0, err
        assert strict_json(out)["parameters"] == list(expected_structure(bad.meaning)[5])
    else:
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
