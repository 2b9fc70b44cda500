"""URDF in, calibrated URDF out (INTERFACE.md section 11).

Reader: the standard library's expat parser (`xml.parsers.expat`), for the kinematic subset of
URDF only (links, joints: type, parent, child, origin, axis, limit, mimic). It gives the byte
offset of every element, which export needs to rewrite the chain's ``<origin>`` elements in
place and leave every other byte of the file as it was (see docs/urdf.md for why not yourdfpy).

Conventions (the URDF specification, ROS wiki "urdf/XML/joint"):

* a joint's ``<origin xyz rpy>`` is parent link -> joint frame,
  ``Trans(xyz) Rz(yaw) Ry(pitch) Rx(roll)`` (fixed-axis roll, pitch, yaw); absent: identity;
* the child link frame is the joint frame moved by the joint value q: ``Rot(a, q)`` about the
  ``<axis xyz>`` a (revolute, continuous) or ``Trans(q a)`` (prismatic), a given in the joint
  frame, default (1, 0, 0). The specification asks for a unit axis; like KDL and Pinocchio we
  normalise it, so a prismatic q is metres along the axis whatever the length of a;
* fixed joints are rigid; floating and planar joints and mimic joints cannot be jaxcal joints.

Import builds Khalil-Kleinfinger frames (INTERFACE.md section 1) on the joint axes of the URDF
at q = 0, so that a jaxcal reading is the URDF reading (z_j along the URDF axis, same zero):

* the world frame is the base link frame; frame 0 is the general ``[base] xyz, rpy`` frame
  (section 7), put on axis 1 (origin at the URDF joint 1 origin, z0 along axis 1, x0
  horizontal), so that alpha1 = d1 = 0 and the base carries the six regular parameters of the
  robot's placement, whatever link is the base;
* for each pair of consecutive axes (j-1, j) whose lines make an angle below 45 degrees
  (``|sin| < BETA_BELOW_SIN``), Hayati's beta (`_beta_transition`): x_{j-1} is the
  perpendicular from the origin of frame j-1 to axis j, so r_{j-1} = 0 and every length is
  bounded by the distances between joint origins, for exactly parallel, slightly tilted and
  anti-parallel axes alike; otherwise the common normal (`_normal_transition`), whose feet
  then lie within the distance between the axes' reference points. 45 degrees is where the
  two parametrisations are equally well conditioned (KK degenerates at parallel axes, Hayati's
  at perpendicular ones);
* the tool is the general tool frame ``gamma, b, alpha, d, theta, r`` (section 1): the tip
  link frame translated by ``point`` (tip link coordinates), with x_n along the common normal
  of axis n and the tool's z axis (gamma = b = 0 nominally).

Export rewrites only the origins of the chain's moving joints: each link L of the chain keeps
its pose C_L relative to the KK frame of its joint (``C_L = F_m(0)^-1 W_L(0)``, m the last
moving joint before L, F_0 the world), so its meshes and inertias follow the calibrated frame:
``W_L'(q) = F_m^cal(q) C_L``. A fixed joint from the tip link to a new link carries the
calibrated terminal frame.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import xml.parsers.expat
from pathlib import Path
from typing import Any

import numpy as np

# Consecutive axes whose lines make an angle with |sin| below this get Hayati's beta
# (45 degrees: see the module docstring).
BETA_BELOW_SIN = math.sqrt(0.5)
# |sin| of the angle below which the tool's z axis counts as parallel to axis n: the tool frame
# has no beta, so an exactly parallel tool (the usual case; printed pi/2 in a URDF is off by
# ~5e-12) is snapped to parallel, which moves it by less than this angle.
PARALLEL_SIN = 1e-9
# A line that passes closer than this to a point passes through it (m).
LENGTH_TOL = 1e-12
# Parameter values are cleaned of rounding noise for reading (0.425, not 0.42500000000000004):
# angles within ANGLE_SNAP of a multiple of pi/2 become that multiple (a URDF's printed
# 1.57079632679 is pi/2 - 4.9e-12), other angles keep SIGNIFICANT digits, and lengths are
# rounded to LENGTH_DECIMALS decimals (a picometre: the feet of common normals move by ~1e-12 m
# under such printed angles). This moves the model by ~1e-11 at most, far less than FK_TOL, and
# the FK check runs on the cleaned, written file.
ANGLE_SNAP = 1e-11
SIGNIFICANT = 15
LENGTH_DECIMALS = 12
# Largest difference allowed between the URDF's and the robot file's forward kinematics (m, rad).
FK_TOL = 1e-9
CHECK_CONFIGS = 200
CHECK_SEED = 0
# A general tool frame whose lengths pass this is refused (m): see `_tool_transition`.
TOOL_LENGTH_LIMIT = 10.0

MOVING_TYPES = ("revolute", "continuous", "prismatic")
URDF_JOINT_TYPES = MOVING_TYPES + ("fixed", "floating", "planar")
DEFAULT_TOOL_LINK = "calibrated_tool"


# ----------------------------------------------------------------------------- rotations


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF's fixed-axis roll, pitch, yaw: ``Rz(yaw) Ry(pitch) Rx(roll)``, 3x3."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_rpy(rotation: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) with ``rotation = Rz(yaw) Ry(pitch) Rx(roll)``.

    Pitch from atan2 (accurate everywhere), yaw from the first column, then roll fitted to
    what ``Rz(yaw) Ry(pitch)`` leaves, so the three reproduce the matrix to rounding even at
    pitch = +-90 degrees, where roll and yaw alone are not determined (yaw = 0 there).
    """
    r = np.asarray(rotation, dtype=np.float64)
    horizontal = math.hypot(r[0, 0], r[1, 0])
    pitch = math.atan2(-r[2, 0], horizontal)
    yaw = math.atan2(r[1, 0], r[0, 0]) if horizontal > 1e-12 else 0.0
    rest = rpy_matrix(0.0, pitch, yaw).T @ r
    roll = math.atan2(rest[2, 1], rest[1, 1])
    return roll, pitch, yaw


def homogeneous(rotation: np.ndarray, position) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = position
    return t


def _axis_rotation(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rodrigues: rotations by ``angles`` (N,) about the unit ``axis``, (N, 3, 3)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    c, s = np.cos(angles)[:, None, None], np.sin(angles)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def rotation_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle of ``a^T b`` for rotation stacks (..., 3, 3), accurate for small angles too
    (atan2 of the skew and symmetric parts, not acos of the trace)."""
    m = np.swapaxes(a, -1, -2) @ b
    skew = np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        axis=-1,
    )
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    return np.arctan2(np.linalg.norm(skew, axis=-1) / 2, (trace - 1) / 2)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _signed_angle(a: np.ndarray, b: np.ndarray, axis: np.ndarray) -> float:
    """Angle of the rotation about ``axis`` taking the direction ``a`` to ``b`` (both
    perpendicular to it, or their projections)."""
    return math.atan2(float(np.cross(a, b) @ axis), float(a @ b))


# ----------------------------------------------------------------------------- XML


@dataclasses.dataclass
class Element:
    """An XML element with its place in the file: ``start`` is the byte offset of its '<',
    ``start_end`` just after its start tag's '>', ``end`` just after the element."""

    tag: str
    attrs: dict[str, str]
    line: int
    start: int
    start_end: int = -1
    end: int = -1
    children: list[Element] = dataclasses.field(default_factory=list)

    def child(self, tag: str) -> Element | None:
        return next((c for c in self.children if c.tag == tag), None)


def _tag_end(data: bytes, start: int) -> int:
    """Offset just after the '>' closing the tag that starts at ``start`` ('>' may appear
    inside quoted attribute values)."""
    quote = None
    for i in range(start + 1, len(data)):
        ch = data[i]
        if quote is not None:
            if ch == quote:
                quote = None
        elif ch in (0x22, 0x27):  # " or '
            quote = ch
        elif ch == 0x3E:  # >
            return i + 1
    raise ValueError("unterminated tag")


def parse_xml(data: bytes, source: str) -> Element:
    """The element tree of ``data`` with byte offsets; malformed XML is a one-line error."""
    parser = xml.parsers.expat.ParserCreate()
    stack: list[Element] = []
    roots: list[Element] = []

    def start(tag, attrs):
        element = Element(tag, attrs, parser.CurrentLineNumber, parser.CurrentByteIndex)
        (stack[-1].children if stack else roots).append(element)
        stack.append(element)

    def end(tag):
        element = stack.pop()
        at = parser.CurrentByteIndex
        if element.start < 0 or at < 0:
            return  # inside an entity expansion: no offsets (export refuses such elements)
        element.start_end = _tag_end(data, element.start)
        # expat reports an empty element's end after its '/>', another's at its '</'
        self_closing = data[element.start_end - 2 : element.start_end] == b"/>"
        element.end = element.start_end if self_closing else _tag_end(data, at)

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as err:
        message = xml.parsers.expat.ErrorString(err.code)
        raise ValueError(
            f"{source}: malformed XML at line {err.lineno}, column {err.offset + 1}: {message}"
        ) from None
    return roots[0]


# ----------------------------------------------------------------------------- URDF model


@dataclasses.dataclass(frozen=True)
class ChainJoint:
    """One joint of the base-to-tip path. ``origin`` is parent link -> joint frame (4x4);
    ``axis`` the unit axis in the joint frame (moving joints); ``limits`` (lower, upper) in
    radians or metres, or None (continuous joints, or no usable ``<limit>``)."""

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray | None
    limits: tuple[float, float] | None
    element: Element

    @property
    def moving(self) -> bool:
        return self.type in MOVING_TYPES

    @property
    def jaxcal_type(self) -> str:
        return "prismatic" if self.type == "prismatic" else "revolute"


@dataclasses.dataclass(frozen=True)
class Chain:
    """The serial path from ``base`` to ``tip``: every joint on it in order, fixed ones too."""

    robot_name: str
    base: str
    tip: str
    joints: tuple[ChainJoint, ...]

    @property
    def moving(self) -> tuple[ChainJoint, ...]:
        return tuple(j for j in self.joints if j.moving)

    @property
    def links(self) -> tuple[str, ...]:
        """Path links, base first."""
        return (self.base,) + tuple(j.child for j in self.joints)

    @property
    def n_joints(self) -> int:
        return len(self.moving)

    def last_moving(self) -> list[int]:
        """Per path link, the number of moving joints before it (0: attached to the world)."""
        out, m = [0], 0
        for joint in self.joints:
            m += joint.moving
            out.append(m)
        return out


@dataclasses.dataclass(frozen=True)
class Urdf:
    """A parsed URDF: its bytes, element tree, links and top-level joints by name."""

    source: str
    data: bytes
    root: Element
    links: dict[str, Element]
    joints: dict[str, Element]

    @property
    def name(self) -> str:
        return self.root.attrs.get("name", "robot")


def read_urdf(path: str | Path) -> Urdf:
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"{path}: URDF file not found; check the path") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a directory; give a URDF file") from None
    except ValueError:
        raise ValueError(f"{path!r}: not a valid file path") from None
    except OSError as err:
        raise ValueError(f"{path}: cannot read URDF file ({err.strerror})") from None
    return parse_urdf(data, str(path))


def parse_urdf(data: bytes, source: str) -> Urdf:
    """The links and top-level joints of a URDF document (``<joint>`` elements inside
    ``<transmission>`` and other tags are not joints)."""
    root = parse_xml(data, source)
    if root.tag != "robot":
        raise ValueError(f"{source}: not a URDF: the root element is <{root.tag}>, not <robot>")
    links: dict[str, Element] = {}
    joints: dict[str, Element] = {}
    for element in root.children:
        if element.tag not in ("link", "joint"):
            continue
        name = element.attrs.get("name")
        if not name:
            raise ValueError(f"{source}: line {element.line}: <{element.tag}> has no name")
        table = links if element.tag == "link" else joints
        if name in table:
            raise ValueError(f"{source}: two <{element.tag}> elements are named {name!r}")
        table[name] = element
    if not links:
        raise ValueError(f"{source}: the URDF has no <link>")
    return Urdf(source, data, root, links, joints)


def _numbers(text: str, count: int, what: str, source: str) -> np.ndarray:
    parts = text.split()
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(
            f"{source}: {what} = {text!r} is not {count} numbers (a xacro file? run xacro first)"
        ) from None
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{source}: {what} = {text!r} must be {count} finite numbers")
    return np.array(values)


def _link_of(element: Element, tag: str, joint: str, source: str) -> str:
    ref = element.child(tag)
    if ref is None or not ref.attrs.get("link"):
        raise ValueError(f'{source}: joint {joint!r} has no <{tag} link="..."/>')
    return ref.attrs["link"]


def _close(name: str, names) -> str:
    close = difflib.get_close_matches(name, list(names), n=3, cutoff=0.5)
    return f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""


def _chain_joint(urdf: Urdf, name: str) -> ChainJoint:
    element, source = urdf.joints[name], urdf.source
    jtype = element.attrs.get("type", "")
    if jtype not in URDF_JOINT_TYPES:
        raise ValueError(
            f"{source}: joint {name!r} has type {jtype!r}; URDF joints are "
            f"{', '.join(URDF_JOINT_TYPES)}"
        )
    if jtype in ("floating", "planar"):
        raise ValueError(
            f"{source}: joint {name!r} on the chain is {jtype}; a jaxcal chain takes revolute, "
            "continuous, prismatic and fixed joints only"
        )
    if element.child("mimic") is not None and jtype in MOVING_TYPES:
        leader = element.child("mimic").attrs.get("joint", "?")
        raise ValueError(
            f"{source}: joint {name!r} on the chain mimics {leader!r}; jaxcal joints are "
            "independent, so choose a tip link whose path has no mimic joint"
        )
    origin = element.child("origin")
    attrs = origin.attrs if origin is not None else {}
    xyz = _numbers(attrs.get("xyz", "0 0 0"), 3, f"joint {name!r} origin xyz", source)
    rpy = _numbers(attrs.get("rpy", "0 0 0"), 3, f"joint {name!r} origin rpy", source)
    axis = limits = None
    if jtype in MOVING_TYPES:
        axis_element = element.child("axis")
        text = axis_element.attrs.get("xyz", "1 0 0") if axis_element is not None else "1 0 0"
        axis = _numbers(text, 3, f"joint {name!r} axis xyz", source)
        norm = float(np.linalg.norm(axis))
        if norm < 1e-12:
            raise ValueError(
                f"{source}: joint {name!r} has a zero axis ({text!r}); give a direction"
            )
        axis = axis / norm
        limit = element.child("limit")
        if jtype != "continuous" and limit is not None:
            lower = _numbers(limit.attrs.get("lower", "0"), 1, f"joint {name!r} lower", source)
            upper = _numbers(limit.attrs.get("upper", "0"), 1, f"joint {name!r} upper", source)
            if lower[0] < upper[0]:
                limits = (float(lower[0]), float(upper[0]))
    return ChainJoint(
        name=name,
        type=jtype,
        parent=_link_of(element, "parent", name, source),
        child=_link_of(element, "child", name, source),
        origin=homogeneous(rpy_matrix(*rpy), xyz),
        axis=axis,
        limits=limits,
        element=element,
    )


def extract_chain(urdf: Urdf, base: str, tip: str) -> Chain:
    """The serial path from link ``base`` down to link ``tip``: only the path matters, so
    branches off it (fingers, sensors, a world link above the base) are fine."""
    source = urdf.source
    for role, name in (("base", base), ("tip", tip)):
        if name not in urdf.links:
            raise ValueError(
                f"{source}: there is no link {name!r} (the {role} link){_close(name, urdf.links)}"
            )
    if base == tip:
        raise ValueError(f"{source}: base and tip are both {base!r}; give two different links")
    parents: dict[str, list[str]] = {}
    for name, element in urdf.joints.items():
        child = _link_of(element, "child", name, source)
        parents.setdefault(child, []).append(name)

    def walk_up(start: str, stop: str) -> list[str] | None:
        path, link, seen = [], start, {start}
        while link != stop:
            above = parents.get(link, [])
            if not above:
                return None
            if len(above) > 1:
                raise ValueError(
                    f"{source}: link {link!r} is the child of several joints "
                    f"({', '.join(above)}); a URDF must be a tree"
                )
            path.append(above[0])
            link = _link_of(urdf.joints[above[0]], "parent", above[0], source)
            if link in seen:
                raise ValueError(f"{source}: the joints above link {start!r} form a loop")
            seen.add(link)
        return path

    names = walk_up(tip, base)
    if names is None:
        hint = (
            f"; {base!r} is below {tip!r}: swap --base and --tip"
            if walk_up(base, tip) is not None
            else ""
        )
        raise ValueError(f"{source}: tip link {tip!r} is not below base link {base!r}{hint}")
    joints = tuple(_chain_joint(urdf, n) for n in reversed(names))
    chain = Chain(urdf.name, base, tip, joints)
    if chain.n_joints == 0:
        raise ValueError(
            f"{source}: the path from {base!r} to {tip!r} has only fixed joints; nothing moves"
        )
    return chain


def link_poses(chain: Chain, q) -> np.ndarray:
    """Base link -> every path link (base first), (N, links, 4, 4), for joint values ``q``
    of shape (N, n) (moving joints in chain order)."""
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    t = np.broadcast_to(np.eye(4), (q.shape[0], 4, 4)).copy()
    out, k = [t], 0
    for joint in chain.joints:
        t = t @ joint.origin
        if joint.moving:
            motion = np.broadcast_to(np.eye(4), t.shape).copy()
            if joint.type == "prismatic":
                motion[:, :3, 3] = q[:, k, None] * joint.axis
            else:
                motion[:, :3, :3] = _axis_rotation(joint.axis, q[:, k])
            t = t @ motion
            k += 1
        out.append(t)
    return np.stack(out, axis=1)


def tool_pose(chain: Chain, point, q) -> np.ndarray:
    """Base link -> tool frame (the tip link frame translated by ``point``), (N, 4, 4)."""
    return link_poses(chain, q)[:, -1] @ homogeneous(np.eye(3), point)


# ----------------------------------------------------------------------------- KK frames


@dataclasses.dataclass
class _Frame:
    """A frame on a joint axis: origin and x axis (z is the axis direction)."""

    origin: np.ndarray
    x: np.ndarray
    z: np.ndarray


def _place(incoming: _Frame, origin: np.ndarray, x: np.ndarray) -> tuple[float, float]:
    """(theta, r) of Rot(z, theta) Trans(z, r) taking the incoming frame (after Rot(x, alpha)
    Trans(x, d) of its joint) to the frame with ``origin`` and ``x`` on the same axis."""
    return _signed_angle(incoming.x, x, incoming.z), float((origin - incoming.origin) @ incoming.z)


def _closest_sign(v: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``v`` or ``-v``, whichever is nearer ``reference`` (so theta offsets stay within
    +-90 degrees)."""
    return -v if float(v @ reference) < -1e-12 else v


def _beta_transition(incoming: _Frame, point: np.ndarray, u: np.ndarray):
    """Hayati: frame j-1 and (beta, alpha, d) of ``Rot(y, beta) Rot(x, alpha) Trans(x, d)``
    reaching axis j (``point``, ``u``) for consecutive axes less than 45 degrees apart.

    Frame j-1 keeps the incoming origin O (r_{j-1} = 0); x_{j-1} points along the
    perpendicular w from O to axis j (projected off z_{j-1}), so w lies in the x-z plane of
    frame j-1 and equals d Rot(y, beta) x_{j-1}: d = |w| is at most the distance from O to the
    joint origin, beta and alpha are the small tilts of axis j. Exact for any angle below 45
    degrees, parallel or not; anti-parallel axes get alpha near 180 degrees.
    """
    z, origin = incoming.z, incoming.origin
    foot = point + float((origin - point) @ u) * u
    w = foot - origin
    if np.linalg.norm(w) < LENGTH_TOL:
        x = incoming.x
    else:
        x = _closest_sign(_unit(np.cross(np.cross(z, w), z)), incoming.x)
    y = np.cross(z, x)
    ux, uy, uz = float(u @ x), float(u @ y), float(u @ z)
    sign = 1.0 if uz >= 0 else -1.0
    alpha = math.atan2(-uy, sign * math.hypot(ux, uz))
    beta = math.atan2(sign * ux, sign * uz)
    x_after = math.cos(beta) * x - math.sin(beta) * z
    d = float(w @ x_after) if np.linalg.norm(w) >= LENGTH_TOL else 0.0
    frame = _Frame(origin, x, z)
    after = _Frame(origin + d * x_after, x_after, u)
    return frame, (beta, alpha, d), after


def _normal_transition(incoming: _Frame, point: np.ndarray, u: np.ndarray):
    """Khalil-Kleinfinger: frame j-1 on the common normal of axes j-1 and j, and (alpha, d)
    of ``Rot(x, alpha) Trans(x, d)`` reaching axis j. The sign of x_{j-1} is the one nearest
    the incoming x axis; d is then signed."""
    z, start = incoming.z, incoming.origin
    normal = np.cross(z, u)
    normal = normal / np.linalg.norm(normal)
    w0 = start - point
    b, dz, du = float(z @ u), float(z @ w0), float(u @ w0)
    den = 1.0 - b * b
    s, t = (b * du - dz) / den, (du - b * dz) / den
    origin, foot = start + s * z, point + t * u
    x = _closest_sign(normal, incoming.x)
    d = float((foot - origin) @ x)
    alpha = math.atan2(float(np.cross(z, u) @ x), b)
    return _Frame(origin, x, z), (alpha, d), _Frame(foot, x, u)


def _tool_transition(incoming: _Frame, tool: np.ndarray, source: str):
    """Frame n and the general tool frame (gamma, b, alpha, d, theta, r) reaching ``tool``
    (4x4, in the world at q = 0). gamma = b = 0: x_n is the common normal of axis n and the
    tool's z axis, or, when they are parallel (|sin| < PARALLEL_SIN, snapped), the
    perpendicular from frame n's origin to the tool's z axis.

    A tool z axis only slightly tilted from axis n, with the tool point off their common plane,
    has no physical KK tool frame (the tool frame has no beta): its common normal is far away.
    That is refused past TOOL_LENGTH_LIMIT rather than written with kilometre lengths.
    """
    z, p_tool, z_tool, x_tool = incoming.z, tool[:3, 3], tool[:3, 2], tool[:3, 0]
    sin = float(np.linalg.norm(np.cross(z, z_tool)))
    if sin < PARALLEL_SIN:
        origin = incoming.origin
        w = p_tool - origin
        w = w - float(w @ z) * z
        x = incoming.x if np.linalg.norm(w) < LENGTH_TOL else _closest_sign(_unit(w), incoming.x)
        d = float(w @ x) if np.linalg.norm(w) >= LENGTH_TOL else 0.0
        alpha = 0.0 if float(z @ z_tool) > 0 else math.pi
        z_after = z if alpha == 0.0 else -z
        frame, after_origin = _Frame(origin, x, z), origin + d * x
    else:
        frame, (alpha, d), after = _normal_transition(incoming, p_tool, z_tool)
        x, z_after, after_origin = frame.x, z_tool, after.origin
    theta = _signed_angle(x, x_tool, z_after)
    r = float((p_tool - after_origin) @ z_after)
    reach = max(abs(r), abs(d), abs(float((frame.origin - incoming.origin) @ z)))
    if reach > TOOL_LENGTH_LIMIT:
        angle = math.asin(min(sin, 1.0))
        raise ValueError(
            f"{source}: the tip frame's z axis is {angle:.3g} rad from parallel to the last "
            f"joint axis, and the tool point is off their common plane: the KK tool frame "
            f"would need a {reach:.3g} m common normal. Give a tip link (or --point) whose z "
            "axis is parallel to, or clearly tilted from, the last joint axis"
        )
    return frame, (0.0, 0.0, alpha, d, theta, r)


def _base_frame(point: np.ndarray, u: np.ndarray) -> _Frame:
    """Frame 0 on axis 1: origin at the URDF joint 1 origin, z along axis 1, x horizontal (so
    the base pitch is 0, far from the rpy singularity at +-90 degrees), nearest world x."""
    ex, ey = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    h = np.array([-u[1], u[0], 0.0])
    if np.linalg.norm(h) < 1e-9:
        x = _unit(ex - float(ex @ u) * u)
    else:
        x = _unit(h)
        reference = ex if abs(float(x @ ex)) > 1e-12 else ey
        x = _closest_sign(x, reference)
    return _Frame(point.copy(), x, u)


def _clean_angle(value: float) -> float:
    k = round(value / (math.pi / 2))
    if abs(value - k * (math.pi / 2)) < ANGLE_SNAP:
        return k * (math.pi / 2) + 0.0  # + 0.0: no "-0.0" in files
    return float(f"{value:.{SIGNIFICANT}g}")


def _clean_length(value: float) -> float:
    return round(value, LENGTH_DECIMALS) + 0.0


@dataclasses.dataclass(frozen=True)
class Conversion:
    """The KK description of a chain, radians and metres: base (xyz, rpy), per joint a dict
    (beta or None, alpha, d, theta, r), the tool (gamma, b, alpha, d, theta, r)."""

    base_xyz: tuple[float, float, float]
    base_rpy: tuple[float, float, float]
    joints: tuple[dict[str, float | None], ...]
    tool: tuple[float, float, float, float, float, float]


def kk_conversion(chain: Chain, point, source: str) -> Conversion:
    """KK frames on the chain's joint axes at q = 0 (module docstring)."""
    poses = link_poses(chain, np.zeros((1, chain.n_joints)))[0]
    lines = []
    for index, joint in enumerate(chain.joints, start=1):
        if joint.moving:
            pose = poses[index]
            lines.append((pose[:3, 3], _unit(pose[:3, :3] @ joint.axis)))
    tool = poses[-1] @ homogeneous(np.eye(3), point)

    base = _base_frame(*lines[0])
    rotation = np.column_stack([base.x, np.cross(base.z, base.x), base.z])
    incoming = base  # alpha1 = d1 = 0: frame 0 is on axis 1
    joints: list[dict[str, Any]] = [{"beta": None, "alpha": 0.0, "d": 0.0}]
    for p, u in lines[1:]:
        if float(np.linalg.norm(np.cross(incoming.z, u))) < BETA_BELOW_SIN:
            frame, (beta, alpha, d), after = _beta_transition(incoming, p, u)
        else:
            frame, (alpha, d), after = _normal_transition(incoming, p, u)
            beta = None
        joints[-1]["theta"], joints[-1]["r"] = _place(incoming, frame.origin, frame.x)
        joints.append({"beta": beta, "alpha": alpha, "d": d})
        incoming = after
    frame, tool_values = _tool_transition(incoming, tool, source)
    joints[-1]["theta"], joints[-1]["r"] = _place(incoming, frame.origin, frame.x)

    for values in joints:
        for key in ("beta", "alpha", "theta"):
            if values[key] is not None:
                values[key] = _clean_angle(values[key])
        values["d"], values["r"] = _clean_length(values["d"]), _clean_length(values["r"])
    gamma, b, alpha, d, theta, r = tool_values
    return Conversion(
        base_xyz=tuple(_clean_length(v) for v in base.origin),
        base_rpy=tuple(_clean_angle(v) for v in matrix_rpy(rotation)),
        joints=tuple(joints),
        tool=(
            _clean_angle(gamma),
            _clean_length(b),
            _clean_angle(alpha),
            _clean_length(d),
            _clean_angle(theta),
            _clean_length(r),
        ),
    )


# ----------------------------------------------------------------------------- import


def robot_document(
    chain: Chain, point, angle_unit: str = "rad", source_name: str = "robot.urdf"
) -> dict:
    """The robot file (as a TOML document dict) of the chain: general base, one KK joint per
    moving joint (beta written where used, ``parallel = false`` elsewhere), ``qmin``/``qmax``
    from the URDF limits, a general tool frame, and the ``[urdf]`` table (without the FK
    check, which `import_urdf` adds)."""
    if angle_unit not in ("rad", "deg"):
        raise ValueError(f"angle unit must be 'rad' or 'deg', not {angle_unit!r}")
    unit = math.degrees if angle_unit == "deg" else float
    conv = kk_conversion(chain, np.asarray(point, dtype=np.float64), source_name)
    joints = []
    for joint, values in zip(chain.moving, conv.joints, strict=True):
        entry: dict[str, Any] = {"type": joint.jaxcal_type}
        if values["beta"] is None:
            entry["parallel"] = False
        else:
            entry["beta"] = unit(values["beta"])
        entry.update(
            alpha=unit(values["alpha"]), d=values["d"], theta=unit(values["theta"]), r=values["r"]
        )
        if joint.limits is not None:
            to_file = unit if joint.type != "prismatic" else float
            entry["qmin"], entry["qmax"] = (to_file(v) for v in joint.limits)
        joints.append(entry)
    gamma, b, alpha, d, theta, r = conv.tool
    return {
        "name": chain.robot_name,
        "angle_unit": angle_unit,
        "gains": False,
        "base": {"xyz": list(conv.base_xyz), "rpy": [unit(v) for v in conv.base_rpy]},
        "joint": joints,
        "tool": {
            "gamma": unit(gamma),
            "b": b,
            "alpha": unit(alpha),
            "d": d,
            "theta": unit(theta),
            "r": r,
        },
        "urdf": {
            "source": source_name,
            "robot": chain.robot_name,
            "base_link": chain.base,
            "tip_link": chain.tip,
            "point": [float(v) for v in point],
            "joints": [j.name for j in chain.moving],
            "links": list(chain.links),
        },
    }


def check_configurations(robot, n_configs: int = CHECK_CONFIGS, seed: int = CHECK_SEED):
    """The zero configuration and ``n_configs`` uniform draws within the robot's joint ranges
    (defaults where the URDF gives none: continuous joints), (n_configs + 1, n)."""
    low, high = robot.joint_bounds()
    rng = np.random.default_rng(seed)
    q = rng.uniform(low, high, size=(n_configs, robot.n_joints))
    return np.vstack([np.zeros((1, robot.n_joints)), q])


def refuse_fk_difference(source: str, position: float, angle: float, reference: str) -> None:
    """A ValueError when a forward-kinematics check found more than FK_TOL."""
    if not (position <= FK_TOL and angle <= FK_TOL):
        raise ValueError(
            f"{source}: the robot file's FK differs from {reference} by {position:.3g} m / "
            f"{angle:.3g} rad (limit {FK_TOL:g} m / rad); please report this as a jaxcal bug"
        )


def fk_difference(chain: Chain, point, robot, q) -> tuple[float, float]:
    """Largest (terminal point distance m, tool orientation angle rad) between the URDF's
    tool frame and the robot's `jaxcal.dgm` over the configurations ``q``."""
    from ._kinematics import dgm

    urdf = tool_pose(chain, point, q)
    ours = np.asarray(dgm(robot, q))
    position = np.linalg.norm(urdf[:, :3, 3] - ours[:, :3, 3], axis=-1)
    angle = rotation_angle(urdf[:, :3, :3], ours[:, :3, :3])
    return float(position.max()), float(angle.max())


def _chain_parameters(robot) -> dict[str, float]:
    """Base and joint parameters by name (radians, metres): what the URDF decides; the tool
    is left out, so a robot file may add or change tools between import and export."""
    n_tool = sum(len(t.parameter_kinds()) for t in robot.structure.tools)
    names = robot.parameter_names[: robot.structure.n_params - n_tool]
    values = robot.as_dict()
    return {name: values[name] for name in names}


@dataclasses.dataclass(frozen=True)
class ImportResult:
    robot: Any  # jaxcal.Robot, with the [urdf] table in robot.info.tables
    chain: Chain
    point_error: float
    orientation_error: float
    n_configs: int

    @property
    def beta_joints(self) -> list[int]:
        return [j + 1 for j, on in enumerate(self.robot.structure.has_beta) if on]


def import_urdf(
    path: str | Path, base: str, tip: str, point=(0.0, 0.0, 0.0), angle_unit: str = "rad"
) -> ImportResult:
    """The chain of a URDF from link ``base`` to link ``tip`` as a jaxcal robot.

    The robot file's forward kinematics (as written and read back, in its angle unit) is
    compared with the URDF's at the zero configuration and CHECK_CONFIGS random ones within
    the joint limits, on the terminal point and the tool frame orientation; a difference over
    FK_TOL (1e-9 m / rad) is refused. The result is recorded in the ``[urdf]`` table.
    """
    import tomllib

    from ._robot_io import robot_from_dict, robot_to_toml

    urdf = read_urdf(path)
    chain = extract_chain(urdf, base, tip)
    point = [float(v) for v in point]
    doc = robot_document(chain, point, angle_unit, Path(path).name)
    robot = robot_from_dict(doc, source=str(path))
    written = robot_from_dict(tomllib.loads(robot_to_toml(robot)), source=str(path))
    q = check_configurations(written)
    position, angle = fk_difference(chain, point, written, q)
    refuse_fk_difference(str(path), position, angle, "the URDF's")
    table = dict(written.info.tables["urdf"])
    table.update(
        check_configs=int(q.shape[0]),
        max_point_difference_m=position,
        max_orientation_difference_rad=angle,
        nominal=_chain_parameters(written),
    )
    tables = dict(written.info.tables, urdf=table)
    return ImportResult(written.with_info(tables=tables), chain, position, angle, int(q.shape[0]))


# ----------------------------------------------------------------------------- export


def _format(values) -> str:
    # shortest text that reads back to the same double; rounding noise below 1e-15 dropped
    return " ".join(repr(float(v) if abs(v) >= 1e-15 else 0.0) for v in values)


_ATTRIBUTE = re.compile(rb"""\s+([^\s=/>]+)\s*=\s*(?:"([^"]*)"|'([^']*)')""")


def _attribute_edit(data: bytes, element: Element, values: dict[str, str]) -> list:
    """Edits (start, end, new bytes) setting attributes of ``element``'s start tag: existing
    values are replaced in place (quotes, order and spacing kept), missing ones appended.
    The attributes are matched in order from the tag name on, so a name inside another
    attribute's value is never taken for an attribute."""
    tag = data[element.start : element.start_end]
    spans = {}
    for match in _ATTRIBUTE.finditer(tag):
        group = 2 if match.group(2) is not None else 3
        spans[match.group(1).decode()] = (match.start(group), match.end(group))
    edits, missing = [], []
    for name, value in values.items():
        if name in spans:
            begin, end = spans[name]
            edits.append((element.start + begin, element.start + end, value.encode()))
        else:
            missing.append(f' {name}="{value}"')
    if missing:
        close = element.start_end - (2 if tag.endswith(b"/>") else 1)
        edits.append((close, close, "".join(missing).encode()))
    return edits


def _newline(data: bytes) -> bytes:
    return b"\r\n" if b"\r\n" in data else b"\n"


def _indent_of(data: bytes, offset: int) -> bytes:
    """The whitespace between the start of ``offset``'s line and ``offset``."""
    line_start = data.rfind(b"\n", 0, offset) + 1
    head = data[line_start:offset]
    return head if head.strip() == b"" else b""


def _escape(text: str) -> str:
    return (
        text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")
    )


@dataclasses.dataclass(frozen=True)
class ExportResult:
    data: bytes
    gains: dict[str, float]  # joint name -> k (only for robots with gains)
    tool_links: tuple[str, ...]
    rewritten: tuple[str, ...]  # joints whose <origin> was rewritten
    position_error: float
    orientation_error: float
    n_configs: int


def _urdf_table(robot, source: str) -> dict:
    table = robot.info.tables.get("urdf")
    if not isinstance(table, dict):
        raise ValueError(
            f"{source}: the robot file has no [urdf] table; export needs a robot imported with "
            "jaxcal import-urdf (and calibrated from it)"
        )
    for key, kind in (("base_link", str), ("tip_link", str), ("joints", list), ("links", list)):
        if not isinstance(table.get(key), kind):
            raise ValueError(f"{source}: [urdf].{key} is missing or not a {kind.__name__}")
    return table


def _check_match(robot, nominal, chain: Chain, table: dict, source: str, urdf_source: str):
    """Refuse a URDF whose chain (names, joint types, geometry) is not the imported one."""
    names = [j.name for j in chain.moving]
    if names != list(table["joints"]) or list(chain.links) != list(table["links"]):
        theirs = ", ".join(table["joints"])
        raise ValueError(
            f"{urdf_source}: its chain {chain.base} -> {chain.tip} ({', '.join(names)}) does not "
            f"match the one {source} was imported from ({theirs}); give the original URDF"
        )
    s, n = robot.structure, nominal.structure
    if s.joint_types != n.joint_types or s.has_beta != n.has_beta or s.base != n.base:
        raise ValueError(
            f"{source}: its joint types, beta parameters or base form differ from a fresh "
            f"import of {urdf_source}; export needs the structure import-urdf wrote"
        )
    stored = table.get("nominal")
    if isinstance(stored, dict):
        fresh = nominal.as_dict()
        for key, value in stored.items():
            if key in fresh and isinstance(value, int | float):
                diff = abs(fresh[key] - float(value))
                if not diff <= FK_TOL:
                    raise ValueError(
                        f"{urdf_source}: its geometry is not the one {source} was imported from "
                        f"({key} differs by {diff:.3g}); give the original URDF"
                    )


def export_urdf(robot, urdf: Urdf, tool_link: str = DEFAULT_TOOL_LINK, source: str = "robot"):
    """The URDF ``urdf`` with the chain of the calibrated ``robot`` (its ``[urdf]`` table) on
    the calibrated geometry, and a fixed joint ``{tool_link}_joint`` from the tip link to a new
    link ``tool_link`` at the calibrated terminal frame (one per tool: ``{tool_link}_{name}``
    when the robot has several).

    Only the ``<origin>`` elements of the chain's moving joints change (attribute values
    rewritten in place, an ``<origin>`` added where a joint had none), and the new link and
    joint are inserted before ``</robot>``; every other byte is kept. Gain errors k_j cannot
    be held by a URDF: the geometry is exported with k = 0 and the gains returned.

    The result is parsed again and its FK (base link to every chain link and to the tool
    links) compared with the calibrated frames at the zero configuration and CHECK_CONFIGS
    random ones; a difference over FK_TOL is refused.
    """
    from ._kinematics import link_frames
    from ._robot_io import robot_from_dict

    table = _urdf_table(robot, source)
    data = urdf.data
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise ValueError(f"{urdf.source}: UTF-16 URDF; export edits UTF-8 (or ASCII) files")
    chain = extract_chain(urdf, table["base_link"], table["tip_link"])
    point = table.get("point", [0.0, 0.0, 0.0])
    numbers = isinstance(point, list) and all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in point
    )
    if not (numbers and len(point) == 3):
        raise ValueError(f"{source}: [urdf].point must be a list of three numbers")
    point = [float(v) for v in point]
    doc = robot_document(chain, point, "rad", Path(urdf.source).name)
    nominal = robot_from_dict(doc, source=urdf.source)
    _check_match(robot, nominal, chain, table, source, urdf.source)

    geometry = robot
    gains: dict[str, float] = {}
    if robot.structure.gains:
        values = np.asarray(robot.params).copy()
        for j, joint in enumerate(chain.moving, start=1):
            k = robot.structure.index[f"k{j}"]
            gains[joint.name] = float(values[k])
            values[k] = 0.0
        geometry = robot.with_params(values)

    tools = robot.structure.tool_names
    tool_links = (tool_link,) if len(tools) == 1 else tuple(f"{tool_link}_{name}" for name in tools)
    for name in tool_links:
        if name in urdf.links or f"{name}_joint" in urdf.joints:
            raise ValueError(
                f"{urdf.source}: it already has a link {name!r} or joint {name + '_joint'!r}; "
                "pass --tool-link with another name"
            )

    zero = np.zeros((1, chain.n_joints))
    frames_nominal = np.asarray(link_frames(nominal, zero))[0]
    frames_cal = np.asarray(link_frames(geometry, zero))[0]
    poses = link_poses(chain, zero)[0]
    stage = chain.last_moving()

    def joint_frame(frames, m):  # F_m, with F_0 the world: links before joint 1 stay put
        return np.eye(4) if m == 0 else frames[m]

    offsets = [
        np.linalg.inv(joint_frame(frames_nominal, m)) @ w for m, w in zip(stage, poses, strict=True)
    ]
    new_pose = {
        link: joint_frame(frames_cal, m) @ c
        for link, m, c in zip(chain.links, stage, offsets, strict=True)
    }

    edits, rewritten = [], []
    newline = _newline(data)
    for joint in chain.moving:
        origin = np.linalg.inv(new_pose[joint.parent]) @ new_pose[joint.child]
        values = {"xyz": _format(origin[:3, 3]), "rpy": _format(matrix_rpy(origin[:3, :3]))}
        element = joint.element.child("origin")
        if element is not None and element.start_end > 0:
            edits += _attribute_edit(data, element, values)
        elif element is None and joint.element.start_end > 0:
            first = joint.element.children[0] if joint.element.children else None
            indent = _indent_of(data, first.start) if first is not None else b""
            text = f'<origin xyz="{values["xyz"]}" rpy="{values["rpy"]}"/>'.encode()
            at = joint.element.start_end
            edits.append((at, at, newline + indent + text))
        else:
            raise ValueError(f"{urdf.source}: cannot locate joint {joint.name!r} in the file")
        rewritten.append(joint.name)

    # The new link and joint go just before </robot>, indented like the file's own elements.
    root_end = data.rfind(b"</", 0, urdf.root.end)
    line_start = data.rfind(b"\n", 0, root_end) + 1
    own_line = data[line_start:root_end].strip() == b""
    at = line_start if own_line else root_end
    first = next((c for c in urdf.root.children if c.start >= 0), None)
    indent = (_indent_of(data, first.start) if first is not None else b"") or b"  "
    # "--" may not appear inside an XML comment
    label = _escape(Path(source).name).replace("--", "- -")
    lines = [(0, f"<!-- jaxcal export-urdf: calibrated terminal frame of {label} -->")]
    tip = _escape(chain.tip)
    for k, name in enumerate(tool_links):
        frame = np.asarray(link_frames(geometry, zero, tool=k))[0, -1]
        origin = np.linalg.inv(new_pose[chain.tip]) @ frame
        xyz, rpy = _format(origin[:3, 3]), _format(matrix_rpy(origin[:3, :3]))
        lines += [
            (0, f'<link name="{_escape(name)}"/>'),
            (0, f'<joint name="{_escape(name)}_joint" type="fixed">'),
            (1, f'<parent link="{tip}"/>'),
            (1, f'<child link="{_escape(name)}"/>'),
            (1, f'<origin xyz="{xyz}" rpy="{rpy}"/>'),
            (0, "</joint>"),
        ]
    block = b"".join(indent * (1 + level) + text.encode() + newline for level, text in lines)
    if not own_line:
        block = newline + block
    edits.append((at, at, block))

    out = bytearray()
    last = 0
    for begin, end, text in sorted(edits, key=lambda e: (e[0], e[1])):
        out += data[last:begin] + text
        last = end
    out += data[last:]
    result = bytes(out)

    position, angle, n_configs = _check_export(
        result, urdf.source, chain, geometry, offsets, stage, tool_links
    )
    return ExportResult(result, gains, tool_links, tuple(rewritten), position, angle, n_configs)


def _check_export(data, source, chain, robot, offsets, stage, tool_links):
    """FK of the exported URDF against the calibrated frames, every chain link and tool."""
    from ._kinematics import link_frames

    exported = parse_urdf(data, source)
    q = check_configurations(robot)
    frames = np.asarray(link_frames(robot, q))
    position = angle = 0.0

    def compare(a, b):
        nonlocal position, angle
        distance = np.linalg.norm(a[..., :3, 3] - b[..., :3, 3], axis=-1)
        position = max(position, float(distance.max()))
        angle = max(angle, float(rotation_angle(a[..., :3, :3], b[..., :3, :3]).max()))

    poses = link_poses(extract_chain(exported, chain.base, chain.tip), q)
    for i, (m, c) in enumerate(zip(stage, offsets, strict=True)):
        expected = c if m == 0 else frames[:, m] @ c
        compare(poses[:, i], expected)
    for k, name in enumerate(tool_links):
        tool = link_poses(extract_chain(exported, chain.base, name), q)[:, -1]
        compare(tool, np.asarray(link_frames(robot, q, tool=k))[:, -1])
    if not (position <= FK_TOL and angle <= FK_TOL):
        raise ValueError(
            f"{source}: the exported URDF's FK differs from the calibrated robot's by "
            f"{position:.3g} m / {angle:.3g} rad (limit {FK_TOL:g} m / rad); please report "
            "this as a jaxcal bug"
        )
    return position, angle, int(q.shape[0])
