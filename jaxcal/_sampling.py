"""Configurations: random joint readings, and readings that satisfy a method's constraint.

The autonomous methods need configurations whose terminal point truly lies on the plane or
truly meets the other configurations of its group, for the model in hand (the real robot when
simulating data, the nominal one when analysing identifiability). They are found in joint space
with the robot's own DGM: random readings are pulled onto the constraint by minimum-norm
Gauss-Newton steps (q <- q - J^+ c(q)), then kept only if they converged inside the joint
ranges. Starting from readings spread over the joint ranges spreads the touches over the
reachable part of the plane.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ._host import device_array
from ._kinematics import chain, point_and_joint_jacobian
from ._robot import Robot, RobotStructure
from ._runtime import QUICK_COMPILE

_PROJECTION_STEPS = 40


def random_joints(robot: Robot, n: int, rng: np.random.Generator, margin: float = 0.0):
    """``n`` readings uniform over the joint ranges (shrunk by ``margin`` on each side)."""
    low, high = robot.joint_bounds()
    span = high - low
    low, high = low + margin * span, high - margin * span
    return rng.uniform(low, high, size=(n, robot.n_joints))


def _points(structure: RobotStructure, params, joints, tools=None):
    """Terminal points (N, 3) of readings (N, n). The frame form: measured faster than the
    point form here, where the derivatives wanted are by the few joints, not the parameters.
    ``tools``: None or per-configuration tool indices (used when the robot has several)."""
    return chain(structure, params, joints.T, _per_row(structure, tools))[3].T


def _per_row(structure: RobotStructure, tools):
    """Per-row tool indices only where the robot has several tools (None compiles no
    selection)."""
    return tools if tools is not None and structure.n_tools > 1 else None


def _point_jacobian(structure, params, joints, tools=None):
    """Terminal points (3, N) and dP/dq as a list over joints of (3, N) columns."""
    return point_and_joint_jacobian(structure, params, joints.T, _per_row(structure, tools))


def wrap_revolute(structure: RobotStructure, joints, low):
    """Revolute readings moved by whole turns into [qmin, qmin + 2 pi): the same pose, and
    inside the range whenever any equivalent reading is (``low``: qmin per joint)."""
    revolute = jnp.asarray(structure.revolute_mask)
    wrapped = low + jnp.mod(joints - low, 2.0 * jnp.pi)
    return jnp.where(revolute, wrapped, joints)


@partial(jax.jit, static_argnums=0, static_argnames="steps")
def _project_to_planes(
    structure, params, joints, normals, offsets, low, tools=None, steps=_PROJECTION_STEPS
):
    """Pull each configuration onto its plane n_i . P = d_i by minimum-norm Newton steps
    (elementwise over the batch: no per-configuration small matrix products)."""
    n = normals.T  # (3, N)

    def step(q, _):
        p, columns = _point_jacobian(structure, params, q, tools)
        c = n[0] * p[0] + n[1] * p[1] + n[2] * p[2] - offsets
        g = [n[0] * col[0] + n[1] * col[1] + n[2] * col[2] for col in columns]
        g2 = sum(gj * gj for gj in g)
        scale = c / jnp.where(g2 > 1e-12, g2, 1e-12)
        return q - jnp.stack([scale * gj for gj in g], axis=-1), None

    joints, _ = jax.lax.scan(step, joints, None, length=steps)
    joints = wrap_revolute(structure, joints, low)
    p = _points(structure, params, joints, tools)
    return joints, jnp.sum(normals * p, axis=-1) - offsets


@partial(jax.jit, static_argnums=0, static_argnames="steps")
def _project_to_points(
    structure, params, joints, targets, low, tools=None, steps=_PROJECTION_STEPS
):
    """Pull each configuration's terminal point onto its target by damped pseudo-inverse
    steps q <- q - J^T (J J^T + mu I)^-1 e, the 3x3 solve written out by cofactors."""
    t = targets.T

    def step(q, _):
        p, columns = _point_jacobian(structure, params, q, tools)
        e = [p[k] - t[k] for k in range(3)]
        a = [
            [sum(col[i] * col[k] for col in columns) + (1e-9 if i == k else 0.0) for k in range(3)]
            for i in range(3)
        ]
        cof = [
            [
                a[(i + 1) % 3][(k + 1) % 3] * a[(i + 2) % 3][(k + 2) % 3]
                - a[(i + 1) % 3][(k + 2) % 3] * a[(i + 2) % 3][(k + 1) % 3]
                for k in range(3)
            ]
            for i in range(3)
        ]
        det = sum(a[0][k] * cof[0][k] for k in range(3))
        # a is symmetric, so its inverse is cof / det (cofactors are symmetric too).
        y = [sum(cof[i][k] * e[k] for k in range(3)) / det for i in range(3)]
        dq = [sum(col[i] * y[i] for i in range(3)) for col in columns]
        return q - jnp.stack(dq, axis=-1), None

    joints, _ = jax.lax.scan(step, joints, None, length=steps)
    joints = wrap_revolute(structure, joints, low)
    err = _points(structure, params, joints, tools) - targets
    return joints, jnp.sqrt(jnp.sum(err**2, axis=-1))


# The host-side draws below (a structural analysis's synthetic configurations) run once per
# calibration on a few hundred configurations: compiled quick (`QUICK_COMPILE`). The plain
# projections stay nestable in the simulator's own compiled draws.
_planes_once = jax.jit(
    _project_to_planes, static_argnums=0, static_argnames="steps", compiler_options=QUICK_COMPILE
)
_points_once = jax.jit(
    _project_to_points, static_argnums=0, static_argnames="steps", compiler_options=QUICK_COMPILE
)


def _bucket(size: int) -> int:
    """Batch sizes rounded up to a power of two (at least 64): few shapes, few compiles."""
    return max(64, 1 << (int(size) - 1).bit_length())


def _within_ranges(robot: Robot, joints: np.ndarray) -> np.ndarray:
    low, high = robot.joint_bounds()
    return np.all((joints >= low) & (joints <= high), axis=1)


def _draw_until_found(robot: Robot, n: int, project, rng, max_rounds: int, starts=None):
    """Random starts pulled onto a constraint by ``project(idx, start) -> (q, converged)``,
    redrawn for the configurations still missing, for at most ``max_rounds`` rounds; keeps
    only converged readings inside the joint ranges. ``starts(count, rng)`` draws the
    starting readings (default: uniform over the ranges). Returns (readings, found mask)."""
    if starts is None:

        def starts(count, rng):
            return random_joints(robot, count, rng, margin=0.02)

    found = np.zeros((n, robot.n_joints))
    done = np.zeros(n, dtype=bool)
    # One batch size for every round (the missing ones repeated to fill it): one compiled
    # projection, where a shrinking batch compiled it again for each size (1.2-1.4 s each).
    size = _bucket(2 * n)
    for _ in range(max_rounds):
        todo = np.flatnonzero(~done)
        if todo.size == 0:
            break
        idx = np.resize(todo, size)
        q, converged = project(idx, np.asarray(starts(idx.size, rng), dtype=np.float64))
        good = converged & _within_ranges(robot, q) & np.all(np.isfinite(q), axis=1)
        for k in np.flatnonzero(good):
            i = idx[k]
            if not done[i]:
                found[i], done[i] = q[k], True
    return found, done


def joints_on_planes(
    robot: Robot,
    normals,
    offsets,
    n: int,
    rng: np.random.Generator,
    plane_index=None,
    tol: float = 1e-12,
    max_rounds: int = 20,
    shifts=None,
    tools=None,
    starts=None,
) -> np.ndarray:
    """``n`` joint readings whose terminal point lies on its plane (n . P = d, to ``tol`` m).

    ``normals`` (n_planes, 3) and ``offsets`` (n_planes,); ``plane_index`` (n,) says which
    plane each configuration touches (default: plane 0). ``starts(count, rng)``: starting
    readings, (count, n_joints), each pulled to the nearest reading on its plane (default:
    uniform over the joint ranges; readings near a working pose give touches of one patch of
    a table with the probe held as in that pose). Raises ValueError when the plane is out of
    reach.
    """
    normals = np.atleast_2d(np.asarray(normals, dtype=np.float64))
    offsets = np.atleast_1d(np.asarray(offsets, dtype=np.float64))
    plane_index = np.zeros(n, dtype=int) if plane_index is None else np.asarray(plane_index)
    shifts = np.zeros(n) if shifts is None else np.asarray(shifts, dtype=np.float64)
    tools = np.zeros(n, dtype=np.int32) if tools is None else np.asarray(tools, dtype=np.int32)

    def project(idx, start):
        q, gap = _planes_once(
            robot.structure,
            robot.params,
            device_array(start),
            device_array(normals[plane_index[idx]]),
            device_array(offsets[plane_index[idx]] + shifts[idx]),
            device_array(robot.joint_bounds()[0]),
            device_array(tools[idx]),
        )
        return np.asarray(q), np.abs(np.asarray(gap)) <= tol

    found, done = _draw_until_found(robot, n, project, rng, max_rounds, starts)
    if not done.all():
        raise ValueError(
            f"plane out of reach: only {int(done.sum())} of {n} configurations could put the "
            "terminal point on the plane within the joint ranges; give a plane the robot reaches"
        )
    return found


def joints_meeting(
    robot: Robot,
    targets,
    per_point: int,
    rng: np.random.Generator,
    tol: float = 1e-12,
    max_rounds: int = 20,
    tools=None,
) -> tuple[np.ndarray, np.ndarray]:
    """``per_point`` configurations reaching each target point; returns (joints, point ids).
    ``tools``: per configuration (in the output's order) the tool that reaches the point."""
    targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
    n = targets.shape[0] * per_point
    point_ids = np.repeat(np.arange(targets.shape[0]), per_point)
    tools = np.zeros(n, dtype=np.int32) if tools is None else np.asarray(tools, dtype=np.int32)

    def project(idx, start):
        q, gap = _points_once(
            robot.structure,
            robot.params,
            device_array(start),
            device_array(targets[point_ids[idx]]),
            device_array(robot.joint_bounds()[0]),
            device_array(tools[idx]),
        )
        return np.asarray(q), np.asarray(gap) <= tol

    found, done = _draw_until_found(robot, n, project, rng, max_rounds)
    if not done.all():
        raise ValueError(
            f"point out of reach: only {int(done.sum())} of {n} configurations reach their "
            "point within the joint ranges; choose reachable points"
        )
    return found, point_ids


def terminal_points(robot: Robot, joints, tools=None) -> np.ndarray:
    """Terminal points (N, 3) as NumPy, for host-side set-up work (``tools``: per
    configuration tool indices, default the first tool)."""
    joints = device_array(joints)
    if tools is not None:
        tools = device_array(tools, dtype=np.int32)
    return np.asarray(_points_jit(robot.structure, robot.params, joints, tools))


@partial(jax.jit, static_argnums=0)
def _points_jit(structure, params, joints, tools):
    return _points(structure, params, joints, tools)


def generic_plane(robot: Robot, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """A generic plane the robot reaches: a random normal through a reachable point.

    The point is the median terminal point of random configurations, so much of the plane
    around it is within reach; a plane nearer than 0.2 m to the world origin is shifted along
    its normal so the paper's coefficients a, b, c exist and are well conditioned.
    """
    points = terminal_points(robot, random_joints(robot, 256, rng, margin=0.05))
    centre = np.median(points, axis=0)
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    offset = float(normal @ centre)
    if abs(offset) < 0.2:
        offset = 0.2 if offset >= 0 else -0.2
    return normal, offset


def reachable_points(robot: Robot, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points the robot's terminal point reaches (inside the joint ranges)."""
    return terminal_points(robot, random_joints(robot, n, rng, margin=0.1))
