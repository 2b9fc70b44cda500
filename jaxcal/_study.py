"""Study files of `jaxcal sweep` (README, "Monte Carlo studies"): a grid of cells, method x
solver x error level x noise x number of configurations, each with ``trials`` trials."""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import itertools
import math
import tomllib
from pathlib import Path

import numpy as np

from ._files import read_user_file
from ._planes import Plane, parse_planes
from ._robot import Robot
from ._robot_io import load_robot
from ._sampling import generic_plane

# How planar cells with LM are solved (`_basin`): "robust" (the default of `jaxcal calibrate`
# too) or "plain".
STUDY_STRATEGIES = ("robust", "plain")

# Methods a study simulates (the traced simulator covers these; distance data are not
# simulated in studies yet).
STUDY_METHODS = ("position", "pose", "point", "plane-known", "plane-unknown")
_STUDY_KEYS = (
    "robot",
    "methods",
    "solvers",
    "error_levels",
    "noise",
    "n_configs",
    "trials",
    "held_out",
    "seed",
    "chunk",
    "max_iterations",
    "planes",
    "group_size",
    "name",
    "description",
    "strategy",
)


@dataclasses.dataclass(frozen=True)
class Cell:
    index: int
    method: str
    solver: str
    error_level: float
    noise: float
    joint_noise: float
    n_configs: int


@dataclasses.dataclass(frozen=True)
class Study:
    """A parsed study file (see the README, "Monte Carlo studies")."""

    path: Path
    robot: Robot
    robot_path: Path
    methods: tuple[str, ...]
    solvers: tuple[str, ...]
    error_levels: tuple[float, ...]
    noise: tuple[tuple[float, float], ...]
    n_configs: tuple[int, ...]
    trials: int
    held_out: int
    seed: int
    chunk: int
    max_iterations: int
    planes: dict[int, tuple[np.ndarray, float]]
    group_size: int
    digest: str
    strategy: str = "robust"

    def cells(self) -> list[Cell]:
        grid = itertools.product(
            self.methods, self.solvers, self.error_levels, self.noise, self.n_configs
        )
        return [Cell(i, m, s, e, n[0], n[1], c) for i, (m, s, e, n, c) in enumerate(grid)]


def _fail(path, message):
    raise ValueError(f"{path}: {message}")


def _list_of(doc, key, kind, path, default=None):
    value = doc.get(key, default)
    if value is None:
        _fail(path, f"missing key {key!r}")
    if not isinstance(value, list) or not value:
        value = [value]
    for v in value:
        if kind is float and (isinstance(v, bool) or not isinstance(v, int | float)):
            _fail(path, f"{key} must hold numbers, not {v!r}")
        if kind is int and (isinstance(v, bool) or not isinstance(v, int)):
            _fail(path, f"{key} must hold integers, not {v!r}")
        if kind is str and not isinstance(v, str):
            _fail(path, f"{key} must hold strings, not {v!r}")
    return value


def load_study(path: str | Path, trials: int | None = None, seed: int | None = None) -> Study:
    """Read and check a study file; ``trials`` and ``seed`` override the file's."""
    path = Path(path)
    text = read_user_file(path, "study", ".toml")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: TOML syntax error: {err}") from None
    for key in doc:
        if key not in _STUDY_KEYS:
            close = difflib.get_close_matches(key, _STUDY_KEYS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            _fail(path, f"unknown key {key!r}{hint}; allowed: {', '.join(_STUDY_KEYS)}")
    if "robot" not in doc or not isinstance(doc["robot"], str):
        _fail(path, 'needs robot = "path/to/robot.toml" (relative to the study file)')
    if "\x00" in doc["robot"]:
        _fail(path, "robot path contains a NUL character")
    robot_path = (path.parent / doc["robot"]).resolve()
    robot = load_robot(robot_path)
    robot_text = read_user_file(robot_path, "robot", ".toml")
    methods = tuple(_list_of(doc, "methods", str, path))
    for m in methods:
        if m not in STUDY_METHODS:
            close = difflib.get_close_matches(m, STUDY_METHODS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            _fail(path, f"unknown method {m!r}{hint}; use {', '.join(STUDY_METHODS)}")
    solvers = tuple(_list_of(doc, "solvers", str, path, ["lm"]))
    for s in solvers:
        if s not in ("lm", "gn"):
            _fail(path, f"unknown solver {s!r}; use 'lm' or 'gn'")
    levels = tuple(float(v) for v in _list_of(doc, "error_levels", float, path))
    if not all(math.isfinite(v) and v >= 0 for v in levels):
        _fail(path, "error_levels must be finite numbers >= 0")
    noise = []
    for entry in (
        doc.get("noise", [0.0]) if isinstance(doc.get("noise", [0.0]), list) else [doc["noise"]]
    ):
        pair = entry if isinstance(entry, list) else [entry, 0.0]
        if len(pair) != 2 or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
            for v in pair
        ):
            _fail(path, f"noise entries are numbers or [sensor, joints] pairs >= 0, not {entry!r}")
        noise.append((float(pair[0]), float(pair[1])))
    if not noise:
        _fail(path, "noise is empty; give at least one level, e.g. noise = [0.0]")
    n_configs = tuple(_list_of(doc, "n_configs", int, path, [100]))

    def integer(key, default, low):
        value = doc.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            _fail(path, f"{key} must be an integer >= {low}, not {value!r}")
        return value

    trials_value = trials if trials is not None else integer("trials", 40, 1)
    if trials_value < 1:
        raise ValueError("--trials must be at least 1")
    seed_value = seed if seed is not None else integer("seed", 0, 0)
    if not 0 <= seed_value < 2**32:
        raise ValueError(f"{path}: seed {seed_value} is out of range; use 0 to 2**32 - 1")
    planes_spec = doc.get("planes", [])
    if not isinstance(planes_spec, list) or not all(isinstance(p, str) for p in planes_spec):
        _fail(path, 'planes is a list of strings like "0.3,0.2,-1.5" or "nx,ny,nz,d"')
    try:
        planes = parse_planes(planes_spec, "planes") if planes_spec else {}
    except ValueError as err:
        raise ValueError(f"{path}: planes: {err}") from None
    if not planes and any(m.startswith("plane") for m in methods):
        planes = {0: Plane.coerce(generic_plane(robot, np.random.default_rng(seed_value)))}
    group_size = integer("group_size", 5, 2)
    strategy = doc.get("strategy", "robust")
    if strategy not in STUDY_STRATEGIES:
        _fail(path, f"strategy must be one of {', '.join(STUDY_STRATEGIES)}, not {strategy!r}")
    for n in n_configs:
        if n < 10:
            _fail(path, f"n_configs {n} is too small; use at least 10")
    # The results depend on the study file, the robot file it names (edited between two runs
    # into one --out, old and new trials must not mix), and the command-line overrides.
    digest = hashlib.sha256(
        "\x00".join([text, robot_text, str(trials_value), str(seed_value)]).encode()
    ).hexdigest()[:16]
    return Study(
        path=path,
        robot=robot,
        robot_path=robot_path,
        methods=methods,
        solvers=solvers,
        error_levels=levels,
        noise=tuple(noise),
        n_configs=n_configs,
        trials=trials_value,
        held_out=integer("held_out", 50, 10),
        seed=seed_value,
        chunk=integer("chunk", 64, 1),
        max_iterations=integer("max_iterations", 60, 1),
        planes=planes,
        group_size=group_size,
        digest=digest,
        strategy=strategy,
    )
