"""Shared test setup: float64, a deterministic hypothesis profile, and a zoo of robots."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from props_support import QUAD_TOML, simulate_bases

import jaxcal  # noqa: E402

# The measured runtime defaults, float64 included; no persistent compilation cache (tests must
# not write into the user's cache, and each test run compiles afresh).
jaxcal.configure_runtime(cache_dir=None)

# Deterministic (CI reruns draw the same examples) and small: every example runs compiled
# code whose compile is shared, so a few dozen examples cost little.
settings.register_profile(
    "jaxcal",
    deadline=None,
    max_examples=25,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile("jaxcal")

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
CONFIG_NAMES = ("puma560", "rx90", "stanford", "iiwa7")

# A radian file with gains on every joint, a prismatic joint, an automatic beta (joint 3,
# alpha = 0) and a general tool frame (gamma, b).
SYNTHETIC_GAINS = {
    "name": "synthetic gains + general tool",
    "angle_unit": "rad",
    "gains": True,
    "base": {"theta": 0.3, "r": 0.2},
    "joint": [
        {"type": "revolute", "alpha": 0.2, "d": 0.05, "theta": 0.1, "r": 0.3, "k": 0.01},
        {
            "type": "prismatic",
            "alpha": -1.2,
            "d": 0.1,
            "theta": 0.4,
            "r": 0.2,
            "k": -0.02,
            "qmin": 0.0,
            "qmax": 0.4,
        },
        {"type": "revolute", "alpha": 0.0, "d": 0.3, "theta": -0.2, "r": 0.05, "k": 0.003},
        {"type": "revolute", "alpha": 1.0, "d": 0.02, "theta": 0.0, "r": 0.1, "k": 0.0},
    ],
    "tool": {"gamma": 0.2, "b": 0.05, "alpha": 0.1, "d": 0.04, "theta": 0.3, "r": 0.1},
}

# A degree file whose betas are forced: joint 2 is not parallel to joint 1 but has
# `parallel = true`, joint 3 gives a nonzero beta, joint 4 (alpha = 0) has `parallel = false`.
SYNTHETIC_BETA = {
    "name": "synthetic forced beta",
    "angle_unit": "deg",
    "base": {"theta": -15.0, "r": 0.1},
    "joint": [
        {"type": "revolute", "alpha": 10.0, "d": 0.0, "theta": 0.0, "r": 0.25},
        {"type": "revolute", "alpha": 30.0, "d": 0.2, "theta": 5.0, "r": 0.0, "parallel": True},
        {"type": "revolute", "alpha": -90.0, "d": 0.1, "theta": 0.0, "r": 0.1, "beta": 2.0},
        {"type": "revolute", "alpha": 0.0, "d": 0.3, "theta": 0.0, "r": 0.0, "parallel": False},
        {"type": "revolute", "alpha": 90.0, "d": 0.0, "theta": 0.0, "r": 0.2},
    ],
    "tool": {"alpha": 0.0, "d": 0.05, "theta": 0.0, "r": 0.1},
}

SYNTHETIC = {"synthetic_gains": SYNTHETIC_GAINS, "synthetic_beta": SYNTHETIC_BETA}
ZOO_NAMES = CONFIG_NAMES + tuple(SYNTHETIC)

_CACHE: dict[str, jaxcal.Robot] = {}


def zoo_robot(name: str) -> jaxcal.Robot:
    """A zoo robot by name, loaded once per session."""
    if name not in _CACHE:
        if name in SYNTHETIC:
            _CACHE[name] = jaxcal.robot_from_dict(SYNTHETIC[name], source=name)
        else:
            _CACHE[name] = jaxcal.load_robot(CONFIGS / f"{name}.toml")
    return _CACHE[name]


def perturbed(robot: jaxcal.Robot, seed: int, scale: float = 1.0) -> jaxcal.Robot:
    """The robot with every parameter moved: ~0.02 rad on angles, ~0.01 m on lengths and
    ~0.005 on gains (errors of the size calibration deals with, and then some)."""
    rng = np.random.default_rng(seed)
    s = robot.structure
    sigma = np.where(s.angle_mask, 0.02, np.where(s.length_mask, 0.01, 0.005))
    return robot.with_params(np.asarray(robot.params) + scale * sigma * rng.normal(size=s.n_params))


def random_joints(robot: jaxcal.Robot, n_configs: int, seed: int) -> np.ndarray:
    """Configurations drawn uniformly in the robot's joint ranges, (n_configs, n)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(robot.joint_ranges).T
    return rng.uniform(lo, hi, size=(n_configs, robot.n_joints))


@pytest.fixture(scope="session")
def get_robot():
    """`zoo_robot(name)`: a zoo robot by name."""
    return zoo_robot


@pytest.fixture(scope="session")
def perturb():
    """`perturbed(robot, seed, scale=1.0)`."""
    return perturbed


@pytest.fixture(scope="session")
def sample_joints():
    """`random_joints(robot, n_configs, seed)`."""
    return random_joints


@pytest.fixture(scope="session")
def allclose_tree():
    """`tree_allclose(a, b, rtol=0, atol=1e-12)`."""
    return tree_allclose


@pytest.fixture(scope="session")
def configs_dir() -> Path:
    return CONFIGS


@pytest.fixture(scope="session")
def puma() -> jaxcal.Robot:
    return zoo_robot("puma560")


@pytest.fixture(scope="session")
def rx90() -> jaxcal.Robot:
    return zoo_robot("rx90")


@pytest.fixture(scope="session")
def stanford() -> jaxcal.Robot:
    return zoo_robot("stanford")


@pytest.fixture(scope="session")
def iiwa7() -> jaxcal.Robot:
    return zoo_robot("iiwa7")


@pytest.fixture(scope="session", params=ZOO_NAMES)
def zoo(request) -> jaxcal.Robot:
    """Every zoo robot in turn: the four configs and the two synthetic ones."""
    return zoo_robot(request.param)


# The property tests' robot and data (tests/props_support.py), made once per session: every
# test_props_* file and test_fixed_regressions.py share them.


@pytest.fixture(scope="session")
def work(tmp_path_factory) -> Path:
    """A folder for hypothesis examples (`props_support.fresh_dir` makes one per example)."""
    return tmp_path_factory.mktemp("props")


@pytest.fixture(scope="session")
def quad_dir(tmp_path_factory) -> Path:
    """A folder with the quad robot (quad.toml) and its simulated data (see `bases`)."""
    folder = tmp_path_factory.mktemp("quad")
    (folder / "quad.toml").write_text(QUAD_TOML)
    return folder


@pytest.fixture(scope="session")
def bases(quad_dir):
    """Per method: quad data simulated by ``jaxcal simulate`` and its calibration report."""
    return simulate_bases(quad_dir)


@pytest.fixture(scope="session")
def quad(quad_dir) -> jaxcal.Robot:
    return jaxcal.load_robot(quad_dir / "quad.toml")


def tree_allclose(a, b, rtol: float = 0.0, atol: float = 1e-12) -> bool:
    """Whether two pytrees have the same structure and close leaves."""
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    if ta != tb:
        return False
    return all(
        np.shape(x) == np.shape(y) and np.allclose(x, y, rtol=rtol, atol=atol)
        for x, y in zip(la, lb, strict=True)
    )
