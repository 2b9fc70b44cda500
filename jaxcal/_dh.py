"""Denavit-Hartenberg tables in (INTERFACE.md section 11).

A table is a CSV file with the header ``type,a,alpha,d,theta`` (any column order; ``#`` starts
a comment line), one row per joint, ``theta`` the constant offset of a revolute joint's angle
and ``d`` that of a prismatic joint's length, ``type`` ``revolute`` or ``prismatic``.

* Standard DH: ``T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` (joint variable added to
  theta_i or d_i). Since ``Tx(a) Rx(alpha)`` commute, the product
  ``T_1 ... T_n = Rz(th1) Tz(d1) [Rx(al1) Tx(a1) Rz(th2) Tz(d2)] ... [Rx(al_n) Tx(a_n)]``
  regroups into KK frames: joint 1 has alpha = d = 0 on a base frame equal to the world,
  joint j > 1 takes alpha_{j-1}, a_{j-1} of the row before, and the tool is
  ``alpha = alpha_n, d = a_n``: the terminal frame is DH frame n.
* Modified DH (Craig): ``T_i = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i)``, the row i
  holding alpha_{i-1}, a_{i-1}, theta_i, d_i: this is KK itself, row by row; the tool is the
  identity, so the terminal frame is Craig's frame n (on axis n; add a tool by hand).

Beta parameters follow the robot file's rule (INTERFACE.md section 1: where alpha is a
multiple of pi, including joint 1, whose axis is z0).
"""

from __future__ import annotations

import csv
import difflib
import io
import math
from pathlib import Path

import numpy as np

from ._robot import rotation_4x4, translation_4x4

COLUMNS = ("type", "a", "alpha", "d", "theta")
CONVENTIONS = ("dh", "mdh")
TYPES = ("revolute", "prismatic")
FK_TOL = 1e-9


def read_table(path: str | Path) -> list[dict]:
    """Rows of a DH table as dicts (type str, a, alpha, d, theta floats, in the table's unit);
    every mistake a one-line ValueError naming the file, row and column."""
    from ._files import read_user_file

    text = read_user_file(path, "DH table", ".csv")
    lines = [(n, line) for n, line in enumerate(text.splitlines(), start=1)]
    lines = [(n, line) for n, line in lines if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise ValueError(f"{path}: empty DH table; give a header type,a,alpha,d,theta and rows")
    rows = list(csv.reader(io.StringIO("\n".join(line for _, line in lines))))
    header = [h.strip().lower() for h in rows[0]]
    if sorted(header) != sorted(COLUMNS):
        raise ValueError(
            f"{path}: header is {','.join(header)!r}; a DH table's header is "
            f"{','.join(COLUMNS)} (any order)"
        )
    out = []
    for (line, _), row in zip(lines[1:], rows[1:], strict=True):
        if len(row) != len(header):
            raise ValueError(f"{path}: line {line} has {len(row)} values for {len(header)} columns")
        entry: dict = {}
        for key, value in zip(header, row, strict=True):
            value = value.strip()
            if key == "type":
                kind = value.lower()
                if kind not in TYPES:
                    close = difflib.get_close_matches(kind, TYPES, n=1)
                    hint = f" (did you mean {close[0]!r}?)" if close else ""
                    raise ValueError(
                        f"{path}: line {line}: joint type {value!r}{hint}; use revolute or "
                        "prismatic"
                    )
                entry[key] = kind
                continue
            try:
                number = float(value)
            except ValueError:
                raise ValueError(
                    f"{path}: line {line}: {key} = {value!r} is not a number"
                ) from None
            if not math.isfinite(number):
                raise ValueError(f"{path}: line {line}: {key} = {value!r} is not finite")
            entry[key] = number
        out.append(entry)
    if not out:
        raise ValueError(f"{path}: the DH table has a header but no joint rows")
    return out


def robot_document(rows: list[dict], convention: str, angle_unit: str, name: str) -> dict:
    """The robot file (TOML document dict) whose FK is the DH product (module docstring);
    angles stay in the table's unit, which becomes the file's ``angle_unit``."""
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown DH convention {convention!r}; use dh or mdh")
    joints = []
    for i, row in enumerate(rows):
        if convention == "mdh":
            alpha, d = row["alpha"], row["a"]
        else:  # standard DH: the x part of the row before
            alpha, d = (rows[i - 1]["alpha"], rows[i - 1]["a"]) if i > 0 else (0.0, 0.0)
        joints.append(
            {"type": row["type"], "alpha": alpha, "d": d, "theta": row["theta"], "r": row["d"]}
        )
    last = rows[-1]
    if convention == "dh":
        tool = {"alpha": last["alpha"], "d": last["a"], "theta": 0.0, "r": 0.0}
    else:
        tool = {"alpha": 0.0, "d": 0.0, "theta": 0.0, "r": 0.0}
    return {
        "name": name,
        "angle_unit": angle_unit,
        "gains": False,
        "base": {"theta": 0.0, "r": 0.0},
        "joint": joints,
        "tool": tool,
    }


def dh_product(rows: list[dict], convention: str, q: np.ndarray, to_rad=float) -> np.ndarray:
    """The DH product T_1(q_1) ... T_n(q_n), (N, 4, 4), for readings ``q`` (N, n) in radians
    and metres (the table's angles converted by ``to_rad``)."""
    out = []
    for readings in np.atleast_2d(q):
        t = np.eye(4)
        for i, row in enumerate(rows):
            theta = to_rad(row["theta"]) + (readings[i] if row["type"] == "revolute" else 0.0)
            d = row["d"] + (readings[i] if row["type"] == "prismatic" else 0.0)
            if convention == "dh":
                t = (
                    t
                    @ rotation_4x4(2, theta)
                    @ translation_4x4(2, d)
                    @ translation_4x4(0, row["a"])
                )
                t = t @ rotation_4x4(0, to_rad(row["alpha"]))
            else:
                t = t @ rotation_4x4(0, to_rad(row["alpha"])) @ translation_4x4(0, row["a"])
                t = t @ rotation_4x4(2, theta) @ translation_4x4(2, d)
        out.append(t)
    return np.stack(out)


def import_dh(path: str | Path, convention: str, angle_unit: str = "rad"):
    """(robot, largest point difference m, largest orientation difference rad) for a DH
    table; the robot file's FK is checked against the DH product at random readings (the
    zero configuration and 200 uniform draws in the default joint ranges)."""
    import tomllib

    from ._kinematics import dgm
    from ._robot_io import robot_from_dict, robot_to_toml
    from ._urdf import check_configurations, refuse_fk_difference, rotation_angle

    rows = read_table(path)
    doc = robot_document(rows, convention, angle_unit, Path(path).stem)
    robot = robot_from_dict(doc, source=str(path))
    written = robot_from_dict(tomllib.loads(robot_to_toml(robot)), source=str(path))
    q = check_configurations(written)
    expected = dh_product(rows, convention, q, math.radians if angle_unit == "deg" else float)
    ours = np.asarray(dgm(written, q))
    position = float(np.linalg.norm(expected[:, :3, 3] - ours[:, :3, 3], axis=-1).max())
    angle = float(rotation_angle(expected[:, :3, :3], ours[:, :3, :3]).max())
    refuse_fk_difference(str(path), position, angle, "the DH product")
    return written, position, angle
