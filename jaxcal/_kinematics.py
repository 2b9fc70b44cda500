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

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

from ._robot import Robot, RobotStructure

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
    """The chain's elementary factors up to frame n, executed from the structure's factor
    program, as (kind, frame axis, value); with ``with_joints``, a 4th entry (joint index,
    rate, offset, reading) on each joint's variable factor, value = offset + rate * reading
    with rate = 1 + k_j, and None elsewhere."""
    out = []
    for kind, axis, index, joint, gain in structure.chain_factors:
        value = params[index]
        info = None
        if joint is not None:
            # rate stays the Python float 1.0 without a gain, so no per-reading product is made
            rate = 1.0 + params[gain] if gain is not None else 1.0
            reading = joints[joint]
            info = (joint, rate, value, reading)
            value = value + rate * reading
        out.append((kind, axis, value, info))
    return out if with_joints else [f[:3] for f in out]


def _tool_factors(structure: RobotStructure, params, tool: int):
    """Tool ``tool``'s factors from frame n to its frame n+1, as (kind, axis, value, None)."""
    return [
        (kind, axis, params[index], None)
        for kind, axis, index, _, _ in structure.tool_factors[tool]
    ]


def _apply(frame: Frame, factors, trig=None) -> Frame:
    """Right-multiply ``frame`` by the factors in order (trig: their (cos, sin), or None to
    compute them here, for factors without joint readings)."""
    for i, (kind, axis, value, _) in enumerate(factors):
        if kind == "rot":
            cs = trig[i] if trig is not None else (jnp.cos(value), jnp.sin(value))
            frame = _rotate(frame, axis, cs)
        else:
            frame = _translate(frame, axis, value)
    return frame


def _tool_point(structure: RobotStructure, params, tool: int):
    """Tool ``tool``'s terminal point in frame n: three scalars (the point form of its
    factors applied to the origin)."""
    zero = jnp.zeros((), dtype=jnp.float64)
    return _push_point([zero, zero, zero], _tool_factors(structure, params, tool))


def _push_point(p, factors, trig=None):
    """P = F_1(F_2(... F_K(p))): a 3-vector pushed through the factors from the last one."""
    p = list(p)
    for i in reversed(range(len(factors))):
        kind, axis, value, _ = factors[i]
        if kind == "trans":
            p[axis] = p[axis] + value
            continue
        # Rot(axis, a) applied to the point mixes the two other coordinates.
        a, b = {0: (1, 2), 1: (2, 0), 2: (0, 1)}[axis]
        c, s = trig[i] if trig is not None else (jnp.cos(value), jnp.sin(value))
        p[a], p[b] = c * p[a] - s * p[b], s * p[a] + c * p[b]
    return p


def _select(tools, per_tool):
    """Per configuration, the entry of its tool: ``per_tool[k]`` where ``tools == k``
    (elementwise: no gathers under jacfwd). ``tools`` None or a Python int: no selection."""
    if tools is None or isinstance(tools, int):
        return per_tool[0 if tools is None else tools]
    out = per_tool[0]
    for k in range(1, len(per_tool)):
        out = jax.tree.map(lambda new, old, k=k: jnp.where(tools == k, new, old), per_tool[k], out)
    return out


def _tools_used(structure: RobotStructure, tools) -> list[int]:
    """The tool indices a call needs: one for a static tool, all for a per-row array."""
    if tools is None:
        return [0]
    if isinstance(tools, int):
        return [tools]
    return list(range(structure.n_tools))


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


def stored_rows(rows) -> list:
    """Batch arrays of one shape computed once and stored (`_stored` on their stack)."""
    stacked = _stored(jnp.stack(rows))
    return [stacked[i] for i in range(len(rows))]


def _rotation_trig(factors, store_scalars: bool = False) -> list:
    """(cos, sin) of every rotation factor's angle, in factor order (None for translations).

    A joint angle theta + (1 + k) q is split by angle addition into the readings' own
    cos q, sin q (computed once for the batch, see `_stored`) and the phase theta + k q
    (a scalar without gains): cos(q + phase) = cos q cos phase - sin q sin phase.
    ``store_scalars``: the cos and sin of the scalar angles also pass through `_stored`, so
    that per-configuration loops read them instead of each recomputing ~30 of them per
    entry (what XLA's CPU fusion did in the pose W's columns: measured, see `frame_axes`).
    """
    joint_slots = [
        i for i, f in enumerate(factors) if f[0] == "rot" and len(f) > 3 and f[3] is not None
    ]
    trig = [
        (jnp.cos(f[2]), jnp.sin(f[2])) if f[0] == "rot" and i not in joint_slots else None
        for i, f in enumerate(factors)
    ]

    def phase_trig(i):
        _, rate, offset, reading = factors[i][3]
        phase = offset if isinstance(rate, float) else offset + (rate - 1.0) * reading
        return jnp.cos(phase), jnp.sin(phase)

    phases = None
    if store_scalars:
        trig, phases = _store_scalar_pairs(trig, {i: phase_trig(i) for i in joint_slots})
    if not joint_slots:
        return trig
    readings = jnp.stack([factors[i][3][3] for i in joint_slots])
    m = len(joint_slots)
    stored = _stored(jnp.concatenate([jnp.cos(readings), jnp.sin(readings)]))
    for a, i in enumerate(joint_slots):
        # (in this order, as before store_scalars existed: the programs of the kinematics'
        # other users are unchanged by it, checked on their lowered text)
        cos_q, sin_q = stored[a], stored[m + a]
        cos_p, sin_p = phases[i] if phases is not None else phase_trig(i)
        trig[i] = (cos_q * cos_p - sin_q * sin_p, sin_q * cos_p + cos_q * sin_p)
    return trig


def _store_scalar_pairs(trig, phases):
    """The 0-d (cos, sin) pairs of ``trig`` (a list) and ``phases`` (a dict) through one
    `_stored` product; per-configuration pairs are left as they are."""
    pairs = [(("t", i), cs) for i, cs in enumerate(trig) if cs is not None]
    pairs += [(("p", i), cs) for i, cs in phases.items()]
    scalar = [(key, cs) for key, cs in pairs if jnp.ndim(cs[0]) == 0]
    if not scalar:
        return trig, phases
    stored = _stored(jnp.stack([v for _, cs in scalar for v in cs]))
    trig, phases = list(trig), dict(phases)
    for n, ((where, i), _) in enumerate(scalar):
        pair = (stored[2 * n], stored[2 * n + 1])
        if where == "t":
            trig[i] = pair
        else:
            phases[i] = pair
    return trig, phases


def point_and_joint_jacobian(structure: RobotStructure, params, joints, tools=None):
    """Terminal point (3, *batch) and its derivative by each joint reading, a list of
    (3, *batch) columns: z_j x (P - O_j) for a revolute joint, z_j for a prismatic one
    (times 1 + k_j), from the joint axes met in one pass of the frame chain. Used to pull
    configurations onto constraints, where only these few derivatives are needed.
    ``tools``: None (the first tool), a tool index, or a per-configuration index array."""
    frame = _identity(joints.ndim - 1)
    axes = []
    factors = _factors(structure, params, joints, with_joints=True)
    for (kind, axis, value, joint), trig in zip(factors, _rotation_trig(factors), strict=True):
        if joint is not None:
            axes.append((kind, joint[:2], frame[2], frame[3]))
        frame = _rotate(frame, axis, trig) if kind == "rot" else _translate(frame, axis, value)
    full = (3,) + joints.shape[1:]
    local = _select(
        tools,
        {k: _tool_point(structure, params, k) for k in _tools_used(structure, tools)},
    )
    x, y, z, origin = frame
    point = jnp.broadcast_to(
        origin + x * _lift(local[0]) + y * _lift(local[1]) + z * _lift(local[2]), full
    )
    columns = [None] * structure.n_joints
    for kind, (j, rate), z_axis, joint_origin in axes:
        z_axis = jnp.broadcast_to(z_axis, full)
        if kind == "rot":
            d = point - joint_origin
            column = jnp.stack(
                [
                    z_axis[1] * d[2] - z_axis[2] * d[1],
                    z_axis[2] * d[0] - z_axis[0] * d[2],
                    z_axis[0] * d[1] - z_axis[1] * d[0],
                ]
            )
        else:
            column = z_axis
        columns[j] = _lift(rate) * column
    return point, columns


def _check_params(structure: RobotStructure, params) -> None:
    if params.shape != (structure.n_params,):
        raise ValueError(
            f"parameter vector has shape {params.shape}, but the robot has "
            f"{structure.n_params} parameters; give one value per name in parameter_names"
        )


def flange(structure: RobotStructure, params: jax.Array, joints: jax.Array) -> Frame:
    """World-to-frame-n as columns (3, *batch), for readings ``joints`` of shape (n, *batch)."""
    _check_params(structure, params)
    frame = _identity(joints.ndim - 1)
    factors = _factors(structure, params, joints, with_joints=True)
    return _apply(frame, factors, _rotation_trig(factors))


def chain(structure: RobotStructure, params: jax.Array, joints: jax.Array, tools=None) -> Frame:
    """World-to-tool frame as columns (3, *batch), for readings ``joints`` of shape (n, *batch).

    ``params`` is the parameter vector in the contract's order (radians, metres). Joint j
    contributes theta_j + (1 + k_j) q_j (revolute) or r_j + (1 + k_j) q_j (prismatic).
    ``tools``: None (the first tool), a tool index, or an index array of shape batch.
    """
    frame = flange(structure, params, joints)
    full = (3,) + joints.shape[1:]
    per_tool = {
        k: tuple(
            jnp.broadcast_to(c, full) for c in _apply(frame, _tool_factors(structure, params, k))
        )
        for k in _tools_used(structure, tools)
    }
    return _select(tools, per_tool)


def terminal_xyz(structure: RobotStructure, params: jax.Array, joints: jax.Array, tools=None):
    """Terminal point (px, py, pz), each of shape batch, for readings ``joints`` (n, *batch).

    The point form of the chain: the tool origin is pushed through the elementary factors from
    the tool end, P = F_1(F_2(... F_K(0))), so each factor touches a 3-vector instead of a
    whole frame. For residuals of the terminal point alone (position, plane, point) this is
    what the observation matrix differentiates: measured here, `jacfwd` of the plane residual
    costs ~0.7 us per configuration this way against ~9 us through the frame form, whose
    rotation columns XLA then carries through every tangent. With several tools, each tool's
    point in frame n (three scalars) is selected per configuration before the push.

    Its derivatives are JAX's own forward mode. The analytic twist columns below (`frame_axes`,
    `twists`, `contract`) were measured on it too: 1.4x faster for the 3-row position W, 1.7x
    slower for the 1-row plane W (three coordinate tangents are written where JAX's forward
    mode writes one row), so they serve the pose residual only (docs/performance.md).
    """
    _check_params(structure, params)
    local = _select(
        tools,
        {k: _tool_point(structure, params, k) for k in _tools_used(structure, tools)},
    )
    factors = _factors(structure, params, joints, with_joints=True)
    p = _push_point(local, factors, _rotation_trig(factors))
    shape = joints.shape[1:]
    return tuple(jnp.broadcast_to(v, shape) for v in p)


class _FactorAxis(NamedTuple):
    """One elementary factor of the chain as its world-frame line, for analytic derivatives:
    ``axis`` (3, B) the direction it rotates about or moves along, ``origin`` (3, B) a point
    on the line (for rotations), ``index`` / ``gain`` the parameters in its value
    (value = p[index] + (1 + p[gain]) q_joint), ``joint``, ``rate`` = 1 + k, ``reading``
    (B,), and ``mask`` (B,) where the factor belongs to one tool among several (else None)."""

    kind: str
    axis: jax.Array
    origin: jax.Array
    index: int
    gain: int | None
    joint: int | None
    rate: object
    reading: jax.Array | None
    mask: jax.Array | None


def _materialise(frame: Frame, full) -> Frame:
    """The frame's columns computed once and stored (`_stored`, on the 12 entries at once).

    Why: every twist column of a frame's factors reads the frames before it; fused into each
    column, XLA's CPU backend recomputed the chain up to that frame once per column (seen in
    the optimised HLO: 30 cosines and 80 products in each column's loop).
    `jax.lax.optimization_barrier` is dropped by the CPU compiler here (checked in the
    optimised HLO). Measured, pose W at N = 100,000: 22 -> 8 us per configuration with the
    link frames and the scalar cosines stored, then 3.5 with the columns written in place
    (`contract`).
    """
    stacked = _stored(jnp.concatenate([jnp.broadcast_to(c, full) for c in frame]))
    return tuple(stacked[3 * k : 3 * k + 3] for k in range(4))


def frame_axes(structure: RobotStructure, params, joints, tools=None):
    """The tool frame (columns (3, B), each configuration's own tool) and every factor's
    world-frame line (`_FactorAxis`, in factor order: chain, then each tool's), for readings
    ``joints`` (n, B). ``tools``: None, a tool index, or an index array (B,)."""
    full = (3,) + joints.shape[1:]
    factors = _factors(structure, params, joints, with_joints=True)
    used = _tools_used(structure, tools)
    tool_factors = [f for k in used for f in _tool_factors(structure, params, k)]
    trig = _rotation_trig(factors + tool_factors, store_scalars=True)
    tool_trig = iter(trig[len(factors) :])
    ends = set(structure.frame_ends)
    frame = _identity(joints.ndim - 1)
    axes = []
    for i, ((kind, axis, value, info), cs, spec) in enumerate(
        zip(factors, trig[: len(factors)], structure.chain_factors, strict=True)
    ):
        joint, rate, reading = (info[0], info[1], info[3]) if info is not None else (None,) * 3
        axes.append(
            _FactorAxis(kind, frame[axis], frame[3], spec[2], spec[4], joint, rate, reading, None)
        )
        frame = _rotate(frame, axis, cs) if kind == "rot" else _translate(frame, axis, value)
        if i in ends:
            frame = _materialise(frame, full)
    per_tool = {}
    several = tools is not None and not isinstance(tools, int)
    for k in used:
        mask = (tools == k) if several else None
        tip = frame
        for kind, axis, index, _, _ in structure.tool_factors[k]:
            cs = next(tool_trig)
            axes.append(_FactorAxis(kind, tip[axis], tip[3], index, None, None, 1.0, None, mask))
            if kind == "rot":
                tip = _rotate(tip, axis, cs)
            else:
                tip = _translate(tip, axis, params[index])
        per_tool[k] = tuple(jnp.broadcast_to(c, full) for c in tip)
    return _select(tools, per_tool), axes


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def twists(axes, point):
    """Per factor, the world-frame twist (v, w) of the frame at ``point`` (3, B) per unit of
    the factor's value: v = a x (P - o), w = a for a rotation; v = a, w = None (zero) for a
    translation. Each is a list of three (B,) arrays (broadcast ones for the base factors)."""
    out = []
    for f in axes:
        a = [f.axis[c] for c in range(3)]
        if f.kind == "rot":
            v, w = _cross(a, [point[c] - f.origin[c] for c in range(3)]), a
        else:
            v, w = a, None
        if f.mask is not None:
            v = [jnp.where(f.mask, c, 0.0) for c in v]
            w = None if w is None else [jnp.where(f.mask, c, 0.0) for c in w]
        out.append((v, w))
    return out


def parameter_columns(axes, columns):
    """The columns by parameter: (parameter index, column) for each factor's own parameter and,
    for joints with gains, the gain's column (reading x the factor's); ``columns`` per factor."""
    out = []
    for f, col in zip(axes, columns, strict=True):
        out.append((f.index, col))
        if f.gain is not None:
            out.append((f.gain, [f.reading * c for c in col]))
    return out


def contract(columns, batch: int, tangent, index):
    """sum_k columns[k] * tangent[index[k]]: rows (B, R) for columns of R entries each, as one
    matrix product (K,) x (K, B R), column k a contiguous (B, R) block.

    Why a product: under `jacfwd` the tangent is a batch of P unit vectors, so this is a
    (P, K) x (K, B R) matrix product, which XLA runs as one library call, where JAX's forward
    mode would push P tangents through the chain. Why blocks written in place: stacking the
    K R entries by `jnp.stack` made XLA's CPU backend materialise each entry and then copy
    them all in a concatenation that cost twice the product itself (profiled, pose W at
    N = 100,000); each block is instead computed straight into its slice of one buffer. With
    the tangents first the product needs no transpose; the one transpose left (to W's
    (B R, P) layout) is fused with the weighting of the rows. Measured (pose W, PUMA 560,
    N = 100,000, same run): in-place blocks 3.5, `jnp.stack` on the last axis 3.7, on the
    first axis 3.8 us per configuration; JAX's forward mode 10.8.
    """
    n_rows = len(columns[0])
    dtype = jnp.result_type(tangent)
    stacked = jnp.zeros((len(columns), batch * n_rows), dtype=dtype)
    for k, col in enumerate(columns):
        block = jnp.stack([jnp.broadcast_to(c, (batch,)).astype(dtype) for c in col], axis=-1)
        stacked = stacked.at[k].set(block.reshape(-1))
    return (tangent[jnp.asarray(index)] @ stacked).reshape(batch, n_rows)


def joint_tangent(axes, columns, tangent_joints):
    """sum over joint factors of column * rate * dq_joint: the derivative by the readings
    (entrywise per configuration; used when differentiating in the joint readings)."""
    total = None
    for f, col in zip(axes, columns, strict=True):
        if f.joint is None:
            continue
        scale = f.rate * tangent_joints[f.joint]
        term = jnp.stack([scale * c for c in col], axis=-1)
        total = term if total is None else total + term
    return total


def is_symbolic_zero(tangent) -> bool:
    """Whether a custom_jvp rule's tangent is a symbolic zero (that input is not differentiated)."""
    return isinstance(tangent, SymbolicZero)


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


def _homogeneous(frame: Frame, batch) -> jax.Array:
    top = _entries_last(frame, 4)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), batch + (4,))
    return jnp.concatenate([top, bottom], axis=-1).reshape(batch + (4, 4))


def terminal_point(robot: Robot, joints, tool=None) -> jax.Array:
    """Terminal point (origin of frame n+1) in the world frame, shape (..., 3).

    ``joints`` has shape (..., n): any leading batch shape; ``tool``: a tool name or index
    (default: the first tool). Pure and differentiable in both ``robot.params`` and
    ``joints``; compose with `jax.jit`, `jax.vmap`, `jax.jacfwd`.
    """
    joints = _check_joints(robot, joints)
    tools = robot.structure.tool_index(tool)
    frame = chain(robot.structure, robot.params, jnp.moveaxis(joints, -1, 0), tools)
    return jnp.moveaxis(frame[3], 0, -1)


def tool_frame(robot: Robot, joints, tool=None) -> tuple[jax.Array, jax.Array]:
    """Tool frame in the world: rotation (..., 3, 3) and position (..., 3)."""
    joints = _check_joints(robot, joints)
    tools = robot.structure.tool_index(tool)
    frame = chain(robot.structure, robot.params, jnp.moveaxis(joints, -1, 0), tools)
    return frame_to_arrays(frame)


def link_frames(robot: Robot, joints, tool=None) -> jax.Array:
    """World-to-frame-j homogeneous transforms for j = 0 .. n+1, shape (..., n + 2, 4, 4).

    Frame 0 is the base frame, frames 1..n the joint frames of eq. (1) (frame j after its
    own joint variable), frame n+1 the frame of ``tool`` (default the first): the last entry
    equals `dgm`. Used where every link matters (URDF export, drawing a robot); the
    residuals use the cheaper `chain` / `terminal_xyz`.
    """
    joints = _check_joints(robot, joints)
    structure = robot.structure
    batch = joints.shape[:-1]
    flat = jnp.moveaxis(joints, -1, 0)
    factors = _factors(structure, robot.params, flat, with_joints=True)
    ends = set(structure.frame_ends)
    frame = _identity(flat.ndim - 1)
    full = (3,) + batch
    out = []
    for i, ((kind, axis, value, _), trig) in enumerate(
        zip(factors, _rotation_trig(factors), strict=True)
    ):
        frame = _rotate(frame, axis, trig) if kind == "rot" else _translate(frame, axis, value)
        if i in ends:
            out.append(_homogeneous(tuple(jnp.broadcast_to(c, full) for c in frame), batch))
    k = structure.tool_index(tool)
    tip = _apply(frame, _tool_factors(structure, robot.params, k))
    out.append(_homogeneous(tuple(jnp.broadcast_to(c, full) for c in tip), batch))
    return jnp.stack(out, axis=-3)


def dgm(robot: Robot, joints, tool=None) -> jax.Array:
    """World-to-tool homogeneous transform, eq. (1): shape (..., 4, 4)."""
    joints = _check_joints(robot, joints)
    tools = robot.structure.tool_index(tool)
    frame = chain(robot.structure, robot.params, jnp.moveaxis(joints, -1, 0), tools)
    return _homogeneous(frame, joints.shape[:-1])
