"""A plain NumPy direct geometric model, written from INTERFACE.md section 1 only.

Independent of jaxcal's code: 4x4 homogeneous matrices multiplied in the order the contract
states them, parameters looked up by name (a missing beta, k, gamma or b is 0), one
configuration at a time. Used as the reference the JAX kinematics and the columns of the
observation matrix are compared with.

    world -> 0:   Rot(z, theta0) Trans(z, r0)
    j-1 -> j:     Rot(y, beta_j) Rot(x, alpha_j) Trans(x, d_j) Rot(z, theta_j) Trans(z, r_j)
                  revolute: theta_j += (1 + k_j) q_j;  prismatic: r_j += (1 + k_j) q_j
    n -> n+1:     Rot(z, gamma) Trans(z, b) Rot(x, alpha) Trans(x, d) Rot(z, theta) Trans(z, r)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

_AXES = {"x": 0, "y": 1, "z": 2}


def rot(axis: str, angle: float) -> np.ndarray:
    """Homogeneous rotation about a frame axis."""
    c, s = math.cos(angle), math.sin(angle)
    t = np.eye(4)
    if axis == "x":
        t[1:3, 1:3] = [[c, -s], [s, c]]
    elif axis == "y":
        t[0, 0], t[0, 2], t[2, 0], t[2, 2] = c, s, -s, c
    elif axis == "z":
        t[0:2, 0:2] = [[c, -s], [s, c]]
    else:
        raise ValueError(axis)
    return t


def trans(axis: str, length: float) -> np.ndarray:
    """Homogeneous translation along a frame axis."""
    t = np.eye(4)
    t[_AXES[axis], 3] = length
    return t


def factors(values: Mapping[str, float], joint_types: Sequence[str], q) -> list:
    """The chain's elementary factors, in order, for one configuration q (n,).

    Each entry is ``(names, kind, axis, value)``: ``names`` is a tuple of (parameter name,
    d value / d parameter) pairs (joint readings appear as ``q{j}``), ``kind`` is ``"rot"``
    or ``"trans"`` and ``axis`` the frame axis it acts along. ``("frame", j)`` marks the end
    of frame j, ``("frame-mid", j)`` the point after ``Trans(x, d_j)``.
    """
    v = dict(values)
    n = len(joint_types)
    q = np.asarray(q, dtype=np.float64)
    if "base.x" in v:  # the general base: Trans(xyz) Rz(yaw) Ry(pitch) Rx(roll)
        out = [((("base.x", 1.0),), "trans", "x", v["base.x"])]
        out += [((("base.y", 1.0),), "trans", "y", v["base.y"])]
        out += [((("base.z", 1.0),), "trans", "z", v["base.z"])]
        out += [((("base.yaw", 1.0),), "rot", "z", v["base.yaw"])]
        out += [((("base.pitch", 1.0),), "rot", "y", v["base.pitch"])]
        out += [((("base.roll", 1.0),), "rot", "x", v["base.roll"]), ("frame", 0)]
    else:
        out = [
            ((("theta0", 1.0),), "rot", "z", v["theta0"]),
            ((("r0", 1.0),), "trans", "z", v["r0"]),
            ("frame", 0),
        ]
    for j in range(1, n + 1):
        gain = 1.0 + v.get(f"k{j}", 0.0)
        qj = float(q[j - 1])
        theta, r = v[f"theta{j}"], v[f"r{j}"]
        theta_names = [(f"theta{j}", 1.0)]
        r_names = [(f"r{j}", 1.0)]
        if joint_types[j - 1] == "prismatic":
            r = r + gain * qj
            r_names += [(f"k{j}", qj), (f"q{j}", gain)]
        elif joint_types[j - 1] == "revolute":
            theta = theta + gain * qj
            theta_names += [(f"k{j}", qj), (f"q{j}", gain)]
        else:
            raise ValueError(joint_types[j - 1])
        out += [
            (((f"beta{j}", 1.0),), "rot", "y", v.get(f"beta{j}", 0.0)),
            (((f"alpha{j}", 1.0),), "rot", "x", v[f"alpha{j}"]),
            (((f"d{j}", 1.0),), "trans", "x", v[f"d{j}"]),
            ("frame-mid", j),
            (tuple(theta_names), "rot", "z", theta),
            (tuple(r_names), "trans", "z", r),
            ("frame", j),
        ]
    t = n + 1
    out += [
        (((f"gamma{t}", 1.0),), "rot", "z", v.get(f"gamma{t}", 0.0)),
        (((f"b{t}", 1.0),), "trans", "z", v.get(f"b{t}", 0.0)),
        (((f"alpha{t}", 1.0),), "rot", "x", v[f"alpha{t}"]),
        (((f"d{t}", 1.0),), "trans", "x", v[f"d{t}"]),
        ("frame-mid", t),
        (((f"theta{t}", 1.0),), "rot", "z", v[f"theta{t}"]),
        (((f"r{t}", 1.0),), "trans", "z", v[f"r{t}"]),
        ("frame", t),
    ]
    return out


def _walk(values, joint_types, q):
    """Multiply the factors out; yield (entry, world transform before the entry)."""
    t = np.eye(4)
    for entry in factors(values, joint_types, q):
        yield entry, t
        if entry[0] in ("frame", "frame-mid"):
            continue
        _, kind, axis, value = entry
        t = t @ (rot(axis, value) if kind == "rot" else trans(axis, value))


def base_frame(v) -> np.ndarray:
    """World -> frame 0: the general base Trans(xyz) Rz(yaw) Ry(pitch) Rx(roll) where
    ``v`` has base.x, ..., else the KK base Rot(z, theta0) Trans(z, r0)."""
    if "base.x" in v:
        t = trans("x", v["base.x"]) @ trans("y", v["base.y"]) @ trans("z", v["base.z"])
        return t @ rot("z", v["base.yaw"]) @ rot("y", v["base.pitch"]) @ rot("x", v["base.roll"])
    return rot("z", v["theta0"]) @ trans("z", v["r0"])


def dgm_one(values, joint_types, q) -> np.ndarray:
    """World-to-tool 4x4 transform for one configuration, the contract's product verbatim."""
    v = dict(values)
    q = np.asarray(q, dtype=np.float64)
    t = base_frame(v)
    for j, jtype in enumerate(joint_types, start=1):
        gain = 1.0 + v.get(f"k{j}", 0.0)
        theta, r = v[f"theta{j}"], v[f"r{j}"]
        if jtype == "revolute":
            theta += gain * q[j - 1]
        else:
            r += gain * q[j - 1]
        t = (
            t
            @ rot("y", v.get(f"beta{j}", 0.0))
            @ rot("x", v[f"alpha{j}"])
            @ trans("x", v[f"d{j}"])
            @ rot("z", theta)
            @ trans("z", r)
        )
    return t @ tool_frame(v, len(joint_types) + 1)


def tool_frame(v, e: int) -> np.ndarray:
    """Frame n -> tool frame e = n+1: an xyz/rpy tool Trans(x, y, z) Rz(yaw) Ry(pitch)
    Rx(roll) where ``v`` has roll{e} (jaxcal's extension of section 7), else the
    contract's Rot(z, gamma) Trans(z, b) Rot(x, alpha) Trans(x, d) Rot(z, theta) Trans(z, r)."""
    if f"roll{e}" in v:
        t = trans("x", v[f"x{e}"]) @ trans("y", v[f"y{e}"]) @ trans("z", v[f"z{e}"])
        return t @ rot("z", v[f"yaw{e}"]) @ rot("y", v[f"pitch{e}"]) @ rot("x", v[f"roll{e}"])
    return (
        rot("z", v.get(f"gamma{e}", 0.0))
        @ trans("z", v.get(f"b{e}", 0.0))
        @ rot("x", v[f"alpha{e}"])
        @ trans("x", v[f"d{e}"])
        @ rot("z", v[f"theta{e}"])
        @ trans("z", v[f"r{e}"])
    )


def dgm(values, joint_types, q) -> np.ndarray:
    """World-to-tool transforms, q of shape (..., n) -> (..., 4, 4)."""
    q = np.asarray(q, dtype=np.float64)
    flat = q.reshape(-1, q.shape[-1])
    out = np.stack([dgm_one(values, joint_types, row) for row in flat])
    return out.reshape(q.shape[:-1] + (4, 4))


def frames(values, joint_types, q) -> dict:
    """World transforms of the frames of one configuration.

    Keys: ``j`` (0..n+1) for frame j, ``("mid", j)`` for the intermediate frame of j after
    ``Rot(y, beta_j) Rot(x, alpha_j) Trans(x, d_j)`` (for the tool: after ``... Trans(x, d)``),
    whose z axis is z_j and whose x axis is the direction d_j moves along.
    """
    out = {}
    for entry, before in _walk(values, joint_types, q):
        if entry[0] == "frame":
            out[entry[1]] = before.copy()
        elif entry[0] == "frame-mid":
            out[("mid", entry[1])] = before.copy()
    return out


def position_columns(values, joint_types, q) -> dict[str, np.ndarray]:
    """d P / d(parameter) for one configuration, from the screw of each elementary factor.

    A factor Rot(u, eps) applied in a frame with world axis u and origin o moves the terminal
    point P by u x (P - o) per radian; Trans(u, eps) moves it by u. Returns name -> (6,):
    position rows then world-frame rotation rows (u for a rotation, 0 for a translation).
    Joint readings appear as ``q{j}``.
    """
    entries = list(_walk(values, joint_types, q))
    tool = entries[-1][1]
    p = tool[:3, 3]
    cols: dict[str, np.ndarray] = {}
    for entry, before in entries:
        if entry[0] in ("frame", "frame-mid"):
            continue
        names, kind, axis, _ = entry
        u = before[:3, _AXES[axis]]
        o = before[:3, 3]
        if kind == "rot":
            col = np.concatenate([np.cross(u, p - o), u])
        else:
            col = np.concatenate([u, np.zeros(3)])
        for name, scale in names:
            cols[name] = cols.get(name, 0.0) + scale * col
    return cols


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (angle below pi), by the axis-angle formula."""
    cos = np.clip(0.5 * (np.trace(rotation) - 1.0), -1.0, 1.0)
    angle = math.acos(cos)
    w = 0.5 * np.array(
        [
            rotation[2, 1] - rotation[1, 2],
            rotation[0, 2] - rotation[2, 0],
            rotation[1, 0] - rotation[0, 1],
        ]
    )
    if angle < 1e-12:
        return w
    return w * angle / math.sin(angle)


def rotation_matrix(rotvec) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues' formula)."""
    w = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(w))
    if angle < 1e-300:
        return np.eye(3)
    k = w / angle
    skew = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * skew + (1.0 - math.cos(angle)) * (skew @ skew)
