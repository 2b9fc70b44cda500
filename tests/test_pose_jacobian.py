"""The pose residual's analytic derivatives (issue 16 item 1).

The orientation rows are differentiated as J_l^-1(e) w (e the residual rotation vector, w the
world-frame twist of each factor), not through the matrix log. Checked here where that matters:
large orientation errors, near a half turn, several tools, gains and a prismatic joint, and
in the joint readings and the measurements too; three ways (jacfwd, jacrev, central finite
differences), and under jit / vmap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from derivative_checks import (
    FD_STEP,
    assert_tools_move_their_own_rows,
    central_differences,
    jacobian_rev,
)

import jaxcal
from jaxcal._so3 import exp_so3, left_jacobian_inverse_entries, log_so3

# Orientation errors of the measured poses, rad: small, large, and close to a half turn
# (the log is continuous below pi, so differences of a 1e-6 step stay on one side).
ANGLES = (1e-9, 0.3, 2.0, 3.0, np.pi - 1e-3, np.pi - 1e-5)

TOOLS = {
    "name": "three tools",
    "angle_unit": "deg",
    "base": {"xyz": [0.1, -0.2, 0.3], "rpy": [5.0, -3.0, 20.0]},
    "joint": [
        {"type": "revolute", "alpha": 0.0, "d": 0.0, "theta": 0.0, "r": 0.29},
        {"type": "revolute", "alpha": -90.0, "d": 0.0, "theta": -90.0, "r": 0.0},
        {"type": "revolute", "alpha": 0.0, "d": 0.27, "theta": 0.0, "r": 0.0},
        {"type": "revolute", "alpha": -90.0, "d": 0.07, "theta": 0.0, "r": 0.302},
        {"type": "revolute", "alpha": 90.0, "d": 0.0, "theta": 0.0, "r": 0.0},
        {"type": "revolute", "alpha": -90.0, "d": 0.0, "theta": 0.0, "r": 0.072},
    ],
    "tool": [
        {"name": "flange", "alpha": 0.0, "d": 0.0, "theta": 0.0, "r": 0.0},
        {"name": "probe", "gamma": 10.0, "b": 0.02, "alpha": 30.0, "d": 0.01, "theta": 5.0,
         "r": 0.1},
        {"name": "pin", "alpha": -20.0, "d": 0.05, "theta": 40.0, "r": 0.08},
    ],
}  # fmt: skip


def _poses(robot, q, angles, rng, tools=None):
    """Poses measured off the robot's own by rotations of the given angles (random axes)."""
    rotation, position = (np.array(a) for a in jaxcal.tool_frame(robot, q))
    if tools is not None:
        for k in range(robot.structure.n_tools):
            r_k, p_k = jaxcal.tool_frame(robot, q, tool=k)
            rotation[tools == k], position[tools == k] = (
                np.asarray(a)[tools == k] for a in (r_k, p_k)
            )
    axis = rng.normal(size=(len(q), 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    tilt = np.asarray(exp_so3(jnp.asarray(axis * np.resize(angles, len(q))[:, None])))
    measured = np.einsum("nij,njk->nik", tilt, rotation)
    return np.concatenate([position + 0.01, np.asarray(log_so3(jnp.asarray(measured)))], axis=1)


def _problem(robot, q, poses, tools=None):
    return jaxcal.Problem(robot.structure, (jaxcal.pose_term(robot, q, poses, tools=tools),))


def _check(problem, x):
    forward = np.asarray(jaxcal.observation_matrix(problem, x))
    scale = np.abs(forward).max()
    np.testing.assert_allclose(jacobian_rev(problem, x), forward, rtol=1e-11, atol=1e-11 * scale)
    differences = central_differences(problem, x)
    np.testing.assert_allclose(differences, forward, rtol=1e-6, atol=1e-7 * scale)
    return forward


@pytest.mark.parametrize("name", ["puma560", "stanford", "synthetic_gains"])
def test_pose_rows_three_ways_at_large_errors(name, get_robot, perturb, sample_joints):
    robot = get_robot(name)
    q = sample_joints(robot, 2 * len(ANGLES), 3)
    poses = _poses(robot, q, ANGLES, np.random.default_rng(0))
    problem = _problem(robot, q, poses)
    x = problem.initial_vector(robot)
    angles = np.linalg.norm(np.asarray(problem.residuals(x)).reshape(-1, 6)[:, 3:], axis=1)
    np.testing.assert_allclose(angles, np.resize(ANGLES, len(q)), atol=1e-9)
    _check(problem, x)
    # and off the measured robot, at a perturbed parameter vector
    _check(problem, jnp.asarray(perturb(robot, 5).params))


def test_pose_rows_with_several_tools(sample_joints):
    robot = jaxcal.robot_from_dict(TOOLS, source="test")
    q = sample_joints(robot, 12, 4)
    tools = np.arange(12) % 3
    poses = _poses(robot, q, ANGLES, np.random.default_rng(1), tools=tools)
    problem = _problem(robot, q, poses, tools=tools)
    w = _check(problem, problem.initial_vector(robot))
    assert_tools_move_their_own_rows(w, problem.parameter_names, tools, 6, ("probe", "pin"))


def test_pose_rows_in_joints_and_measurements(get_robot, sample_joints):
    """Derivatives by the joint readings and by the measured poses, three ways."""
    from jaxcal._measurements import pose_rows

    robot = get_robot("synthetic_gains")
    q = sample_joints(robot, 6, 5)
    poses = _poses(robot, q, ANGLES, np.random.default_rng(2))
    structure = robot.structure

    def by_joints(joints):
        return pose_rows(structure, robot.params, joints.T, None, jnp.asarray(poses)).ravel()

    def by_targets(targets):
        return pose_rows(structure, robot.params, jnp.asarray(q).T, None, targets).ravel()

    for fn, x in ((by_joints, jnp.asarray(q)), (by_targets, jnp.asarray(poses))):
        # jitted: traced once each, instead of dispatched op by op (40 s -> a few)
        forward = np.asarray(jax.jit(jax.jacfwd(fn))(x)).reshape(-1, x.size)
        reverse = np.asarray(jax.jit(jax.jacrev(fn))(x)).reshape(-1, x.size)

        def central(step, fn=fn, x=x):
            step = step.reshape(x.shape)
            return (fn(x + step) - fn(x - step)) / (2 * FD_STEP)

        diffs = jax.jit(jax.vmap(central))(FD_STEP * np.eye(x.size)).T
        np.testing.assert_allclose(reverse, forward, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(np.asarray(diffs), forward, rtol=1e-6, atol=1e-7)


def test_left_jacobian_inverse_is_the_inverse_of_the_left_jacobian():
    """J_l^-1(w) J_l(w) = I from the identity to just below a half turn (J_l written here in
    its own closed form)."""
    rng = np.random.default_rng(3)
    for angle in (0.0, 1e-7, 1e-3, 0.5, 2.0, np.pi - 1e-4):
        axis = rng.normal(size=3)
        w = angle * axis / np.linalg.norm(axis)
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        t = np.linalg.norm(w)
        if t < 1e-3:  # the closed form cancels there; its series to t^2
            left = np.eye(3) + k / 2 + k @ k / 6
        else:
            left = np.eye(3) + (1 - np.cos(t)) / t**2 * k + (t - np.sin(t)) / t**3 * k @ k
        inverse = np.array(left_jacobian_inverse_entries(tuple(jnp.asarray(v) for v in w)))
        np.testing.assert_allclose(inverse @ left, np.eye(3), atol=1e-12)


def test_pose_w_under_vmap_matches_one_by_one(puma, perturb, sample_joints):
    q = sample_joints(puma, 6, 6)
    batch = []
    for seed in range(3):
        poses = _poses(perturb(puma, seed), q, ANGLES, np.random.default_rng(seed))
        batch.append(_problem(puma, q, poses))
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *batch)
    x = batch[0].initial_vector(puma)
    batched = jax.jit(jax.vmap(lambda p: jax.jacfwd(p.residuals)(x)))(stacked)
    for i, problem in enumerate(batch):
        np.testing.assert_allclose(batched[i], jaxcal.observation_matrix(problem, x), atol=1e-13)
