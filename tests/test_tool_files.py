"""One data file per tool (`--tool`, `--add METHOD:FILE:tool=NAME`), and hold-outs that keep a
configuration's rows of every file together."""

from __future__ import annotations

import json

import numpy as np
import pytest
from props_support import THREE_TOOL_ARM, cli

import jaxcal
from jaxcal._data import load_data
from jaxcal._simulate import ErrorScale, perturb, simulate_data
from jaxcal._validate import holdout_rows

TOOLS = ("p1", "p2", "probe")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The arm's file, a real robot, its rows of the three tools at 30 configurations: one
    file per tool (no tool column) and the same rows in one file with a tool column."""
    tmp = tmp_path_factory.mktemp("tools")
    arm = jaxcal.robot_from_dict(THREE_TOOL_ARM)
    rng = np.random.default_rng(21)
    real = perturb(arm, ErrorScale(1e-3, 1e-3), rng)
    data, _ = simulate_data(real, arm, "position", 30, rng, tools=[0, 1, 2])
    robot_path = tmp / "arm.toml"
    jaxcal.save_robot(arm, robot_path)
    per_tool = []
    for k, name in enumerate(TOOLS):
        rows = data.tools == k
        path = tmp / f"{name}.csv"
        jaxcal.save_data(path, arm, "position", data.joints[rows], data.targets[rows])
        assert "tool" not in path.read_text().splitlines()[0]
        per_tool.append(path)
    merged = tmp / "all.csv"
    jaxcal.save_data(merged, arm, "position", data.joints, data.targets, tools=data.tools)
    return tmp, arm, real, robot_path, per_tool, merged


def test_load_data_gives_rows_without_a_tool_cell_the_named_tool(files, tmp_path):
    _, arm, _, _, per_tool, _ = files
    assert load_data(per_tool[1], arm, "position").tools is None
    np.testing.assert_array_equal(load_data(per_tool[1], arm, "position", tool="p2").tools, 1)
    mixed = tmp_path / "mixed.csv"
    mixed.write_text(
        "q1,q2,q3,q4,q5,q6,x,y,z,tool\n0,0,0,0,0,0,0.5,0,0.5,\n0,0,0,0,0,0,0.5,0,0.5,p1\n"
    )
    np.testing.assert_array_equal(load_data(mixed, arm, "position", tool="probe").tools, [2, 0])
    np.testing.assert_array_equal(load_data(mixed, arm, "position").tools, [0, 0])
    with pytest.raises(ValueError, match=r"p2\.csv: the robot has no tool 'p4'.*p1, p2, probe"):
        load_data(per_tool[1], arm, "position", tool="p4")


def test_one_file_per_tool_calibrates_as_one_file_with_a_tool_column(files):
    """The same rows, held-out split and calibrated robot either way; the robot is the real
    one (noise-free data) for every tool at configurations it was not fitted to."""
    tmp, arm, real, robot_path, per_tool, merged = files
    common = ("--method", "position", "--holdout", "0.25", "--force")
    code, _, err = cli(
        "calibrate", robot_path, merged, "--out", tmp / "m.toml", "--report", tmp / "m.json",
        *common,
    )  # fmt: skip
    assert code == 0, err
    code, _, err = cli(
        "calibrate", robot_path, per_tool[0], "--tool", "p1",
        "--add", f"position:{per_tool[1]}:tool=p2", "--add", f"position:{per_tool[2]}:1:tool=probe",
        "--out", tmp / "s.toml", "--report", tmp / "s.json", *common,
    )  # fmt: skip
    assert code == 0, err
    one, three = (json.loads((tmp / f"{k}.json").read_text()) for k in "ms")
    assert one["status"] == three["status"] == "converged"
    assert one["n_rows"] == three["n_rows"] == 3 * 3 * 22
    assert three["holdout"]["n_configs"] == one["holdout"]["n_configs"] == 3 * 8
    assert three["holdout"]["mean"] == pytest.approx(one["holdout"]["mean"], rel=1e-6, abs=1e-12)
    calibrated = [jaxcal.load_robot(tmp / f"{k}.toml") for k in "ms"]
    np.testing.assert_allclose(calibrated[1].params, calibrated[0].params, atol=1e-10)
    q = np.random.default_rng(22).uniform(-1.2, 1.2, (20, 6))
    for tool in TOOLS:
        error = jaxcal.terminal_point(calibrated[1], q, tool=tool) - jaxcal.terminal_point(
            real, q, tool=tool
        )
        assert np.max(np.abs(np.asarray(error))) < 1e-8


def test_validate_scores_the_named_tool(files):
    _, _, real, _, per_tool, _ = files
    real_path = per_tool[0].parent / "real.toml"
    jaxcal.save_robot(real, real_path)
    means = []
    for extra in ([], ["--tool", "probe"]):
        code, out, err = cli(
            "validate", real_path, per_tool[2], "--method", "position", "--json", *extra
        )
        assert code == 0, err
        means.append(json.loads(out)["mean"])
    # The probe's rows scored as p1's are ~3 cm off (the two tool points); as its own, exact.
    assert means[1] < 1e-10 < 1e-2 < means[0]


@pytest.mark.parametrize(
    ("option", "fragment"),
    [
        (["--tool", "p4"], "no tool 'p4'"),
        (["--add", "position:{p2}:tool="], "tool= needs a tool name"),
        (["--add", "position:{p2}:tool=smr"], "no tool 'smr'"),
        (["--add", "position:{p2}:1:2:tool=p2"], "METHOD:FILE"),
        (["--add", "position:{p2}:-1:tool=p2"], "weight must be positive"),
    ],
)
def test_bad_tool_options_are_one_line_errors(files, option, fragment):
    tmp, _, _, robot_path, per_tool, _ = files
    option = [o.format(p2=per_tool[1]) for o in option]
    code, _, err = cli(
        "calibrate", robot_path, per_tool[0], "--method", "position", "--out", tmp / "x.toml",
        "--force", *option,
    )  # fmt: skip
    lines = err.splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("jaxcal: error: "), err
    assert fragment in lines[0], lines[0]


def test_a_held_out_configuration_leaves_every_term():
    """Two terms measured at the same readings and one at others: a configuration held out
    of one of the first two is held out of both, and each term keeps its share."""
    arm = jaxcal.robot_from_dict(THREE_TOOL_ARM)
    rng = np.random.default_rng(23)
    q = rng.uniform(-1, 1, (40, 6))
    other = rng.uniform(-1, 1, (20, 6))
    targets = np.asarray(jaxcal.terminal_point(arm, q))
    terms = [
        jaxcal.position_term(arm, q, targets, tools=np.zeros(40, int)),
        jaxcal.position_term(arm, q[::-1], targets[::-1], tools=np.ones(40, int)),
        jaxcal.position_term(arm, other, np.asarray(jaxcal.terminal_point(arm, other))),
    ]
    (train0, held0), (train1, held1), (train2, held2) = holdout_rows(
        terms, 0.25, np.random.default_rng(0)
    )
    assert len(held0) == len(held1) == 10 and len(held2) == 5
    as_set = {tuple(r) for r in q[held0]}
    assert as_set == {tuple(r) for r in q[::-1][held1]}
    assert not as_set & {tuple(r) for r in q[train0]}
    # A term alone is split as before the shared numbering: its own draw.
    alone = holdout_rows(terms[2:], 0.25, np.random.default_rng(5))[0][1]
    expected = np.sort(np.random.default_rng(5).choice(20, size=5, replace=False))
    order = np.lexsort(other.T[::-1])  # np.unique's row order
    np.testing.assert_array_equal(np.sort(alone), np.sort(order[expected]))
