"""Residuals and the observation matrix W (eq. 3-4, 9, 11 of the planar paper).

W is checked three ways (jacfwd via `observation_matrix`, `jax.jacrev`, central finite
differences), and its columns against their geometric meaning computed with the NumPy
oracle: a rotation parameter about world axis u through point o moves the terminal point P by
u x (P - o), a translation along u by u.
"""

from __future__ import annotations

import jax
import numpy as np
import numpy_oracle as oracle
import pytest
from derivative_checks import central_differences, jacobian_rev
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import jaxcal

N_CONFIGS = 8  # one shape for every problem of a robot and method: one compile each


@jax.jit
def residuals_jit(problem, x):
    return problem.residuals(x)


def oracle_poses(robot, q):
    """Measured-style targets from the oracle: (N, 3) positions and (N, 6) poses."""
    t = oracle.dgm(robot.as_dict(), robot.structure.joint_types, q)
    rotvecs = np.stack([oracle.rotation_vector(m[:3, :3]) for m in t])
    return t[:, :3, 3], np.concatenate([t[:, :3, 3], rotvecs], axis=1)


def make_term(method, robot, q, measured_by):
    positions, poses = oracle_poses(measured_by, q)
    if method == "position":
        return jaxcal.position_term(robot, q, positions)
    return jaxcal.pose_term(robot, q, poses)


def joints_in_range(robot, unit):
    """Map draws in [0, 1] onto the robot's joint ranges."""
    lo, hi = np.array(robot.joint_ranges).T
    return lo + unit * (hi - lo)


# Reverse mode compiles slowly (about a second a robot); these robots cover every kind of
# parameter (beta, gains, prismatic joint, general tool) and both rotation conventions.
REVERSE_MODE_ROBOTS = ("PUMA 560", "Stanford arm", "synthetic gains + general tool")


def check_three_ways(problem, x, reverse=True):
    w_fwd = np.asarray(jaxcal.observation_matrix(problem, x))
    assert w_fwd.shape == (problem.n_rows, len(problem.parameter_names))
    scale = np.abs(w_fwd).max()
    if reverse:
        w_rev = np.asarray(jacobian_rev(problem, x))
        np.testing.assert_allclose(w_rev, w_fwd, rtol=1e-12, atol=1e-12 * scale)
    w_fd = np.asarray(central_differences(problem, x))
    np.testing.assert_allclose(w_fd, w_fwd, rtol=1e-7, atol=1e-7 * scale)
    return w_fwd


# --- W three ways --------------------------------------------------------------------------


@given(data=st.data())
def test_observation_matrix_three_ways(zoo, data):
    """Position and pose rows (one problem with both terms, so one compile per robot)."""
    n, n_params = zoo.n_joints, zoo.structure.n_params
    unit = data.draw(arrays(np.float64, (N_CONFIGS, n), elements=st.floats(0, 1)), label="q01")
    delta = data.draw(arrays(np.float64, n_params, elements=st.floats(-0.05, 0.05)), label="delta")
    measured_delta = data.draw(
        arrays(np.float64, n_params, elements=st.floats(-0.05, 0.05)), label="truth_delta"
    )
    robot = zoo.with_params(np.asarray(zoo.params) + delta)
    truth = zoo.with_params(np.asarray(zoo.params) + measured_delta)
    q = joints_in_range(zoo, unit)
    terms = tuple(make_term(method, robot, q, truth) for method in ("position", "pose"))
    problem = jaxcal.Problem(zoo.structure, terms)
    assert problem.n_rows == 9 * N_CONFIGS
    check_three_ways(problem, problem.initial_vector(robot), zoo.name in REVERSE_MODE_ROBOTS)


@pytest.mark.parametrize("name", ["stanford", "synthetic_gains"])
def test_autonomous_methods_three_ways(name, get_robot, perturb, sample_joints):
    """Known planes, unknown planes (abc and near-origin charts) and points, one problem."""
    robot = perturb(get_robot(name), 1)
    q = sample_joints(robot, N_CONFIGS, 1)
    normal = np.array([0.3, -0.2, 0.9])
    normal /= np.linalg.norm(normal)
    planes = {0: (normal, 0.4), 3: (np.array([1.0, 0.0, 0.0]), -0.01)}
    ids = [0, 3] * (N_CONFIGS // 2)
    terms = (
        jaxcal.plane_term(robot, q, planes, unknown=False, plane_ids=ids),
        jaxcal.plane_term(robot, q, planes, unknown=True, plane_ids=ids),
        jaxcal.point_term(robot, q, np.arange(N_CONFIGS) % 2),
    )
    problem = jaxcal.Problem(robot.structure, terms)
    assert problem.n_unknowns == 6
    check_three_ways(problem, problem.initial_vector(robot))


# --- residual values against the oracle ----------------------------------------------------


def test_residual_values(zoo, perturb, sample_joints):
    robot, truth = perturb(zoo, 2), perturb(zoo, 3)
    q = sample_joints(robot, N_CONFIGS, 2)
    model = oracle.dgm(robot.as_dict(), robot.structure.joint_types, q)
    positions, poses = oracle_poses(truth, q)
    for method in ("position", "pose"):
        problem = jaxcal.Problem(zoo.structure, (make_term(method, robot, q, truth),))
        r = np.asarray(residuals_jit(problem, problem.initial_vector(robot)))
        rows = 3 if method == "position" else 6
        r = r.reshape(N_CONFIGS, rows)
        np.testing.assert_allclose(r[:, :3], model[:, :3, 3] - positions, atol=1e-12)
        if method == "pose":
            for i in range(N_CONFIGS):
                error = model[i, :3, :3] @ oracle.rotation_matrix(poses[i, 3:]).T
                np.testing.assert_allclose(r[i, 3:], oracle.rotation_vector(error), atol=1e-10)
    # The public (jitted) residuals helper agrees.
    np.testing.assert_allclose(
        jaxcal.residuals(problem, problem.initial_vector(robot)), r.reshape(-1), atol=1e-15
    )


def test_plane_and_point_residual_values(puma, perturb, sample_joints):
    robot = perturb(puma, 4)
    q = sample_joints(robot, N_CONFIGS, 4)
    p = oracle.dgm(robot.as_dict(), robot.structure.joint_types, q)[:, :3, 3]
    normal = np.array([0.0, 0.6, 0.8])
    term = jaxcal.plane_term(robot, q, {0: (2 * normal, 0.5)}, unknown=False)
    problem = jaxcal.Problem(robot.structure, (term,))
    # The normal is normalised with its offset: 2n . x = 0.5 is n . x = 0.25.
    np.testing.assert_allclose(
        residuals_jit(problem, problem.initial_vector(robot)), p @ normal - 0.25, atol=1e-12
    )
    ids = np.array([5, 5, 2, 2, 2, 7, 7, 5])
    term = jaxcal.point_term(robot, q, ids)
    problem = jaxcal.Problem(robot.structure, (term,))
    r = np.asarray(residuals_jit(problem, problem.initial_vector(robot))).reshape(N_CONFIGS, 3)
    for i in range(N_CONFIGS):
        np.testing.assert_allclose(r[i], p[i] - p[ids == ids[i]].mean(axis=0), atol=1e-12)


# --- the meaning of W's columns ------------------------------------------------------------


def expected_columns(robot, q):
    """d(P, orientation)/d(parameter) by hand from the oracle's frames: name -> (6,)."""
    values, types = robot.as_dict(), robot.structure.joint_types
    n = robot.n_joints
    f = oracle.frames(values, types, q)
    p = f[n + 1][:3, 3]

    def rot(axis, origin):
        return np.concatenate([np.cross(axis, p - origin), axis])

    def trans(axis):
        return np.concatenate([axis, np.zeros(3)])

    ez = np.array([0.0, 0.0, 1.0])
    cols = {"theta0": rot(ez, np.zeros(3)), "r0": trans(ez)}
    for j in range(1, n + 2):
        prev = f[j - 1]
        if j == n + 1:
            # gamma about z_n, b along z_n, then alpha about the x axis of that frame.
            cols[f"gamma{j}"] = rot(prev[:3, 2], prev[:3, 3])
            cols[f"b{j}"] = trans(prev[:3, 2])
            before_alpha = (
                prev
                @ oracle.rot("z", values.get(f"gamma{j}", 0.0))
                @ oracle.trans("z", values.get(f"b{j}", 0.0))
            )
        else:
            # beta about y_{j-1}, then alpha about the x axis after Rot(y, beta).
            cols[f"beta{j}"] = rot(prev[:3, 1], prev[:3, 3])
            before_alpha = prev @ oracle.rot("y", values.get(f"beta{j}", 0.0))
        cols[f"alpha{j}"] = rot(before_alpha[:3, 0], before_alpha[:3, 3])
        cols[f"d{j}"] = trans(f[("mid", j)][:3, 0])
        z_j, o_j = f[j][:3, 2], f[j][:3, 3]
        cols[f"theta{j}"] = rot(z_j, o_j)
        cols[f"r{j}"] = trans(z_j)
        if j <= n:
            joint = cols[f"theta{j}"] if types[j - 1] == "revolute" else cols[f"r{j}"]
            cols[f"k{j}"] = q[j - 1] * joint
    return cols


def test_oracle_frames_match_oracle_dgm(zoo, perturb, sample_joints):
    robot = perturb(zoo, 6)
    for q in sample_joints(robot, 3, 6):
        f = oracle.frames(robot.as_dict(), robot.structure.joint_types, q)
        np.testing.assert_allclose(
            f[robot.n_joints + 1],
            oracle.dgm_one(robot.as_dict(), robot.structure.joint_types, q),
            atol=1e-14,
        )


@pytest.mark.parametrize("method", ["position", "pose"])
def test_columns_have_their_geometric_meaning(zoo, method, perturb, sample_joints):
    robot = perturb(zoo, 8)
    q = sample_joints(robot, N_CONFIGS, 8)
    # Measurements equal to the model: at zero orientation error the rotation-vector rows of a
    # rotation about world axis u are exactly u.
    problem = jaxcal.Problem(zoo.structure, (make_term(method, robot, q, robot),))
    w = np.asarray(jaxcal.observation_matrix(problem, problem.initial_vector(robot)))
    rows = 3 if method == "position" else 6
    w = w.reshape(N_CONFIGS, rows, -1)
    names = problem.parameter_names
    assert names == robot.parameter_names
    for i in range(N_CONFIGS):
        expected = expected_columns(robot, q[i])
        generic = oracle.position_columns(robot.as_dict(), robot.structure.joint_types, q[i])
        for c, name in enumerate(names):
            np.testing.assert_allclose(
                w[i, :, c], expected[name][:rows], atol=1e-10, err_msg=f"column {name}"
            )
            np.testing.assert_allclose(generic[name], expected[name], atol=1e-12, err_msg=name)


def test_prismatic_joint_column(stanford, perturb, sample_joints):
    """Stanford joint 3: r3 translates along z3, theta3 rotates about it, d3 moves along x."""
    robot = perturb(stanford, 10)
    q = sample_joints(robot, N_CONFIGS, 10)
    problem = jaxcal.Problem(stanford.structure, (make_term("position", robot, q, robot),))
    w = np.asarray(jaxcal.observation_matrix(problem, problem.initial_vector(robot)))
    w = w.reshape(N_CONFIGS, 3, -1)
    names = problem.parameter_names
    for i in range(N_CONFIGS):
        f = oracle.frames(robot.as_dict(), robot.structure.joint_types, q[i])
        z3, o3, p = f[3][:3, 2], f[3][:3, 3], f[7][:3, 3]
        np.testing.assert_allclose(w[i, :, names.index("r3")], z3, atol=1e-12)
        np.testing.assert_allclose(w[i, :, names.index("theta3")], np.cross(z3, p - o3), atol=1e-12)
        np.testing.assert_allclose(w[i, :, names.index("d3")], f[("mid", 3)][:3, 0], atol=1e-12)


def test_plane_rows_are_normal_times_position_rows(zoo, perturb, sample_joints):
    """Eq. (9): a known plane's row is n . (the position rows), n the unit normal."""
    robot = perturb(zoo, 12)
    q = sample_joints(robot, N_CONFIGS, 12)
    positions, _ = oracle_poses(robot, q)
    normals = {0: np.array([0.0, 0.6, -0.8]), 4: np.array([1.0, 0.0, 0.0])}
    ids = np.array([0, 4] * (N_CONFIGS // 2))
    planes = {p: (nrm, 0.3) for p, nrm in normals.items()}
    term = jaxcal.plane_term(robot, q, planes, unknown=False, plane_ids=ids)
    problem = jaxcal.Problem(zoo.structure, (term,))
    w_plane = np.asarray(jaxcal.observation_matrix(problem, problem.initial_vector(robot)))
    assert w_plane.shape == (N_CONFIGS, robot.structure.n_params)
    position = jaxcal.Problem(zoo.structure, (jaxcal.position_term(robot, q, positions),))
    w_pos = np.asarray(jaxcal.observation_matrix(position, position.initial_vector(robot)))
    w_pos = w_pos.reshape(N_CONFIGS, 3, -1)
    for i in range(N_CONFIGS):
        cols = expected_columns(robot, q[i])
        by_hand = np.array([cols[name][:3] for name in robot.parameter_names]).T
        np.testing.assert_allclose(w_pos[i], by_hand, atol=1e-10)
        np.testing.assert_allclose(w_plane[i], normals[ids[i]] @ by_hand, atol=1e-10)


def test_unknown_plane_columns(puma, perturb, sample_joints):
    """Eq. (11) over |(a, b, c)|: the residual (c . P + 1) / |c| of a x + b y + c z + 1 = 0."""
    robot = perturb(puma, 13)
    q = sample_joints(robot, N_CONFIGS, 13)
    normal = np.array([0.48, -0.6, 0.64])
    offset = 0.8
    term = jaxcal.plane_term(robot, q, {0: (normal, offset)}, unknown=True)
    problem = jaxcal.Problem(robot.structure, (term,))
    assert problem.parameter_names[:3] == ("plane0.a", "plane0.b", "plane0.c")
    assert problem.parameter_names[3:] == robot.parameter_names
    x = np.asarray(problem.initial_vector(robot))
    # The start is the given plane in the paper's coefficients, whose unit normal c / |c| is
    # -normal (n . x = d is -n . x = -d): the residual's sign follows a, b, c.
    coeffs = -normal / offset
    np.testing.assert_allclose(x[:3], coeffs, atol=1e-15)
    w = np.asarray(jaxcal.observation_matrix(problem, x))
    norm = np.linalg.norm(coeffs)
    for i in range(N_CONFIGS):
        cols = expected_columns(robot, q[i])
        p = oracle.dgm_one(robot.as_dict(), robot.structure.joint_types, q[i])[:3, 3]
        d_coeffs = p / norm - (coeffs @ p + 1.0) * coeffs / norm**3
        np.testing.assert_allclose(w[i, :3], d_coeffs, atol=1e-12)
        for c, name in enumerate(robot.parameter_names, start=3):
            np.testing.assert_allclose(w[i, c], coeffs / norm @ cols[name][:3], atol=1e-10)


@pytest.mark.parametrize("change", ["short", "long"])
def test_wrong_unknown_vector_length(puma, change, sample_joints):
    q = sample_joints(puma, N_CONFIGS, 0)
    problem = jaxcal.Problem(puma.structure, (jaxcal.position_term(puma, q, np.zeros((8, 3))),))
    x = np.asarray(problem.initial_vector(puma))
    x = x[:-1] if change == "short" else np.concatenate([x, [0.1]])
    with pytest.raises(ValueError, match="31"):
        jaxcal.observation_matrix(problem, x)
