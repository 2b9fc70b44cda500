"""Measurement models as residual functions, one per calibration method.

A `Term` is one block of data taken by one method (joint readings plus what was measured). Its
residual, model minus measurement, is a pure function of the stacked unknown vector

    x = [method unknowns (plane coefficients) ..., robot parameters ...]

so the observation matrix W of eq. (3) is `jax.jacfwd` of the stacked residual (see
`_observation.py`), for every method alike. A `Problem` is a robot structure plus terms; it
names the unknowns in the contract's order (INTERFACE.md section 3: method unknowns first).

Methods
-------
``position``: P(q) - P_measured, 3 rows a configuration (eq. 2 restricted to position).
``pose``: position rows plus log(R(q) R_measured^T), a world-frame rotation vector (eq. 2).
``plane``: signed distance n . P(q) - d of the terminal point to its plane, 1 row a
    configuration. For a plane a x + b y + c z + 1 = 0 this is eq. (7) divided by |(a, b, c)|, so
    rows are metres whatever the plane's distance from the origin and its derivative is the
    row of eq. (9) (known plane) or eq. (11) (unknown plane) up to that constant factor.
``point``: P_i(q) - mean of P over the configurations sharing point i's id (the paper's
    reference [7]). Identifying the unknown common point with the robot and eliminating it in
    closed form (its least-squares estimate is the group mean) gives exactly these centred
    residuals and centred Jacobian: variable projection, which keeps the full problem's
    Gauss-Newton steps and residual sum of squares while carrying no extra unknowns. Each group
    still consumes 3 degrees of freedom (`Term.dof_used`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from ._kinematics import chain, terminal_xyz
from ._robot import Robot, RobotStructure
from ._so3 import exp_entries, log_entries

POSITION = "position"
POSE = "pose"
PLANE = "plane"
POINT = "point"
METHODS = (POSITION, POSE, PLANE, POINT)

# How a plane's three unknowns are coordinated (per plane, static):
#  "known": no unknowns, the plane is data.
#  "abc":   the paper's coefficients (a, b, c) of a x + b y + c z + 1 = 0, eq. (6).
#  "tilt":  normal n0 + t1 e1 + t2 e2 normalised, offset d0 + s; regular for planes through or
#           near the world origin, where the paper's form does not exist.
PLANE_CHARTS = ("known", "abc", "tilt")

# A plane far enough from the world origin is coordinated by the paper's (a, b, c); nearer, by
# the tilt chart, because a x + b y + c z + 1 = 0 cannot pass through the origin and an
# estimate may have to cross it while it converges.
ABC_MIN_DISTANCE = 0.05


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Term:
    """One block of data from one method.

    Array fields (pytree leaves):
        joints: joint readings, (n_configs, n_joints), radians / metres.
        targets: measured positions (n_configs, 3) or poses (n_configs, 6: x, y, z and a
            world-frame rotation vector); (n_configs, 0) for the autonomous methods.
        labels: per configuration, the index (0..n_labels-1) of its plane or point group.
        planes: per plane, reference normal (3), offset (1), tangent basis e1 (3), e2 (3); the
            plane is n . x = d. Shape (n_planes, 10); (0, 10) for other methods.
        weight: per-configuration weights (n_configs,) multiplying that configuration's
            residual rows (a method weight, times robust-loss weights when those are used).
    Static fields: ``method``, ``n_labels``, ``label_ids`` (the user's plane or point ids),
    ``charts`` (one entry of PLANE_CHARTS per plane), ``group_size``: for point data whose
    groups are contiguous and equally sized (labels 0,0,..,1,1,..), the configurations per
    point, else 0 (then the group means are taken by segment sums, which are 2-3x slower
    under `jacfwd` on CPU than the reshape this allows).
    """

    method: str
    joints: jax.Array
    targets: jax.Array
    labels: jax.Array
    planes: jax.Array
    weight: jax.Array
    n_labels: int = 1
    label_ids: tuple[int, ...] = (0,)
    charts: tuple[str, ...] = ()
    group_size: int = 0

    def tree_flatten(self):
        leaves = (self.joints, self.targets, self.labels, self.planes, self.weight)
        static = (self.method, self.n_labels, self.label_ids, self.charts, self.group_size)
        return leaves, static

    @classmethod
    def tree_unflatten(cls, static, leaves):
        method, n_labels, label_ids, charts, group_size = static
        return cls(
            method,
            *leaves,
            n_labels=n_labels,
            label_ids=label_ids,
            charts=charts,
            group_size=group_size,
        )

    @property
    def n_configs(self) -> int:
        return self.joints.shape[0]

    @property
    def rows_per_config(self) -> int:
        return {POSITION: 3, POSE: 6, PLANE: 1, POINT: 3}[self.method]

    @property
    def n_rows(self) -> int:
        return self.n_configs * self.rows_per_config

    @property
    def dof_used(self) -> int:
        """Degrees of freedom eliminated in closed form (3 per common point)."""
        return 3 * self.n_labels if self.method == POINT else 0

    def unknown_names(self) -> tuple[str, ...]:
        names = []
        for plane_id, chart in zip(self.label_ids, self.charts, strict=False):
            if chart == "abc":
                names += [f"plane{plane_id}.{c}" for c in ("a", "b", "c")]
            elif chart == "tilt":
                names += [f"plane{plane_id}.{c}" for c in ("tilt1", "tilt2", "offset")]
        return tuple(names)

    @property
    def n_unknowns(self) -> int:
        return len(self.unknown_names())

    def initial_unknowns(self) -> np.ndarray:
        """Starting values of the unknowns: the reference planes in their chart."""
        planes = np.asarray(self.planes)
        values = []
        for p, chart in enumerate(self.charts):
            if chart == "abc":
                normal, offset = planes[p, :3], planes[p, 3]
                values += list(-normal / offset)
            elif chart == "tilt":
                values += [0.0, 0.0, 0.0]
        return np.array(values, dtype=np.float64)

    def with_weight(self, weight) -> Term:
        """The same data with other weights: a scalar or one per configuration."""
        return dataclasses.replace(self, weight=_weights(weight, self.n_configs))


def tangent_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing ``normal`` to a right-handed orthonormal basis."""
    normal = normal / np.linalg.norm(normal)
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


def plane_row(normal, offset) -> np.ndarray:
    """The 10 numbers a Term stores per plane: unit normal, offset, tangent basis."""
    normal = np.asarray(normal, dtype=np.float64)
    norm = np.linalg.norm(normal)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError("plane normal is zero or not finite; give a nonzero normal")
    normal = normal / norm
    offset = float(offset) / norm
    e1, e2 = tangent_basis(normal)
    return np.concatenate([normal, [offset], e1, e2])


def plane_from_abc(a: float, b: float, c: float) -> tuple[np.ndarray, float]:
    """Unit normal and offset (n . x = d) of the paper's plane a x + b y + c z + 1 = 0."""
    coeffs = np.array([a, b, c], dtype=np.float64)
    norm = np.linalg.norm(coeffs)
    if not np.all(np.isfinite(coeffs)) or norm < 1e-12:
        raise ValueError(
            f"plane coefficients ({a}, {b}, {c}) are degenerate; give a, b, c not all zero "
            "(a x + b y + c z + 1 = 0), or a unit normal and offset nx,ny,nz,d"
        )
    return coeffs / norm, -1.0 / norm


def abc_from_plane(normal, offset) -> tuple[float, float, float] | None:
    """The paper's coefficients of n . x = d, or None for a plane through the origin."""
    if abs(offset) < 1e-12:
        return None
    coeffs = -np.asarray(normal, dtype=np.float64) / offset
    return tuple(float(c) for c in coeffs)


def _plane_geometry(term: Term, unknowns: jax.Array):
    """Per-plane unit normals (n_planes, 3) and offsets (n_planes,) at these unknowns."""
    normals, offsets = [], []
    cursor = 0
    for p, chart in enumerate(term.charts):
        row = term.planes[p]
        if chart == "known":
            normal, offset = row[:3], row[3]
        elif chart == "abc":
            coeffs = unknowns[cursor : cursor + 3]
            cursor += 3
            norm = jnp.sqrt(jnp.sum(coeffs**2))
            normal, offset = coeffs / norm, -1.0 / norm
        else:
            t1, t2, s = unknowns[cursor], unknowns[cursor + 1], unknowns[cursor + 2]
            cursor += 3
            direction = row[:3] + t1 * row[4:7] + t2 * row[7:10]
            normal = direction / jnp.sqrt(jnp.sum(direction**2))
            offset = row[3] + s
        normals.append(normal)
        offsets.append(offset)
    return jnp.stack(normals), jnp.stack(offsets)


def plane_geometry(term: Term, unknowns) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals and offsets of a plane term's planes at given unknown values."""
    normals, offsets = _plane_geometry(term, jnp.asarray(unknowns, dtype=jnp.float64))
    return np.asarray(normals), np.asarray(offsets)


def _positions(structure: RobotStructure, params, joints):
    """Terminal points as three (n_configs,) arrays (the point form of the DGM)."""
    return terminal_xyz(structure, params, joints.T)


def term_residual(structure: RobotStructure, params, unknowns, term: Term) -> jax.Array:
    """Model minus measurement for one term, (n_configs, rows_per_config), unweighted."""
    if term.method == POSITION:
        # The barrier keeps XLA from recomputing the whole chain once per stacked component
        # (measured: 50x slower inside the vmapped sweeps without it).
        px, py, pz = jax.lax.optimization_barrier(_positions(structure, params, term.joints))
        return jnp.stack([px, py, pz], axis=-1) - term.targets
    if term.method == POSE:
        # The barrier makes XLA compute the frame once instead of once per consumer entry.
        x, y, z, p = jax.lax.optimization_barrier(chain(structure, params, term.joints.T))
        model = (x, y, z)  # model[k][i] = R[i, k]
        measured = exp_entries((term.targets[:, 3], term.targets[:, 4], term.targets[:, 5]))
        # E = R_model R_measured^T entrywise: E_ij = sum_k R_ik M_jk.
        error = [
            [sum(model[k][i] * measured[j][k] for k in range(3)) for j in range(3)]
            for i in range(3)
        ]
        wx, wy, wz = log_entries(error)
        return jnp.stack(
            [
                p[0] - term.targets[:, 0],
                p[1] - term.targets[:, 1],
                p[2] - term.targets[:, 2],
                wx,
                wy,
                wz,
            ],
            axis=-1,
        )
    if term.method == PLANE:
        px, py, pz = _positions(structure, params, term.joints)
        normals, offsets = _plane_geometry(term, unknowns)
        # Elementwise per plane (a gather of per-row normals is slow under jacfwd on CPU).
        distance = 0.0
        for p in range(term.n_labels):
            n, d = normals[p], offsets[p]
            on_p = n[0] * px + n[1] * py + n[2] * pz - d
            distance = on_p if term.n_labels == 1 else jnp.where(term.labels == p, on_p, distance)
        return jnp.broadcast_to(distance, px.shape)[:, None]
    if term.method == POINT and term.group_size:
        # Contiguous equal groups: each group's mean by a reshape, coordinate by coordinate
        # (no gathers or scatters under jacfwd).
        coords = jax.lax.optimization_barrier(_positions(structure, params, term.joints))
        shape = (term.n_labels, term.group_size)
        centred = []
        for c in coords:
            grouped = c.reshape(shape)
            centred.append((grouped - jnp.mean(grouped, axis=1, keepdims=True)).reshape(-1))
        return jnp.stack(centred, axis=-1)
    if term.method == POINT:
        px, py, pz = _positions(structure, params, term.joints)
        points = jnp.stack([px, py, pz], axis=-1)
        sums = jax.ops.segment_sum(points, term.labels, num_segments=term.n_labels)
        counts = jax.ops.segment_sum(jnp.ones_like(px), term.labels, num_segments=term.n_labels)
        means = sums / counts[:, None]
        return points - means[term.labels]
    raise ValueError(f"unknown method {term.method!r}; use one of {', '.join(METHODS)}")


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Problem:
    """A robot structure and the data terms it is calibrated from.

    The unknown vector is ``[term unknowns in term order ..., robot parameters ...]``, named by
    `parameter_names`.
    """

    structure: RobotStructure
    terms: tuple[Term, ...]

    def tree_flatten(self):
        return (self.terms,), self.structure

    @classmethod
    def tree_unflatten(cls, structure, leaves):
        return cls(structure, tuple(leaves[0]))

    @property
    def unknown_names(self) -> tuple[str, ...]:
        return tuple(name for term in self.terms for name in term.unknown_names())

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return self.unknown_names + self.structure.parameter_names

    @property
    def n_unknowns(self) -> int:
        return len(self.unknown_names)

    @property
    def n_rows(self) -> int:
        return sum(term.n_rows for term in self.terms)

    @property
    def dof_used(self) -> int:
        return sum(term.dof_used for term in self.terms)

    def initial_vector(self, robot: Robot) -> jax.Array:
        """``[initial method unknowns, robot parameters]``."""
        unknowns = [term.initial_unknowns() for term in self.terms]
        head = np.concatenate(unknowns) if unknowns else np.zeros(0)
        # Assembled in NumPy: one transfer instead of two eager device operations.
        return jnp.asarray(np.concatenate([head, np.asarray(robot.params)]))

    def split(self, x: jax.Array) -> tuple[list[jax.Array], jax.Array]:
        """Per-term unknowns and the robot parameters of a stacked unknown vector."""
        expected = self.n_unknowns + self.structure.n_params
        if x.shape != (expected,):
            raise ValueError(
                f"unknown vector has shape {x.shape}; this problem has {expected} unknowns "
                f"({self.n_unknowns} method unknowns + {self.structure.n_params} robot "
                "parameters), in the order of parameter_names"
            )
        parts, cursor = [], 0
        for term in self.terms:
            parts.append(x[cursor : cursor + term.n_unknowns])
            cursor += term.n_unknowns
        return parts, x[cursor:]

    def residuals(self, x: jax.Array) -> jax.Array:
        """Stacked weighted residuals, shape (n_rows,): the -dY of eq. (3)."""
        unknowns, params = self.split(x)
        blocks = [
            (term.weight[:, None] * term_residual(self.structure, params, u, term)).reshape(-1)
            for term, u in zip(self.terms, unknowns, strict=True)
        ]
        return jnp.concatenate(blocks)


def _as_joints(joints, n_joints: int, what: str) -> jax.Array:
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 2 or joints.shape[1] != n_joints:
        raise ValueError(
            f"{what}: joint readings have shape {joints.shape}; expected (n_configs, {n_joints})"
        )
    if not np.all(np.isfinite(joints)):
        raise ValueError(f"{what}: joint readings contain NaN or inf; remove those rows")
    return jnp.asarray(joints)


def _weights(weight, n: int) -> jax.Array:
    weight = jnp.asarray(weight, dtype=jnp.float64)
    if weight.ndim == 0:
        weight = jnp.full(n, weight)
    if weight.shape != (n,):
        raise ValueError(
            f"weights have shape {weight.shape}; give a scalar or one per configuration"
        )
    return weight


def _empty_planes():
    return jnp.zeros((0, 10))


def _measured_term(method: str, robot: Robot, joints, targets, width: int, weight) -> Term:
    joints = _as_joints(joints, robot.n_joints, f"{method} data")
    targets = np.asarray(targets, dtype=np.float64)
    if targets.shape != (joints.shape[0], width):
        raise ValueError(f"{method} data: targets have shape {targets.shape}; need (n, {width})")
    n = joints.shape[0]
    labels = jnp.zeros(n, dtype=jnp.int32)
    return Term(method, joints, jnp.asarray(targets), labels, _empty_planes(), _weights(weight, n))


def position_term(robot: Robot, joints, positions, weight: float = 1.0) -> Term:
    """Classical calibration data: measured terminal points (n_configs, 3), world frame."""
    return _measured_term(POSITION, robot, joints, positions, 3, weight)


def pose_term(robot: Robot, joints, poses, weight: float = 1.0) -> Term:
    """Classical calibration data: measured poses (n_configs, 6): x, y, z, rotation vector."""
    return _measured_term(POSE, robot, joints, poses, 6, weight)


def _dense_labels(ids, what: str) -> tuple[np.ndarray, tuple[int, ...]]:
    ids = np.asarray(ids)
    if ids.ndim != 1:
        raise ValueError(f"{what}: ids must be one integer per configuration")
    if ids.size and not np.all(np.equal(np.mod(ids, 1), 0)):
        raise ValueError(f"{what}: ids must be integers")
    ids = ids.astype(np.int64)
    unique, labels = np.unique(ids, return_inverse=True)
    return labels.astype(np.int32), tuple(int(u) for u in unique)


def plane_term(
    robot: Robot,
    joints,
    planes: dict[int, tuple[np.ndarray, float]],
    unknown: dict[int, bool] | bool,
    plane_ids=None,
    weight: float = 1.0,
) -> Term:
    """Planar data (method 1 / method 2, eq. 7-12): each configuration touches a plane.

    Args:
        planes: plane id -> (unit normal, offset) with n . x = d: the known plane, or the
            initial estimate of an unknown one.
        unknown: per plane id (or for all), whether its coefficients are identified (method 2)
            or known (method 1).
        plane_ids: per configuration, its plane id (default: all on plane 0).
    """
    joints = _as_joints(joints, robot.n_joints, "plane data")
    if plane_ids is None:
        plane_ids = np.zeros(joints.shape[0], dtype=np.int64)
    labels, label_ids = _dense_labels(plane_ids, "plane data")
    missing = [p for p in label_ids if p not in planes]
    if missing:
        raise ValueError(
            f"plane data: no coefficients for plane {missing[0]}; give one --plane per plane id"
        )
    rows, charts = [], []
    for p in label_ids:
        normal, offset = planes[p]
        row = plane_row(normal, offset)
        rows.append(row)
        is_unknown = unknown if isinstance(unknown, bool) else unknown.get(p, False)
        if not is_unknown:
            charts.append("known")
        elif abs(row[3]) >= ABC_MIN_DISTANCE:
            charts.append("abc")
        else:
            charts.append("tilt")
    return Term(
        PLANE,
        joints,
        jnp.zeros((joints.shape[0], 0)),
        jnp.asarray(labels),
        jnp.asarray(np.stack(rows)),
        _weights(weight, joints.shape[0]),
        n_labels=len(label_ids),
        label_ids=label_ids,
        charts=tuple(charts),
    )


def point_term(robot: Robot, joints, point_ids, weight: float = 1.0) -> Term:
    """Point-method data (reference [7]): configurations sharing an id meet at one point."""
    joints = _as_joints(joints, robot.n_joints, "point data")
    labels, label_ids = _dense_labels(point_ids, "point data")
    counts = np.bincount(labels, minlength=len(label_ids))
    lonely = [label_ids[i] for i in np.flatnonzero(counts < 2)]
    if lonely:
        raise ValueError(
            f"point data: point id {lonely[0]} has a single configuration; each point needs "
            "at least two configurations reaching it"
        )
    size = joints.shape[0] // len(label_ids)
    contiguous = np.array_equal(labels, np.repeat(np.arange(len(label_ids)), size))
    return Term(
        POINT,
        joints,
        jnp.zeros((joints.shape[0], 0)),
        jnp.asarray(labels),
        _empty_planes(),
        _weights(weight, joints.shape[0]),
        n_labels=len(label_ids),
        label_ids=label_ids,
        group_size=size if contiguous else 0,
    )


def fit_plane_eq12(points) -> tuple[float, float, float]:
    """Initial plane coefficients by eq. (12): least squares of [P] (a, b, c)^T = -1.

    Ill-posed for a plane through the world origin; `fit_plane` handles that case.
    """
    points = np.asarray(points, dtype=np.float64)
    coeffs, *_ = np.linalg.lstsq(points, -np.ones(points.shape[0]), rcond=None)
    return tuple(float(c) for c in coeffs)


def fit_plane(points) -> tuple[np.ndarray, float]:
    """Nearest plane to points (unit normal, offset): eq. (12) when the plane has the
    paper's form far from the origin, otherwise the orthogonal (total) least-squares plane."""
    points = np.asarray(points, dtype=np.float64)
    if points.shape[0] < 3:
        raise ValueError("need at least three points to fit a plane")
    centroid = points.mean(axis=0)
    _, singular, vt = np.linalg.svd(points - centroid, full_matrices=False)
    if singular[1] < 1e-9 * max(singular[0], 1e-300):
        raise ValueError("the terminal points are collinear: they do not define a plane")
    normal = vt[-1]
    offset = float(normal @ centroid)
    if offset < 0:
        normal, offset = -normal, -offset
    if offset >= ABC_MIN_DISTANCE:
        a, b, c = fit_plane_eq12(points)
        if math.isfinite(a + b + c):
            return plane_from_abc(a, b, c)
    return normal, offset
