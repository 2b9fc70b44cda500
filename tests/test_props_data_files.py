"""Property tests of data files (INTERFACE.md section 4), for every method.

Each method's file simulated (noise-free) for the quad robot is rewritten in every valid way
(row and column order, number formats, padding, comments, line endings) and broken in many
ways, then given to `load_data` and ``jaxcal calibrate``. A file that loads holds the numbers
the test wrote (compared with the table it parsed itself); a valid one calibrates to a robot
that explains the data by the method's own definition (residuals computed with the NumPy
oracle from the calibrated robot file); a broken one is one line with exit 2.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import event, given, note, settings
from hypothesis import strategies as st
from props_support import (
    ID_COLUMNS,
    METHODS,
    PLANE_ABC,
    SUPPRESS,
    Base,
    assert_holds,
    assert_user_error,
    cli,
    fresh_dir,
    method_residuals,
    strict_json,
)

from jaxcal._data import load_data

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
# How far a calibration of noise-free data may leave the model from the data: the quad's
# non-identifiable parameters stay nominal, so position and pose fits keep a second-order
# residual (~1e-6 m for 1e-3 errors; the data start ~1e-3 m away); plane and point fits are
# exact to rounding. Data rounded to float32 (joints moved by up to ~2e-7 rad) leave ~1e-7 m.
FIT_TOLERANCE = {"position": 1e-5, "pose": 1e-5, "plane-known": 1e-9, "plane-unknown": 1e-9}
FIT_TOLERANCE["point"] = 1e-9
FLOAT32_FIT_TOLERANCE = 1e-6


@dataclasses.dataclass
class DataCase:
    kind: str
    content: bytes
    # "same": loads to ``values`` and calibrates like the base file; "load": load_data
    # refuses it; "cli": load_data reads it as ``values`` but calibrate refuses it (exit 2).
    expect: str
    fragments: tuple[str, ...] = ()
    columns: tuple[str, ...] = ()
    values: np.ndarray | None = None  # what the file holds, as the test wrote it
    bad_row: int | None = None  # index of the row a line-numbered error must name


@st.composite
def data_cases(draw, base: Base, kind: str, n_joints: int = 4):
    method = base.method
    id_col = ID_COLUMNS.get(method)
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
    # The numbers of a file that loads, kept in step with the cells it changes.
    value_columns, values = list(columns), [list(r) for r in rows]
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
            value_columns.pop(k)
            values = [r[:k] + r[k + 1 :] for r in values]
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
        values[pick_row][k] = 999.0
        expect, fragments = "cli", ("999",)
    elif kind == "unknown_plane_id" and method == "plane-known":
        k = columns.index(id_col)
        for r, v in zip(cells, values, strict=True):
            r[k], v[k] = "3", 3.0
        expect, fragments = "cli", ("plane 3", "--plane")
    elif kind == "no_rows":
        cells = []
        expect, fragments = "load", ("no data rows",)
    elif kind == "few_rows":
        cells, values = cells[:3], values[:3]
        lonely = id_col == "point" and any(
            [v[columns.index("point")] for v in values].count(i) == 1
            for i in {v[columns.index("point")] for v in values}
        )
        why = "a single configuration" if lonely else "too few measurements"
        expect, fragments = "cli", (why,)
    elif kind == "degrees":
        j = draw(st.integers(1, n_joints))
        k = columns.index(f"q{j}")
        for r, v in zip(cells, rows, strict=True):
            r[k] = repr(math.degrees(v[k]))
        # Degrees read as radians: readings up to ~180 "rad", far beyond any revolute joint
        # (more than 8 pi turns the robot file's own range check refuses).
        assert max(abs(math.degrees(v[k])) for v in rows) > 8 * math.pi
        expect, fragments = "load", (f"q{j}", "--joint-unit deg")
    elif kind == "float32":
        for i, r in enumerate(rows):
            cells[i] = [
                cell(c, v) if c == id_col else repr(float(np.float32(v)))
                for c, v in zip(columns, r, strict=True)
            ]
            values[i] = [
                v if c == id_col else float(np.float32(v)) for c, v in zip(columns, r, strict=True)
            ]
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
    table = np.array(values, dtype=np.float64).reshape(len(values), len(value_columns))
    return DataCase(kind, content, expect, tuple(fragments), tuple(value_columns), table, bad_row)


def _load_case(folder: Path, case: DataCase, base: Base, quad):
    """load_data on the case: (path, message or None); checks what the case expects."""
    path = folder / "data.csv"
    path.write_bytes(case.content)
    try:
        dataset = load_data(path, quad, base.method)
    except ValueError as err:
        message = str(err)
        assert case.expect == "load", f"{case.kind}: refused: {message}"
        assert str(path) in message, message
        for fragment in case.fragments:
            assert fragment in message, (fragment, message)
        return path, message
    assert case.expect != "load", f"{case.kind}: accepted"
    assert_holds(dataset, base.method, case.columns, case.values)
    return path, None


@pytest.mark.parametrize("method, kind", DATA_CASES)
@settings(max_examples=6, suppress_health_check=SUPPRESS)
@given(data=st.data())
def test_data_files_load_or_fail_with_one_value_error(method, kind, data, bases, quad, work):
    case = data.draw(data_cases(bases[method], kind))
    note(case.content)
    _, message = _load_case(fresh_dir(work), case, bases[method], quad)
    event(f"{case.kind}: {'refused' if message else 'loaded'}")


def _planes(method: str, report: dict):
    """id -> (a, b, c): the known plane given on the command line, or the planes the report
    says it identified."""
    if method == "plane-known":
        return {0: PLANE_ABC}
    return {p["id"]: (p["a"], p["b"], p["c"]) for p in report["planes"]}


def assert_explains_data(folder: Path, method: str, case: DataCase, tolerance: float) -> dict:
    """Outputs written; the calibrated robot file (read here with tomllib) leaves residuals
    below ``tolerance`` on the data, by the oracle, and their RMS is the report's rms_after."""
    out, report = folder / "cal.toml", folder / "report.json"
    assert out.is_file() and report.is_file()
    doc = strict_json(report.read_text())
    for key in ("method", "solver", "status", "iterations", "rms_before", "rms_after"):
        assert key in doc
    for key in ("identified", "non_identifiable", "planes"):
        assert key in doc
    assert doc["method"] == method and doc["status"] == "converged", doc["status"]
    calibrated = tomllib.loads(out.read_text())
    residuals = method_residuals(
        method, calibrated, case.columns, case.values, _planes(method, doc)
    )
    assert np.max(np.abs(residuals)) < tolerance, np.max(np.abs(residuals))
    rms = math.sqrt(np.mean(residuals**2))
    assert math.isclose(doc["rms_after"], rms, rel_tol=1e-6, abs_tol=1e-12), (doc, rms)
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
    if case.expect in ("load", "cli"):
        # The load's own message, or (data that load but cannot calibrate) one naming why.
        if message is not None:
            assert_user_error(code, err, message=message)
        else:
            assert_user_error(code, err, *case.fragments)
        assert not out.exists() and not report.exists()  # nothing half-written
        return
    assert code == 0, err
    # A reformatted file calibrates as the original (rows in another order at most: the same
    # estimates to rounding) and the result explains the data; float32 numbers move the data
    # by ~6e-8 relative and the estimates by ~1e-7.
    float32 = case.kind == "float32"
    tolerance = FIT_TOLERANCE[method]
    tolerance = max(tolerance, FLOAT32_FIT_TOLERANCE) if float32 else tolerance
    doc = assert_explains_data(folder, method, case, tolerance)
    assert doc["identified"].keys() == base.report["identified"].keys()
    for name, entry in doc["identified"].items():
        reference = base.report["identified"][name]["estimate"]
        assert abs(entry["estimate"] - reference) < (1e-5 if float32 else 1e-9), name


@pytest.mark.parametrize("method", METHODS)
def test_crlf_data_is_accepted(method, bases, quad, work):
    path = fresh_dir(work) / "crlf.csv"
    path.write_bytes(bases[method].path.read_bytes().replace(b"\n", b"\r\n"))
    base = bases[method]
    assert_holds(load_data(path, quad, method), method, base.columns, base.rows)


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


def test_joint_readings_in_degrees_are_refused_with_the_fix(bases, quad, work):
    base = bases["position"]
    rows = np.array(base.rows)
    degrees = rows.copy()
    degrees[:, :4] = np.degrees(rows[:, :4])
    text = (
        ",".join(base.columns)
        + "\n"
        + "\n".join(",".join(repr(float(v)) for v in r) for r in degrees)
    )
    path = fresh_dir(work) / "deg.csv"
    path.write_text(text + "\n")
    with pytest.raises(ValueError, match="--joint-unit deg"):
        load_data(path, quad, "position")
    dataset = load_data(path, quad, "position", joint_unit="deg")
    np.testing.assert_allclose(dataset.joints, rows[:, :4], rtol=1e-15, atol=1e-15)
    np.testing.assert_array_equal(dataset.targets, rows[:, 4:])
