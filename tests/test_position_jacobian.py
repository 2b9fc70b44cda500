"""The position residual's analytic derivatives (issue 16 item 2: the solver's W^T comes from
one matrix product of the twist columns, `_measurements._frame_rows_jvp`).

Checked against independent derivatives: reverse mode through the rule's transpose, and
central finite differences of the primal (the point form of the DGM, a separate code path);
with several tools, gains and a prismatic joint, in the joint readings and the measurements,
and under vmap.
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
from test_pose_jacobian import TOOLS

import jaxcal


def _measured(robot, q, rng, tools=None):
    """Positions off the robot's own by a few millimetres (nonzero residuals)."""
    points = np.array(jaxcal.terminal_point(robot, q))
    if tools is not None:
        for k in range(robot.structure.n_tools):
            points[tools == k] = np.asarray(jaxcal.terminal_point(robot, q, tool=k))[tools == k]
    return points + rng.normal(scale=3e-3, size=points.shape)


def _check(problem, x):
    forward = np.asarray(jaxcal.observation_matrix(problem, x))
    scale = np.abs(forward).max()
    np.testing.assert_allclose(jacobian_rev(problem, x), forward, rtol=1e-11, atol=1e-11 * scale)
    differences = np.asarray(central_differences(problem, x))
    np.testing.assert_allclose(differences, forward, rtol=1e-6, atol=1e-7 * scale)
    return forward


@pytest.mark.parametrize("name", ["puma560", "stanford", "synthetic_gains"])
def test_position_rows_three_ways(name, get_robot, perturb, sample_joints):
    robot = get_robot(name)
    q = sample_joints(robot, 9, 3)
    positions = _measured(robot, q, np.random.default_rng(0))
    problem = jaxcal.Problem(robot.structure, (jaxcal.position_term(robot, q, positions),))
    _check(problem, problem.initial_vector(robot))
    _check(problem, jnp.asarray(perturb(robot, 5).params))


def test_position_rows_with_several_tools(sample_joints):
    robot = jaxcal.robot_from_dict(TOOLS, source="test")
    q = sample_joints(robot, 12, 4)
    tools = np.arange(12) % 3
    positions = _measured(robot, q, np.random.default_rng(1), tools=tools)
    term = jaxcal.position_term(robot, q, positions, tools=tools)
    problem = jaxcal.Problem(robot.structure, (term,))
    w = _check(problem, problem.initial_vector(robot))
    assert_tools_move_their_own_rows(w, problem.parameter_names, tools, 3, ("probe", "pin"))


def test_position_rows_in_joints_and_measurements(get_robot, sample_joints):
    from jaxcal._measurements import position_rows

    robot = get_robot("synthetic_gains")
    q = sample_joints(robot, 6, 5)
    positions = jnp.asarray(_measured(robot, q, np.random.default_rng(2)))
    structure = robot.structure

    def by_joints(joints):
        return position_rows(structure, robot.params, joints.T, None, positions).ravel()

    def by_targets(targets):
        return position_rows(structure, robot.params, jnp.asarray(q).T, None, targets).ravel()

    for fn, x in ((by_joints, jnp.asarray(q)), (by_targets, positions)):
        forward = np.asarray(jax.jit(jax.jacfwd(fn))(x)).reshape(-1, x.size)
        reverse = np.asarray(jax.jit(jax.jacrev(fn))(x)).reshape(-1, x.size)

        def central(step, fn=fn, x=x):
            step = step.reshape(x.shape)
            return (fn(x + step) - fn(x - step)) / (2 * FD_STEP)

        diffs = np.asarray(jax.jit(jax.vmap(central))(FD_STEP * np.eye(x.size)).T)
        np.testing.assert_allclose(reverse, forward, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(diffs, forward, rtol=1e-6, atol=1e-7)
    # By the measurements the rows move by exactly -1 each.
    jac = np.asarray(jax.jacfwd(by_targets)(positions)).reshape(positions.size, positions.size)
    np.testing.assert_array_equal(jac, -np.eye(positions.size))


def test_position_w_under_vmap_matches_one_by_one(puma, perturb, sample_joints):
    q = sample_joints(puma, 6, 6)
    rng = np.random.default_rng(7)
    batch = [
        jaxcal.Problem(puma.structure, (jaxcal.position_term(puma, q, _measured(puma, q, rng)),))
        for _ in range(3)
    ]
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *batch)
    x = jnp.asarray(perturb(puma, 1).params)
    batched = jax.jit(jax.vmap(lambda p: jax.jacfwd(p.residuals)(x)))(stacked)
    for i, problem in enumerate(batch):
        np.testing.assert_allclose(batched[i], jaxcal.observation_matrix(problem, x), atol=1e-13)
