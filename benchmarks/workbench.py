"""Robots and simulated data shared by the benchmark sections (jaxcal's public API only).

The data are simulated with `jaxcal.simulate_data`: a perturbed "real" PUMA 560 plus noise,
with constraint-satisfying configurations for the planar and point methods. For large N a pool
of configurations is tiled. The NumPy baseline (numpy_baseline.py) gets the same data.
"""

from __future__ import annotations

import numpy as np
import numpy_baseline as nb
from harness import ROOT

import jaxcal

METHODS = ("position", "pose", "plane-known", "plane-unknown", "point")
SOLVERS = ("lm", "gn")
NOISE = jaxcal.Noise(sensor=1e-5, orientation=1e-5, joints=1e-5)
ERRORS = jaxcal.ErrorScale(1e-3, 1e-3)
POOL = 2000  # constraint-satisfying configurations drawn per method, tiled to larger N
GROUP = 5  # configurations per common point (point method)


def load(name: str) -> jaxcal.Robot:
    return jaxcal.load_robot(ROOT / "configs" / f"{name}.toml")


def synthetic_robot(n_axes: int = 12) -> jaxcal.Robot:
    """A generic revolute chain: alternating twists, some parallel axes, offsets on x and z."""
    twists = (0.0, -90.0, 90.0, 0.0, -90.0, 90.0)
    joints = [
        dict(
            type="revolute",
            alpha=twists[j % 6],
            d=0.05 if j % 3 == 1 else 0.0,
            theta=0.0,
            r=0.12 if j % 2 == 0 else 0.0,
            qmin=-170.0,
            qmax=170.0,
        )
        for j in range(n_axes)
    ]
    doc = dict(
        name=f"synthetic {n_axes}-axis",
        angle_unit="deg",
        base=dict(theta=5.0, r=0.3),
        joint=joints,
        tool=dict(d=0.05, r=0.1),
    )
    return jaxcal.robot_from_dict(doc, source="synthetic")


def random_joints(robot: jaxcal.Robot, n: int, rng: np.random.Generator) -> np.ndarray:
    low, high = robot.joint_bounds()
    return rng.uniform(low, high, size=(n, robot.n_joints))


def layout(robot) -> nb.Layout:
    return nb.Layout.from_names(robot.parameter_names, robot.structure.joint_types)


class Data:
    """One method's data for a robot: joints, targets, point ids, plane (known or start)."""

    def __init__(self, method, joints, targets=None, ids=None, plane=None):
        self.method = method
        self.joints = np.asarray(joints)
        self.targets, self.ids, self.plane = targets, ids, plane

    @property
    def n(self):
        return len(self.joints)

    def tiled(self, n) -> Data:
        """The first n configurations, cycling over the pool (groups stay whole)."""
        idx = np.arange(n) % self.n
        targets = None if self.targets is None else self.targets[idx]
        ids = None
        if self.ids is not None:
            ids = self.ids[idx] + (np.arange(n) // self.n) * (int(self.ids.max()) + 1)
        return Data(self.method, self.joints[idx], targets, ids, self.plane)


def point_data(real, nominal, n, rng, noise=NOISE):
    """Point-method data in blocks of 50 common points, a block redrawn when one of its points
    is out of reach (`jaxcal.simulate_data` raises for the whole set then)."""
    joints, ids, groups = [], [], 0
    block_configs = 50 * GROUP
    while sum(len(j) for j in joints) < n:
        m = min(block_configs, n - sum(len(j) for j in joints))
        m = max(GROUP * 2, m - m % GROUP)
        for _attempt in range(10):
            try:
                data, _ = jaxcal.simulate_data(
                    real, nominal, "point", m, rng, noise=noise, group_size=GROUP
                )
                break
            except ValueError:
                continue
        else:
            raise RuntimeError("could not draw point-method data")
        joints.append(data.joints)
        ids.append(np.asarray(data.ids) + groups)
        groups += int(np.max(data.ids)) + 1
    return np.concatenate(joints)[:n], np.concatenate(ids)[:n]


def simulate(real, nominal, method, n, rng, plane, noise=NOISE) -> Data:
    if method == "point":
        joints, ids = point_data(real, nominal, n, rng, noise)
        return Data(method, joints, ids=ids)
    data, _ = jaxcal.simulate_data(real, nominal, method, n, rng, noise=noise, planes={0: plane})
    if method == "plane-unknown":
        start = jaxcal.plane_start_from_points(nominal, data.joints)[0]
        return Data(method, data.joints, plane=start)
    if method == "plane-known":
        return Data(method, data.joints, plane=plane)
    return Data(method, data.joints, targets=data.targets)


def jax_term(robot, d: Data):
    if d.method == "position":
        return jaxcal.position_term(robot, d.joints, d.targets)
    if d.method == "pose":
        return jaxcal.pose_term(robot, d.joints, d.targets)
    if d.method == "point":
        return jaxcal.point_term(robot, d.joints, d.ids)
    return jaxcal.plane_term(robot, d.joints, {0: d.plane}, unknown=d.method == "plane-unknown")


def numpy_problem(robot, d: Data):
    """(residual, x0) of the NumPy baseline for the same data."""
    residual = nb.Residual(
        layout(robot), d.method, d.joints, targets=d.targets, plane=d.plane, ids=d.ids
    )
    x0 = np.asarray(robot.params, dtype=np.float64)
    if d.method == "plane-unknown":
        normal, offset = d.plane
        x0 = np.concatenate([-np.asarray(normal) / offset, x0])
    return residual, x0


def numpy_free(robot, d: Data, ident) -> np.ndarray:
    """Indices of the unknowns the NumPy baseline estimates: the same base parameters as
    jaxcal's structural analysis, given to it as data. (Its own rank test of W at the nominal
    robot keeps extra columns for the planar and point methods, because the nominal robot
    does not satisfy the constraint, and Gauss-Newton then finds an exact degenerate fit.)"""
    names = jaxcal.Problem(robot.structure, (jax_term(robot, d.tiled(10)),)).parameter_names
    index = {name: i for i, name in enumerate(names)}
    return np.array([index[name] for name in ident.identifiable])


class Workbench:
    """The PUMA 560, its simulated "real" robot and plane, and data pools and structural
    analyses made on first use (shared by the sections of one run)."""

    def __init__(self, seed: int = 2024, pool: int = POOL):
        self.rng = np.random.default_rng(seed)
        self.puma = load("puma560")
        self.real = jaxcal.perturb(self.puma, ERRORS, self.rng)
        # A generic plane within the nominal robot's reach (what simulate_data picks).
        _, planes = jaxcal.simulate_data(self.puma, self.puma, "plane-known", 10, self.rng)
        self.plane = planes[0].as_pair()
        self.pool_size = pool
        self._pools: dict = {}
        self._idents: dict = {}

    def pool(self, method: str) -> Data:
        if method not in self._pools:
            self._pools[method] = simulate(
                self.real, self.puma, method, self.pool_size, self.rng, self.plane
            )
        return self._pools[method]

    def data(self, method: str, n: int) -> Data:
        return simulate(self.real, self.puma, method, n, self.rng, self.plane)

    def identifiability(self, method: str) -> jaxcal.Identifiability:
        if method not in self._idents:
            d = self.data(method, 100)
            problem = jaxcal.Problem(self.puma.structure, (jax_term(self.puma, d),))
            self._idents[method] = jaxcal.structural_identifiability(self.puma, problem)
        return self._idents[method]

    def set_identifiability(self, method: str, ident) -> None:
        self._idents[method] = ident
