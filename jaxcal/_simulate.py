"""Simulation of the whole data taking: a "real" robot and the data it would produce.

The real robot is the nominal one plus random errors on every parameter. Its data are taken as
on the shop floor: for the classical methods an external sensor measures the terminal point
(or the tool pose) with noise; for the autonomous methods the real robot is driven until its
terminal point touches the plane (or the common point), found in joint space with the real
robot's own DGM, and only the joint readings are recorded, with encoder noise; the probe's own
error moves each touch off the plane along its normal (or off the common point).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from ._data import Dataset
from ._kinematics import chain, frame_to_arrays, tool_frame
from ._methods import generic_anchor, get_method
from ._planes import Plane
from ._robot import Robot
from ._sampling import (
    _points,
    _project_to_planes,
    _project_to_points,
    generic_plane,
    random_joints,
)
from ._so3 import exp_so3, log_so3

POINT_GROUP_SIZE = 5


@dataclasses.dataclass(frozen=True)
class ErrorScale:
    """Standard deviations of the parameter errors of a simulated real robot."""

    length: float = 1e-3  # metres, for d, r, b
    angle: float = 1e-3  # radians, for theta, alpha, beta, gamma
    gain: float = 1e-3  # dimensionless, for k


def error_sigmas(robot: Robot, scale: ErrorScale) -> np.ndarray:
    """Per parameter, the standard deviation of a simulated real robot's error."""
    s = robot.structure
    return np.where(s.angle_mask, scale.angle, np.where(s.length_mask, scale.length, scale.gain))


def perturb(robot: Robot, scale: ErrorScale, rng: np.random.Generator) -> Robot:
    """The nominal robot plus independent Gaussian errors on every parameter."""
    s = robot.structure
    sigma = error_sigmas(robot, scale)
    return robot.with_params(np.asarray(robot.params) + rng.normal(size=s.n_params) * sigma)


@dataclasses.dataclass(frozen=True)
class Noise:
    """Measurement noise: sensor (m per axis, or the probe's distance to the plane), sensor
    orientation (rad per axis, pose only) and joint encoders (rad, or m for prismatic)."""

    sensor: float = 0.0
    orientation: float = 0.0
    joints: float = 0.0


def simulate_data(
    real: Robot,
    nominal: Robot,
    method: str,
    n_configs: int,
    rng: np.random.Generator,
    noise: Noise = Noise(),
    planes: dict | None = None,
    group_size: int = POINT_GROUP_SIZE,
    tools=None,
    anchor=None,
) -> tuple[Dataset, dict[int, Plane]]:
    """Data the real robot produces for ``method``; returns (data, planes used).

    Planes: id -> `Plane` (or (unit normal, offset)); by default one generic plane within the
    nominal robot's reach. With several planes, configurations are spread evenly over them.
    ``tools``: tool indices to measure with (default the first): the classical methods
    measure every configuration with each of them (one row per tool), the others cycle
    through them. ``anchor``: the distance method's (x, y, z, offset) (default generic).
    """
    kind = get_method(method).kind
    tools = [0] if tools is None else [int(t) for t in tools]
    used_planes = {p: Plane.coerce(v) for p, v in (planes or {}).items()}
    tool_rows = None
    if kind in ("position", "pose", "distance"):
        configs = random_joints(real, n_configs, rng)
        true_joints = np.repeat(configs, len(tools), axis=0)
        tool_rows = np.tile(np.asarray(tools, dtype=np.int32), n_configs)
        rotation = np.empty((len(true_joints), 3, 3))
        position = np.empty((len(true_joints), 3))
        for k in tools:
            rows = tool_rows == k
            r, p = _tool_frame_jit(real, true_joints[rows], tool=k)
            rotation[rows], position[rows] = np.asarray(r), np.asarray(p)
        m = len(true_joints)
        if kind == "distance":
            anchor = np.asarray(anchor if anchor is not None else generic_anchor(nominal, rng))
            lengths = np.linalg.norm(position - anchor[:3], axis=1) - anchor[3]
            targets = (lengths + noise.sensor * rng.normal(size=m))[:, None]
        else:
            targets = position + noise.sensor * rng.normal(size=position.shape)
        if kind == "pose":
            tilt = np.asarray(_exp_so3_jit(noise.orientation * rng.normal(size=(m, 3))))
            measured = tilt @ rotation
            targets = np.concatenate([targets, np.asarray(_log_so3_jit(measured))], axis=1)
        ids = None
    elif kind == "plane":
        if not used_planes:
            used_planes = {0: Plane.coerce(generic_plane(nominal, rng))}
        plane_ids = np.array(sorted(used_planes))
        normals = jnp.asarray(np.array([used_planes[p].normal for p in plane_ids]))
        offsets = jnp.asarray(np.array([used_planes[p].offset for p in plane_ids]))
        tool_rows = jnp.asarray(np.resize(np.asarray(tools, dtype=np.int32), n_configs))
        low, high = (jnp.asarray(b) for b in real.joint_bounds())

        def draw(key, factor):
            return _touch_planes_jit(
                real.structure, real.params, key, n_configs, low, high, normals, offsets,
                noise.sensor, factor, _per_row(real, tool_rows),
            )  # fmt: skip

        _, noisy, index, tool_out = _until_enough(draw, rng, PLANE_FACTOR, "plane", n_configs)
        true_joints = noisy
        ids = plane_ids[index]
        tool_rows = np.asarray(tool_out) if tool_out is not None else None
        targets = np.zeros((n_configs, 0))
    elif kind == "point":
        n_groups = max(1, n_configs // group_size)
        group_tools = jnp.asarray(np.resize(np.asarray(tools, dtype=np.int32), n_groups))
        low, high = (jnp.asarray(b) for b in real.joint_bounds())
        sigma = jnp.full(n_groups, float(noise.sensor))

        def draw(key, factor):
            return _meet_points_jit(
                real.structure, nominal.params, real.params, key, n_groups, group_size, low,
                high, sigma, int(factor), _per_row(real, group_tools),
            )  # fmt: skip

        _, noisy, labels, tool_out = _until_enough(draw, rng, POINT_FACTOR, "point", n_groups)
        true_joints, ids = noisy, labels
        tool_rows = np.asarray(tool_out) if tool_out is not None else None
        targets = np.zeros((len(ids), 0))
    else:
        raise ValueError(f"jaxcal simulate does not simulate method {method!r}")
    readings = true_joints + noise.joints * rng.normal(size=true_joints.shape)
    if real.structure.n_tools == 1:
        tool_rows = None
    return Dataset(method, readings, targets, ids, tool_rows), used_planes


def patch_touches(
    real: Robot,
    plane,
    centre,
    radius: float,
    n: int,
    rng: np.random.Generator,
    noise: Noise = Noise(),
    max_tilt: float = math.radians(35.0),
    pool_size: int = 4096,
) -> np.ndarray:
    """``n`` joint readings of ``real`` touching ``plane`` as a probe touches a table: each
    touch within ``radius`` m of ``centre`` (a point of the plane, world frame) and the z
    axis of the robot's first tool within ``max_tilt`` rad of the plane's normal. Touches
    spread over the whole reachable plane with the wrist at any angle pin the geometry far
    better than a real experiment does; a Monte Carlo study of one should sample like this.

    The probe's error moves each touch ``noise.sensor`` off the plane along its normal, and
    the readings carry ``noise.joints``. Raises ValueError when no touch of the plane lands in
    the patch with the probe so held.
    """
    from ._sampling import joints_on_planes

    if int(n) < 1:
        raise ValueError(f"patch_touches: n = {n}; give at least one touch")
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"patch_touches: radius {radius} m must be positive")
    if not 0 < max_tilt <= math.pi / 2:
        raise ValueError(f"patch_touches: max_tilt {max_tilt} rad must be in (0, pi/2]")
    plane = Plane.coerce(plane)
    normal, centre = np.asarray(plane.normal, dtype=np.float64), np.asarray(centre, float)
    if centre.shape != (3,) or not np.all(np.isfinite(centre)):
        raise ValueError(f"patch_touches: centre {centre.tolist()} must be a finite x, y, z")

    def in_patch(joints):
        rotation, point = (np.asarray(a) for a in _tool_frame_jit(real, joints))
        along = np.abs(rotation[:, :, 2] @ normal)
        on_plane = point - np.outer(point @ normal - plane.offset, normal)
        near = np.linalg.norm(on_plane - centre, axis=1) < radius
        return near & (along > math.cos(max_tilt))

    normals, offsets = normal[None], np.array([plane.offset])
    broad = joints_on_planes(real, normals, offsets, pool_size, rng)
    pool = broad[in_patch(broad)]
    if pool.shape[0] == 0:
        raise ValueError(
            f"no touch of the plane lands within {radius} m of {centre.tolist()} with the tool "
            f"within {math.degrees(max_tilt):.0f} deg of its normal; give a patch the robot "
            "reaches so"
        )

    def near_pool(count, rng):
        # Starts near touches already in the patch: most of their projections stay in it.
        picks = pool[rng.integers(pool.shape[0], size=count)]
        return picks + rng.normal(0.0, 0.15, picks.shape)

    found = np.zeros((0, real.n_joints))
    for _ in range(50):
        shifts = noise.sensor * rng.normal(size=n)
        joints = joints_on_planes(real, normals, offsets, n, rng, shifts=shifts, starts=near_pool)
        found = np.concatenate([found, joints[in_patch(joints)]])
        if found.shape[0] >= n:
            break
    else:
        raise ValueError(f"too few touches land in the patch around {centre.tolist()}")
    return found[:n] + noise.joints * rng.normal(size=(n, real.n_joints))


def _per_row(robot: Robot, tools):
    """Per-row tool indices only where the robot has several tools."""
    return tools if robot.structure.n_tools > 1 else None


def _until_enough(draw, rng, factor, what: str, count: int, attempts: int = 4):
    """``draw(key, factor)`` -> (exact, noisy, labels, enough, tools) of the traced
    simulator, redrawn with twice the random starts while some configurations are missing."""
    import jax.random

    for _ in range(attempts):
        key = jax.random.key(int(rng.integers(2**31)))
        exact, noisy, labels, enough, tools = draw(key, factor)
        if bool(enough):
            return np.asarray(exact), np.asarray(noisy), np.asarray(labels), tools
        factor *= 2
    raise ValueError(
        f"{what} out of reach: not every one of the {count} "
        + ("touches" if what == "plane" else "common points")
        + " could be reached within the joint ranges by the real robot; give a "
        + ("plane the robot reaches" if what == "plane" else "robot whose workspace is wider")
    )


# ----------------------------------------------------------------------------- traced
# The data taking as one pure function of a PRNG key, for batched Monte Carlo trials and for
# `jaxcal simulate` alike: the real robot is driven onto the planes / common points in joint
# space with its own DGM (a fixed number of Newton steps from a fixed number of random starts,
# so the shapes are static), and the first valid configurations are kept.

_GAP_TOL = 1e-10  # m: a configuration counts as on its plane / point below this gap
# Newton steps and random starts per wanted configuration, measured on the PUMA 560: one
# plane constraint converges in 5 steps from 79% of random starts (so 1.8 starts per touch
# leave a shortfall about 4 standard deviations away); reaching a point (3 constraints)
# needs ~25 steps and succeeds from ~57% within the joint ranges.
PLANE_STEPS, PLANE_FACTOR = 6, 1.8
POINT_STEPS, POINT_FACTOR = 25, 5
NUDGE_STEPS = 4  # re-projection from an exact touch by a probe error of micrometres


def uniform_joints(key, n, low, high, margin=0.0):
    span = high - low
    return jax.random.uniform(
        key, (n, low.shape[0]), minval=low + margin * span, maxval=high - margin * span
    )


def _first_valid(candidates, ok, n):
    """The first ``n`` candidates with ok, and whether there were enough."""
    order = jnp.argsort(~ok, stable=True)
    return candidates[order[:n]], order[:n], jnp.sum(ok) >= n


def _in_range(q, low, high):
    return jnp.all((q >= low) & (q <= high) & jnp.isfinite(q), axis=-1)


def touch_planes(
    structure, params, key, n, low, high, normals, offsets, shift_sigma, factor=PLANE_FACTOR,
    tools=None,
):  # fmt: skip
    """``n`` configurations of ``params`` touching the planes in turn, from ``factor * n``
    random starts. Returns exact touches, the same touches off the plane by the probe error
    (``shift_sigma``, scalar or per touch; re-projected from the exact ones), the plane index
    and whether there were enough."""
    candidates = int(math.ceil(factor * n))
    k1, k2 = jax.random.split(key)
    index = jnp.arange(candidates) % normals.shape[0]
    cand_tools = None if tools is None else jnp.resize(tools, candidates)
    start = uniform_joints(k1, candidates, low, high, 0.02)
    q, gap = _project_to_planes(
        structure, params, start, normals[index], offsets[index], low, cand_tools,
        steps=PLANE_STEPS,
    )  # fmt: skip
    ok = (jnp.abs(gap) < _GAP_TOL) & _in_range(q, low, high)
    exact, order, enough = _first_valid(q, ok, n)
    index = index[order]
    chosen_tools = None if tools is None else cand_tools[order]
    shifts = shift_sigma * jax.random.normal(k2, (n,))
    noisy, gap = _project_to_planes(
        structure, params, exact, normals[index], offsets[index] + shifts, low, chosen_tools,
        steps=NUDGE_STEPS,
    )  # fmt: skip
    enough = enough & jnp.all((jnp.abs(gap) < _GAP_TOL) & _in_range(noisy, low, high))
    return exact, noisy, index, enough, chosen_tools


def meet_points(
    structure, nominal, real, key, n_groups, size, low, high, sigma, factor=POINT_FACTOR,
    group_tools=None,
):  # fmt: skip
    """``size`` configurations of ``real`` reaching each of ``n_groups`` points reachable by the
    nominal robot, from ``factor * size`` starts per point. Returns exact configurations, the
    same ones off their point by the probe error (``sigma`` per group), the group index and
    whether there were enough. ``group_tools``: per group the tool that reaches it."""
    k1, k2, k3 = jax.random.split(key, 3)
    centres = _points(structure, nominal, uniform_joints(k1, n_groups, low, high, 0.1), group_tools)
    per = factor * size
    group = jnp.repeat(jnp.arange(n_groups), per)
    cand_tools = None if group_tools is None else group_tools[group]
    start = uniform_joints(k3, n_groups * per, low, high, 0.02)
    q, gap = _project_to_points(
        structure, real, start, centres[group], low, cand_tools, steps=POINT_STEPS
    )
    ok = (gap < _GAP_TOL) & _in_range(q, low, high)
    chosen, _, enough = jax.vmap(lambda qq, oo: _first_valid(qq, oo, size))(
        q.reshape(n_groups, per, -1), ok.reshape(n_groups, per)
    )
    exact = chosen.reshape(n_groups * size, -1)
    labels = jnp.repeat(jnp.arange(n_groups), size)
    row_tools = None if group_tools is None else group_tools[labels]
    moved = centres[labels] + sigma[labels][:, None] * jax.random.normal(k2, (n_groups * size, 3))
    noisy, gap = _project_to_points(
        structure, real, exact, moved, low, row_tools, steps=NUDGE_STEPS
    )
    enough = jnp.all(enough) & jnp.all((gap < _GAP_TOL) & _in_range(noisy, low, high))
    return exact, noisy, labels, enough, row_tools


def clean_measurements(structure, real, true_q, kind):
    """What a perfect sensor would read at ``true_q``: positions (n, 3) or poses (n, 6)."""
    frame = chain(structure, real, true_q.T)
    if kind == "position":
        return frame[3].T
    rotation, position = frame_to_arrays(frame)
    return jnp.concatenate([position, log_so3(rotation)], axis=1)


def simulate_traced(
    kind: str, structure, nominal, real, key, n, n_held, low, high, planes_rows, sensor,
    joint_noise, group_size: int,
):  # fmt: skip
    """One trial's data, traced (static: kind, n, n_held, group_size; the first tool).

    Returns a dict: ``readings`` (noisy joint readings of the data), ``targets`` (measured
    positions / poses, or (n, 0)), ``labels`` (plane or group index), ``true_q`` (the
    configurations the robot was really in), ``clean_q`` / ``clean_targets`` (the same data
    without any noise: the noise-free twin), ``held_q`` / ``held_labels`` (exact held-out
    configurations), ``enough`` (whether every configuration was found). Entry 0 of
    ``jax.random.split(key, 8)`` is left to the caller (a study draws the real robot with it).
    """
    keys = jax.random.split(key, 8)
    normals, offsets = planes_rows[:, :3], planes_rows[:, 3]
    if kind in ("position", "pose"):
        true_q = uniform_joints(keys[1], n, low, high, 0.0)
        enough = jnp.asarray(True)
        labels = jnp.zeros(n, dtype=jnp.int32)
        frame = chain(structure, real, true_q.T)
        position = frame[3].T + sensor * jax.random.normal(keys[2], (n, 3))
        if kind == "position":
            targets = position
        else:
            rotation, _ = frame_to_arrays(frame)
            tilt = exp_so3(sensor * jax.random.normal(keys[3], (n, 3)))
            targets = jnp.concatenate([position, log_so3(tilt @ rotation)], axis=1)
        held_q = uniform_joints(keys[4], n_held, low, high, 0.0)
        held_labels = jnp.zeros(n_held, dtype=jnp.int32)
        clean_q, clean_targets = true_q, clean_measurements(structure, real, true_q, kind)
    elif kind == "plane":
        # Data and held-out touches in one pass (one copy of the projection in the program);
        # only the data touches get the probe error.
        total = n + n_held
        sigmas = jnp.where(jnp.arange(total) < n, sensor, 0.0)
        exact_all, noisy_all, labels_all, enough, _ = touch_planes(
            structure, real, keys[1], total, low, high, normals, offsets, sigmas
        )
        clean_q, true_q, labels = exact_all[:n], noisy_all[:n], labels_all[:n]
        held_q, held_labels = exact_all[n:], labels_all[n:]
        targets = clean_targets = jnp.zeros((n, 0))
    else:
        groups = n // group_size
        held_groups = max(2, n_held // group_size)
        sigmas = jnp.where(jnp.arange(groups + held_groups) < groups, sensor, 0.0)
        exact_all, noisy_all, labels_all, enough, _ = meet_points(
            structure, nominal, real, keys[1], groups + held_groups, group_size, low, high,
            sigmas,
        )  # fmt: skip
        split = groups * group_size
        clean_q, true_q, labels = exact_all[:split], noisy_all[:split], labels_all[:split]
        held_q, held_labels = exact_all[split:], labels_all[split:] - groups
        targets = clean_targets = jnp.zeros((true_q.shape[0], 0))
    readings = true_q + joint_noise * jax.random.normal(keys[5], true_q.shape)
    return dict(
        readings=readings,
        targets=targets,
        labels=labels,
        true_q=true_q,
        clean_q=clean_q,
        clean_targets=clean_targets,
        held_q=held_q,
        held_labels=held_labels,
        enough=enough,
    )


_touch_planes_jit = jax.jit(touch_planes, static_argnums=(0, 3, 9))
# Host-side set-up in one compiled program each: eagerly, every operation of the DGM compiled
# a program of its own (~50 of them, 0.8 s of a cold `simulate`; `_host`).
_tool_frame_jit = jax.jit(tool_frame, static_argnames="tool")
_exp_so3_jit = jax.jit(exp_so3)
_log_so3_jit = jax.jit(log_so3)
_meet_points_jit = jax.jit(meet_points, static_argnums=(0, 4, 5, 9))
