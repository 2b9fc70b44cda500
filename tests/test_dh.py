"""DH tables in: the robot file's FK equals the DH product, computed here independently."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from props_support import cli

import jaxcal

TOL = 1e-9


def rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    i, j = {"x": (1, 2), "z": (0, 1)}[axis]
    t = np.eye(4)
    t[i, i], t[i, j], t[j, i], t[j, j] = c, -s, s, c
    return t


def trans(axis: str, v: float) -> np.ndarray:
    t = np.eye(4)
    t["xyz".index(axis), 3] = v
    return t


def product(rows, convention: str, q, deg: bool) -> np.ndarray:
    """Standard: prod Rz(theta) Tz(d) Tx(a) Rx(alpha); modified (Craig):
    prod Rx(alpha) Tx(a) Rz(theta) Tz(d); the joint variable added to theta or d."""
    angle = math.radians if deg else float
    t = np.eye(4)
    for (kind, a, alpha, d, theta), qi in zip(rows, q, strict=True):
        theta = angle(theta) + (qi if kind == "revolute" else 0.0)
        d = d + (qi if kind == "prismatic" else 0.0)
        if convention == "dh":
            t = t @ rot("z", theta) @ trans("z", d) @ trans("x", a) @ rot("x", angle(alpha))
        else:
            t = t @ rot("x", angle(alpha)) @ trans("x", a) @ rot("z", theta) @ trans("z", d)
    return t


R, P = "revolute", "prismatic"
# (type, a, alpha, d, theta)
TABLES = {
    # PUMA 560, standard DH (Corke's Robotics Toolbox values), degrees
    "puma560-dh": ("dh", True, [
        (R, 0.0, 90.0, 0.0, 0.0),
        (R, 0.4318, 0.0, 0.0, 0.0),
        (R, 0.0203, -90.0, 0.15005, 0.0),
        (R, 0.0, 90.0, 0.4318, 0.0),
        (R, 0.0, -90.0, 0.0, 0.0),
        (R, 0.0, 0.0, 0.0, 0.0),
    ]),
    # UR5, standard DH from the Universal Robots datasheet, radians
    "ur5-dh": ("dh", False, [
        (R, 0.0, math.pi / 2, 0.089159, 0.0),
        (R, -0.425, 0.0, 0.0, 0.0),
        (R, -0.39225, 0.0, 0.0, 0.0),
        (R, 0.0, math.pi / 2, 0.10915, 0.0),
        (R, 0.0, -math.pi / 2, 0.09465, 0.0),
        (R, 0.0, 0.0, 0.0823, 0.0),
    ]),
    # PUMA 560, modified DH (Craig), with offsets, degrees
    "puma560-mdh": ("mdh", True, [
        (R, 0.0, 0.0, 0.0, 10.0),
        (R, 0.0, -90.0, 0.0, -20.0),
        (R, 0.4318, 0.0, 0.15005, 0.0),
        (R, 0.0203, -90.0, 0.4318, 5.0),
        (R, 0.0, 90.0, 0.0, 0.0),
        (R, 0.0, -90.0, 0.0, 0.0),
    ]),
    # Stanford arm (prismatic joint 3), standard DH, degrees
    "stanford-dh": ("dh", True, [
        (R, 0.0, -90.0, 0.412, 0.0),
        (R, 0.0, 90.0, 0.154, 0.0),
        (P, 0.0, 0.0, 0.1, 0.0),
        (R, 0.0, -90.0, 0.0, 0.0),
        (R, 0.0, 90.0, 0.0, 0.0),
        (R, 0.0, 0.0, 0.263, 0.0),
    ]),
}  # fmt: skip


def write_table(path: Path, rows, header="type,a,alpha,d,theta") -> Path:
    lines = ["# a DH table", header] + [",".join(map(str, row)) for row in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("name", sorted(TABLES))
def test_dh_tables_give_the_dh_product(tmp_path, capsys, name):
    convention, deg, rows = TABLES[name]
    table = write_table(tmp_path / f"{name}.csv", rows)
    out = tmp_path / f"{name}.toml"
    argv = ["import-dh", table, "--convention", convention, "--out", out]
    code, text, err = cli(*argv + (["--angle-unit", "deg"] if deg else []))
    assert code == 0, err
    assert "FK check" in text
    robot = jaxcal.load_robot(out)
    assert robot.angle_unit == ("deg" if deg else "rad")
    rng = np.random.default_rng(0)
    q = rng.uniform(-math.pi, math.pi, size=(30, len(rows)))
    q[:, [r[0] == P for r in rows]] = rng.uniform(0, 0.5, size=(30, 1))
    ours = np.asarray(jaxcal.dgm(robot, q))
    for i in range(len(q)):
        assert np.allclose(ours[i], product(rows, convention, q[i], deg), rtol=0, atol=TOL)


def test_dh_columns_in_any_order(tmp_path, capsys):
    convention, deg, rows = TABLES["ur5-dh"]
    shuffled = [(r[4], r[3], r[0], r[2], r[1]) for r in rows]
    table = write_table(tmp_path / "t.csv", shuffled, header="theta, d, type, alpha, a")
    out = tmp_path / "t.toml"
    code, _, err = cli(*["import-dh", table, "--convention", "dh", "--out", out])
    assert code == 0, err
    q = np.linspace(-1, 1, 6)
    assert np.allclose(jaxcal.dgm(jaxcal.load_robot(out), q), product(rows, "dh", q, False))


@pytest.mark.parametrize(
    "header, row, fragment",
    [
        ("type,a,alpha,d", "revolute,0,0,0", "header"),
        ("type,a,alpha,d,theta", "revolute,0,x,0,0", "'x' is not a number"),
        ("type,a,alpha,d,theta", "rotary,0,0,0,0", "joint type 'rotary'"),
        ("type,a,alpha,d,theta", "revolut,0,0,0,0", "did you mean 'revolute'"),
        ("type,a,alpha,d,theta", "revolute,0,0,0", "4 values for 5 columns"),
        ("type,a,alpha,d,theta", "revolute,0,nan,0,0", "not finite"),
        ("type,a,alpha,d,theta", "", "no joint rows"),
    ],
)
def test_dh_errors_are_one_line(tmp_path, capsys, header, row, fragment):
    table = tmp_path / "bad.csv"
    table.write_text(f"{header}\n{row}\n")
    code, _, err = cli(*["import-dh", table, "--convention", "dh", "--out", tmp_path / "o"])
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxcal: error: "), err
    assert fragment in lines[0]
    assert not (tmp_path / "o").exists()


def test_dh_unknown_convention(tmp_path, capsys):
    table = write_table(tmp_path / "t.csv", TABLES["ur5-dh"][2])
    code, _, err = cli(*["import-dh", table, "--convention", "sdh", "--out", tmp_path / "o"])
    assert code == 2 and "invalid choice" in err
