"""Property tests of the numerics over random robots, configurations and planes, each against
a truth computed here: the NumPy oracle's kinematics, its geometric Jacobian columns and
finite differences of its residuals, the rank structure of W checked with NumPy, the robot
that generated noise-free data; and ``jaxcal simulate``: the same bytes for a seed, data that
are the true robot's measurements."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import numpy_oracle as oracle
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from props_support import (
    METHODS,
    PLANE_ABC,
    QUAD_TOML,
    STATUSES,
    SUPPRESS,
    cli,
    doc_joint_types,
    doc_values,
    expected_structure,
    fresh_dir,
    method_residuals,
    robot_docs,
    simulate_argv,
)

import jaxcal
from jaxcal._methods import analysis_configs

_SMALL = dict(length=1.0, angle=100.0, extremes=False, ranges=False)


@st.composite
def unit_vectors(draw):
    """A direction drawn uniformly by its spherical coordinates (no rejection)."""
    z = draw(st.floats(-1, 1))
    phi = draw(st.floats(0, 2 * math.pi))
    rho = math.sqrt(max(0.0, 1.0 - z * z))
    return np.array([rho * math.cos(phi), rho * math.sin(phi), z])


N_CONFIGS = 6


def _configs(data, n):
    row = st.lists(st.floats(-10, 10), min_size=n, max_size=n)
    return np.array(data.draw(st.lists(row, min_size=N_CONFIGS, max_size=N_CONFIGS)))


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


def _check_rank_analysis(w: np.ndarray, names: tuple[str, ...], no_effect=()) -> None:
    """The rank analysis of W, and its meaning checked with NumPy: the no-effect columns are
    zero, the kept (scaled) columns are independent with the reported condition number, and
    every other column is the reported regrouping combination of the kept ones."""
    assert w.shape[1] == len(names)
    assert np.all(np.isfinite(w))
    base = jaxcal.identify_base_parameters(w, names)
    assert base.rank == len(base.identifiable) > 0
    assert set(base.identifiable).isdisjoint(base.non_identifiable)
    assert tuple(sorted(base.identifiable + base.non_identifiable, key=names.index)) == names
    assert [n for n in names if n in base.identifiable] == list(base.identifiable)
    assert set(base.no_effect) <= set(base.non_identifiable)
    assert set(no_effect) <= set(base.no_effect)
    column = {n: w[:, i] for i, n in enumerate(names)}
    norms = {n: float(np.linalg.norm(c)) for n, c in column.items()}
    biggest = max(norms.values())
    for n in base.no_effect:
        assert norms[n] <= 1e-10 * biggest, n
    kept = np.column_stack([column[n] / norms[n] for n in base.identifiable])
    singular = np.linalg.svd(kept, compute_uv=False)
    assert singular[-1] > 0
    assert math.isclose(base.condition_number, singular[0] / singular[-1], rel_tol=1e-6)
    for n in set(base.non_identifiable) - set(base.no_effect):
        combination = sum(base.regrouping[k].get(n, 0.0) * column[k] for k in base.identifiable)
        assert np.linalg.norm(column[n] - combination) <= 1e-6 * norms[n], n


def _w(robot, term) -> np.ndarray:
    problem = jaxcal.Problem(robot.structure, (term,))
    assert problem.parameter_names == robot.parameter_names
    w = np.asarray(jaxcal.observation_matrix(problem, problem.initial_vector(robot)))
    assert w.shape == (term.n_rows, robot.structure.n_params)
    return w


def _variants(robot, doc, seed):
    """The robot and a perturbed copy (the same compiled code at other parameter values),
    each with its parameters for the oracle: the document's, moved by the test's own
    perturbation."""
    rng = np.random.default_rng(seed)
    values = doc_values(doc)
    delta = 0.05 * rng.normal(size=robot.params.shape)
    moved = dict(values)
    moved.update(zip(robot.parameter_names, np.asarray(robot.params) + delta, strict=True))
    return [(robot, values), (robot.with_params(robot.params + delta), moved)]


def _oracle_columns(values, types, names, joints) -> np.ndarray:
    """d(P, orientation)/d(parameters) by the oracle's screws, (configs, 6, parameters)."""
    out = []
    for q in joints:
        cols = oracle.position_columns(values, types, q)
        out.append(np.stack([cols[n] for n in names], axis=1))
    return np.array(out)


def _orientation_rows_by_differences(values, types, names, joints, rotvecs, h=1e-6):
    """Central differences of the oracle's orientation residual log(R(p) R_target^T), and the
    angle of that residual, per configuration."""
    targets = [oracle.rotation_matrix(w) for w in rotvecs]

    def residual(vals, i):
        rotation = oracle.dgm_one(vals, types, joints[i])[:3, :3]
        return oracle.rotation_vector(rotation @ targets[i].T)

    rows, angles = [], []
    for i in range(len(joints)):
        angles.append(np.linalg.norm(residual(values, i)))
        columns = []
        for n in names:
            plus, minus = dict(values), dict(values)
            plus[n] += h
            minus[n] -= h
            columns.append((residual(plus, i) - residual(minus, i)) / (2 * h))
        rows.append(np.stack(columns, axis=1))
    return np.array(rows), np.array(angles)


# The most expensive compiles are the observation matrices of position and pose terms (seconds
# for 7 joints), so the plane test covers 2..7 joints and the position / pose test 2..4.
@settings(max_examples=4, suppress_health_check=SUPPRESS)
@given(doc=robot_docs(2, 7, **_SMALL), data=st.data())
def test_terminal_point_and_plane_observation_matrix(doc, data):
    robot = jaxcal.robot_from_dict(doc)
    types, names = doc_joint_types(doc), robot.parameter_names
    tool_theta = f"theta{robot.n_joints + 1}"  # rotates the terminal point about itself
    joints = _configs(data, robot.n_joints)
    normal, offset = data.draw(unit_vectors()), data.draw(st.floats(-2, 2))
    for r, values in _variants(robot, doc, data.draw(st.integers(0, 2**16))):
        points = np.asarray(jaxcal.terminal_point(r, joints))
        np.testing.assert_allclose(points, oracle.dgm(values, types, joints)[:, :3, 3], atol=1e-12)
        term = jaxcal.plane_term(r, joints, {0: (normal, offset)}, unknown=False)
        w = _w(r, term)
        # Eq. (9): a known plane's row is n . (the position columns).
        expected = normal @ _oracle_columns(values, types, names, joints)[:, :3]
        np.testing.assert_allclose(w, expected, atol=1e-10)
        _check_rank_analysis(w, names, no_effect=(tool_theta,))


@settings(max_examples=2, suppress_health_check=SUPPRESS)
@given(doc=robot_docs(2, 4, **_SMALL), data=st.data())
def test_position_and_pose_observation_matrices(doc, data):
    robot = jaxcal.robot_from_dict(doc)
    types, names = doc_joint_types(doc), robot.parameter_names
    tool_theta = f"theta{robot.n_joints + 1}"
    joints = _configs(data, robot.n_joints)
    row = st.lists(st.floats(-1.8, 1.8), min_size=3, max_size=3)
    rotvecs = np.array(data.draw(st.lists(row, min_size=N_CONFIGS, max_size=N_CONFIGS)))
    for r, values in _variants(robot, doc, data.draw(st.integers(0, 2**16))):
        frames = oracle.dgm(values, types, joints)
        rotation, points = (np.asarray(a) for a in jaxcal.tool_frame(r, joints))
        np.testing.assert_allclose(rotation, frames[:, :3, :3], atol=1e-12)
        np.testing.assert_allclose(points, frames[:, :3, 3], atol=1e-12)
        columns = _oracle_columns(values, types, names, joints)
        w_position = _w(r, jaxcal.position_term(r, joints, points + 1e-3))
        np.testing.assert_allclose(w_position.reshape(N_CONFIGS, 3, -1), columns[:, :3], atol=1e-10)
        _check_rank_analysis(w_position, names, no_effect=(tool_theta,))
        # Orientation measured at the model's (the usual case: the rows of a rotation about
        # world axis u are u) and anywhere (up to ~pi away: central differences of the
        # oracle's residual, where its angle keeps clear of pi).
        at_model = np.array([oracle.rotation_vector(f[:3, :3]) for f in frames])
        for targets in (at_model, rotvecs):
            w_pose = _w(r, jaxcal.pose_term(r, joints, np.hstack([points, targets])))
            w_pose = w_pose.reshape(N_CONFIGS, 6, -1)
            # The pose rows hold the position rows.
            np.testing.assert_allclose(
                w_pose[:, :3], w_position.reshape(N_CONFIGS, 3, -1), atol=1e-12
            )
            if targets is at_model:
                np.testing.assert_allclose(w_pose[:, 3:], columns[:, 3:], atol=1e-10)
            else:
                by_differences, angles = _orientation_rows_by_differences(
                    values, types, names, joints, targets
                )
                clear = angles < 3.0
                np.testing.assert_allclose(
                    w_pose[clear, 3:], by_differences[clear], rtol=1e-6, atol=1e-6
                )
            stacked = np.vstack([w_position, w_pose.reshape(6 * N_CONFIGS, -1)])
            _check_rank_analysis(stacked, names)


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
    assert a.parameters == expected_structure(doc)[5]
    assert a.rank == len(a.identifiable) > 0
    assert tuple(sorted(a.identifiable + a.non_identifiable, key=a.parameters.index)) == (
        a.parameters
    )
    # The terminal point is the origin of frame n+1: the tool's theta turns it about itself.
    assert f"theta{robot.n_joints + 1}" in a.no_effect


@settings(max_examples=2, suppress_health_check=SUPPRESS)
@given(doc=robot_docs(3, 4, length=1.0, angle=math.pi, extremes=False, ranges=False))
def test_noise_free_calibration_fits_the_true_robot(doc):
    """Data measured (by the oracle) on a robot with 1e-3 errors: the calibration converges
    to a robot whose terminal points (by the oracle) are the measurements, to the
    second-order residual the nominal non-identifiable parameters leave."""
    robot = jaxcal.robot_from_dict(doc)
    types, names = doc_joint_types(doc), robot.parameter_names
    rng = np.random.default_rng(0)
    errors = 1e-3 * rng.normal(size=robot.structure.n_params)
    real = doc_values(doc)
    real.update(zip(names, np.asarray(robot.params) + errors, strict=True))
    low, high = np.array(robot.joint_ranges).T
    # As many configurations as the structural analysis uses: its compile is shared.
    joints = rng.uniform(low, high, size=(analysis_configs(robot), robot.n_joints))
    measured = oracle.dgm(real, types, joints)[:, :3, 3]
    result = jaxcal.calibrate(robot, jaxcal.position_term(robot, joints, measured))
    report = result.report("position")
    assert report["status"] in STATUSES
    assert_finite_tree(report)
    assert result.converged, result.status
    # The calibrated robot's own names: a KK base on joint 1's axis comes back as a general
    # frame (`with_general_base`), which the oracle reads as such.
    calibrated = doc_values(doc)
    calibrated.update(
        zip(result.robot.parameter_names, np.asarray(result.robot.params), strict=True)
    )
    residuals = oracle.dgm(calibrated, types, joints)[:, :3, 3] - measured
    before = oracle.dgm(doc_values(doc), types, joints)[:, :3, 3] - measured
    assert np.max(np.abs(residuals)) < 1e-5 < np.max(np.abs(before))
    # abs_tol: a fit exact to rounding (a general base leaves no second-order residual) has
    # RMS ~1e-17 in both programs, whose ratio is noise.
    assert math.isclose(
        result.rms_after, math.sqrt(np.mean(residuals**2)), rel_tol=1e-6, abs_tol=1e-12
    )
    assert math.isclose(result.rms_before, math.sqrt(np.mean(before**2)), rel_tol=1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_simulate_is_deterministic_for_a_seed(method, bases, quad_dir, work):
    """The fixture's ``simulate --seed 1`` again: the same bytes."""
    folder = fresh_dir(work)
    data, truth = folder / "data.csv", folder / "true.toml"
    code, _, err = cli(*simulate_argv(quad_dir / "quad.toml", method, data, truth, "--seed", 1))
    assert code == 0, err
    assert data.read_bytes() == bases[method].path.read_bytes()
    assert truth.read_bytes() == bases[method].truth.read_bytes()


def test_simulate_depends_on_the_seed(bases, quad_dir, work):
    folder = fresh_dir(work)
    data = folder / "data.csv"
    robot = quad_dir / "quad.toml"
    code, _, err = cli(*simulate_argv(robot, "position", data, folder / "t.toml", "--seed", 2))
    assert code == 0, err
    assert data.read_bytes() != bases["position"].path.read_bytes()


@pytest.mark.parametrize("method", METHODS)
def test_simulated_data_are_the_true_robots_measurements(method, bases):
    """Noise-free data (the default): the true robot file (read here) explains them exactly
    by the oracle; it is the nominal robot with every parameter moved by errors of the
    default scale (0.001 m and rad)."""
    base = bases[method]
    truth = tomllib.loads(base.truth.read_text())
    if method == "plane-unknown":
        # The plane is not given: the true terminal points of each plane id are coplanar.
        ids = np.array(base.rows)[:, base.columns.index("plane")]
        points = oracle.dgm(doc_values(truth), doc_joint_types(truth), np.array(base.rows)[:, :4])
        for i in np.unique(ids):
            group = points[ids == i, :3, 3]
            singular = np.linalg.svd(group - group.mean(axis=0), compute_uv=False)
            assert singular[2] < 1e-12 * singular[0], singular
    else:
        residuals = method_residuals(method, truth, base.columns, base.rows, {0: PLANE_ABC})
        assert np.max(np.abs(residuals)) < 1e-12
    nominal = tomllib.loads(QUAD_TOML)
    names = expected_structure(nominal)[5]
    assert expected_structure(truth)[5] == names
    errors = np.array([doc_values(truth)[n] - doc_values(nominal)[n] for n in names])
    assert np.all(errors != 0) and np.max(np.abs(errors)) < 6e-3
    assert 0.5e-3 < np.std(errors) < 2e-3
