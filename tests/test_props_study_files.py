"""Property tests of study files (README, "Monte Carlo studies") through `load_study` and
``jaxcal sweep`` (no sweep is run): a valid file is the grid and the settings it writes (the
README's defaults where it writes none); a malformed one is one line with exit 2."""

from __future__ import annotations

import itertools
import math
import shutil
import tomllib

import numpy as np
import numpy_oracle as oracle
import pytest
from hypothesis import assume, event, given, note, settings
from hypothesis import strategies as st
from props_support import (
    METHODS,
    QUAD_TOML,
    SUPPRESS,
    assert_user_error,
    cli,
    doc_joint_types,
    doc_values,
    fresh_dir,
    misspell,
    toml_document,
)

from jaxcal._sweep import load_study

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
# The README's table of study keys: the defaults of the integer settings.
DEFAULTS = {"trials": 40, "held_out": 50, "seed": 0, "chunk": 64, "max_iterations": 60}
DEFAULTS["group_size"] = 5
PLANE_SPECS = ("0.3,0.2,-1.5", "0,0,1,0.6", "1:0.3,0.2,-1.5")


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
        doc["planes"] = draw(st.lists(st.sampled_from(PLANE_SPECS), max_size=1))
    if draw(st.booleans()):
        doc["name"] = draw(st.text(max_size=10))
    return doc


def _listed(doc, key, default):
    value = doc.get(key, default)
    return value if isinstance(value, list) else [value]


def expected_grid(doc) -> list[tuple]:
    """The cells the README describes: method x solver x error level x noise x number of
    configurations, in that order; a noise entry is a sensor std or a [sensor, encoder]."""
    noise = [tuple(n) if isinstance(n, list) else (n, 0.0) for n in _listed(doc, "noise", [0.0])]
    return list(
        itertools.product(
            _listed(doc, "methods", None),
            _listed(doc, "solvers", ["lm"]),
            _listed(doc, "error_levels", None),
            noise,
            _listed(doc, "n_configs", [100]),
        )
    )


def assert_plane(plane, spec: str) -> None:
    """The plane (unit normal n, offset d: n . x = d) is the one the spec writes: a x + b y +
    c z + 1 = 0, or nx,ny,nz,d; checked on three points of the spec's plane built here."""
    numbers = [float(v) for v in spec.split(":")[-1].split(",")]
    if len(numbers) == 3:
        coeffs = np.array(numbers)
        on_plane = -coeffs / (coeffs @ coeffs)
    else:
        coeffs, offset = np.array(numbers[:3]), numbers[3]
        on_plane = offset * coeffs / (coeffs @ coeffs)
    e1 = np.cross(coeffs, [1.0, 0.0, 0.0] if abs(coeffs[0]) < 0.9 else [0.0, 1.0, 0.0])
    normal = np.asarray(plane.normal)
    assert math.isclose(np.linalg.norm(normal), 1.0, rel_tol=1e-12)
    for point in (on_plane, on_plane + e1, on_plane + np.cross(coeffs, e1)):
        assert abs(normal @ point - plane.offset) < 1e-12, (plane, spec)


def assert_reachable(plane) -> None:
    """The quad robot's terminal point (NumPy oracle, random configurations) reaches both
    sides of the plane."""
    doc = tomllib.loads(QUAD_TOML)
    joints = np.random.default_rng(0).uniform(-math.pi, math.pi, size=(200, 4))
    points = oracle.dgm(doc_values(doc), doc_joint_types(doc), joints)[:, :3, 3]
    distances = points @ np.asarray(plane.normal) - plane.offset
    assert distances.min() < 0 < distances.max(), plane


@settings(max_examples=30, suppress_health_check=SUPPRESS)
@given(doc=study_docs())
def test_valid_study_files_load(doc, quad_dir, work):
    folder = fresh_dir(work)
    shutil.copy(quad_dir / "quad.toml", folder / "quad.toml")
    path = folder / "study.toml"
    path.write_text(toml_document(doc))
    study = load_study(path)
    cells = [
        (c.method, c.solver, c.error_level, (c.noise, c.joint_noise), c.n_configs)
        for c in study.cells()
    ]
    assert cells == expected_grid(doc)
    assert [c.index for c in study.cells()] == list(range(len(cells)))
    assert study.methods == tuple(_listed(doc, "methods", None))
    assert study.error_levels == tuple(_listed(doc, "error_levels", None))
    assert study.n_configs == tuple(_listed(doc, "n_configs", [100]))
    for key, default in DEFAULTS.items():
        assert getattr(study, key) == doc.get(key, default), key
    assert study.robot_path == (folder / "quad.toml").resolve()
    assert study.robot.n_joints == 4
    # The planes it writes, with their ids; a plane method without planes gets one.
    specs = doc.get("planes", [])
    ids = [int(s.split(":")[0]) if ":" in s else k for k, s in enumerate(specs)]
    if specs:
        assert sorted(study.planes) == sorted(ids)
        for plane_id, spec in zip(ids, specs, strict=True):
            assert_plane(study.planes[plane_id], spec)
    elif any(m.startswith("plane") for m in study.methods):
        assert list(study.planes) == [0]
        assert_reachable(study.planes[0])
    # A pure function of the file and the overrides, which change it.
    assert load_study(path).digest == study.digest
    other = load_study(path, trials=3, seed=5)
    assert (other.trials, other.seed) == (3, 5)
    assert other.digest != study.digest or (study.trials, study.seed) == (3, 5)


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
        bad = misspell(key, draw(st.integers(0, 6)), "")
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
