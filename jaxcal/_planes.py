"""Planes: one type from the command line to the residual.

A plane is ``n . x = d`` with a unit normal n and offset d (metres). The paper writes it
``a x + b y + c z + 1 = 0`` (eq. 6), which is the same plane with (a, b, c) = -n / d; that form
cannot hold a plane through the world origin, so an unknown plane is coordinated by a *chart*:

* ``"known"``: no unknowns (method 1); the plane is data.
* ``"abc"``: the paper's (a, b, c), for planes at least `ABC_MIN_DISTANCE` from the origin.
* ``"tilt"``: the normal n0 + t1 e1 + t2 e2 (normalised) and the offset d0 + s, regular for
  planes through or near the origin, where an estimate may have to cross it.
* ``"projected"``: no unknowns; the plane is eliminated in closed form (variable projection):
  for the current robot it is the total-least-squares plane of its own terminal points
  (`tls_plane`), the plane an unknown-plane solve would pick for that robot. It still uses 3
  degrees of freedom of the data. Never chosen for a data file; the robust planar solve
  (`_basin`) refits unknown planes with it.

Inside a `Term` a plane is a row of 10 numbers (unit normal, offset, tangent basis e1, e2): the
traced form. `Plane` is the host form: parsed from ``--plane`` text or a study file, fitted to
points (eq. 12), converted to and from the paper's coefficients.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

CHARTS = ("known", "abc", "tilt", "projected")
# A plane far enough from the world origin is coordinated by the paper's (a, b, c); nearer, by
# the tilt chart, because a x + b y + c z + 1 = 0 cannot pass through the origin.
ABC_MIN_DISTANCE = 0.05
ROW_SIZE = 10


@dataclasses.dataclass(frozen=True)
class Plane:
    """The plane n . x = d (unit normal, offset in metres)."""

    normal: tuple[float, float, float]
    offset: float

    def __post_init__(self):
        normal = np.asarray(self.normal, dtype=np.float64)
        norm = float(np.linalg.norm(normal))
        if normal.shape != (3,) or not math.isfinite(norm) or norm < 1e-12:
            raise ValueError("plane normal is zero or not finite; give a nonzero normal")
        if not math.isfinite(float(self.offset)):
            raise ValueError("plane offset is not finite")
        object.__setattr__(self, "normal", tuple(float(v) for v in normal / norm))
        object.__setattr__(self, "offset", float(self.offset) / norm)

    @classmethod
    def from_abc(cls, a: float, b: float, c: float) -> Plane:
        """The paper's plane a x + b y + c z + 1 = 0 (eq. 6)."""
        coeffs = np.array([a, b, c], dtype=np.float64)
        norm = float(np.linalg.norm(coeffs))
        if not np.all(np.isfinite(coeffs)) or norm < 1e-12:
            raise ValueError(
                f"plane coefficients ({a}, {b}, {c}) are degenerate; give a, b, c not all zero "
                "(a x + b y + c z + 1 = 0), or a unit normal and offset nx,ny,nz,d"
            )
        return cls(tuple(coeffs / norm), -1.0 / norm)

    @classmethod
    def coerce(cls, value) -> Plane:
        """A `Plane` from a Plane or a (normal, offset) pair."""
        if isinstance(value, Plane):
            return value
        normal, offset = value
        return cls(tuple(np.asarray(normal, dtype=np.float64)), float(offset))

    @property
    def normal_array(self) -> np.ndarray:
        return np.array(self.normal)

    def abc(self) -> tuple[float, float, float] | None:
        """The paper's coefficients, or None for a plane through the origin."""
        if abs(self.offset) < 1e-12:
            return None
        return tuple(float(-n / self.offset) for n in self.normal)

    def distance(self, points) -> np.ndarray:
        """Signed distances of points (N, 3) to the plane."""
        return np.asarray(points, dtype=np.float64) @ self.normal_array - self.offset

    def chart(self, unknown: bool) -> str:
        """How the plane's unknowns are coordinated (see the module docstring)."""
        if not unknown:
            return "known"
        return "abc" if abs(self.offset) >= ABC_MIN_DISTANCE else "tilt"

    def row(self) -> np.ndarray:
        """The 10 numbers a Term stores: unit normal, offset, tangent basis e1, e2."""
        normal = self.normal_array
        e1, e2 = tangent_basis(normal)
        return np.concatenate([normal, [self.offset], e1, e2])

    def as_pair(self) -> tuple[np.ndarray, float]:
        return self.normal_array, self.offset

    def to_json(self, plane_id: int, known: bool) -> dict:
        abc = self.abc()
        return {
            "id": plane_id,
            "a": abc[0] if abc else None,
            "b": abc[1] if abc else None,
            "c": abc[2] if abc else None,
            "normal": list(self.normal),
            "offset": self.offset,
            "known": known,
        }

    def describe(self) -> str:
        abc = self.abc()
        if abc:
            return f"a,b,c = {abc[0]!r},{abc[1]!r},{abc[2]!r}"
        n = self.normal
        return f"nx,ny,nz,d = {n[0]!r},{n[1]!r},{n[2]!r},{self.offset!r}"

    @classmethod
    def fit(cls, points) -> Plane:
        """Nearest plane to points: eq. (12) when the plane has the paper's form far from the
        origin, otherwise the orthogonal (total) least-squares plane."""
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
                return cls.from_abc(a, b, c)
        return cls(tuple(normal), offset)


def tangent_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing ``normal`` to a right-handed orthonormal basis."""
    normal = np.asarray(normal, dtype=np.float64)
    normal = normal / np.linalg.norm(normal)
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


def fit_plane_eq12(points) -> tuple[float, float, float]:
    """Initial plane coefficients by eq. (12): least squares of [P] (a, b, c)^T = -1.

    Ill-posed for a plane through the world origin; `Plane.fit` handles that case.
    """
    points = np.asarray(points, dtype=np.float64)
    coeffs, *_ = np.linalg.lstsq(points, -np.ones(points.shape[0]), rcond=None)
    return tuple(float(c) for c in coeffs)


def parse_plane(spec: str, what: str = "--plane") -> Plane:
    """``a,b,c`` (the paper's a x + b y + c z + 1 = 0) or ``nx,ny,nz,d`` (n . x = d)."""
    try:
        values = [float(v) for v in spec.split(",")]
    except ValueError:
        raise ValueError(f"{what} {spec!r} is not a comma-separated list of numbers") from None
    if len(values) not in (3, 4):
        raise ValueError(f"{what} {spec!r} has {len(values)} numbers; give 3 or 4")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} {spec!r} has a non-finite number")
    if len(values) == 3:
        return Plane.from_abc(*values)
    if float(np.linalg.norm(values[:3])) < 1e-12:
        raise ValueError(
            f"{what} {spec!r} has a zero normal; give nx,ny,nz,d with a nonzero normal"
        )
    return Plane(tuple(values[:3]), values[3])


def parse_planes(specs, what: str = "--plane") -> dict[int, Plane]:
    """Several plane specs, each optionally prefixed ``ID:``; without ids they are planes
    0, 1, 2, ... in order."""
    planes: dict[int, Plane] = {}
    for k, spec in enumerate(specs or []):
        plane_id = k
        if ":" in spec:
            head, spec = spec.split(":", 1)
            try:
                plane_id = int(head)
            except ValueError:
                raise ValueError(f"{what} id {head!r} is not an integer") from None
        if plane_id in planes:
            raise ValueError(f"{what} gives plane {plane_id} twice")
        planes[plane_id] = parse_plane(spec, what)
    return planes


# ----------------------------------------------------------------------------- charts (traced)


def chart_unknown_names(plane_id: int, chart: str) -> tuple[str, ...]:
    if chart == "abc":
        return tuple(f"plane{plane_id}.{c}" for c in ("a", "b", "c"))
    if chart == "tilt":
        return tuple(f"plane{plane_id}.{c}" for c in ("tilt1", "tilt2", "offset"))
    return ()


def chart_start(row: np.ndarray, chart: str) -> np.ndarray:
    """Starting unknowns of a plane in its chart: the reference plane itself."""
    if chart == "abc":
        return -np.asarray(row[:3]) / row[3]
    if chart == "tilt":
        return np.zeros(3)
    return np.zeros(0)


def chart_geometry(row, chart: str, unknowns):
    """Unit normal (3,) and offset of a plane at its chart's unknowns (traced; in NumPy when
    both are NumPy arrays, for host-side reports); a projected plane depends on the terminal
    points instead (`tls_plane`)."""
    if chart == "projected":
        raise ValueError("a projected plane is the TLS plane of its points; use tls_plane")
    if chart == "known":
        return row[:3], row[3]
    xp = np if isinstance(row, np.ndarray) and isinstance(unknowns, np.ndarray) else jnp
    if chart == "abc":
        norm = xp.sqrt(xp.sum(unknowns**2))
        return unknowns / norm, -1.0 / norm
    direction = row[:3] + unknowns[0] * row[4:7] + unknowns[1] * row[7:10]
    return direction / xp.sqrt(xp.sum(direction**2)), row[3] + unknowns[2]


def chart_unknowns(row, chart: str, normal, offset):
    """The unknowns of ``chart`` (reference ``row``) that describe the plane n . x = d: the
    inverse of `chart_geometry` (traced). abc: (a, b, c) = -n / d (eq. 6); tilt: with n
    oriented like the reference normal n0, n is proportional to n0 + t1 e1 + t2 e2 for
    t_k = (n . e_k) / (n . n0), and s = d - d0. Known and projected planes have none."""
    if chart == "abc":
        return -normal / offset
    if chart == "tilt":
        flip = jnp.where(normal @ row[:3] < 0, -1.0, 1.0)
        n, d = flip * normal, flip * offset
        along = n @ row[:3]
        return jnp.stack([n @ row[4:7] / along, n @ row[7:10] / along, d - row[3]])
    return jnp.zeros(0, dtype=normal.dtype)


def tls_plane(points, weight, reference):
    """The weighted total-least-squares plane of points (N, 3): the unit normal and offset
    minimising sum_i w_i^2 (n . P_i - d)^2, i.e. the elimination of an unknown plane for
    fixed robot parameters (variable projection). d is the weighted centroid's distance and
    n the eigenvector of the smallest eigenvalue of the weighted scatter (differentiable
    while that eigenvalue is simple), oriented like ``reference`` (a normal). Weights 0 leave
    a point out (another plane's configuration)."""
    w2 = weight**2
    centroid = jnp.sum(points * w2[:, None], axis=0) / jnp.sum(w2)
    centred = (points - centroid) * weight[:, None]
    _, vectors = jnp.linalg.eigh(centred.T @ centred)
    normal = vectors[:, 0]
    normal = jnp.where(normal @ reference < 0, -normal, normal)
    return normal, normal @ centroid


def traced_tangent_basis(normal):
    helper = jnp.eye(3, dtype=normal.dtype)[jnp.argmin(jnp.abs(normal))]
    e1 = jnp.cross(normal, helper)
    e1 = e1 / jnp.linalg.norm(e1)
    return e1, jnp.cross(normal, e1)


def traced_fit(points, weight, chart: str):
    """Reference row and starting unknowns of the plane nearest to the points with
    ``weight`` 1 (traced, for batched studies): eq. (12) for the paper's chart, the orthogonal
    fit otherwise (the host `Plane.fit` does the same)."""
    total = jnp.sum(weight)
    centroid = jnp.sum(points * weight[:, None], axis=0) / total
    centred = (points - centroid) * weight[:, None]
    _, vectors = jnp.linalg.eigh(centred.T @ centred)
    normal = vectors[:, 0]
    offset = normal @ centroid
    normal = jnp.where(offset < 0, -normal, normal)
    offset = jnp.abs(offset)
    if chart == "abc":
        a_mat = points * weight[:, None]
        coeffs = jnp.linalg.solve(a_mat.T @ points, -a_mat.T @ jnp.ones_like(weight))
        norm = jnp.linalg.norm(coeffs)
        normal, offset = coeffs / norm, -1.0 / norm
        unknowns = coeffs
    else:
        unknowns = jnp.zeros(3, dtype=points.dtype)
    e1, e2 = traced_tangent_basis(normal)
    return jnp.concatenate([normal, offset[None], e1, e2]), unknowns
