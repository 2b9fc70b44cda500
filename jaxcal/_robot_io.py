"""Reading and writing robot files (INTERFACE.md section 2).

Every mistake becomes a one-line `ValueError` naming the file, the table and the key, with the
fix; unknown keys get the nearest valid key suggested.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from ._robot import (
    ANGLE_KINDS,
    BASE_FRAME,
    BASE_KK,
    JOINT_TYPES,
    LENGTH_KINDS,
    REVOLUTE,
    TOOL_FRAME,
    TOOL_GENERAL,
    TOOL_POINT,
    TOOL_XYZRPY,
    Robot,
    RobotInfo,
    RobotStructure,
    ToolSpec,
    axes_parallel,
    default_range,
    parameter_kind,
)
from ._runtime import require_x64

_TOP_KEYS = ("name", "angle_unit", "gains", "base", "joint", "tool", "prior", "urdf")
_BASE_KEYS = ("theta", "r", "xyz", "rpy")
_JOINT_KEYS = ("type", "alpha", "d", "theta", "r", "beta", "parallel", "k", "qmin", "qmax")
_TOOL_KEYS = ("name", "alpha", "d", "theta", "r", "gamma", "b", "point", "xyz", "rpy")
_PRIOR_CLASSES = ("length", "angle", "gain")
# Tables kept verbatim through reading and writing (metadata of other tools).
PASSTHROUGH_TABLES = ("urdf",)


def _check_keys(table: dict, allowed: tuple[str, ...], where: str, source: str) -> None:
    for key in table:
        if key not in allowed:
            close = difflib.get_close_matches(key, allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(
                f"{source}: unknown key {key!r} in {where}{hint}; allowed keys: "
                f"{', '.join(allowed)}"
            )


def _as_float(value, what: str, source: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{source}: {what} must be a number, not {type(value).__name__} {value!r}")
    try:
        number = float(value)
    except OverflowError:
        raise ValueError(f"{source}: {what} is too large for a float") from None
    if not math.isfinite(number):
        raise ValueError(f"{source}: {what} is {value}; give a finite number")
    return number


def _number(table: dict, key: str, where: str, source: str, default: float | None = 0.0):
    if key not in table:
        if default is None:
            raise ValueError(f"{source}: {where} needs a value for {key!r}")
        return float(default)
    return _as_float(table[key], f"{where}.{key}", source)


def _triple(table: dict, key: str, where: str, source: str) -> list[float]:
    value = table[key]
    if not isinstance(value, list) or len(value) != 3:
        raise ValueError(f"{source}: {where}.{key} must be a list of three numbers [a, b, c]")
    return [_as_float(v, f"{where}.{key}", source) for v in value]


_PLAUSIBLE_LENGTH = 1000.0  # m


def _table(doc: dict, key: str, source: str) -> dict:
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise ValueError(f"{source}: [{key}] must be a table")
    return value


def _read_base(base: dict, to_rad, source: str) -> tuple[str, list[float]]:
    _check_keys(base, _BASE_KEYS, "[base]", source)
    general = "xyz" in base or "rpy" in base
    if general and ("theta" in base or "r" in base):
        raise ValueError(
            f"{source}: [base] gives both theta/r and xyz/rpy; use one form (xyz/rpy for a "
            "general frame)"
        )
    if not general:
        return BASE_KK, [
            to_rad(_number(base, "theta", "[base]", source)),
            _number(base, "r", "[base]", source),
        ]
    xyz = _triple(base, "xyz", "[base]", source) if "xyz" in base else [0.0, 0.0, 0.0]
    rpy = _triple(base, "rpy", "[base]", source) if "rpy" in base else [0.0, 0.0, 0.0]
    return BASE_FRAME, xyz + [to_rad(a) for a in rpy]


def _read_tool(tool: dict, where: str, to_rad, source: str, named: bool):
    """(ToolSpec, values in the kind's parameter order)."""
    if not isinstance(tool, dict):
        raise ValueError(f"{source}: {where} must be a table")
    _check_keys(tool, _TOOL_KEYS, where, source)
    name = tool.get("name", "")
    if named:
        if not isinstance(name, str) or not name:
            raise ValueError(
                f'{source}: {where} needs a name (name = "probe"); every [[tool]] table is named'
            )
    elif "name" in tool:
        if not isinstance(name, str):
            raise ValueError(f"{source}: {where}.name must be a string")
    if not isinstance(name, str) or (name and not _valid_tool_name(name)):
        raise ValueError(
            f"{source}: {where}.name {name!r} is not valid; use letters, digits, '_' and '-'"
        )
    if "point" in tool:
        others = [k for k in tool if k not in ("name", "point")]
        if others:
            raise ValueError(
                f"{source}: {where} gives point and {others[0]!r}; a point tool has only "
                "point = [x, y, z]"
            )
        return ToolSpec(name, TOOL_POINT), _triple(tool, "point", where, source)
    if "xyz" in tool or "rpy" in tool:
        others = [k for k in tool if k not in ("name", "xyz", "rpy")]
        if others:
            raise ValueError(
                f"{source}: {where} gives xyz/rpy and {others[0]!r}; use one form (xyz/rpy "
                "for a tool frame anywhere, or alpha, d, theta, r)"
            )
        xyz = _triple(tool, "xyz", where, source) if "xyz" in tool else [0.0, 0.0, 0.0]
        rpy = _triple(tool, "rpy", where, source) if "rpy" in tool else [0.0, 0.0, 0.0]
        return ToolSpec(name, TOOL_XYZRPY), xyz + [to_rad(a) for a in rpy]
    kind = TOOL_GENERAL if ("gamma" in tool or "b" in tool) else TOOL_FRAME
    values = []
    if kind == TOOL_GENERAL:
        values += [to_rad(_number(tool, "gamma", where, source)), _number(tool, "b", where, source)]
    values += [
        to_rad(_number(tool, "alpha", where, source)),
        _number(tool, "d", where, source),
        to_rad(_number(tool, "theta", where, source)),
        _number(tool, "r", where, source),
    ]
    return ToolSpec(name, kind), values


def _valid_tool_name(name: str) -> bool:
    return all(c.isascii() and (c.isalnum() or c in "_-") for c in name)


def _read_prior(prior: dict, names: tuple[str, ...], to_rad, source: str) -> dict[str, float]:
    """The [prior] table: class sigmas (length m, angle in the file's unit, gain) and
    per-parameter sigmas by name; returned in radians and metres."""
    out = {}
    for key, value in prior.items():
        if key in _PRIOR_CLASSES:
            kind_of = {"length": "length", "angle": "angle", "gain": "gain"}[key]
        elif key in names:
            kind = parameter_kind(key)
            kind_of = (
                "angle" if kind in ANGLE_KINDS else "length" if kind in LENGTH_KINDS else "gain"
            )
        else:
            close = difflib.get_close_matches(key, list(_PRIOR_CLASSES) + list(names), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(
                f"{source}: unknown key {key!r} in [prior]{hint}; give length, angle, gain "
                "or a parameter name"
            )
        sigma = _as_float(value, f"[prior].{key}", source)
        if not sigma > 0:
            raise ValueError(f"{source}: [prior].{key} = {value} must be positive")
        out[key] = to_rad(sigma) if kind_of == "angle" else sigma
    return out


def _table_of(name: str, structure: RobotStructure) -> str:
    """The robot-file table a parameter comes from: [base], [[joint]] j, [tool] or
    [[tool]] NAME."""
    if name.startswith("base.") or name in ("theta0", "r0"):
        return "[base]"
    head, _, tool = name.partition(".")
    frame = int(head.lstrip("abcdefghijklmnopqrstuvwxyz"))
    if frame <= structure.n_joints:
        return f"[[joint]] {frame}"
    return f"[[tool]] {tool}" if tool else "[tool]"


def robot_from_dict(doc: dict[str, Any], source: str = "robot") -> Robot:
    """Build a `Robot` from a parsed robot file (INTERFACE.md sections 2 and 7).

    Beta parameters are added where axis j is parallel to axis j-1 in the nominal model
    (Hayati's parameter; for j = 1 the axis before is z0), unless the joint table says
    ``parallel = false``; ``parallel = true`` or a given ``beta`` forces one.
    """
    # Refused in float32, not rounded: a robot read with float64 off keeps float32 values
    # (3e-8 m on a 1 m link) after float64 is turned on, and calibrates them silently.
    require_x64("loading a robot")
    _check_keys(doc, _TOP_KEYS, "the top level", source)
    name = doc.get("name", "robot")
    if not isinstance(name, str):
        raise ValueError(f"{source}: name must be a string")
    unit = doc.get("angle_unit", "rad")
    if unit not in ("deg", "rad"):
        raise ValueError(f'{source}: angle_unit must be "deg" or "rad", not {unit!r}')
    to_rad = math.radians if unit == "deg" else float
    gains = doc.get("gains", False)
    if not isinstance(gains, bool):
        raise ValueError(f"{source}: gains must be true or false, not {gains!r}")

    base_kind, values = _read_base(_table(doc, "base", source), to_rad, source)

    joints = doc.get("joint")
    if not isinstance(joints, list) or not joints:
        raise ValueError(f"{source}: no joints; add one [[joint]] table per joint")
    types, has_beta, ranges, given = [], [], [], []
    for j, joint in enumerate(joints, start=1):
        where = f"[[joint]] {j}"
        if not isinstance(joint, dict):
            raise ValueError(f"{source}: {where} must be a table")
        _check_keys(joint, _JOINT_KEYS, where, source)
        jtype = joint.get("type", REVOLUTE)
        if jtype not in JOINT_TYPES:
            close = difflib.get_close_matches(str(jtype), JOINT_TYPES, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(
                f'{source}: {where}.type is {jtype!r}{hint}; use "revolute" or "prismatic"'
            )
        alpha = to_rad(_number(joint, "alpha", where, source))
        parallel = joint.get("parallel")
        if parallel is not None and not isinstance(parallel, bool):
            raise ValueError(f"{source}: {where}.parallel must be true or false")
        if "beta" in joint:
            if parallel is False:
                raise ValueError(
                    f"{source}: {where} gives beta but parallel = false; remove one of them"
                )
            beta_on, beta = True, to_rad(_number(joint, "beta", where, source))
        elif parallel is not None:
            beta_on, beta = parallel, 0.0
        else:
            beta_on, beta = axes_parallel(alpha), 0.0
        if beta_on:
            values.append(beta)
        values += [
            alpha,
            _number(joint, "d", where, source),
            to_rad(_number(joint, "theta", where, source)),
            _number(joint, "r", where, source),
        ]
        if gains:
            values.append(_number(joint, "k", where, source))
        elif "k" in joint:
            raise ValueError(
                f"{source}: {where} gives k but gains = false; set gains = true at the top"
            )
        lo_default, hi_default = default_range(jtype)
        joint_to_unit = to_rad if jtype == REVOLUTE else float
        lo = joint_to_unit(_number(joint, "qmin", where, source)) if "qmin" in joint else lo_default
        hi = joint_to_unit(_number(joint, "qmax", where, source)) if "qmax" in joint else hi_default
        if not lo < hi:
            raise ValueError(f"{source}: {where} has qmin >= qmax; give qmin < qmax")
        limit = 8 * math.pi if jtype == REVOLUTE else 100.0
        if max(abs(lo), abs(hi)) > limit:
            raise ValueError(
                f"{source}: {where} has a joint range beyond {limit:g} "
                f"{'rad' if jtype == REVOLUTE else 'm'} (qmin {lo:g}, qmax {hi:g}); check "
                "qmin, qmax and angle_unit"
            )
        types.append(jtype)
        has_beta.append(beta_on)
        ranges.append((lo, hi))
        given.append("qmin" in joint or "qmax" in joint)

    tool_doc = doc.get("tool", {})
    if isinstance(tool_doc, list):
        if not tool_doc:
            raise ValueError(f"{source}: [[tool]] is empty; give at least one tool")
        read = [
            _read_tool(t, f"[[tool]] {i}", to_rad, source, named=True)
            for i, t in enumerate(tool_doc, start=1)
        ]
    elif isinstance(tool_doc, dict):
        read = [_read_tool(tool_doc, "[tool]", to_rad, source, named=False)]
    else:
        raise ValueError(f"{source}: [tool] must be a table (or [[tool]] tables)")
    tool_names = [spec.name for spec, _ in read]
    if len(set(tool_names)) != len(tool_names):
        dup = next(n for n in tool_names if tool_names.count(n) > 1)
        raise ValueError(f"{source}: tool name {dup!r} appears twice; give each tool its own name")
    for _, tool_values in read:
        values += tool_values

    structure = RobotStructure(
        joint_types=tuple(types),
        has_beta=tuple(has_beta),
        gains=gains,
        base=base_kind,
        tools=tuple(spec for spec, _ in read),
    )
    for param_name, value, is_length in zip(
        structure.parameter_names, values, structure.length_mask, strict=True
    ):
        if is_length and abs(value) > _PLAUSIBLE_LENGTH:
            raise ValueError(
                f"{source}: {_table_of(param_name, structure)} gives the length {param_name} = "
                f"{value:g} m, beyond {_PLAUSIBLE_LENGTH:g} m; lengths are metres"
            )
    prior = _read_prior(_table(doc, "prior", source), structure.parameter_names, to_rad, source)
    tables = {}
    for key in PASSTHROUGH_TABLES:
        if key in doc:
            tables[key] = _table(doc, key, source)
    info = RobotInfo(
        name=name,
        angle_unit=unit,
        joint_ranges=tuple(ranges),
        ranges_given=tuple(given),
        prior=prior,
        tables=tables,
    )
    return Robot(structure, jnp.asarray(np.array(values), dtype=jnp.float64), info)


def load_robot(path: str | Path) -> Robot:
    """Read a robot file (TOML, INTERFACE.md section 2)."""
    from ._files import read_user_file

    path = Path(path)
    text = read_user_file(path, "robot", ".toml")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: TOML syntax error: {err}") from None
    return robot_from_dict(doc, source=str(path))


def _fmt(value: float) -> str:
    """Shortest float text that reads back to the same double."""
    text = repr(float(value))
    return text if ("." in text or "e" in text or "n" in text) else text + ".0"


def robot_to_toml(robot: Robot) -> str:
    """The robot as a robot file, angle unit kept, beta and gains written explicitly."""
    s = robot.structure
    info = robot.info
    values = robot.as_dict()
    deg = info.angle_unit == "deg"

    def to_unit(v: float) -> float:
        return math.degrees(v) if deg else v

    def angle(name: str) -> str:
        return _fmt(to_unit(values[name]))

    def length(name: str) -> str:
        return _fmt(values[name])

    def triple(items) -> str:
        return "[" + ", ".join(_fmt(v) for v in items) + "]"

    lines = [
        f"name = {_toml_string(info.name)}",
        f'angle_unit = "{info.angle_unit}"',
        f"gains = {'true' if s.gains else 'false'}",
        "",
        "[base]",
    ]
    if s.base == BASE_KK:
        lines += [f"theta = {angle('theta0')}", f"r = {length('r0')}"]
    else:
        lines += [
            f"xyz = {triple(values[f'base.{k}'] for k in 'xyz')}",
            f"rpy = {triple(to_unit(values[f'base.{k}']) for k in ('roll', 'pitch', 'yaw'))}",
        ]
    for j in range(1, s.n_joints + 1):
        jtype = s.joint_types[j - 1]
        lines += ["", "[[joint]]", f'type = "{jtype}"']
        if s.has_beta[j - 1]:
            lines.append(f"beta = {angle(f'beta{j}')}")
        else:
            lines.append("parallel = false")
        lines += [
            f"alpha = {angle(f'alpha{j}')}",
            f"d = {length(f'd{j}')}",
            f"theta = {angle(f'theta{j}')}",
            f"r = {length(f'r{j}')}",
        ]
        if s.gains:
            lines.append(f"k = {_fmt(values[f'k{j}'])}")
        if info.ranges_given[j - 1]:
            lo, hi = info.joint_ranges[j - 1]
            if jtype == REVOLUTE and deg:
                lo, hi = math.degrees(lo), math.degrees(hi)
            lines += [f"qmin = {_fmt(lo)}", f"qmax = {_fmt(hi)}"]
    t = s.n_joints + 1
    for tool in s.tools:
        suffix = f".{tool.name}" if tool.name else ""
        lines += ["", "[[tool]]" if tool.name else "[tool]"]
        if tool.name:
            lines.append(f"name = {_toml_string(tool.name)}")
        if tool.kind == TOOL_POINT:
            lines.append(f"point = {triple(values[f'{k}{t}{suffix}'] for k in 'xyz')}")
            continue
        if tool.kind == TOOL_XYZRPY:
            rpy = (to_unit(values[f"{k}{t}{suffix}"]) for k in ("roll", "pitch", "yaw"))
            lines += [
                f"xyz = {triple(values[f'{k}{t}{suffix}'] for k in 'xyz')}",
                f"rpy = {triple(rpy)}",
            ]
            continue
        if tool.kind == TOOL_GENERAL:
            lines += [
                f"gamma = {angle(f'gamma{t}{suffix}')}",
                f"b = {length(f'b{t}{suffix}')}",
            ]
        lines += [
            f"alpha = {angle(f'alpha{t}{suffix}')}",
            f"d = {length(f'd{t}{suffix}')}",
            f"theta = {angle(f'theta{t}{suffix}')}",
            f"r = {length(f'r{t}{suffix}')}",
        ]
    if info.prior:
        lines += ["", "[prior]"]
        for key, sigma in info.prior.items():
            kind = key if key in _PRIOR_CLASSES else parameter_kind(key)
            is_angle = kind == "angle" or kind in ANGLE_KINDS
            lines.append(f"{_toml_key(key)} = {_fmt(to_unit(sigma) if is_angle else sigma)}")
    for key, table in info.tables.items():
        lines += ["", *_toml_table(key, table)]
    return "\n".join(lines) + "\n"


def _toml_key(key: str) -> str:
    bare = key and all(c.isascii() and (c.isalnum() or c in "_-") for c in key)
    return key if bare else _toml_string(key)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"cannot write the non-finite number {value} to a robot file")
        return _fmt(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ValueError(f"cannot write {type(value).__name__} {value!r} to a robot file")


def _toml_table(name: str, table: dict) -> list[str]:
    """A table (and its sub-tables) as TOML lines: scalars and arrays first, then each
    sub-table under its dotted header."""
    lines = [f"[{name}]"]
    subtables = []
    for key, value in table.items():
        if isinstance(value, dict):
            subtables.append((key, value))
        else:
            lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    for key, value in subtables:
        lines += ["", *_toml_table(f"{name}.{_toml_key(key)}", value)]
    return lines


def _toml_string(text: str) -> str:
    """A TOML basic string: backslash, quote and every control character escaped."""
    out = []
    for ch in text:
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def save_robot(robot: Robot, path: str | Path) -> None:
    """Write a robot file atomically (temporary file in the same folder, then rename)."""
    from ._files import write_text_atomic

    write_text_atomic(path, robot_to_toml(robot))
