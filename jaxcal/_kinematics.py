"""Direct geometric model (DGM), eq. (1) of the planar paper: -1T(n+1) = -1T0 0Tn(q) nT(n+1).

Formulation (chosen by measurement, see benchmarks/run.py): structure of arrays. A transform is
held as its three axis columns and its origin, each a (3, *batch) array over the configurations,
and every elementary factor Rot(y, beta), Rot(x, alpha), Trans(x, d), Rot(z, theta), Trans(z, r)
is applied by right-multiplication written out by hand: a rotation about a frame axis mixes only
two columns, a translation adds one column to the origin. XLA fuses the chain into a few
elementwise loops over the batch, an order of magnitude faster on CPU than `vmap` over 4x4
matrix products.

Derivatives are JAX's own (forward mode for the observation matrix): on whole-batch arrays the
tangent directions become one more leading axis of the same fused loops. Residuals built on it
keep that shape by staying elementwise (no gathers or tiny matrix products per configuration,
which XLA's CPU backend runs an order of magnitude slower under `jacfwd`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._robot import PRISMATIC, Robot, RobotStructure

# A frame as columns: (x axis, y axis, z axis, origin), each an array of shape (3, *batch)
# (the batch axes may be broadcast ones). Columns rather than rows because every elementary
# factor acts on columns; whole 3-vectors per operation keep the compiled program small.
Frame = tuple[jax.Array, jax.Array, jax.Array, jax.Array]


def _lift(value):
    """A scalar or batch array as a (1, *batch) factor for (3, *batch) columns."""
    return jnp.asarray(value)[None, ...]


def _mix(u, v, trig):
    """(c u + s v, c v - s u): the two columns an axis rotation with (cos, sin) touches."""
    c, s = _lift(trig[0]), _lift(trig[1])
    return c * u + s * v, c * v - s * u


def _rotate(frame: Frame, axis: int, trig) -> Frame:
    """Right-multiply by Rot(axis, angle), given (cos, sin) of the angle; the axis column
    itself is unchanged."""
    x, y, z, p = frame
    if axis == 0:
        y, z = _mix(y, z, trig)
    elif axis == 1:
        # Rot(y, b): new x = c x - s z, new z = s x + c z, i.e. _mix(z, x).
        z, x = _mix(z, x, trig)
    else:
        x, y = _mix(x, y, trig)
    return x, y, z, p


def _translate(frame: Frame, axis: int, length) -> Frame:
    x, y, z, p = frame
    return x, y, z, p + _lift(length) * frame[axis]


def _identity(batch_ndim: int) -> Frame:
    eye = jnp.eye(4, 3, dtype=jnp.float64)  # rows: x, y, z axes, then the zero origin
    shape = (3,) + (1,) * batch_ndim
    return tuple(eye[k].reshape(shape) for k in range(4))


def _factors(structure: RobotStructure, params, joints, with_joints: bool = False):
    """The chain's elementary factors in order, as (kind, frame axis, value); with
    ``with_joints``, a 4th entry (joint index, rate, offset, reading) on each joint's variable
    factor, value = offset + rate * reading with rate = 1 + k_j, and None elsewhere."""
    index = structure.index
    out = [("rot", 2, params[index["theta0"]], None), ("trans", 2, params[index["r0"]], None)]
    for j, slots in enumerate(structure.frame_slots, start=1):
        is_tool = j == structure.n_joints + 1
        if is_tool and "gamma" in slots:
            out += [
                ("rot", 2, params[slots["gamma"]], None),
                ("trans", 2, params[slots["b"]], None),
            ]
        if "beta" in slots:
            out.append(("rot", 1, params[slots["beta"]], None))
        out += [("rot", 0, params[slots["alpha"]], None), ("trans", 0, params[slots["d"]], None)]
        theta, r = params[slots["theta"]], params[slots["r"]]
        theta_joint = r_joint = None
        if not is_tool:
            # rate stays the Python float 1.0 without a gain, so no per-reading product is made
            rate = 1.0 + params[slots["k"]] if "k" in slots else 1.0
            reading = joints[j - 1]
            if structure.joint_types[j - 1] == PRISMATIC:
                r_joint = (j - 1, rate, r, reading)
                r = r + rate * reading
            else:
                theta_joint = (j - 1, rate, theta, reading)
                theta = theta + rate * reading
        out += [("rot", 2, theta, theta_joint), ("trans", 2, r, r_joint)]
    return out if with_joints else [f[:3] for f in out]


def _stored(x: jax.Array) -> jax.Array:
    """``x`` itself, through a product with the identity matrix along its first axis.

    Why: XLA's CPU backend fuses elementwise producers into every consumer loop, so the
    trigonometry of the joint readings would be recomputed once per output entry of the chain
    (12 times for a frame, 31 x more under `jacfwd`); a matrix product is never fused, so its
    result is computed once and stored. `jax.lax.optimization_barrier` does not survive CPU
    compilation here. Measured: jaxcal.dgm 0.55 -> 0.14 us per configuration (PUMA 560,
    N = 100,000). The readings are data, so under `jacfwd` in the parameters the product has
    no tangent to carry.
    """
    return jnp.tensordot(jnp.eye(x.shape[0], dtype=x.dtype), x, axes=1)


def _rotation_trig(factors) -> list:
    """(cos, sin) of every rotation factor's angle, in factor order (None for translations).

    A joint angle theta + (1 + k) q is split by angle addition into the readings' own
    cos q, sin q (computed once for the batch, see `_stored`) and the phase theta + k q
    (a scalar without gains): cos(q + phase) = cos q cos phase - sin q sin phase.
    """
    joint_slots = [
        i for i, f in enumerate(factors) if f[0] == "rot" and len(f) > 3 and f[3] is not None
    ]
    trig = [
        (jnp.cos(f[2]), jnp.sin(f[2])) if f[0] == "rot" and i not in joint_slots else None
        for i, f in enumerate(factors)
    ]
    if not joint_slots:
        return trig
    readings = jnp.stack([factors[i][3][3] for i in joint_slots])
    m = len(joint_slots)
    stored = _stored(jnp.concatenate([jnp.cos(readings), jnp.sin(readings)]))
    for a, i in enumerate(joint_slots):
        _, rate, offset, reading = factors[i][3]
        phase = offset if isinstance(rate, float) else offset + (rate - 1.0) * reading
        cos_q, sin_q, cos_p, sin_p = stored[a], stored[m + a], jnp.cos(phase), jnp.sin(phase)
        trig[i] = (cos_q * cos_p - sin_q * sin_p, sin_q * cos_p + cos_q * sin_p)
    return trig


def point_and_joint_jacobian(structure: RobotStructure, params, joints):
    """Terminal point (3, *batch) and its derivative by each joint reading, a list of
    (3, *batch) columns: z_j x (P - O_j) for a revolute joint, z_j for a prismatic one
    (times 1 + k_j), from the joint axes met in one pass of the frame chain. Used to pull
    configurations onto constraints, where only these few derivatives are needed."""
    frame = _identity(joints.ndim - 1)
    axes = []
    factors = _factors(structure, params, joints, with_joints=True)
    for (kind, axis, value, joint), trig in zip(factors, _rotation_trig(factors), strict=True):
        if joint is not None:
            axes.append((kind, joint[:2], frame[2], frame[3]))
        frame = _rotate(frame, axis, trig) if kind == "rot" else _translate(frame, axis, value)
    full = (3,) + joints.shape[1:]
    point = jnp.broadcast_to(frame[3], full)
    columns = [None] * structure.n_joints
    for kind, (j, rate), z, origin in axes:
        z = jnp.broadcast_to(z, full)
        if kind == "rot":
            d = point - origin
            column = jnp.stack(
                [z[1] * d[2] - z[2] * d[1], z[2] * d[0] - z[0] * d[2], z[0] * d[1] - z[1] * d[0]]
            )
        else:
            column = z
        columns[j] = _lift(rate) * column
    return point, columns


def chain(structure: RobotStructure, params: jax.Array, joints: jax.Array) -> Frame:
    """World-to-tool frame as columns (3, *batch), for readings ``joints`` of shape (n, *batch).

    ``params`` is the parameter vector in the contract's order (radians, metres). Joint j
    contributes theta_j + (1 + k_j) q_j (revolute) or r_j + (1 + k_j) q_j (prismatic).
    """
    if params.shape != (structure.n_params,):
        raise ValueError(
            f"parameter vector has shape {params.shape}, but {structure.name} has "
            f"{structure.n_params} parameters; give one value per name in parameter_names"
        )
    frame = _identity(joints.ndim - 1)
    factors = _factors(structure, params, joints, with_joints=True)
    for (kind, axis, value, _), trig in zip(factors, _rotation_trig(factors), strict=True):
        frame = _rotate(frame, axis, trig) if kind == "rot" else _translate(frame, axis, value)
    full = (3,) + joints.shape[1:]
    return tuple(jnp.broadcast_to(column, full) for column in frame)


def terminal_xyz(structure: RobotStructure, params: jax.Array, joints: jax.Array):
    """Terminal point (px, py, pz), each of shape batch, for readings ``joints`` (n, *batch).

    The point form of the chain: the tool origin is pushed through the elementary factors from
    the tool end, P = F_1(F_2(... F_K(0))), so each factor touches a 3-vector instead of a
    whole frame. For residuals of the terminal point alone (position, plane, point) this is
    what the observation matrix differentiates: measured here, `jacfwd` of the plane residual
    costs ~0.7 us per configuration this way against ~9 us through the frame form, whose
    rotation columns XLA then carries through every tangent.
    """
    if params.shape != (structure.n_params,):
        raise ValueError(
            f"parameter vector has shape {params.shape}, but {structure.name} has "
            f"{structure.n_params} parameters; give one value per name in parameter_names"
        )
    zero = jnp.zeros((), dtype=jnp.float64)
    p = [zero, zero, zero]
    factors = _factors(structure, params, joints, with_joints=True)
    for (kind, axis, value, _), trig in reversed(
        list(zip(factors, _rotation_trig(factors), strict=True))
    ):
        if kind == "trans":
            p[axis] = p[axis] + value
            continue
        # Rot(axis, a) applied to the point mixes the two other coordinates.
        i, k = {0: (1, 2), 1: (2, 0), 2: (0, 1)}[axis]
        c, s = trig
        p[i], p[k] = c * p[i] - s * p[k], s * p[i] + c * p[k]
    shape = joints.shape[1:]
    return tuple(jnp.broadcast_to(v, shape) for v in p)


def _check_joints(robot: Robot, joints) -> jax.Array:
    joints = jnp.asarray(joints)
    n = robot.n_joints
    if joints.ndim == 0 or joints.shape[-1] != n:
        raise ValueError(
            f"joint readings have shape {joints.shape}, but {robot.name} has {n} joints; "
            f"give an array of shape (..., {n})"
        )
    if not jnp.issubdtype(joints.dtype, jnp.floating):
        joints = joints.astype(jnp.float64)
    return joints


def _entries_last(frame: Frame, columns: int):
    """Rows of [x y z p][:, :columns] flattened on a new last axis, (*batch, 3 * columns).

    One stack of per-entry arrays on the last axis: measured 2x faster on CPU than stacking
    the (3, *batch) columns and moving the axes afterwards.
    """
    return jnp.stack([frame[c][i] for i in range(3) for c in range(columns)], axis=-1)


def frame_to_arrays(frame: Frame) -> tuple[jax.Array, jax.Array]:
    """Columns (3, *batch) -> rotation (*batch, 3, 3) and position (*batch, 3)."""
    batch = frame[0].shape[1:]
    rotation = _entries_last(frame, 3).reshape(batch + (3, 3))
    return rotation, jnp.stack([frame[3][i] for i in range(3)], axis=-1)


def terminal_point(robot: Robot, joints) -> jax.Array:
    """Terminal point (origin of frame n+1) in the world frame, shape (..., 3).

    ``joints`` has shape (..., n): any leading batch shape. Pure and differentiable in both
    ``robot.params`` and ``joints``; compose with `jax.jit`, `jax.vmap`, `jax.jacfwd`.
    """
    joints = _check_joints(robot, joints)
    frame = chain(robot.structure, robot.params, jnp.moveaxis(joints, -1, 0))
    return jnp.moveaxis(frame[3], 0, -1)


def tool_frame(robot: Robot, joints) -> tuple[jax.Array, jax.Array]:
    """Tool frame in the world: rotation (..., 3, 3) and position (..., 3)."""
    joints = _check_joints(robot, joints)
    frame = chain(robot.structure, robot.params, jnp.moveaxis(joints, -1, 0))
    return frame_to_arrays(frame)


def link_frames(robot: Robot, joints) -> jax.Array:
    """World-to-frame-j homogeneous transforms for j = 0 .. n+1, shape (..., n + 2, 4, 4).

    Frame 0 is the base frame (after theta0, r0), frames 1..n the joint frames of eq. (1)
    (frame j after its own joint variable), frame n+1 the tool frame: the last entry equals
    `dgm`. Used where every link matters (URDF export, drawing a robot); the residuals use
    the cheaper `chain` / `terminal_xyz`.
    """
    joints = _check_joints(robot, joints)
    structure = robot.structure
    batch = joints.shape[:-1]
    flat = jnp.moveaxis(joints, -1, 0)
    factors = _factors(structure, robot.params, flat, with_joints=True)
    # Frame boundaries: after the base's two factors, then after each frame's trailing
    # Trans(z, r) (a frame's factors always end with Rot(z, theta) Trans(z, r)).
    per_frame = [2]
    for j, slots in enumerate(structure.frame_slots, start=1):
        is_tool = j == structure.n_joints + 1
        count = 4 + ("beta" in slots) + (2 if is_tool and "gamma" in slots else 0)
        per_frame.append(count)
    ends = set(np.cumsum(per_frame) - 1)
    frame = _identity(flat.ndim - 1)
    out = []
    full = (3,) + batch
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=jnp.float64), batch + (4,))
    for i, ((kind, axis, value, _), trig) in enumerate(
        zip(factors, _rotation_trig(factors), strict=True)
    ):
        frame = _rotate(frame, axis, trig) if kind == "rot" else _translate(frame, axis, value)
        if i in ends:
            columns = tuple(jnp.broadcast_to(column, full) for column in frame)
            top = _entries_last(columns, 4)
            out.append(jnp.concatenate([top, bottom], axis=-1).reshape(batch + (4, 4)))
    return jnp.stack(out, axis=-3)


def dgm(robot: Robot, joints) -> jax.Array:
    """World-to-tool homogeneous transform, eq. (1): shape (..., 4, 4)."""
    joints = _check_joints(robot, joints)
    frame = chain(robot.structure, robot.params, jnp.moveaxis(joints, -1, 0))
    batch = joints.shape[:-1]
    top = _entries_last(frame, 4)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), batch + (4,))
    return jnp.concatenate([top, bottom], axis=-1).reshape(batch + (4, 4))
