"""The calibration methods, in one table: every switch on a method reads it.

A method (the contract's ``--method`` names, INTERFACE.md sections 4, 5, 9) says which data
columns it reads, which kind of residual term it builds (`_measurements`), how to build that
term from a data file and the command-line context (planes, known distances, an anchor), a
*template* term (the method's unknowns and their charts, for a rank analysis before any data
exist), and constraint-satisfying configurations for the nominal robot (for the structural
identifiability of `_identifiability`, eq. 5, and for designs).

A new method is one `Method` entry here and, if its residual is new, one kind in
`_measurements`.
"""

from __future__ import annotations

import dataclasses
import difflib

import numpy as np

from ._host import device_array
from ._measurements import (
    DISTANCE,
    PLANE,
    POINT,
    POSE,
    POSITION,
    Term,
    distance_term,
    plane_term,
    point_term,
    pose_term,
    position_term,
)
from ._planes import Plane
from ._robot import Robot
from ._sampling import (
    generic_plane,
    joints_meeting,
    joints_on_planes,
    random_joints,
    reachable_points,
    terminal_points,
)

# Configurations per common point in synthetic point data (rank analysis).
POINT_GROUP_SIZE = 4


@dataclasses.dataclass(frozen=True)
class Context:
    """What a method needs beyond the data file: planes (id -> `Plane`; known ones, or
    starting values for unknown ones), the number of generic planes to invent when none are
    given, known distances between points {(a, b): metres}, and the distance method's anchor
    (x, y, z, offset) with whether it is known."""

    planes: dict = dataclasses.field(default_factory=dict)
    n_generic_planes: int = 1
    distances: dict = dataclasses.field(default_factory=dict)
    anchor: tuple[float, ...] | None = None
    anchor_known: bool = False


@dataclasses.dataclass(frozen=True)
class Method:
    """One calibration method.

    Attributes:
        name: the ``--method`` name.
        kind: the residual kind of its terms (`_measurements.KINDS`).
        columns: measurement columns after the joints (x, y, z; ...).
        id_column: the integer id column (plane, point), or None.
        id_required: whether a data file must have the id column.
        unknown_planes: for planar methods, whether the planes are identified.
        label: a human name for tables.
    """

    name: str
    kind: str
    columns: tuple[str, ...]
    id_column: str | None = None
    id_required: bool = False
    unknown_planes: bool = False
    label: str = ""

    @property
    def planar(self) -> bool:
        return self.kind == PLANE

    def build_term(self, robot: Robot, dataset, context: Context, weight: float = 1.0) -> Term:
        """The residual term of a loaded data set (`_data.Dataset`)."""
        tools = dataset.tools
        if self.kind == POSITION:
            return position_term(robot, dataset.joints, dataset.targets, weight, tools)
        if self.kind == POSE:
            return pose_term(robot, dataset.joints, dataset.targets, weight, tools)
        if self.kind == POINT:
            return point_term(robot, dataset.joints, dataset.ids, weight, tools, context.distances)
        if self.kind == DISTANCE:
            anchor = context.anchor
            if anchor is None:
                anchor = anchor_start(robot, dataset.joints, dataset.targets[:, 0], tools)
            return distance_term(
                robot, dataset.joints, dataset.targets[:, 0], anchor, context.anchor_known,
                weight, tools,
            )  # fmt: skip
        ids = dataset.ids if dataset.ids is not None else np.zeros(dataset.n_configs, dtype=int)
        planes = context.planes
        if not self.unknown_planes:
            missing = sorted(set(int(i) for i in ids) - set(planes))
            if missing:
                raise ValueError(
                    f"{self.name} needs the coefficients of plane {missing[0]}: pass "
                    f"--plane={missing[0]}:a,b,c (or nx,ny,nz,d)"
                )
            return plane_term(robot, dataset.joints, planes, False, ids, weight, tools)
        fitted = plane_starts(robot, dataset.joints, ids, tools)
        start = {p: planes.get(p, fitted[p]) for p in fitted}
        return plane_term(robot, dataset.joints, start, True, ids, weight, tools)

    def template_term(self, robot: Robot, context: Context, rng, tools=(0,)) -> Term:
        """A term of this method with its unknowns (given or generic planes, the anchor) and
        the given tools; its configurations are placeholders (see `synthetic_term`)."""
        n = max(2, len(tools))
        dummy = np.zeros((n, robot.n_joints))
        tool_rows = np.resize(np.asarray(tools, dtype=np.int32), n)
        if self.kind in (POSITION, POSE):
            width = 3 if self.kind == POSITION else 6
            make = position_term if self.kind == POSITION else pose_term
            return make(robot, dummy, np.zeros((n, width)), 1.0, tool_rows)
        if self.kind == POINT:
            ids = sorted({i for pair in context.distances for i in pair}) or [0]
            ids = ids + [max(ids) + 1] if len(ids) == 1 else ids
            joints = np.zeros((2 * len(ids), robot.n_joints))
            rows = np.repeat(ids, 2)
            return point_term(
                robot, joints, rows, 1.0, np.resize(tool_rows, len(rows)), context.distances
            )
        if self.kind == DISTANCE:
            anchor = context.anchor if context.anchor is not None else generic_anchor(robot, rng)
            return distance_term(
                robot, dummy, np.zeros(n), anchor, context.anchor_known, 1.0, tool_rows
            )
        planes = context.planes or {
            p: Plane.coerce(generic_plane(robot, rng)) for p in range(context.n_generic_planes)
        }
        ids = sorted(planes)
        joints = np.zeros((len(ids), robot.n_joints))
        return plane_term(
            robot, joints, planes, self.unknown_planes, ids, 1.0, np.resize(tool_rows, len(ids))
        )


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("position", POSITION, ("x", "y", "z"), label="classical (position)"),
        Method("pose", POSE, ("x", "y", "z", "wx", "wy", "wz"), label="classical (pose)"),
        Method("point", POINT, (), id_column="point", id_required=True, label="point method [7]"),
        Method("plane-known", PLANE, (), id_column="plane", label="method 1 (known plane)"),
        Method(
            "plane-unknown",
            PLANE,
            (),
            id_column="plane",
            unknown_planes=True,
            label="method 2 (unknown plane)",
        ),
        Method("distance", DISTANCE, ("length",), label="distance (draw wire, ball bar)"),
    )
}
METHOD_NAMES = tuple(METHODS)


def get_method(name: str) -> Method:
    """The method called ``name``; a one-line error with the nearest name otherwise."""
    try:
        return METHODS[name]
    except (KeyError, TypeError):
        close = difflib.get_close_matches(str(name), METHOD_NAMES, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(
            f"unknown method {name!r}{hint}; use one of {', '.join(METHOD_NAMES)}"
        ) from None


def plane_starts(robot: Robot, joints, plane_ids=None, tools=None) -> dict[int, Plane]:
    """Initial planes for method 2 (eq. 12): nearest plane to the nominal terminal points of
    each plane's configurations."""
    joints = np.asarray(joints, dtype=np.float64)
    plane_ids = np.zeros(len(joints), dtype=int) if plane_ids is None else np.asarray(plane_ids)
    points = terminal_points(robot, joints, tools)
    planes = {}
    for p in np.unique(plane_ids):
        try:
            planes[int(p)] = Plane.fit(points[plane_ids == p])
        except ValueError as err:
            raise ValueError(f"plane {int(p)}: {err}") from None
    return planes


def anchor_start(robot: Robot, joints, lengths, tools=None) -> tuple[float, float, float, float]:
    """A start for the distance method's anchor a and offset o: the point whose distances to
    the nominal terminal points best match the lengths L up to a common offset. |P - a|^2 =
    (L + o)^2 is linear in (a, o, k = o^2 - |a|^2): 2 P . a + 2 L o + k = |P|^2 - L^2, solved by
    least squares with k free; ``tools``: per-configuration tool indices."""
    points = terminal_points(robot, joints, tools)
    lengths = np.asarray(lengths, dtype=np.float64)
    # |P - a|^2 = (L + o)^2  <=>  2 P.a + 2 L o + k = |P|^2 - L^2, with k = o^2 - |a|^2.
    a_mat = np.column_stack([2 * points, 2 * lengths, np.ones(len(lengths))])
    rhs = np.sum(points**2, axis=1) - lengths**2
    solution, *_ = np.linalg.lstsq(a_mat, rhs, rcond=None)
    anchor, offset = solution[:3], solution[3]
    if not np.all(np.isfinite(solution)):
        anchor, offset = np.median(points, axis=0), 0.0
    return (float(anchor[0]), float(anchor[1]), float(anchor[2]), float(offset))


def generic_anchor(robot: Robot, rng) -> tuple[float, float, float, float]:
    """A generic anchor for a rank analysis: a reachable point moved off the arm."""
    centre = np.median(terminal_points(robot, random_joints(robot, 256, rng, margin=0.05)), axis=0)
    return (float(centre[0]) + 0.3, float(centre[1]) - 0.2, float(centre[2]) + 0.1, 0.05)


def _tools_of(like: Term, n: int) -> np.ndarray:
    """Per synthetic configuration, a tool of ``like`` in turn (the tools its data use)."""
    used = np.unique(np.asarray(like.tools))
    return np.resize(used, n).astype(np.int32)


def analysis_configs(robot: Robot) -> int:
    """Default number of random configurations for a rank analysis: ample rows."""
    return max(60, 2 * (robot.structure.n_params + 6))


def synthetic_term(robot: Robot, like: Term, n_configs: int, rng: np.random.Generator) -> Term:
    """A term of the same kind, planes, tools and known distances as ``like``, at random
    configurations that satisfy its constraint for ``robot`` (planes truly touched, groups
    truly meeting): the configurations of a structural rank analysis."""
    # Weights do not change the rank; keep the term's overall weight for the conditioning.
    weight = float(np.mean(np.asarray(like.weight)))
    tools = _tools_of(like, n_configs)
    if like.method in (POSITION, POSE, DISTANCE):
        joints = random_joints(robot, n_configs, rng)
        rows = like.rows_per_config
        return dataclasses.replace(
            like,
            joints=device_array(joints),
            targets=device_array(np.zeros((n_configs, rows))),
            labels=device_array(np.zeros(n_configs, dtype=np.int32)),
            weight=device_array(np.full(n_configs, weight)),
            tools=device_array(tools),
        )
    if like.method == PLANE:
        planes = np.asarray(like.planes)
        plane_index = np.arange(n_configs) % like.n_labels
        joints = joints_on_planes(
            robot, planes[:, :3], planes[:, 3], n_configs, rng, plane_index, tools=tools
        )
        return dataclasses.replace(
            like,
            joints=device_array(joints),
            targets=device_array(np.zeros((n_configs, 0))),
            labels=device_array(plane_index, dtype=np.int32),
            weight=device_array(np.full(n_configs, weight)),
            tools=device_array(tools),
        )
    if like.method == POINT:
        n_groups = max(3, n_configs // POINT_GROUP_SIZE, 2 * len(like.pairs) + 1)
        targets = reachable_points(robot, n_groups, rng)
        tools = _tools_of(like, n_groups * POINT_GROUP_SIZE)
        joints, ids = joints_meeting(robot, targets, POINT_GROUP_SIZE, rng, tools=tools)
        # Known distances between synthetic points: the same number of pairs, each pair's
        # length its actual distance (W does not depend on the lengths themselves).
        distances = {
            (2 * k, 2 * k + 1): float(np.linalg.norm(targets[2 * k] - targets[2 * k + 1]))
            for k in range(len(like.pairs))
        }
        return point_term(robot, joints, ids, weight, tools, distances)
    raise ValueError(f"unknown term kind {like.method!r}")
