"""Data files (INTERFACE.md section 4): CSV with a header row; lines starting with # are comments.

Columns: joints ``q1 ... qn`` (radians / metres, or degrees for revolute joints with
``joint_unit="deg"``), then per method ``x, y, z`` (position), ``x, y, z, wx, wy, wz`` (pose),
an optional integer ``plane`` (plane methods) or an integer ``point`` (point method).
"""

from __future__ import annotations

import dataclasses
import difflib
import io
import math
from pathlib import Path

import numpy as np

from ._files import read_user_file, write_text_atomic
from ._methods import METHOD_NAMES, get_method
from ._robot import REVOLUTE, Robot

TOOL_COLUMN = "tool"
CLI_METHODS = METHOD_NAMES

# Readings beyond these magnitudes are almost surely in another unit (degrees read as radians,
# millimetres read as metres), for joints whose file gives no range.
_PLAUSIBLE_RADIANS = 4 * math.pi
_PLAUSIBLE_METRES = 10.0
# Readings may pass a range the robot file gives by this share of its span (soft limits are
# often conservative); a unit mistake (x 57 for degrees, x 1000 for millimetres) is far beyond.
RANGE_SLACK = 0.05


@dataclasses.dataclass(frozen=True)
class Dataset:
    """One data file: joint readings (radians / metres), targets, plane / point ids, and the
    tool index of each row (None when the file has no tool column)."""

    method: str
    joints: np.ndarray
    targets: np.ndarray
    ids: np.ndarray | None
    tools: np.ndarray | None = None

    @property
    def n_configs(self) -> int:
        return self.joints.shape[0]

    def subset(self, rows) -> Dataset:
        rows = np.asarray(rows)
        return Dataset(
            self.method,
            self.joints[rows],
            self.targets[rows],
            None if self.ids is None else self.ids[rows],
            None if self.tools is None else self.tools[rows],
        )


def _check_method(method: str) -> None:
    get_method(method)


def check_joint_readings(robot: Robot, joints: np.ndarray, where: str, joint_unit="rad"):
    """Refuse readings that cannot be what the robot reads: outside the robot file's own
    ``qmin``/``qmax`` (by more than `RANGE_SLACK` of the span), or, for a joint without a
    range, beyond 4 pi rad or 10 m (another unit, almost surely)."""
    low, high = robot.joint_bounds()
    for j, jtype in enumerate(robot.structure.joint_types):
        column = joints[:, j]
        unit = "rad" if jtype == REVOLUTE else "m"
        fix = (
            "pass --joint-unit deg if the readings are degrees"
            if jtype == REVOLUTE and joint_unit == "rad"
            else "check the unit of the readings"
        )
        if robot.info.ranges_given[j]:
            slack = RANGE_SLACK * (high[j] - low[j])
            bad = (column < low[j] - slack) | (column > high[j] + slack)
            if np.any(bad):
                worst = float(column[np.flatnonzero(bad)[0]])
                raise ValueError(
                    f"{where}: q{j + 1} = {worst:g} {unit} is outside the robot's range "
                    f"[{low[j]:g}, {high[j]:g}] {unit} (qmin/qmax of the robot file); {fix}, "
                    "widen qmin/qmax, or pass --no-joint-check"
                )
            continue
        limit = _PLAUSIBLE_RADIANS if jtype == REVOLUTE else _PLAUSIBLE_METRES
        worst = float(np.max(np.abs(column))) if column.size else 0.0
        if worst > limit:
            raise ValueError(
                f"{where}: q{j + 1} reaches {worst:g} {unit}, implausible for a {jtype} joint; "
                f"{fix}, give the joint's qmin/qmax in the robot file, or pass --no-joint-check"
            )


def load_data(
    path: str | Path,
    robot: Robot,
    method: str,
    joint_unit: str = "rad",
    check_joints: bool = True,
    tool: str | None = None,
) -> Dataset:
    """Read a data file for ``method``; every mistake is a one-line ValueError with the fix.

    ``check_joints``: refuse readings outside the robot's ranges (see
    `check_joint_readings`); False turns the check off. ``tool``: the tool of the rows without
    a ``tool`` cell (an empty cell, or a file without the column); default the first tool
    (INTERFACE.md section 7). Why: one file per target, as a tracker's software writes them,
    goes into a calibration of several tools without editing the file.
    """
    spec = get_method(method)
    if joint_unit not in ("rad", "deg"):
        raise ValueError(f"joint unit must be 'rad' or 'deg', not {joint_unit!r}")
    path = Path(path)
    default_tool = 0 if tool is None else _tool_index(robot, tool, f"{path}:")
    text = read_user_file(path, "data", ".csv")

    # Split on newlines only, so line numbers are the file's (splitlines also breaks at form
    # feeds and Unicode separators); a CRLF file leaves a \r that strip() removes.
    lines = [
        (number, line.rstrip("\r"))
        for number, line in enumerate(text.split("\n"), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not lines:
        raise ValueError(f"{path}: no header row; the first line must name the columns")
    header_line, header = lines[0]
    columns = [c.strip() for c in header.split(",")]
    n = robot.n_joints
    joint_cols = [f"q{j}" for j in range(1, n + 1)]
    wanted = list(joint_cols) + list(spec.columns)
    id_col = spec.id_column
    allowed = wanted + ([id_col] if id_col else []) + [TOOL_COLUMN]
    for c in columns:
        if c not in allowed:
            if c.startswith("q") and c[1:].isdigit():
                raise ValueError(
                    f"{path}:{header_line}: column {c!r} but {robot.name} has {n} joints "
                    f"(q1..q{n}); check the robot file or the data"
                )
            close = difflib.get_close_matches(c, allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(
                f"{path}:{header_line}: unknown column {c!r}{hint}; method {method} takes "
                f"{', '.join(allowed)}"
            )
    if len(set(columns)) != len(columns):
        dup = next(c for c in columns if columns.count(c) > 1)
        raise ValueError(f"{path}:{header_line}: column {dup!r} appears twice")
    required = wanted + ([id_col] if spec.id_required else [])
    missing = [c for c in required if c not in columns]
    if missing:
        raise ValueError(
            f"{path}:{header_line}: missing column(s) {', '.join(missing)} for method {method}; "
            f"the header must name {', '.join(required)}"
        )
    tool_at = columns.index(TOOL_COLUMN) if TOOL_COLUMN in columns else None
    rows, tool_cells = [], []
    for number, line in lines[1:]:
        cells = [c.strip() for c in line.split(",")]
        if len(cells) != len(columns):
            raise ValueError(
                f"{path}:{number}: {len(cells)} values but the header has {len(columns)} "
                "columns; give one value per column"
            )
        row = []
        for k, (name, cell) in enumerate(zip(columns, cells, strict=True)):
            if k == tool_at:
                tool_cells.append((number, cell))
                row.append(0.0)
                continue
            try:
                value = float(cell)
            except ValueError:
                raise ValueError(
                    f"{path}:{number}: column {name} has {cell!r}, not a number"
                ) from None
            if not math.isfinite(value):
                raise ValueError(
                    f"{path}:{number}: column {name} is {cell}; give finite numbers only"
                )
            row.append(value)
        rows.append(row)
    if not rows:
        raise ValueError(f"{path}: no data rows after the header")
    table = np.array(rows, dtype=np.float64)
    col = {c: i for i, c in enumerate(columns)}
    joints = table[:, [col[c] for c in joint_cols]]
    for j, jtype in enumerate(robot.structure.joint_types):
        if jtype == REVOLUTE and joint_unit == "deg":
            joints[:, j] = np.radians(joints[:, j])
    if check_joints:
        check_joint_readings(robot, joints, str(path), joint_unit)
    targets = table[:, [col[c] for c in spec.columns]]
    if tool_at is not None:
        tools = _tool_indices(robot, tool_cells, path, default_tool)
    else:
        tools = None if tool is None else np.full(len(rows), default_tool, dtype=np.int32)
    ids = None
    if id_col and id_col in col:
        raw = table[:, col[id_col]]
        if not np.all(raw == np.round(raw)):
            bad = int(np.flatnonzero(raw != np.round(raw))[0])
            raise ValueError(
                f"{path}:{lines[bad + 1][0]}: {id_col} id {raw[bad]} is not an integer"
            )
        if np.any(np.abs(raw) >= 2**53):
            bad = int(np.flatnonzero(np.abs(raw) >= 2**53)[0])
            raise ValueError(
                f"{path}:{lines[bad + 1][0]}: {id_col} id {raw[bad]:g} is too large; "
                "use ids below 2**53"
            )
        ids = raw.astype(np.int64)
    return Dataset(method, joints, targets, ids, tools)


def _tool_indices(robot: Robot, cells, path, default: int = 0) -> np.ndarray:
    """The ``tool`` column as tool indices: an empty cell means the tool ``default``."""
    out = np.full(len(cells), default, dtype=np.int32)
    for i, (number, cell) in enumerate(cells):
        if cell != "":
            out[i] = _tool_index(robot, cell, f"{path}:{number}:")
    return out


def _tool_index(robot: Robot, name: str, where: str) -> int:
    """The index of the robot's tool ``name``; a one-line ValueError (``where`` first) that
    lists the tools when there is none of that name."""
    names = robot.structure.tool_names
    if name in names and name:
        return names.index(name)
    known = [n for n in names if n]
    close = difflib.get_close_matches(name, known, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    listed = (
        f"its tools are {', '.join(known)}"
        if known
        else "it has one unnamed [tool]; name tools with [[tool]] tables"
    )
    raise ValueError(f"{where} the robot has no tool {name!r}{hint}; {listed}")


def format_data(
    robot: Robot, method: str, joints, targets=None, ids=None, comment="", tools=None
) -> str:
    """CSV text of a data set (full float precision), with an optional leading comment;
    ``tools``: per row a tool index (written as the tool's name)."""
    spec = get_method(method)
    joints = np.asarray(joints, dtype=np.float64)
    columns = [f"q{j}" for j in range(1, robot.n_joints + 1)] + list(spec.columns)
    blocks = [joints]
    if spec.columns:
        blocks.append(np.asarray(targets, dtype=np.float64).reshape(len(joints), -1))
    id_col = spec.id_column
    out = io.StringIO()
    for line in comment.splitlines():
        out.write(f"# {line}\n")
    if id_col and ids is not None:
        columns.append(id_col)
    names = robot.structure.tool_names
    if tools is not None:
        columns.append(TOOL_COLUMN)
    out.write(",".join(columns) + "\n")
    table = np.concatenate(blocks, axis=1)
    for i, row in enumerate(table):
        cells = [repr(float(v)) for v in row]
        if id_col and ids is not None:
            cells.append(str(int(ids[i])))
        if tools is not None:
            cells.append(names[int(tools[i])])
        out.write(",".join(cells) + "\n")
    return out.getvalue()


def save_data(
    path, robot: Robot, method: str, joints, targets=None, ids=None, comment="", tools=None
):
    """Write a data file atomically."""
    write_text_atomic(path, format_data(robot, method, joints, targets, ids, comment, tools))
