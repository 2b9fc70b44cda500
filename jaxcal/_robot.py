"""Robot model in Khalil-Kleinfinger notation (INTERFACE.md sections 1, 3 and 7).

A robot is an immutable pytree: its *structure* (joint types, which frames carry beta, whether
joints have gain errors, the base and tool forms) is static and hashable, so it decides shapes
and is baked into compiled code; its *parameters* are one float64 `jax.Array` in the contract's
order, so they can be differentiated, vmapped and traced. What only describes the robot (its
name, the angle unit of its file, its joint ranges, a prior, the URDF it came from) is
`RobotInfo`: it rides along with the robot but is neither hashed nor traced, so renaming a robot
or changing its joint ranges never recompiles anything.

Parameter order (INTERFACE.md sections 3 and 7)::

    base: theta0, r0                      (or base.x, base.y, base.z, base.roll, base.pitch,
                                           base.yaw for a general [base] xyz / rpy frame)
    for j = 1..n: [beta_j], alpha_j, d_j, theta_j, r_j, [k_j]
    each tool (j = n+1): [gamma_j, b_j], alpha_j, d_j, theta_j, r_j   (a frame tool)
                         x_j, y_j, z_j                                (a point tool)
    named tools ([[tool]] tables) suffix their names: alpha7.probe, x7.smr1, ...

All angles are radians internally; the file's angle unit is kept only for writing back.

The chain itself is described once, here, as a *factor program* (`RobotStructure.chain_factors`
and `tool_factors`): every elementary factor Rot(axis, .) or Trans(axis, .) of eq. (1) in order,
with the index of the parameter it takes and, for the joint variable, the joint and its gain.
The kinematics only executes that program, so a new base or tool form is one entry here.
"""

from __future__ import annotations

import dataclasses
import math
import re
from functools import cached_property
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

REVOLUTE = "revolute"
PRISMATIC = "prismatic"
JOINT_TYPES = (REVOLUTE, PRISMATIC)

# Base forms: Khalil-Kleinfinger's Rot(z, theta0) Trans(z, r0), or a general frame
# Trans(x, y, z) Rot(z, yaw) Rot(y, pitch) Rot(x, roll) (INTERFACE.md section 7).
BASE_KK = "kk"
BASE_FRAME = "frame"
BASE_KINDS = (BASE_KK, BASE_FRAME)

# Tool forms: the KK tool frame (alpha, d, theta, r), the general one that adds (gamma, b)
# first, a point (x, y, z) in frame n, and a frame given as xyz / rpy in frame n
# (Trans(x, y, z) Rot(z, yaw) Rot(y, pitch) Rot(x, roll), as the general base: regular
# everywhere, an extension of INTERFACE.md section 7 for pose data).
TOOL_FRAME = "frame"
TOOL_GENERAL = "general"
TOOL_POINT = "point"
TOOL_XYZRPY = "xyzrpy"
TOOL_KINDS = (TOOL_FRAME, TOOL_GENERAL, TOOL_POINT, TOOL_XYZRPY)

TOOL_NAME = re.compile(r"^[A-Za-z0-9_-]+$")

# Parameter kinds that are angles (converted with the file's angle unit), lengths (metres) and
# gains (dimensionless).
ANGLE_KINDS = frozenset({"theta", "alpha", "beta", "gamma", "roll", "pitch", "yaw"})
LENGTH_KINDS = frozenset({"d", "r", "b", "x", "y", "z"})
GAIN_KINDS = frozenset({"k"})

# Default joint ranges used when a file gives none: a full turn for revolute joints, and a
# modest stroke for prismatic ones (metres).
DEFAULT_REVOLUTE_RANGE = (-math.pi, math.pi)
DEFAULT_PRISMATIC_RANGE = (0.0, 0.5)

# One elementary factor of the chain: ("rot" | "trans", frame axis 0/1/2, parameter index,
# joint index (0-based) or None, gain parameter index or None). The joint variable factor's
# value is param + (1 + k) q.
Factor = tuple[str, int, int, "int | None", "int | None"]


@dataclasses.dataclass(frozen=True)
class ToolSpec:
    """The static form of one tool: its name ("" for the file's single unnamed [tool]) and
    kind (``"frame"``, ``"general"`` or ``"point"``)."""

    name: str = ""
    kind: str = TOOL_FRAME

    def __post_init__(self):
        if self.kind not in TOOL_KINDS:
            raise ValueError(f"unknown tool kind {self.kind!r}; use one of {TOOL_KINDS}")
        if self.name and not TOOL_NAME.match(self.name):
            raise ValueError(
                f"tool name {self.name!r} is not valid; use letters, digits, '_' and '-'"
            )

    def parameter_kinds(self) -> tuple[str, ...]:
        if self.kind == TOOL_POINT:
            return ("x", "y", "z")
        if self.kind == TOOL_XYZRPY:
            return ("x", "y", "z", "roll", "pitch", "yaw")
        head = ("gamma", "b") if self.kind == TOOL_GENERAL else ()
        return head + ("alpha", "d", "theta", "r")


@dataclasses.dataclass(frozen=True)
class RobotStructure:
    """The static part of a robot: only what decides shapes and code paths.

    Attributes:
        joint_types: ``"revolute"`` or ``"prismatic"`` for joints 1..n.
        has_beta: whether frame j (1..n) carries Hayati's beta parameter (axis j parallel to
            axis j-1 in the nominal model, or forced by the file).
        gains: whether every joint has a gain-error parameter k_j.
        general_tool: shorthand for a single unnamed tool with (gamma, b); ignored when
            ``tools`` is given.
        base: ``"kk"`` (theta0, r0) or ``"frame"`` (xyz / rpy).
        tools: the tools, in file order (default: one unnamed tool).
    """

    joint_types: tuple[str, ...]
    has_beta: tuple[bool, ...]
    gains: bool = False
    general_tool: bool = False
    base: str = BASE_KK
    tools: tuple[ToolSpec, ...] = ()

    def __post_init__(self):
        if any(t not in JOINT_TYPES for t in self.joint_types):
            bad = [t for t in self.joint_types if t not in JOINT_TYPES]
            raise ValueError(f"unknown joint type {bad[0]!r}: use 'revolute' or 'prismatic'")
        if len(self.has_beta) != len(self.joint_types):
            raise ValueError("has_beta must have one entry per joint")
        if self.base not in BASE_KINDS:
            raise ValueError(f"unknown base form {self.base!r}; use one of {BASE_KINDS}")
        if not self.tools:
            kind = TOOL_GENERAL if self.general_tool else TOOL_FRAME
            object.__setattr__(self, "tools", (ToolSpec("", kind),))
        object.__setattr__(self, "tools", tuple(self.tools))
        object.__setattr__(self, "general_tool", self.tools[0].kind == TOOL_GENERAL)
        names = [t.name for t in self.tools]
        if len(self.tools) > 1 and not all(names):
            raise ValueError("with several tools every tool needs a name")
        if len(set(names)) != len(names):
            dup = next(n for n in names if names.count(n) > 1)
            raise ValueError(f"tool name {dup!r} appears twice; give each tool its own name")

    @property
    def n_joints(self) -> int:
        return len(self.joint_types)

    @property
    def n_tools(self) -> int:
        return len(self.tools)

    @property
    def tool_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.tools)

    def tool_index(self, tool) -> int:
        """Index of a tool given by name or index (None: the first tool)."""
        if tool is None:
            return 0
        if isinstance(tool, int | np.integer) and not isinstance(tool, bool):
            if 0 <= tool < self.n_tools:
                return int(tool)
            raise ValueError(f"tool index {tool} is out of range; the robot has {self.n_tools}")
        if tool in self.tool_names:
            return self.tool_names.index(tool)
        known = ", ".join(repr(n) for n in self.tool_names)
        raise ValueError(f"the robot has no tool {tool!r}; its tools are {known}")

    @cached_property
    def _layout(self):
        """(names, chain factors, frame ends, tool factors): the factor program, once."""
        names: list[str] = []

        def add(name: str) -> int:
            names.append(name)
            return len(names) - 1

        chain: list[Factor] = []
        ends: list[int] = []
        if self.base == BASE_KK:
            chain += [("rot", 2, add("theta0"), None, None), ("trans", 2, add("r0"), None, None)]
        else:
            x, y, z = add("base.x"), add("base.y"), add("base.z")
            roll, pitch, yaw = add("base.roll"), add("base.pitch"), add("base.yaw")
            chain += [
                ("trans", 0, x, None, None),
                ("trans", 1, y, None, None),
                ("trans", 2, z, None, None),
                ("rot", 2, yaw, None, None),
                ("rot", 1, pitch, None, None),
                ("rot", 0, roll, None, None),
            ]
        ends.append(len(chain) - 1)
        for j in range(1, self.n_joints + 1):
            beta = add(f"beta{j}") if self.has_beta[j - 1] else None
            alpha, d, theta, r = (add(f"{k}{j}") for k in ("alpha", "d", "theta", "r"))
            gain = add(f"k{j}") if self.gains else None
            if beta is not None:
                chain.append(("rot", 1, beta, None, None))
            revolute = self.joint_types[j - 1] == REVOLUTE
            chain += [
                ("rot", 0, alpha, None, None),
                ("trans", 0, d, None, None),
                ("rot", 2, theta, j - 1 if revolute else None, gain if revolute else None),
                ("trans", 2, r, None if revolute else j - 1, None if revolute else gain),
            ]
            ends.append(len(chain) - 1)
        t = self.n_joints + 1
        tools = []
        for tool in self.tools:
            suffix = f".{tool.name}" if tool.name else ""
            idx = {k: add(f"{k}{t}{suffix}") for k in tool.parameter_kinds()}
            if tool.kind in (TOOL_POINT, TOOL_XYZRPY):
                factors = [("trans", a, idx[k], None, None) for a, k in enumerate("xyz")]
                if tool.kind == TOOL_XYZRPY:
                    factors += [
                        ("rot", 2, idx["yaw"], None, None),
                        ("rot", 1, idx["pitch"], None, None),
                        ("rot", 0, idx["roll"], None, None),
                    ]
            else:
                factors = []
                if tool.kind == TOOL_GENERAL:
                    factors += [
                        ("rot", 2, idx["gamma"], None, None),
                        ("trans", 2, idx["b"], None, None),
                    ]
                factors += [
                    ("rot", 0, idx["alpha"], None, None),
                    ("trans", 0, idx["d"], None, None),
                    ("rot", 2, idx["theta"], None, None),
                    ("trans", 2, idx["r"], None, None),
                ]
            tools.append(tuple(factors))
        return tuple(names), tuple(chain), tuple(ends), tuple(tools)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """Parameter names in the contract's default order (INTERFACE.md sections 3, 7)."""
        return self._layout[0]

    @property
    def chain_factors(self) -> tuple[Factor, ...]:
        """Base and joint factors up to frame n, in order."""
        return self._layout[1]

    @property
    def frame_ends(self) -> tuple[int, ...]:
        """Index in `chain_factors` of the last factor of frames 0..n."""
        return self._layout[2]

    @property
    def tool_factors(self) -> tuple[tuple[Factor, ...], ...]:
        """Per tool, the factors from frame n to its frame n+1."""
        return self._layout[3]

    @property
    def n_params(self) -> int:
        return len(self.parameter_names)

    @cached_property
    def index(self) -> dict[str, int]:
        """Name -> position in the parameter vector."""
        return {name: i for i, name in enumerate(self.parameter_names)}

    @cached_property
    def kinds(self) -> tuple[str, ...]:
        """Per parameter its kind: 'theta', 'd', 'x', 'roll', 'k', ..."""
        return tuple(parameter_kind(n) for n in self.parameter_names)

    @cached_property
    def angle_mask(self) -> np.ndarray:
        """True where a parameter is an angle (radians inside, the file's unit outside)."""
        return np.array([k in ANGLE_KINDS for k in self.kinds])

    @cached_property
    def length_mask(self) -> np.ndarray:
        """True where a parameter is a length (metres)."""
        return np.array([k in LENGTH_KINDS for k in self.kinds])

    @cached_property
    def gain_mask(self) -> np.ndarray:
        return np.array([k in GAIN_KINDS for k in self.kinds])

    @cached_property
    def revolute_mask(self) -> np.ndarray:
        return np.array([t == REVOLUTE for t in self.joint_types])


def parameter_kind(name: str) -> str:
    """'alpha3' -> 'alpha'; 'theta0' -> 'theta'; 'x7.smr1' -> 'x'; 'base.roll' -> 'roll';
    'plane0.a' -> 'plane'."""
    if name.startswith("base."):
        return name[5:]
    head = name.split(".", 1)[0]
    return head.rstrip("0123456789")


def default_range(joint_type: str) -> tuple[float, float]:
    return DEFAULT_REVOLUTE_RANGE if joint_type == REVOLUTE else DEFAULT_PRISMATIC_RANGE


@dataclasses.dataclass(frozen=True)
class RobotInfo:
    """What describes a robot without deciding its code: never hashed or traced.

    Attributes:
        name: human-readable robot name.
        angle_unit: the unit angles are written back in (``"deg"`` or ``"rad"``).
        joint_ranges: (low, high) reading range per joint, radians or metres (the file's
            ``qmin``/``qmax``, or a default where the file gives none).
        ranges_given: per joint, whether the file gave its range (then readings outside it
            are refused; defaults only guide random configurations).
        prior: the robot file's ``[prior]`` table, radians and metres: ``length``, ``angle``,
            ``gain`` and per-parameter sigmas, by name.
        tables: other tables kept verbatim through reading and writing (``urdf``).
    """

    name: str = "robot"
    angle_unit: str = "rad"
    joint_ranges: tuple[tuple[float, float], ...] = ()
    ranges_given: tuple[bool, ...] = ()
    prior: dict[str, float] = dataclasses.field(default_factory=dict)
    tables: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.angle_unit not in ("deg", "rad"):
            raise ValueError(f"angle_unit must be 'deg' or 'rad', not {self.angle_unit!r}")

    def for_structure(self, structure: RobotStructure) -> RobotInfo:
        """This info with joint ranges completed (defaults) for ``structure``'s joints."""
        n = structure.n_joints
        ranges = tuple(self.joint_ranges)
        given = tuple(self.ranges_given)
        if len(ranges) != n:
            if ranges:
                raise ValueError(f"joint_ranges has {len(ranges)} entries for {n} joints")
            ranges = tuple(default_range(t) for t in structure.joint_types)
            given = (False,) * n
        if len(given) != n:
            given = (True,) * n
        return dataclasses.replace(self, joint_ranges=ranges, ranges_given=given)


class _Unhashed:
    """A box that every other box equals: `RobotInfo` rides in a robot's pytree metadata
    without taking part in jit's cache keys (renaming a robot must not recompile). A robot
    built *inside* a traced function therefore carries the info of the call that was traced;
    set it again with `Robot.with_info` where that matters."""

    __slots__ = ("value",)

    def __init__(self, value):
        self.value = value

    def __eq__(self, other):
        return isinstance(other, _Unhashed)

    def __hash__(self):
        return 0


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Robot:
    """A robot: static structure plus a float64 parameter vector (radians, metres).

    A pytree whose only leaf is ``params``, so ``jax.jit``, ``jax.vmap`` and ``jax.grad`` see
    the geometry as data and the structure as part of the compiled program; ``info`` (name,
    units, joint ranges, prior) is carried along, unhashed.
    """

    structure: RobotStructure
    params: jax.Array
    info: RobotInfo = None  # type: ignore[assignment]

    def __post_init__(self):
        info = self.info if self.info is not None else RobotInfo()
        if len(info.joint_ranges) != self.structure.n_joints or len(info.ranges_given) != len(
            info.joint_ranges
        ):
            info = info.for_structure(self.structure)
        object.__setattr__(self, "info", info)

    def tree_flatten(self):
        return (self.params,), (self.structure, _Unhashed(self.info))

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        structure, info = aux
        return cls(structure, leaves[0], info.value)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return self.structure.parameter_names

    @property
    def n_joints(self) -> int:
        return self.structure.n_joints

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def joint_ranges(self) -> tuple[tuple[float, float], ...]:
        return self.info.joint_ranges

    @property
    def angle_unit(self) -> str:
        return self.info.angle_unit

    def joint_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) reading arrays over the joints."""
        ranges = np.asarray(self.joint_ranges, dtype=np.float64).reshape(-1, 2)
        return ranges[:, 0].copy(), ranges[:, 1].copy()

    def with_params(self, params) -> Robot:
        """The same structure and info with other parameter values."""
        return Robot(self.structure, jnp.asarray(params, dtype=jnp.float64), self.info)

    def with_info(self, **changes) -> Robot:
        """The same robot with some `RobotInfo` fields replaced (name, joint_ranges, ...)."""
        if "joint_ranges" in changes and "ranges_given" not in changes:
            changes["ranges_given"] = (True,) * len(changes["joint_ranges"])
        return Robot(self.structure, self.params, dataclasses.replace(self.info, **changes))

    def param(self, name: str) -> float:
        """One parameter's value (radians or metres), as a Python float."""
        try:
            return float(self.params[self.structure.index[name]])
        except KeyError:
            raise ValueError(
                f"robot has no parameter {name!r}; its parameters are "
                f"{', '.join(self.parameter_names)}"
            ) from None

    def as_dict(self) -> dict[str, float]:
        """Name -> value, radians and metres."""
        values = np.asarray(self.params)
        return {n: float(v) for n, v in zip(self.parameter_names, values, strict=True)}


def axes_parallel(alpha: float, beta: float = 0.0, tol: float = 1e-9) -> bool:
    """Whether z_j is parallel to z_{j-1} for a frame Rot(y, beta) Rot(x, alpha) ...

    The direction of z_j in frame j-1 is Rot(y, beta) Rot(x, alpha) e_z, parallel to e_z only
    when alpha and beta are multiples of pi.
    """
    return abs(math.sin(alpha)) < tol and abs(math.sin(beta)) < tol


def _tool_point(kind: str, values: dict[str, float]) -> np.ndarray:
    """A tool's terminal point in frame n from its parameters (INTERFACE.md section 1):
    Rz(gamma) Tz(b) Rx(alpha) Tx(d) Rz(theta) Tz(r) puts the origin at
    Rz(gamma) ([0, 0, b] + [d, -sin(alpha) r, cos(alpha) r])."""
    if kind in (TOOL_POINT, TOOL_XYZRPY):
        return np.array([values["x"], values["y"], values["z"]])
    alpha, d, r = values["alpha"], values["d"], values["r"]
    gamma, b = values.get("gamma", 0.0), values.get("b", 0.0)
    local = np.array([d, -math.sin(alpha) * r, math.cos(alpha) * r + b])
    c, s = math.cos(gamma), math.sin(gamma)
    return np.array([c * local[0] - s * local[1], s * local[0] + c * local[1], local[2]])


def _tool_values(robot: Robot, k: int) -> dict[str, float]:
    structure = robot.structure
    values = np.asarray(robot.params)
    return {
        kind: float(values[factor_index])
        for kind, factor_index in zip(
            structure.tools[k].parameter_kinds(), _tool_indices(structure, k), strict=True
        )
    }


def _tool_indices(structure: RobotStructure, k: int) -> list[int]:
    """Parameter indices of tool k, in its kind's parameter order."""
    t = structure.n_joints + 1
    tool = structure.tools[k]
    suffix = f".{tool.name}" if tool.name else ""
    return [structure.index[f"{kind}{t}{suffix}"] for kind in tool.parameter_kinds()]


# The KK base (theta0, r0 and joint 1's beta, alpha, d, theta, r) moves frame 1 rigidly in
# every direction only where joint 1's axis stands off z0 or at an angle to it: with the axis
# on z0 (alpha1 = beta1 = 0, d1 = 0, the usual convention) theta0 and theta1 are one rotation
# and nothing moves the axis sideways, and with the axis BASE_LEVER_TOL from that, a sideways
# millimetre needs angles of 1 mm / lever. Measured on the IRB 120 with its base frame at
# identity in a tracker frame 0.9 m off: 0.70 mm RMS left (0.13 mm with the general base).
BASE_LEVER_TOL = 1e-2  # m: smallest singular value of the base's rigid motions (rad x 1 m)


def rotation_4x4(axis: int, angle: float) -> np.ndarray:
    """Homogeneous rotation about frame axis 0, 1, 2 (x, y, z), NumPy (host code)."""
    c, s = math.cos(angle), math.sin(angle)
    out = np.eye(4)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[i, i], out[i, j], out[j, i], out[j, j] = c, -s, s, c
    return out


def translation_4x4(axis: int, length: float) -> np.ndarray:
    """Homogeneous translation along frame axis 0, 1, 2 (x, y, z), NumPy (host code)."""
    out = np.eye(4)
    out[axis, 3] = length
    return out


def _kk_frame_one(v) -> np.ndarray:
    """World to frame 1 at q1 = 0 (4 x 4) of a KK base: Rz(theta0) Tz(r0) [Ry(beta1)]
    Rx(alpha1) Tx(d1) Rz(theta1) Tz(r1), values ``v`` by those names (beta1 optional)."""
    rot, trans = rotation_4x4, translation_4x4
    return (
        rot(2, v["theta0"]) @ trans(2, v["r0"]) @ rot(1, v.get("beta1", 0.0))
        @ rot(0, v["alpha1"]) @ trans(0, v["d1"]) @ rot(2, v["theta1"]) @ trans(2, v["r1"])
    )  # fmt: skip


def kk_base_lever(robot: Robot) -> float:
    """How well a KK base moves frame 1 in every rigid direction: the sixth singular value of
    the spatial twists (rotation in rad, translation in m) that its parameters theta0, r0,
    beta1, alpha1, d1, theta1, r1 give frame 1 (central differences). 0 when joint 1's axis
    lies on z0; about d1 when the axes are parallel d1 apart. inf for a general base."""
    structure = robot.structure
    if structure.base != BASE_KK:
        return math.inf
    names = ["theta0", "r0", "beta1", "alpha1", "d1", "theta1", "r1"]
    names = [n for n in names if n in structure.index]
    params = np.asarray(robot.params)  # host values: no eager device indexing (`_host`)
    return _rigid_lever(_kk_frame_one, {n: float(params[structure.index[n]]) for n in names})


def _rigid_lever(transform, values: dict[str, float]) -> float:
    """The sixth singular value of the spatial twists (rotation in rad, translation in m)
    that the parameters ``values`` give the frame ``transform(values)`` (4 x 4), by central
    differences: 0 when some rigid motion is out of their reach."""
    frame = transform(values)
    twists, h = [], 1e-6
    for name in values:
        up, down = dict(values), dict(values)
        up[name] += h
        down[name] -= h
        delta = (transform(up) - transform(down)) / (2 * h)
        spin = delta[:3, :3] @ frame[:3, :3].T
        omega = np.array([spin[2, 1], spin[0, 2], spin[1, 0]])
        velocity = delta[:3, 3] - np.cross(omega, frame[:3, 3])
        twists.append(np.concatenate([omega, velocity]))
    singular = np.linalg.svd(np.array(twists).T, compute_uv=False)
    return float(singular[5]) if len(singular) >= 6 else 0.0


# A KK tool frame moves the tool in every rigid direction, with the last joint's theta_n and
# r_n before it, only where the tool's z stands off joint n's axis or at an angle to it: with
# the tool on that axis (alpha = 0, d = 0, the usual flange tool) theta_n, gamma and theta
# are one rotation, r_n, b and r one translation, and nothing tilts the tool about y_n or
# moves it along y_n. Pose data see both. The same rule as the base (BASE_LEVER_TOL).
TOOL_LEVER_TOL = BASE_LEVER_TOL


def _tool_transform(kind: str, v) -> np.ndarray:
    """Frame n to the tool frame (4 x 4) of a KK or general tool, values ``v`` by kind."""
    rot, trans = rotation_4x4, translation_4x4
    head = np.eye(4)
    if kind == TOOL_GENERAL:
        head = rot(2, v["gamma"]) @ trans(2, v["b"])
    return head @ rot(0, v["alpha"]) @ trans(0, v["d"]) @ rot(2, v["theta"]) @ trans(2, v["r"])


def tool_transform(robot: Robot, k: int = 0) -> np.ndarray:
    """Frame n to tool k's frame (4 x 4, host) at the robot's values, any tool form."""
    tool = robot.structure.tools[k]
    v = _tool_values(robot, k)
    if tool.kind in (TOOL_FRAME, TOOL_GENERAL):
        return _tool_transform(tool.kind, v)
    out = translation_4x4(0, v["x"]) @ translation_4x4(1, v["y"]) @ translation_4x4(2, v["z"])
    if tool.kind == TOOL_XYZRPY:
        out = out @ rotation_4x4(2, v["yaw"]) @ rotation_4x4(1, v["pitch"])
        out = out @ rotation_4x4(0, v["roll"])
    return out


def kk_tool_lever(robot: Robot, k: int = 0) -> float:
    """How well tool k's KK frame, with joint n's theta_n and r_n, moves the tool frame in
    every rigid direction: the sixth singular value of the spatial twists those parameters
    give it (central differences), as `kk_base_lever`. 0 with the tool on joint n's axis;
    inf for a point or xyz/rpy tool (a point has no orientation; xyz/rpy is regular)."""
    structure = robot.structure
    tool = structure.tools[k]
    if tool.kind not in (TOOL_FRAME, TOOL_GENERAL):
        return math.inf
    n = structure.n_joints
    params = np.asarray(robot.params)  # host values: no eager device indexing (`_host`)
    values = {
        f"joint.{kind}": float(params[structure.index[f"{kind}{n}"]]) for kind in "theta r".split()
    }
    values.update(_tool_values(robot, k))

    def transform(v) -> np.ndarray:
        joint = rotation_4x4(2, v["joint.theta"]) @ translation_4x4(2, v["joint.r"])
        return joint @ _tool_transform(tool.kind, v)

    return _rigid_lever(transform, values)


def with_xyzrpy_tools(robot: Robot, tools=None) -> Robot:
    """The same robot with tools ``tools`` (indices; default every KK or general tool) given
    as xyz / rpy frames in frame n (`TOOL_XYZRPY`), exactly the same transforms:
    xyz = the tool origin, R = Rz(yaw) Ry(pitch) Rx(roll) (pitch within +-pi/2). The rest
    of the robot, the other tools and the prior table are unchanged."""
    structure = robot.structure
    chosen = {
        k
        for k, t in enumerate(structure.tools)
        if t.kind in (TOOL_FRAME, TOOL_GENERAL) and (tools is None or k in tools)
    }
    if not chosen:
        return robot
    specs = tuple(
        ToolSpec(t.name, TOOL_XYZRPY) if k in chosen else t for k, t in enumerate(structure.tools)
    )
    regular = dataclasses.replace(structure, tools=specs)
    n_chain = structure.n_params - sum(len(t.parameter_kinds()) for t in structure.tools)
    values = list(np.asarray(robot.params)[:n_chain])
    for k, tool in enumerate(structure.tools):
        own = _tool_values(robot, k)
        if k not in chosen:
            values += [own[kind] for kind in tool.parameter_kinds()]
            continue
        t = tool_transform(robot, k)
        r = t[:3, :3]
        pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
        yaw, roll = math.atan2(r[1, 0], r[0, 0]), math.atan2(r[2, 1], r[2, 2])
        values += [v + 0.0 for v in (*t[:3, 3], roll, pitch, yaw)]  # no -0.0 in files
    return Robot(regular, jnp.asarray(np.array(values), dtype=jnp.float64), robot.info)


def with_general_base(robot: Robot) -> Robot:
    """The same robot with a KK base (theta0, r0) written as the general frame (INTERFACE.md
    section 7): xyz = (0, 0, r0), rpy = (0, 0, theta0), exactly the same transform
    (Tz(r0) Rz(theta0) = Rz(theta0) Tz(r0)); joint 1 unchanged. The file's prior entries
    for theta0 and r0 become base.yaw's and base.z's. A general base is returned as is."""
    structure = robot.structure
    if structure.base != BASE_KK:
        return robot
    general = dataclasses.replace(structure, base=BASE_FRAME)
    values = np.asarray(robot.params)
    theta0, r0 = values[structure.index["theta0"]], values[structure.index["r0"]]
    params = np.concatenate([[0.0, 0.0, r0, 0.0, 0.0, theta0], values[2:]])
    renamed = {"theta0": "base.yaw", "r0": "base.z"}
    prior = {renamed.get(k, k): v for k, v in robot.info.prior.items()}
    info = dataclasses.replace(robot.info, prior=prior)
    return Robot(general, jnp.asarray(params, dtype=jnp.float64), info)


def with_point_tools(robot: Robot) -> Robot:
    """The same robot with every tool given as its terminal point (x, y, z in frame n).

    For data that see only the terminal point (position, plane, point, distance), this is
    the regular form of a tool: the polar (alpha, d, r) form is singular near the flange
    axis, and once the rank analysis drops d it cannot bring the point closer to axis n than
    |d| (INTERFACE.md section 7). The frames 0..n and their parameters are unchanged."""
    structure = robot.structure
    if all(t.kind == TOOL_POINT for t in structure.tools):
        return robot
    tools = tuple(ToolSpec(t.name, TOOL_POINT) for t in structure.tools)
    regular = dataclasses.replace(structure, tools=tools)
    n_chain = structure.n_params - sum(len(t.parameter_kinds()) for t in structure.tools)
    values = list(np.asarray(robot.params)[:n_chain])
    for k, tool in enumerate(structure.tools):
        values += list(_tool_point(tool.kind, _tool_values(robot, k)))
    return Robot(regular, jnp.asarray(np.array(values), dtype=jnp.float64), robot.info)


def point_form_jacobian(robot: Robot) -> np.ndarray:
    """d(`with_point_tools`(robot).params) / d(robot.params), shape (n_regular, n_params).

    The chain's parameters map to themselves; each tool's point p = Rz(gamma) l with
    l = [d, -sin(alpha) r, cos(alpha) r + b] (`_tool_point`) differentiates to
    dp/dd = Rz(gamma) e_x, dp/dr = Rz(gamma) [0, -sin(alpha), cos(alpha)],
    dp/dalpha = Rz(gamma) [0, -cos(alpha) r, -sin(alpha) r], dp/db = e_z,
    dp/dgamma = e_z x p, and dp/dtheta = 0 (theta turns the tool about its own origin). So
    for data that see only the terminal point the file form's W is the point form's W times
    this matrix (chain rule), with no second compiled analysis."""
    structure = robot.structure
    n_chain = structure.n_params - sum(len(t.parameter_kinds()) for t in structure.tools)
    rows = n_chain + 3 * len(structure.tools)
    out = np.zeros((rows, structure.n_params))
    out[:n_chain, :n_chain] = np.eye(n_chain)
    for k, tool in enumerate(structure.tools):
        index = _tool_indices(structure, k)
        block = out[n_chain + 3 * k : n_chain + 3 * k + 3]
        if tool.kind in (TOOL_POINT, TOOL_XYZRPY):
            block[:, index[:3]] = np.eye(3)  # roll, pitch, yaw turn the tool about its origin
            continue
        values = _tool_values(robot, k)
        alpha, r, gamma = values["alpha"], values["r"], values.get("gamma", 0.0)
        c, s = math.cos(gamma), math.sin(gamma)
        turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        point = _tool_point(tool.kind, values)
        columns = {
            "d": turn @ np.array([1.0, 0.0, 0.0]),
            "r": turn @ np.array([0.0, -math.sin(alpha), math.cos(alpha)]),
            "alpha": turn @ np.array([0.0, -math.cos(alpha) * r, -math.sin(alpha) * r]),
            "b": np.array([0.0, 0.0, 1.0]),
            "gamma": np.array([-point[1], point[0], 0.0]),
            "theta": np.zeros(3),
        }
        for kind, i in zip(tool.parameter_kinds(), index, strict=True):
            block[:, i] = columns[kind]
    return out


def with_tool_points_of(template: Robot, points: Robot) -> Robot:
    """``template``'s structure (its tool forms) with the chain of ``points`` (a robot from
    `with_point_tools`) and each tool moved to put its origin at ``points``' tool point: the
    polar form's alpha, d, r are solved exactly (theta, gamma and b, which do not move the
    terminal point, keep their values; alpha takes the branch nearest its value)."""
    structure = template.structure
    n_chain = structure.n_params - sum(len(t.parameter_kinds()) for t in structure.tools)
    values = np.asarray(template.params).copy()
    values[:n_chain] = np.asarray(points.params)[:n_chain]
    for k, tool in enumerate(structure.tools):
        target = _tool_point(TOOL_POINT, _tool_values(points, k))
        index = _tool_indices(structure, k)
        if tool.kind in (TOOL_POINT, TOOL_XYZRPY):
            values[index[:3]] = target
            continue
        own = _tool_values(template, k)
        gamma, b = own.get("gamma", 0.0), own.get("b", 0.0)
        c, s = math.cos(gamma), math.sin(gamma)
        local = np.array([c * target[0] + s * target[1], -s * target[0] + c * target[1]])
        qx, qy, qz = local[0], local[1], target[2] - b
        r = math.hypot(qy, qz)
        alpha = math.atan2(-qy, qz)
        # (alpha + pi, -r) is the same point: keep the branch nearest the template's alpha.
        if abs(math.remainder(alpha + math.pi - own["alpha"], 2 * math.pi)) < abs(
            math.remainder(alpha - own["alpha"], 2 * math.pi)
        ):
            alpha, r = alpha + math.pi, -r
        alpha = own["alpha"] + math.remainder(alpha - own["alpha"], 2 * math.pi)
        solved = {"alpha": alpha, "d": qx, "r": r}
        for kind, i in zip(tool.parameter_kinds(), index, strict=True):
            if kind in solved:
                values[i] = solved[kind]
    return Robot(structure, jnp.asarray(values, dtype=jnp.float64), template.info)
