"""Measurement models as residual functions, one per kind of data.

A `Term` is one block of data taken by one method (joint readings plus what was measured). Its
residual, model minus measurement, is a pure function of the robot parameters and the term's
own unknowns (plane coefficients, an anchor), so the observation matrix W of eq. (3) is
`jax.jacfwd` of the stacked residual (see `_problem.py`), for every method alike.

Kinds
-----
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
    still consumes 3 degrees of freedom (`Term.dof_used`). Known distances between points (a
    two-socket artefact, a ball bar) add one row each: |mean_A - mean_B| - L.
``distance``: |P(q) - anchor| - (length + offset), 1 row a configuration: a draw-wire sensor or
    telescopic ball bar to a fixed unknown anchor (INTERFACE.md section 9).

With several tools on the arm, each configuration's terminal point is that of its own tool
(`Term.tools`, an index per configuration).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ._host import device_array
from ._kinematics import (
    chain,
    contract,
    frame_axes,
    is_symbolic_zero,
    joint_tangent,
    parameter_columns,
    stored_rows,
    terminal_xyz,
    twists,
)
from ._planes import Plane, chart_geometry, chart_start, chart_unknown_names, tls_plane
from ._robot import Robot, RobotStructure
from ._runtime import QUICK_COMPILE
from ._so3 import exp_entries, left_jacobian_inverse_entries, log_entries

POSITION = "position"
POSE = "pose"
PLANE = "plane"
POINT = "point"
DISTANCE = "distance"
KINDS = (POSITION, POSE, PLANE, POINT, DISTANCE)
ROWS_PER_CONFIG = {POSITION: 3, POSE: 6, PLANE: 1, POINT: 3, DISTANCE: 1}
ANCHOR_NAMES = ("anchor.x", "anchor.y", "anchor.z", "anchor.offset")


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Term:
    """One block of data from one method.

    Array fields (pytree leaves):
        joints: joint readings, (n_configs, n_joints), radians / metres.
        targets: measured positions (n_configs, 3), poses (n_configs, 6: x, y, z and a
            world-frame rotation vector), lengths (n_configs, 1); (n_configs, 0) for the
            autonomous methods.
        labels: per configuration, the index (0..n_labels-1) of its plane or point group.
        planes: per plane, reference normal (3), offset (1), tangent basis e1 (3), e2 (3); the
            plane is n . x = d. Shape (n_planes, 10); (0, 10) for other kinds.
        weight: per-configuration weights (n_configs,) multiplying that configuration's
            residual rows (a method weight over the noise, times robust-loss weights).
        tools: per configuration, the index of its tool in the robot's tools.
        lengths: known distances between point groups (n_pairs,), metres.
        anchor: the distance method's anchor x, y, z and offset (its start, or its known
            value); (0,) for other kinds.
    Static fields: ``method`` (one of KINDS), ``n_labels``, ``label_ids`` (the user's plane or
    point ids), ``charts`` (one per plane, see `_planes`), ``group_size`` (for point data whose
    groups are contiguous and equally sized, the configurations per point, else 0: then the
    group means are taken by segment sums, 2-3x slower under `jacfwd` on CPU than the
    reshape this allows), ``pairs`` (label indices of each known distance), ``anchor_known``.
    """

    method: str
    joints: jax.Array
    targets: jax.Array
    labels: jax.Array
    planes: jax.Array
    weight: jax.Array
    tools: jax.Array = None  # type: ignore[assignment]
    lengths: jax.Array = None  # type: ignore[assignment]
    anchor: jax.Array = None  # type: ignore[assignment]
    n_labels: int = 1
    label_ids: tuple[int, ...] = (0,)
    charts: tuple[str, ...] = ()
    group_size: int = 0
    pairs: tuple[tuple[int, int], ...] = ()
    anchor_known: bool = False

    def __post_init__(self):
        n = self.joints.shape[0]
        if self.tools is None:
            object.__setattr__(self, "tools", device_array(np.zeros(n, dtype=np.int32)))
        if self.lengths is None:
            object.__setattr__(self, "lengths", device_array(np.zeros(len(self.pairs))))
        if self.anchor is None:
            object.__setattr__(self, "anchor", device_array(np.zeros(0)))

    _LEAVES = ("joints", "targets", "labels", "planes", "weight", "tools", "lengths", "anchor")
    _STATIC = ("method", "n_labels", "label_ids", "charts", "group_size", "pairs", "anchor_known")

    def tree_flatten(self):
        return tuple(getattr(self, k) for k in self._LEAVES), tuple(
            getattr(self, k) for k in self._STATIC
        )

    @classmethod
    def tree_unflatten(cls, static, leaves):
        fields = dict(zip(cls._LEAVES, leaves, strict=True))
        fields.update(zip(cls._STATIC, static, strict=True))
        return cls(**fields)

    @property
    def n_configs(self) -> int:
        return self.joints.shape[0]

    @property
    def rows_per_config(self) -> int:
        return ROWS_PER_CONFIG[self.method]

    @property
    def n_rows(self) -> int:
        return self.n_configs * self.rows_per_config + len(self.pairs)

    @property
    def dof_used(self) -> int:
        """Degrees of freedom eliminated in closed form (3 per common point or projected
        plane)."""
        if self.method == POINT:
            return 3 * self.n_labels
        return 3 * sum(chart == "projected" for chart in self.charts)

    def unknown_names(self) -> tuple[str, ...]:
        if self.method == DISTANCE:
            return () if self.anchor_known else ANCHOR_NAMES
        names: list[str] = []
        for plane_id, chart in zip(self.label_ids, self.charts, strict=False):
            names += chart_unknown_names(plane_id, chart)
        return tuple(names)

    @property
    def n_unknowns(self) -> int:
        return len(self.unknown_names())

    def initial_unknowns(self) -> np.ndarray:
        """Starting values of the unknowns: the reference planes in their chart, the anchor."""
        if self.method == DISTANCE:
            return np.zeros(0) if self.anchor_known else np.asarray(self.anchor, dtype=np.float64)
        planes = np.asarray(self.planes)
        values = [chart_start(planes[p], chart) for p, chart in enumerate(self.charts)]
        return np.concatenate(values) if values else np.zeros(0)

    def with_weight(self, weight) -> Term:
        """The same data with other weights: a scalar or one per configuration."""
        return dataclasses.replace(self, weight=_weights(weight, self.n_configs))

    def subset(self, rows) -> Term:
        """The term restricted to some configurations (host-side: for held-out splits)."""
        rows = np.asarray(rows)
        labels = np.asarray(self.labels)[rows]
        if self.method == POINT:
            joints = np.asarray(self.joints)[rows]
            ids = np.asarray(self.label_ids)[labels]
            distances = {
                (self.label_ids[a], self.label_ids[b]): float(length)
                for (a, b), length in zip(self.pairs, np.asarray(self.lengths), strict=True)
                if self.label_ids[a] in ids and self.label_ids[b] in ids
            }
            return _point_term_arrays(
                joints,
                ids,
                np.asarray(self.weight)[rows],
                np.asarray(self.tools)[rows],
                distances,
            )
        return dataclasses.replace(
            self,
            joints=device_array(np.asarray(self.joints)[rows]),
            targets=device_array(np.asarray(self.targets)[rows]),
            labels=device_array(labels),
            weight=device_array(np.asarray(self.weight)[rows]),
            tools=device_array(np.asarray(self.tools)[rows]),
        )

    def planes_at(self, unknowns) -> list[tuple[int, Plane, bool]]:
        """(plane id, plane, known) for each plane at given unknown values (host-side, in
        NumPy: no eager device operation)."""
        unknowns = np.asarray(unknowns, dtype=np.float64)
        rows = np.asarray(self.planes)
        out, cursor = [], 0
        for p, (plane_id, chart) in enumerate(zip(self.label_ids, self.charts, strict=True)):
            width = len(chart_unknown_names(plane_id, chart))
            normal, offset = chart_geometry(rows[p], chart, unknowns[cursor : cursor + width])
            cursor += width
            out.append(
                (plane_id, Plane(tuple(np.asarray(normal)), float(offset)), chart == "known")
            )
        return out


def _plane_geometry(term: Term, unknowns: jax.Array, points=None):
    """Per-plane unit normals (n_planes, 3) and offsets (n_planes,) at these unknowns;
    ``points`` (the term's terminal points, three (n_configs,) arrays) for projected planes."""
    normals, offsets = [], []
    cursor = 0
    for p, chart in enumerate(term.charts):
        width = len(chart_unknown_names(0, chart))
        if chart == "projected":
            if points is None:
                raise ValueError("a projected plane needs the terminal points")
            on_p = (
                term.weight if term.n_labels == 1 else jnp.where(term.labels == p, term.weight, 0)
            )
            normal, offset = tls_plane(jnp.stack(points, axis=-1), on_p, term.planes[p, :3])
        else:
            normal, offset = chart_geometry(
                term.planes[p], chart, unknowns[cursor : cursor + width]
            )
        cursor += width
        normals.append(normal)
        offsets.append(offset)
    return jnp.stack(normals), jnp.stack(offsets)


def project_planes(term: Term) -> Term:
    """The same data with every unknown plane eliminated in closed form (chart "projected",
    variable projection, Golub and Pereyra 1973: the residuals are those of the full problem
    at its best planes for the current robot, so the cost is the full cost minimised over the
    planes and, by the envelope theorem, has the same gradient in the robot parameters)."""
    if term.method != PLANE:
        return term
    charts = tuple("projected" if c in ("abc", "tilt") else c for c in term.charts)
    return dataclasses.replace(term, charts=charts)


def _tools_arg(structure: RobotStructure, term: Term):
    """The per-configuration tool indices where the robot has several tools (static None
    otherwise: one tool, no selection in the compiled program)."""
    return term.tools if structure.n_tools > 1 else None


def terminal_points(structure: RobotStructure, params, term: Term):
    """The term's terminal points as three (n_configs,) arrays (the point form of the DGM)."""
    return terminal_xyz(structure, params, term.joints.T, _tools_arg(structure, term))


@partial(jax.jit, static_argnums=0, compiler_options=QUICK_COMPILE)
def points_and_means(structure, params, term: Term):
    """A point term's terminal points (n_configs, 3) and its fitted points, the group means
    (n_labels, 3), host-side (the start's screen, `validate`): one program compiled quick,
    where the eager DGM compiled each of its operations."""
    coords = terminal_points(structure, params, term)
    return jnp.stack(coords, axis=1), jnp.stack(_group_means(term, coords), axis=1)


def _group_sums(term: Term, values):
    """Per point group, the sum of ``values`` over its configurations: (n_labels,)."""
    if term.group_size:
        return jnp.sum(values.reshape(term.n_labels, term.group_size), axis=1)
    return jax.ops.segment_sum(values, term.labels, num_segments=term.n_labels)


def _group_means(term: Term, coords):
    """Per point group, the weighted mean of each coordinate: (n_labels,) arrays. Weights w^2
    (the configuration weights squared): the least-squares point of the weighted rows
    w_i (P_i - P), so a down-weighted or rejected configuration (weight 0) does not pull the
    point the other rows are measured against; the plain mean at equal weights."""
    w2 = term.weight**2
    total = _group_sums(term, w2)
    total = jnp.where(total > 0, total, 1.0)  # a group of zero weight: its rows count nothing
    return [_group_sums(term, w2 * c) / total for c in coords]


def _orientation_error(model, rotvecs):
    """log(R_model R_measured^T) entrywise (three batch arrays); ``model[k][i]`` = R[i, k]."""
    measured = exp_entries(rotvecs)
    # E = R_model R_measured^T entrywise: E_ij = sum_k R_ik M_jk.
    error = [
        [sum(model[k][i] * measured[j][k] for k in range(3)) for j in range(3)] for i in range(3)
    ]
    return log_entries(error)


def pose_rows(structure: RobotStructure, params, joints, tools, targets) -> jax.Array:
    """The pose residual (n_configs, 6): P(q) - P_measured, then log(R(q) R_measured^T) (a
    world-frame rotation vector). ``joints`` (n_joints, n_configs); ``tools`` None, an index
    or one per configuration. Differentiable in params, joints and targets; its derivatives
    are analytic (`_frame_rows_jvp`)."""
    static, rows = _split_tools(tools)
    return _frame_rows(structure, static, True, params, joints, rows, targets)


def position_rows(structure: RobotStructure, params, joints, tools, targets) -> jax.Array:
    """The position residual (n_configs, 3): P(q) - P_measured, with the pose residual's
    analytic derivatives (`_frame_rows_jvp`, its three position rows). Arguments as
    `pose_rows`; ``targets`` (n_configs, 3)."""
    static, rows = _split_tools(tools)
    return _frame_rows(structure, static, False, params, joints, rows, targets)


def _split_tools(tools):
    """(static part, traced part) of a tools argument for `_frame_rows`: None or one tool
    index is static; an index per configuration is traced ("rows")."""
    if tools is not None and not isinstance(tools, int):
        return "rows", tools
    return tools, None


@partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _frame_rows(structure, static_tools, orientation, params, joints, rows, targets):
    tools = rows if static_tools == "rows" else static_tools
    if not orientation:
        # The barrier keeps XLA from recomputing the whole chain once per stacked component
        # (measured: 50x slower inside the vmapped sweeps without it).
        px, py, pz = jax.lax.optimization_barrier(terminal_xyz(structure, params, joints, tools))
        return jnp.stack([px - targets[:, 0], py - targets[:, 1], pz - targets[:, 2]], axis=-1)
    # The barrier makes XLA compute the frame once instead of once per consumer entry.
    x, y, z, p = jax.lax.optimization_barrier(chain(structure, params, joints, tools))
    wx, wy, wz = _orientation_error((x, y, z), (targets[:, 3], targets[:, 4], targets[:, 5]))
    position = [p[c] - targets[:, c] for c in range(3)]
    return jnp.stack(position + [wx, wy, wz], axis=-1)


@partial(_frame_rows.defjvp, symbolic_zeros=True)
def _frame_rows_jvp(structure, static_tools, orientation, primals, tangents):
    """Analytic derivatives of the pose residual (``orientation``) or of its position rows.

    A factor's value moves the tool frame by its world-frame twist (`_kinematics.twists`):
    the position rows by v = a x (P - o) (rotation) or a (translation), the rotation by w = a
    (rotation only). The orientation rows then move by J_l^-1(e) w, e the residual rotation
    vector (`left_jacobian_inverse_entries`), so the matrix log is needed at the residual's
    value only, never under `jacfwd`. W is one matrix product of these columns with the
    tangents (`_kinematics.contract`). Why: JAX's forward mode carries the whole frame (12
    entries) and the log's expression through every tangent; measured at N = 100,000 (PUMA
    560): 9 -> ~2 us per configuration (docs/performance.md). For the position rows the
    product also hands the solver W^T in the layout its products read, where XLA wrote JAX's
    forward-mode tangents configuration-major at half speed (docs/performance.md). Checked
    against jacrev and finite differences at large orientation errors and near a half turn
    (tests/test_pose_jacobian.py, tests/test_position_jacobian.py).
    """
    params, joints, rows, targets = primals
    d_params, d_joints, _, d_targets = tangents
    tools = rows if static_tools == "rows" else static_tools
    frame, axes = frame_axes(structure, params, joints, tools)
    batch = joints.shape[1]
    position = [frame[3][c] - targets[:, c] for c in range(3)]
    if orientation:
        model = frame[:3]
        rotvecs = (targets[:, 3], targets[:, 4], targets[:, 5])
        error = _orientation_error(model, rotvecs)
        # The log and J_l^-1 computed once and stored: fused into each of the ~50 orientation
        # entries of the columns, XLA's CPU backend recomputed the log once per entry.
        inverse = left_jacobian_inverse_entries(error)
        stored = stored_rows(list(error) + [inverse[i][k] for i in range(3) for k in range(3)])
        error = stored[:3]
        inverse = [stored[3 + 3 * i : 6 + 3 * i] for i in range(3)]
    columns = []
    for v, w in twists(axes, frame[3]):
        if not orientation:
            columns.append(v)
        elif w is None:
            columns.append(v + [0.0, 0.0, 0.0])
        else:
            columns.append(v + [sum(inverse[i][k] * w[k] for k in range(3)) for i in range(3)])
    primal = jnp.stack(position + (list(error) if orientation else []), axis=-1)
    n_rows = primal.shape[-1]
    tangent = jnp.zeros((batch, n_rows), dtype=primal.dtype)
    if not is_symbolic_zero(d_params):
        index, cols = zip(*parameter_columns(axes, columns), strict=True)
        tangent = tangent + contract(list(cols), batch, d_params, index)
    if not is_symbolic_zero(d_joints):
        extra = joint_tangent(axes, columns, d_joints)
        if extra is not None:
            tangent = tangent + extra
    if not is_symbolic_zero(d_targets):
        if orientation:
            # The measurements' own derivative (rarely needed): JAX's forward mode through
            # the measured rotation's exp and the log, the model frame held fixed.
            def from_targets(t):
                w = _orientation_error(model, (t[:, 3], t[:, 4], t[:, 5]))
                return jnp.stack([-t[:, c] for c in range(3)] + list(w), axis=-1)

            tangent = tangent + jax.jvp(from_targets, (targets,), (d_targets,))[1]
        else:
            tangent = tangent - d_targets[:, :3]
    return primal, tangent


def plane_rows(term: Term, normals, offsets, points) -> jax.Array:
    """A plane term's residuals (eq. 10: the distance of each terminal point to its plane),
    (n_configs, 1), unweighted, from its planes (`_plane_geometry`) and terminal points
    (three (n_configs,) arrays)."""
    px, py, pz = points
    # Elementwise per plane (a gather of per-row normals is slow under jacfwd on CPU).
    distance = 0.0
    for p in range(term.n_labels):
        n, d = normals[p], offsets[p]
        on_p = n[0] * px + n[1] * py + n[2] * pz - d
        distance = on_p if term.n_labels == 1 else jnp.where(term.labels == p, on_p, distance)
    return jnp.broadcast_to(distance, px.shape)[:, None]


# What each method's residual reads from the DGM: the position rows P(q) - target, with their
# analytic derivatives (the point method's with target 0: its terminal points), the pose rows,
# or the point form's three coordinate arrays.
_MODEL_SOURCE = {
    POSITION: "position", POINT: "position", POSE: "pose", PLANE: "xyz", DISTANCE: "xyz"
}  # fmt: skip


def term_models(structure: RobotStructure, params, terms) -> list:
    """Per term, what its residual reads from the DGM (see _MODEL_SOURCE): one DGM per source
    over the configurations of all the terms that read it, sliced back per term. Why: each
    DGM traced under `jax.jacfwd` is compiled once more, so a calibration of three position
    files (one per tool) compiled three; exact, since the DGM is per configuration."""
    models = [None] * len(terms)
    for source in ("position", "pose", "xyz"):
        members = [i for i, t in enumerate(terms) if _MODEL_SOURCE.get(t.method) == source]
        if not members:
            continue
        group = [terms[i] for i in members]
        joints = jnp.concatenate([t.joints for t in group]).T
        tools = None
        if structure.n_tools > 1:
            tools = jnp.concatenate([t.tools for t in group])
        if source == "xyz":
            out = jnp.stack(terminal_xyz(structure, params, joints, tools), axis=-1)
        else:
            width = 6 if source == "pose" else 3
            targets = jnp.concatenate(
                [
                    jnp.zeros((t.n_configs, width), t.joints.dtype) if t.method == POINT
                    else t.targets
                    for t in group
                ]
            )  # fmt: skip
            rows = pose_rows if source == "pose" else position_rows
            out = rows(structure, params, joints, tools, targets)
        start = 0
        for i, t in zip(members, group, strict=True):
            block = out[start : start + t.n_configs]
            start += t.n_configs
            models[i] = (block[:, 0], block[:, 1], block[:, 2]) if source == "xyz" else block
    for i, t in enumerate(terms):
        if models[i] is None:
            raise ValueError(f"unknown term kind {t.method!r}; use one of {', '.join(KINDS)}")
    return models


def term_residual(structure: RobotStructure, params, unknowns, term: Term, model=None) -> jax.Array:
    """Model minus measurement for one term, (n_configs, rows_per_config), unweighted; the
    point method's known distances are `pair_residual`. ``model``: the term's `term_models`
    entry, when computed with other terms' (default: computed here)."""
    if model is None:
        model = term_models(structure, params, [term])[0]
    if term.method in (POSITION, POSE):
        return model
    if term.method == PLANE:
        return plane_rows(term, *_plane_geometry(term, unknowns, model), model)
    if term.method == POINT:
        coords = (model[:, 0], model[:, 1], model[:, 2])
        means = _group_means(term, coords)
        if term.group_size:
            # Contiguous equal groups: each group's mean by a reshape, coordinate by
            # coordinate (no gathers or scatters under jacfwd).
            shape = (term.n_labels, term.group_size)
            centred = [
                (c.reshape(shape) - m[:, None]).reshape(-1)
                for c, m in zip(coords, means, strict=True)
            ]
        else:
            centred = [c - m[term.labels] for c, m in zip(coords, means, strict=True)]
        return jnp.stack(centred, axis=-1)
    # DISTANCE (term_models refused any other kind)
    px, py, pz = model
    anchor = term.anchor if term.anchor_known else unknowns
    gap = jnp.sqrt((px - anchor[0]) ** 2 + (py - anchor[1]) ** 2 + (pz - anchor[2]) ** 2)
    return (gap - (term.targets[:, 0] + anchor[3]))[:, None]


def pair_residual(structure: RobotStructure, params, term: Term, points=None) -> jax.Array:
    """Known distances of the point method: |mean_A - mean_B| - L per pair, (n_pairs,).
    ``points``: the term's terminal points (n_configs, 3), when already computed."""
    if not term.pairs:
        return jnp.zeros(0)
    coords = (
        terminal_points(structure, params, term)
        if points is None
        else (points[:, 0], points[:, 1], points[:, 2])
    )
    means = _group_means(term, coords)
    rows = []
    for (a, b), length in zip(term.pairs, term.lengths, strict=True):
        gap = jnp.sqrt(sum((m[a] - m[b]) ** 2 for m in means))
        rows.append(gap - length)
    return jnp.stack(rows)


def weighted_rows(structure: RobotStructure, params, unknowns, term: Term, model=None) -> jax.Array:
    """The term's weighted residual rows, flat: configurations first, then known distances
    (weighted by the term's mean weight: they are measurements of the same kind).
    ``model``: as in `term_residual`."""
    if model is None:
        model = term_models(structure, params, [term])[0]
    residual = term_residual(structure, params, unknowns, term, model)
    rows = (term.weight[:, None] * residual).reshape(-1)
    if not term.pairs:
        return rows
    # The mean over the configurations that count (a rejected outlier has weight 0).
    mean_weight = jnp.sum(term.weight) / jnp.maximum(jnp.sum(term.weight > 0), 1)
    pair = mean_weight * _pair_weights(term) * pair_residual(structure, params, term, model)
    return jnp.concatenate([rows, pair])


def _pair_weights(term: Term) -> jax.Array:
    """Per known distance, 1 / sqrt(1/n_a + 1/n_b): the data alone determine the gap between
    two fitted points (group means of n_a and n_b configurations) to noise x sqrt(1/n_a +
    1/n_b), and a caliper-checked artefact is known better than that, so its row weighs as
    much as the data that fit the two points."""
    # Effective counts (sum w^2)^2 / sum w^4 of the weighted means: n at equal weights.
    w2 = term.weight**2
    counts = _group_sums(term, w2) ** 2 / jnp.maximum(_group_sums(term, w2**2), 1e-300)
    return jnp.stack([1.0 / jnp.sqrt(1.0 / counts[a] + 1.0 / counts[b]) for a, b in term.pairs])


def configuration_sizes(structure: RobotStructure, params, unknowns, term: Term):
    """Per configuration, the size of its residual (unweighted): the position error norm, the
    absolute plane distance, the distance to its point's mean, the absolute length error; and
    for pose data the orientation error angle (else None)."""
    r = term_residual(structure, params, unknowns, term)
    if term.method == POSE:
        return jnp.linalg.norm(r[:, :3], axis=1), jnp.linalg.norm(r[:, 3:], axis=1)
    return jnp.linalg.norm(r, axis=1), None


# ----------------------------------------------------------------------------- builders


def _as_joints(joints, n_joints: int, what: str) -> jax.Array:
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 2 or joints.shape[1] != n_joints:
        raise ValueError(
            f"{what}: joint readings have shape {joints.shape}; expected (n_configs, {n_joints})"
        )
    if not np.all(np.isfinite(joints)):
        raise ValueError(f"{what}: joint readings contain NaN or inf; remove those rows")
    return device_array(joints)


def _weights(weight, n: int) -> jax.Array:
    if not isinstance(weight, jax.Array):  # host values: built on the host, compiling nothing
        weight = np.asarray(weight, dtype=np.float64)
        weight = device_array(np.full(n, weight) if weight.ndim == 0 else weight)
    weight = jnp.asarray(weight, dtype=jnp.float64)
    if weight.ndim == 0:
        weight = jnp.full(n, weight)
    if weight.shape != (n,):
        raise ValueError(
            f"weights have shape {weight.shape}; give a scalar or one per configuration"
        )
    return weight


def _tool_indices(robot: Robot, tools, n: int, what: str) -> jax.Array:
    """Per-configuration tool indices from names or indices (None: the first tool)."""
    if tools is None:
        return device_array(np.zeros(n, dtype=np.int32))
    tools = np.asarray(tools)
    if tools.shape != (n,):
        raise ValueError(f"{what}: give one tool per configuration ({n}), not {tools.shape}")
    if tools.dtype.kind in "iu":
        index = tools.astype(np.int64)
        if np.any((index < 0) | (index >= robot.structure.n_tools)):
            raise ValueError(f"{what}: tool index out of range 0..{robot.structure.n_tools - 1}")
    else:
        index = np.array([robot.structure.tool_index(None if t == "" else str(t)) for t in tools])
    return device_array(index, dtype=np.int32)


def _empty_planes():
    return device_array(np.zeros((0, 10)))


def _measured_term(method, robot, joints, targets, width, weight, tools) -> Term:
    joints = _as_joints(joints, robot.n_joints, f"{method} data")
    targets = np.asarray(targets, dtype=np.float64)
    if targets.shape != (joints.shape[0], width):
        raise ValueError(f"{method} data: targets have shape {targets.shape}; need (n, {width})")
    n = joints.shape[0]
    return Term(
        method,
        joints,
        device_array(targets),
        device_array(np.zeros(n, dtype=np.int32)),
        _empty_planes(),
        _weights(weight, n),
        tools=_tool_indices(robot, tools, n, f"{method} data"),
    )


def position_term(robot: Robot, joints, positions, weight: float = 1.0, tools=None) -> Term:
    """Classical calibration data: measured terminal points (n_configs, 3), world frame;
    ``tools``: per configuration the tool measured (names or indices; default the first)."""
    return _measured_term(POSITION, robot, joints, positions, 3, weight, tools)


def pose_term(robot: Robot, joints, poses, weight: float = 1.0, tools=None) -> Term:
    """Classical calibration data: measured poses (n_configs, 6): x, y, z, rotation vector."""
    return _measured_term(POSE, robot, joints, poses, 6, weight, tools)


def distance_term(
    robot: Robot, joints, lengths, anchor, anchor_known: bool = False, weight=1.0, tools=None
) -> Term:
    """Draw-wire / ball-bar data: measured lengths (n_configs,) from the terminal point to an
    anchor, up to an offset; ``anchor`` = (x, y, z, offset): the start, or the known value."""
    lengths = np.asarray(lengths, dtype=np.float64).reshape(-1, 1)
    term = _measured_term(DISTANCE, robot, joints, lengths, 1, weight, tools)
    anchor = np.asarray(anchor, dtype=np.float64)
    if anchor.shape != (4,) or not np.all(np.isfinite(anchor)):
        raise ValueError("distance data: the anchor is x, y, z, offset (four finite numbers)")
    return dataclasses.replace(term, anchor=device_array(anchor), anchor_known=anchor_known)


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
    planes: dict,
    unknown: dict[int, bool] | bool,
    plane_ids=None,
    weight: float = 1.0,
    tools=None,
) -> Term:
    """Planar data (method 1 / method 2, eq. 7-12): each configuration touches a plane.

    Args:
        planes: plane id -> `Plane` (or (unit normal, offset) with n . x = d): the known
            plane, or the initial estimate of an unknown one.
        unknown: per plane id (or for all), whether its coefficients are identified (method 2)
            or known (method 1).
        plane_ids: per configuration, its plane id (default: all on plane 0).
    """
    joints = _as_joints(joints, robot.n_joints, "plane data")
    n = joints.shape[0]
    if plane_ids is None:
        plane_ids = np.zeros(n, dtype=np.int64)
    labels, label_ids = _dense_labels(plane_ids, "plane data")
    missing = [p for p in label_ids if p not in planes]
    if missing:
        raise ValueError(
            f"plane data: no coefficients for plane {missing[0]}; give one --plane per plane id"
        )
    rows, charts = [], []
    for p in label_ids:
        plane = Plane.coerce(planes[p])
        rows.append(plane.row())
        is_unknown = unknown if isinstance(unknown, bool) else unknown.get(p, False)
        charts.append(plane.chart(is_unknown))
    return Term(
        PLANE,
        joints,
        device_array(np.zeros((n, 0))),
        device_array(labels),
        device_array(np.stack(rows)),
        _weights(weight, n),
        tools=_tool_indices(robot, tools, n, "plane data"),
        n_labels=len(label_ids),
        label_ids=label_ids,
        charts=tuple(charts),
    )


def _point_term_arrays(joints, point_ids, weight, tools, distances) -> Term:
    labels, label_ids = _dense_labels(point_ids, "point data")
    counts = np.bincount(labels, minlength=len(label_ids))
    lonely = [label_ids[i] for i in np.flatnonzero(counts < 2)]
    if lonely:
        raise ValueError(
            f"point data: point id {lonely[0]} has a single configuration; each point needs "
            "at least two configurations reaching it"
        )
    n = joints.shape[0]
    size = n // len(label_ids)
    contiguous = np.array_equal(labels, np.repeat(np.arange(len(label_ids)), size))
    pairs, lengths = [], []
    for (a, b), length in (distances or {}).items():
        for p in (a, b):
            if p not in label_ids:
                raise ValueError(
                    f"--distance names point {p}, which the point data do not have; its ids "
                    f"are {', '.join(str(i) for i in label_ids[:20])}"
                )
        if a == b:
            raise ValueError(f"--distance {a},{b}: a distance needs two different points")
        if not (np.isfinite(length) and length > 0):
            raise ValueError(f"--distance {a},{b},{length}: the length must be positive")
        pairs.append((label_ids.index(a), label_ids.index(b)))
        lengths.append(float(length))
    return Term(
        POINT,
        device_array(joints),
        device_array(np.zeros((n, 0))),
        device_array(labels),
        _empty_planes(),
        device_array(weight),
        tools=device_array(tools, dtype=np.int32),
        lengths=device_array(np.array(lengths, dtype=np.float64)),
        n_labels=len(label_ids),
        label_ids=label_ids,
        group_size=size if contiguous else 0,
        pairs=tuple(pairs),
    )


def point_term(
    robot: Robot, joints, point_ids, weight: float = 1.0, tools=None, distances=None
) -> Term:
    """Point-method data (reference [7]): configurations sharing an id meet at one point.

    ``distances``: {(id_a, id_b): metres} known distances between points (INTERFACE.md
    section 9), which make the scale identifiable.
    """
    joints = _as_joints(joints, robot.n_joints, "point data")
    n = joints.shape[0]
    return _point_term_arrays(
        np.asarray(joints),
        point_ids,
        np.asarray(_weights(weight, n)),
        np.asarray(_tool_indices(robot, tools, n, "point data")),
        distances,
    )
