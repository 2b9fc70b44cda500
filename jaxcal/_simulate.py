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

import numpy as np

from ._data import Dataset
from ._robot import Robot
from ._sampling import (
    generic_plane,
    joints_meeting,
    joints_on_planes,
    random_joints,
    reachable_points,
)

POINT_GROUP_SIZE = 5


@dataclasses.dataclass(frozen=True)
class ErrorScale:
    """Standard deviations of the parameter errors of a simulated real robot."""

    length: float = 1e-3  # metres, for d, r, b
    angle: float = 1e-3  # radians, for theta, alpha, beta, gamma
    gain: float = 1e-3  # dimensionless, for k


def perturb(robot: Robot, scale: ErrorScale, rng: np.random.Generator) -> Robot:
    """The nominal robot plus independent Gaussian errors on every parameter."""
    s = robot.structure
    sigma = np.where(s.angle_mask, scale.angle, np.where(s.length_mask, scale.length, scale.gain))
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
    planes: dict[int, tuple[np.ndarray, float]] | None = None,
    group_size: int = POINT_GROUP_SIZE,
) -> tuple[Dataset, dict[int, tuple[np.ndarray, float]]]:
    """Data the real robot produces for ``method``; returns (data, planes used).

    Planes: id -> (unit normal, offset), n . x = d; by default one generic plane within the
    nominal robot's reach. With several planes, configurations are spread evenly over them.
    """
    from ._kinematics import tool_frame
    from ._so3 import exp_so3, log_so3

    used_planes = planes or {}
    if method in ("position", "pose"):
        true_joints = random_joints(real, n_configs, rng)
        rotation, position = (np.asarray(a) for a in tool_frame(real, true_joints))
        targets = position + noise.sensor * rng.normal(size=position.shape)
        if method == "pose":
            tilt = np.asarray(exp_so3(noise.orientation * rng.normal(size=(n_configs, 3))))
            measured = tilt @ rotation
            targets = np.concatenate([targets, np.asarray(log_so3(measured))], axis=1)
        ids = None
    elif method in ("plane-known", "plane-unknown"):
        if not used_planes:
            used_planes = {0: generic_plane(nominal, rng)}
        plane_ids = np.array(sorted(used_planes))
        ids = plane_ids[np.arange(n_configs) % len(plane_ids)]
        normals = np.array([used_planes[p][0] for p in plane_ids])
        offsets = np.array([used_planes[p][1] for p in plane_ids])
        index = np.searchsorted(plane_ids, ids)
        shifts = noise.sensor * rng.normal(size=n_configs)
        true_joints = joints_on_planes(real, normals, offsets, n_configs, rng, index, shifts=shifts)
        targets = np.zeros((n_configs, 0))
    elif method == "point":
        n_groups = max(1, n_configs // group_size)
        centres = reachable_points(nominal, n_groups, rng)
        true_joints, ids = joints_meeting(real, centres, group_size, rng)
        if noise.sensor:
            # A touch misses the common point by the probe's error: re-solve with moved targets.
            moved = centres[ids] + noise.sensor * rng.normal(size=(len(ids), 3))
            true_joints, _ = _reach_each(real, moved, true_joints, rng)
        targets = np.zeros((len(ids), 0))
    else:
        raise ValueError(
            f"unknown method {method!r}; use position, pose, point, plane-known or plane-unknown"
        )
    readings = true_joints + noise.joints * rng.normal(size=true_joints.shape)
    return Dataset(method, readings, targets, ids), used_planes


def _reach_each(robot, targets, start, rng):
    import jax.numpy as jnp

    from ._sampling import _project_to_points

    q, gap = _project_to_points(
        robot.structure,
        robot.params,
        jnp.asarray(start),
        jnp.asarray(targets),
        jnp.asarray(robot.joint_bounds()[0]),
    )
    return np.asarray(q), np.asarray(gap)
