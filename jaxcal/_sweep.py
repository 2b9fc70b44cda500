"""Monte Carlo calibration studies (`jaxcal sweep`): batched, sharded over devices.

A study is a grid of cells (method x solver x error level x noise x number of configurations);
each cell runs ``trials`` independent calibrations. One trial, written once as a pure function
of a PRNG key and traced cell settings, and batched over the trials of a chunk in one compiled
call (`lax.map` on a single CPU device, `vmap` on accelerators and device meshes; see
`batching`):

1. draw a real robot: nominal + N(0, level^2) on every parameter (level in m and rad);
2. take its data as in `jaxcal simulate`, with the real robot's own DGM: random configurations
   (classical), touches pulled onto the plane(s) in joint space (methods 1 and 2), or groups
   pulled onto common points (point method); probe or sensor noise, then encoder noise;
3. calibrate over the method's structural identifiable set (computed once per method);
4. score on held-out data of the same real robot: plane distance, position error or group
   spread; the initial error (median position error of the data configurations); the error of
   the identified base parameters against the truth's base parameters (regrouping relations);
   and, with noise, the estimate minus the noise-free estimate of the same trial in units of the
   predicted standard deviation (the basis of ``std_ratio``).

Keys come from (seed, cell, trial), so results do not depend on the chunk size or the number of
devices, and an interrupted study resumes by skipping the chunks already in trials.csv.
"""

from __future__ import annotations

import csv
import dataclasses
import difflib
import hashlib
import io
import itertools
import json
import math
import sys
import time
import tomllib
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ._calibrate import structural_identifiability
from ._files import write_text_atomic
from ._kinematics import chain
from ._measurements import PLANE, POINT, POSE, POSITION, Problem, Term, _plane_geometry, plane_row
from ._robot import Robot
from ._robot_io import load_robot
from ._sampling import _points, _project_to_planes, _project_to_points, generic_plane
from ._solvers import CONVERGED, STATUS_NAMES, SolverOptions, _solve, parameter_covariance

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
)
_GAP_TOL = 1e-10  # m: a configuration counts as on its plane / point below this gap
# A trial counts as converged when the solver says so and the held-out residual RMS is below
# SUCCESS_FLOOR + SUCCESS_NOISE_FACTOR * (sensor noise + encoder noise x 1 m): the level a
# correct calibration reaches, far below any wrong local minimum.
SUCCESS_FLOOR = 1e-6
SUCCESS_NOISE_FACTOR = 10.0

TRIAL_COLUMNS = (
    "cell",
    "trial",
    "method",
    "solver",
    "error_level",
    "n_configs",
    "noise",
    "joint_noise",
    "data_ok",
    "status",
    "converged",
    "iterations",
    "initial_error_median_m",
    "final_rms_m",
    "base_error_max",
    "z_rms",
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
    from .cli import parse_planes

    path = Path(path)
    try:
        raw = path.read_bytes()
        doc = tomllib.loads(raw.decode("utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path}: study file not found; check the path") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: TOML syntax error: {err}") from None
    except OSError as err:
        raise ValueError(f"{path}: cannot read study file ({err.strerror})") from None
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
        planes = parse_planes(planes_spec) if planes_spec else {}
    except ValueError as err:
        raise ValueError(f"{path}: planes: {err}") from None
    if not planes and any(m.startswith("plane") for m in methods):
        planes = {0: generic_plane(robot, np.random.default_rng(seed_value))}
    group_size = integer("group_size", 5, 2)
    for n in n_configs:
        if n < 10:
            _fail(path, f"n_configs {n} is too small; use at least 10")
    digest = hashlib.sha256(raw + f"|{trials_value}|{seed_value}".encode()).hexdigest()[:16]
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
    )


# ----------------------------------------------------------------------------- one trial


@dataclasses.dataclass(frozen=True)
class _Setup:
    """What a compiled trial depends on statically (hashable)."""

    method: str  # position, pose, point, plane-known, plane-unknown
    solver: str
    n_configs: int
    held_out: int
    group_size: int
    kept: tuple[int, ...]
    charts: tuple[str, ...]
    plane_ids: tuple[int, ...]
    regroup_dropped: tuple[int, ...]


def _uniform_joints(key, n, low, high, margin):
    span = high - low
    return jax.random.uniform(
        key, (n, low.shape[0]), minval=low + margin * span, maxval=high - margin * span
    )


def _first_valid(candidates, ok, n):
    """The first ``n`` candidates with ok, and whether there were enough."""
    order = jnp.argsort(~ok, stable=True)
    return candidates[order[:n]], order[:n], jnp.sum(ok) >= n


def _in_range(q, low, high):
    return jnp.all((q >= low) & (q <= high) & jnp.isfinite(q), axis=-1)


# Newton steps and random starts per wanted configuration, measured on the PUMA 560: one
# plane constraint converges in 5 steps from 79% of random starts (so 1.8 starts per touch
# leave a shortfall about 4 standard deviations away); reaching a point (3 constraints)
# needs ~25 steps and succeeds from ~57% within the joint ranges.
_PLANE_STEPS, _PLANE_FACTOR = 6, 1.8
_POINT_STEPS, _POINT_FACTOR = 25, 5
_NUDGE_STEPS = 4  # re-projection from an exact touch by a probe error of micrometres


def _touch_planes(
    structure, params, key, n, low, high, normals, offsets, shift_sigma, factor=_PLANE_FACTOR
):
    """``n`` configurations of ``params`` touching the planes in turn, from ``factor * n``
    random starts. Returns exact touches, the same touches off the plane by the probe error
    (re-projected from the exact ones), the plane index and whether there were enough."""
    candidates = int(math.ceil(factor * n))
    k1, k2 = jax.random.split(key)
    index = jnp.arange(candidates) % normals.shape[0]
    start = _uniform_joints(k1, candidates, low, high, 0.02)
    q, gap = _project_to_planes(
        structure, params, start, normals[index], offsets[index], low, steps=_PLANE_STEPS
    )
    ok = (jnp.abs(gap) < _GAP_TOL) & _in_range(q, low, high)
    exact, order, enough = _first_valid(q, ok, n)
    index = index[order]
    shifts = shift_sigma * jax.random.normal(k2, (n,))
    noisy, gap = _project_to_planes(
        structure, params, exact, normals[index], offsets[index] + shifts, low, steps=_NUDGE_STEPS
    )
    enough = enough & jnp.all((jnp.abs(gap) < _GAP_TOL) & _in_range(noisy, low, high))
    return exact, noisy, index, enough


def _meet_points(
    structure, nominal, real, key, n_groups, size, low, high, sigma, factor=_POINT_FACTOR
):
    """``size`` configurations of ``real`` reaching each of ``n_groups`` points reachable by the
    nominal robot, from ``factor * size`` starts per point. Returns exact configurations, the
    same ones off their point by the probe error, the group index and whether there were
    enough."""
    k1, k2, k3 = jax.random.split(key, 3)
    centres = _points(structure, nominal, _uniform_joints(k1, n_groups, low, high, 0.1))
    per = factor * size
    group = jnp.repeat(jnp.arange(n_groups), per)
    start = _uniform_joints(k3, n_groups * per, low, high, 0.02)
    q, gap = _project_to_points(structure, real, start, centres[group], low, steps=_POINT_STEPS)
    ok = (gap < _GAP_TOL) & _in_range(q, low, high)
    chosen, _, enough = jax.vmap(lambda qq, oo: _first_valid(qq, oo, size))(
        q.reshape(n_groups, per, -1), ok.reshape(n_groups, per)
    )
    exact = chosen.reshape(n_groups * size, -1)
    labels = jnp.repeat(jnp.arange(n_groups), size)
    moved = centres[labels] + sigma[labels][:, None] * jax.random.normal(k2, (n_groups * size, 3))
    noisy, gap = _project_to_points(structure, real, exact, moved, low, steps=_NUDGE_STEPS)
    enough = jnp.all(enough) & jnp.all((gap < _GAP_TOL) & _in_range(noisy, low, high))
    return exact, noisy, labels, enough


def _tangent_basis(normal):
    helper = jnp.eye(3)[jnp.argmin(jnp.abs(normal))]
    e1 = jnp.cross(normal, helper)
    e1 = e1 / jnp.linalg.norm(e1)
    return e1, jnp.cross(normal, e1)


def _initial_planes(points, labels, n_planes, charts):
    """Per plane: reference row (n0, d0, e1, e2) and starting unknowns, from the nominal
    terminal points: eq. (12) for the paper's chart, the orthogonal fit for the tilt chart."""
    rows, unknowns = [], []
    for p in range(n_planes):
        weight = (labels == p).astype(points.dtype)
        total = jnp.sum(weight)
        centroid = jnp.sum(points * weight[:, None], axis=0) / total
        centred = (points - centroid) * weight[:, None]
        _, vectors = jnp.linalg.eigh(centred.T @ centred)
        normal = vectors[:, 0]
        offset = normal @ centroid
        normal = jnp.where(offset < 0, -normal, normal)
        offset = jnp.abs(offset)
        if charts[p] == "abc":
            # eq. (12): least squares of [P] (a, b, c)^T = -1 over this plane's touches.
            a_mat = points * weight[:, None]
            coeffs = jnp.linalg.solve(a_mat.T @ points, -a_mat.T @ jnp.ones_like(weight))
            norm = jnp.linalg.norm(coeffs)
            normal, offset = coeffs / norm, -1.0 / norm
            unknowns.append(coeffs)
        else:
            unknowns.append(jnp.zeros(3))
        e1, e2 = _tangent_basis(normal)
        rows.append(jnp.concatenate([normal, offset[None], e1, e2]))
    return jnp.stack(rows), jnp.concatenate(unknowns)


def _trial(
    setup: _Setup,
    structure,
    nominal,
    planes_true,
    regroup,
    key,
    level,
    sensor,
    joint_noise,
    low,
    high,
    options,
    sequential: bool = False,
):
    """One Monte Carlo trial (pure; vmapped over keys). Returns a dict of scalars/vectors.
    ``sequential``: solve the noisy/clean pair one after the other (see `batching`)."""
    method = setup.method
    n = setup.n_configs
    keys = jax.random.split(key, 8)
    real = nominal + level * jax.random.normal(keys[0], nominal.shape)
    normals, offsets = planes_true[:, :3], planes_true[:, 3]
    if method in ("position", "pose"):
        true_q = _uniform_joints(keys[1], n, low, high, 0.0)
        enough = jnp.asarray(True)
        labels = jnp.zeros(n, dtype=jnp.int32)
        frame = chain(structure, real, true_q.T)
        position = frame[3].T + sensor * jax.random.normal(keys[2], (n, 3))
        if method == "position":
            targets = position
        else:
            from ._kinematics import frame_to_arrays
            from ._so3 import exp_so3, log_so3

            rotation, _ = frame_to_arrays(frame)
            tilt = exp_so3(sensor * jax.random.normal(keys[3], (n, 3)))
            targets = jnp.concatenate([position, log_so3(tilt @ rotation)], axis=1)
        held_q = _uniform_joints(keys[4], setup.held_out, low, high, 0.0)
        held_labels = jnp.zeros(setup.held_out, dtype=jnp.int32)
    elif method.startswith("plane"):
        # Data and held-out touches in one pass (one copy of the projection in the program);
        # only the data touches get the probe error.
        total = n + setup.held_out
        sigmas = jnp.where(jnp.arange(total) < n, sensor, 0.0)
        exact_all, noisy_all, labels_all, enough = _touch_planes(
            structure, real, keys[1], total, low, high, normals, offsets, sigmas
        )
        exact_q, true_q, labels = exact_all[:n], noisy_all[:n], labels_all[:n]
        held_q, held_labels = exact_all[n:], labels_all[n:]
        targets = jnp.zeros((n, 0))
    else:
        groups = n // setup.group_size
        held_groups = max(2, setup.held_out // setup.group_size)
        sigmas = jnp.where(jnp.arange(groups + held_groups) < groups, sensor, 0.0)
        exact_all, noisy_all, labels_all, enough = _meet_points(
            structure,
            nominal,
            real,
            keys[1],
            groups + held_groups,
            setup.group_size,
            low,
            high,
            sigmas,
        )
        split = groups * setup.group_size
        exact_q, true_q, labels = exact_all[:split], noisy_all[:split], labels_all[:split]
        held_q, held_labels = exact_all[split:], labels_all[split:] - groups
        targets = jnp.zeros((true_q.shape[0], 0))
    readings = true_q + joint_noise * jax.random.normal(keys[5], true_q.shape)
    # Materialise the simulated data here: without the barrier XLA folds their generation
    # (the real robot's DGM and the noise) into the solver loop and recomputes it at every
    # evaluation (measured: 25x slower for position data).
    readings, targets, true_q, held_q, real = jax.lax.optimization_barrier(
        (readings, targets, true_q, held_q, real)
    )
    if method not in ("position", "pose"):
        exact_q = jax.lax.optimization_barrier(exact_q)

    def problem_for(joints, target_values):
        if method in ("position", "pose"):
            term_method, planes_rows, unknowns0, n_labels = (
                POSITION if method == "position" else POSE,
                jnp.zeros((0, 10)),
                jnp.zeros(0),
                1,
            )
            charts = ()
        elif method.startswith("plane"):
            term_method, n_labels, charts = PLANE, len(setup.plane_ids), setup.charts
            if method == "plane-known":
                planes_rows, unknowns0 = planes_true, jnp.zeros(0)
            else:
                nominal_points = _points(structure, nominal, joints)
                planes_rows, unknowns0 = _initial_planes(nominal_points, labels, n_labels, charts)
        else:
            term_method, planes_rows, unknowns0 = POINT, jnp.zeros((0, 10)), jnp.zeros(0)
            n_labels, charts = n // setup.group_size, ()
        term = Term(
            term_method,
            joints,
            target_values,
            labels,
            planes_rows,
            jnp.ones(joints.shape[0]),
            n_labels=n_labels,
            label_ids=tuple(setup.plane_ids) if term_method == PLANE else tuple(range(n_labels)),
            charts=charts,
            # point groups are drawn contiguous and equal (see _meet_points)
            group_size=setup.group_size if term_method == POINT else 0,
        )
        problem = Problem(structure, (term,))
        return problem, jnp.concatenate([unknowns0, nominal])

    kept = jnp.asarray(setup.kept)

    def solve(problem, x_full):
        def residual_fn(x_kept, args):
            prob, base = args
            return prob.residuals(base.at[kept].set(x_kept))

        return _solve(
            residual_fn, x_full[kept], (problem, x_full), options, damped=setup.solver == "lm"
        )

    # The noisy data and their noise-free twin (the same real robot and configurations), solved
    # side by side as a batch of two: the clean estimate is what the noisy one scatters around.
    if method in ("position", "pose"):
        clean_q, clean_targets = true_q, _clean_targets(structure, real, true_q, method)
    else:
        clean_q, clean_targets = exact_q, targets
    problem, x_full0 = problem_for(readings, targets)
    pair = jax.tree.map(
        lambda a, b: jnp.stack([a, b]), (problem, x_full0), problem_for(clean_q, clean_targets)
    )
    both = jax.lax.map(lambda a: solve(*a), pair) if sequential else jax.vmap(solve)(*pair)
    solution = jax.tree.map(lambda a: a[0], both)
    reference = both.x[1]
    x_est = x_full0.at[kept].set(solution.x)
    cov, _ = parameter_covariance(solution, problem.dof_used)
    std = jnp.sqrt(jnp.maximum(jnp.diagonal(cov), 0.0))
    noisy = (sensor > 0) | (joint_noise > 0)
    # Angles that differ by whole turns are the same robot (big Gauss-Newton steps can jump one).
    n_unknowns_ = x_full0.shape[0] - nominal.shape[0]
    angle = jnp.asarray(
        [k >= n_unknowns_ and bool(structure.angle_mask[k - n_unknowns_]) for k in setup.kept]
    )
    diff = solution.x - reference
    diff = jnp.where(angle, jnp.mod(diff + jnp.pi, 2.0 * jnp.pi) - jnp.pi, diff)
    z = jnp.where(noisy, diff / jnp.where(std > 0, std, jnp.inf), 0.0)
    # The reference must fit its noise-free data exactly (RMS below 1e-8): one that stopped in
    # another local minimum says nothing about the noise.
    clean_rms = jnp.sqrt(2.0 * both.cost[1] / both.residuals.shape[-1])
    z_rms = jnp.where(clean_rms < 1e-8, jnp.sqrt(jnp.mean(z**2)), jnp.nan)

    n_unknowns = x_full0.shape[0] - nominal.shape[0]
    est_params = x_est[n_unknowns:]
    initial_error = jnp.median(
        jnp.linalg.norm(
            _points(structure, nominal, true_q) - _points(structure, real, true_q), axis=1
        )
    )
    held_est = _points(structure, est_params, held_q)
    if method in ("position", "pose"):
        final = jnp.sqrt(
            jnp.mean(jnp.sum((held_est - _points(structure, real, held_q)) ** 2, axis=1))
        )
    elif method.startswith("plane"):
        est_normals, est_offsets = _plane_geometry(problem.terms[0], x_est[:n_unknowns])
        distance = jnp.sum(est_normals[held_labels] * held_est, axis=1) - est_offsets[held_labels]
        final = jnp.sqrt(jnp.mean(distance**2))
    else:
        groups = held_q.shape[0] // setup.group_size
        sums = jax.ops.segment_sum(held_est, held_labels, num_segments=groups)
        means = sums / setup.group_size
        final = jnp.sqrt(jnp.mean(jnp.sum((held_est - means[held_labels]) ** 2, axis=1)))
    # Base parameters of the truth (regrouping relations, robot parameters only).
    robot_kept = [i for i, k in enumerate(setup.kept) if k >= n_unknowns]
    # Dropped parameters stay at nominal in the model, so the base parameters it estimates are
    # the truth's kept values plus the regrouped deviations of its dropped ones.
    true_full = jnp.concatenate([jnp.zeros(n_unknowns), real])
    dropped = jnp.asarray(setup.regroup_dropped, dtype=jnp.int32)  # robot parameter indices
    true_base = true_full[kept] + regroup @ (real[dropped] - nominal[dropped])
    idx = jnp.asarray(robot_kept)
    base_error = jnp.max(jnp.abs(solution.x[idx] - true_base[idx]))
    return dict(
        data_ok=enough,
        status=solution.status,
        iterations=solution.iterations,
        initial_error=initial_error,
        final_rms=final,
        base_error=base_error,
        z_rms=z_rms,
    )


def _clean_targets(structure, real, true_q, method):
    from ._kinematics import frame_to_arrays
    from ._so3 import log_so3

    frame = chain(structure, real, true_q.T)
    if method == "position":
        return frame[3].T
    rotation, position = frame_to_arrays(frame)
    return jnp.concatenate([position, log_so3(rotation)], axis=1)


# ----------------------------------------------------------------------------- running


def _method_setup(study: Study, method: str, solver: str, n_configs: int):
    """Static setup of a cell (kept set from the structural analysis) and the regrouping
    matrix mapping the truth's dropped parameters onto its base parameters."""
    from .cli import _template_term

    robot = study.robot
    rng = np.random.default_rng(study.seed)
    term = _template_term(robot, method, study.planes, 1, rng)
    problem = Problem(robot.structure, (term,))
    ident = structural_identifiability(robot, problem, seed=study.seed)
    names = problem.parameter_names
    index = {name: i for i, name in enumerate(names)}
    kept = tuple(int(i) for i in np.flatnonzero(ident.kept_mask))
    n_unknowns = problem.n_unknowns
    dropped = tuple(index[n] - n_unknowns for n in ident.non_identifiable if index[n] >= n_unknowns)
    regroup = np.zeros((len(kept), len(dropped)))
    dropped_names = [names[d + n_unknowns] for d in dropped]
    for row, k in enumerate(kept):
        for col, name in enumerate(dropped_names):
            regroup[row, col] = ident.regrouping.get(names[k], {}).get(name, 0.0)
    planes_rows = (
        np.stack([plane_row(*study.planes[p]) for p in sorted(study.planes)])
        if method.startswith("plane")
        else np.zeros((0, 10))
    )
    setup = _Setup(
        method=method,
        solver=solver,
        n_configs=n_configs,
        held_out=study.held_out,
        group_size=study.group_size,
        kept=kept,
        charts=term.charts if method.startswith("plane") else (),
        plane_ids=tuple(sorted(study.planes)) if method.startswith("plane") else (),
        regroup_dropped=dropped,
    )
    return setup, regroup, planes_rows, ident


def batching(mesh: Mesh) -> str:
    """How the trials of a chunk are batched: "map" (one compiled loop over the trials, each
    solve stopping at its own iteration count) on a single CPU device, where vmap only adds
    work (every trial iterates as long as the slowest; measured in benchmarks/run.py: 1.7x
    fewer trials/s); "vmap" elsewhere, where batching feeds an accelerator or the devices of
    the mesh. Results agree to the solver's tolerance either way."""
    single_cpu = mesh.devices.size == 1 and mesh.devices.flat[0].platform == "cpu"
    return "map" if single_cpu else "vmap"


def device_mesh() -> Mesh:
    """A one-axis mesh over every device: trials are split across it."""
    return Mesh(np.array(jax.devices()), ("trials",))


@partial(jax.jit, static_argnums=(0, 1), static_argnames=("mode",))
def _run_chunk(
    setup,
    structure,
    nominal,
    planes_rows,
    regroup,
    keys,
    level,
    sensor,
    joint_noise,
    low,
    high,
    options,
    mode="vmap",
):
    trial = partial(_trial, setup, structure, nominal, planes_rows, regroup)
    settings = (level, sensor, joint_noise, low, high, options)
    if mode == "map":
        return jax.lax.map(lambda key: trial(key, *settings, sequential=True), keys)
    return jax.vmap(trial, in_axes=(0,) + (None,) * 6)(keys, *settings)


def run_chunk(
    setup, robot: Robot, planes_rows, regroup, keys, cell: Cell, options, mesh=None, mode=None
):
    """Run one chunk of trials (keys (T, ...)) of a cell, sharded over the mesh's devices;
    ``mode``: "map" or "vmap" (default: `batching`)."""
    mesh = mesh or device_mesh()
    mode = mode or batching(mesh)
    n_devices = mesh.devices.size
    count = keys.shape[0]
    padded = -(-count // n_devices) * n_devices
    if padded != count:
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], padded - count, axis=0)])
    keys = jax.device_put(keys, NamedSharding(mesh, P("trials")))
    s = robot.structure
    low, high = (jnp.asarray(b) for b in robot.joint_bounds())
    out = _run_chunk(
        setup,
        s,
        robot.params,
        jnp.asarray(planes_rows),
        jnp.asarray(regroup),
        keys,
        cell.error_level,
        cell.noise,
        cell.joint_noise,
        low,
        high,
        options,
        mode=mode,
    )
    if jax.process_count() > 1:  # trials sharded across hosts: gather every host's share
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    return {k: np.asarray(v)[:count] for k, v in out.items()}


def trial_keys(seed: int, cell: int, start: int, count: int):
    base = jax.random.fold_in(jax.random.key(seed), cell)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, start + count))


def success_threshold(cell: Cell) -> float:
    return SUCCESS_FLOOR + SUCCESS_NOISE_FACTOR * (cell.noise + cell.joint_noise)


def _rows_for(cell: Cell, start: int, out: dict) -> list[dict]:
    rows = []
    threshold = success_threshold(cell)
    for i in range(len(out["status"])):
        status = STATUS_NAMES[int(out["status"][i])]
        ok = bool(out["data_ok"][i])
        converged = (
            ok and int(out["status"][i]) == CONVERGED and float(out["final_rms"][i]) <= threshold
        )
        rows.append(
            {
                "cell": cell.index,
                "trial": start + i,
                "method": cell.method,
                "solver": cell.solver,
                "error_level": cell.error_level,
                "n_configs": cell.n_configs,
                "noise": cell.noise,
                "joint_noise": cell.joint_noise,
                "data_ok": int(ok),
                "status": status if ok else "data_failed",
                "converged": int(converged),
                "iterations": int(out["iterations"][i]),
                "initial_error_median_m": float(out["initial_error"][i]),
                "final_rms_m": float(out["final_rms"][i]),
                "base_error_max": float(out["base_error"][i]),
                "z_rms": float(out["z_rms"][i]),
            }
        )
    return rows


def _csv_text(rows: list[dict]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=TRIAL_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    return buffer.getvalue()


def _read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        if tuple(reader.fieldnames or ()) != TRIAL_COLUMNS:
            raise ValueError(f"{path}: not a trials file of this version; use another --out")
        rows = []
        for raw in reader:
            row = dict(raw)
            for key in ("cell", "trial", "n_configs", "data_ok", "converged", "iterations"):
                row[key] = int(row[key])
            for key in (
                "error_level",
                "noise",
                "joint_noise",
                "initial_error_median_m",
                "final_rms_m",
                "base_error_max",
                "z_rms",
            ):
                row[key] = float(row[key])
            rows.append(row)
    return rows


def summarise(cells: list[Cell], rows: list[dict]) -> list[dict]:
    """One summary entry per cell (the keys of the issue, plus medians and counts)."""
    out = []
    for cell in cells:
        mine = [r for r in rows if r["cell"] == cell.index]
        if not mine:
            continue
        valid = [r for r in mine if r["data_ok"]]
        good = [r for r in valid if r["converged"]]
        z = [r["z_rms"] for r in good if math.isfinite(r["z_rms"])]
        # The median over trials of each trial's RMS of (estimate - reference) / predicted std:
        # near 1 when the predicted standard deviations are honest, and unmoved by the odd
        # trial whose estimate jumped to a kinematically equivalent parameter set (another
        # turn of an angle, a sign-flipped frame) under large Gauss-Newton steps.
        std_ratio = float(np.median(z)) if z and (cell.noise > 0 or cell.joint_noise > 0) else None
        out.append(
            {
                "cell": cell.index,
                "method": cell.method,
                "solver": cell.solver,
                "error_level": cell.error_level,
                "n_configs": cell.n_configs,
                "noise": cell.noise,
                "joint_noise": cell.joint_noise,
                "trials": len(mine),
                "data_failed": len(mine) - len(valid),
                "converged_rate": len(good) / len(valid) if valid else None,
                "initial_error_median_m": float(
                    np.median([r["initial_error_median_m"] for r in valid])
                )
                if valid
                else None,
                "final_rms_median_m": float(np.median([r["final_rms_m"] for r in good]))
                if good
                else None,
                "iterations_median": float(np.median([r["iterations"] for r in good]))
                if good
                else None,
                "base_error_median": float(np.median([r["base_error_max"] for r in good]))
                if good
                else None,
                "std_ratio": std_ratio,
                "success_threshold_m": success_threshold(cell),
            }
        )
    return out


def _progress(done: int, total: int, started: float, label: str) -> None:
    elapsed = time.perf_counter() - started
    rate = done / elapsed if elapsed > 0 else 0.0
    eta = (total - done) / rate if rate > 0 else float("nan")
    width = 30
    filled = int(width * done / total) if total else width
    bar = "#" * filled + "-" * (width - filled)
    eta_text = f"{eta:5.0f}s" if math.isfinite(eta) else "    ?"
    sys.stderr.write(f"\r[{bar}] {done}/{total} trials  ETA {eta_text}  {label:<40}")
    sys.stderr.flush()
    if done == total:
        sys.stderr.write("\n")


def _json_safe(value):
    from .cli import _json_safe as safe

    return safe(value)


def run_study(study: Study, out_dir: Path, quiet: bool = False) -> list[dict]:
    """Run (or resume) a study, writing trials.csv as each chunk finishes, then summary.json
    and the plots."""
    out_dir.mkdir(parents=True, exist_ok=True)
    trials_path = out_dir / "trials.csv"
    meta_path = out_dir / "study.json"
    cells = study.cells()
    rows: list[dict] = []
    if trials_path.exists():
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        if meta.get("digest") != study.digest:
            raise ValueError(
                f"{out_dir}: holds results of another study (or other --trials/--seed); "
                "use a new --out folder"
            )
        rows = _read_rows(trials_path)
    done = {(r["cell"], r["trial"]) for r in rows}
    write_text_atomic(
        meta_path,
        json.dumps(
            {
                "study": str(study.path),
                "digest": study.digest,
                "trials": study.trials,
                "seed": study.seed,
                "devices": [str(d) for d in jax.devices()],
            },
            indent=2,
        )
        + "\n",
    )
    mesh = device_mesh()
    options = SolverOptions(max_iterations=study.max_iterations)
    total = len(cells) * study.trials
    started = time.perf_counter()
    count = len(done)
    setups = {}
    for cell in cells:
        key = (cell.method, cell.solver, cell.n_configs)
        if key not in setups:
            setups[key] = _method_setup(study, *key)
        setup, regroup, planes_rows, _ = setups[key]
        for start in range(0, study.trials, study.chunk):
            size = min(study.chunk, study.trials - start)
            if all((cell.index, t) in done for t in range(start, start + size)):
                continue
            keys = trial_keys(study.seed, cell.index, start, size)
            out = run_chunk(setup, study.robot, planes_rows, regroup, keys, cell, options, mesh)
            rows = [
                r
                for r in rows
                if not (r["cell"] == cell.index and start <= r["trial"] < start + size)
            ]
            rows += _rows_for(cell, start, out)
            write_text_atomic(
                trials_path, _csv_text(sorted(rows, key=lambda r: (r["cell"], r["trial"])))
            )
            count += size
            if not quiet:
                _progress(
                    count, total, started, f"{cell.method}/{cell.solver} level {cell.error_level:g}"
                )
    summary = summarise(cells, rows)
    write_text_atomic(out_dir / "summary.json", json.dumps(_json_safe(summary), indent=2) + "\n")
    _plots(summary, out_dir)
    return summary


def _plots(summary: list[dict], out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._files import write_bytes_atomic

    def save(fig, name):
        buffer = io.BytesIO()
        fig.tight_layout()
        fig.savefig(buffer, format="png", dpi=100)
        plt.close(fig)
        write_bytes_atomic(out_dir / name, buffer.getvalue())

    series = {}
    for entry in summary:
        series.setdefault((entry["method"], entry["solver"]), []).append(entry)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (method, solver), entries in sorted(series.items()):
        points = sorted(
            (e["initial_error_median_m"], e["converged_rate"])
            for e in entries
            if e["initial_error_median_m"] is not None and e["converged_rate"] is not None
        )
        if points:
            x, y = zip(*points, strict=True)
            ax.semilogx(
                x,
                100 * np.array(y),
                "o-" if solver == "lm" else "s--",
                label=f"{method} / {solver}",
            )
    ax.axhline(95, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("median initial position error (m)")
    ax.set_ylabel("converged trials (%)")
    ax.set_title("convergence rate against initial error")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, "convergence.png")

    for axis_key, name, label in (
        ("noise", "accuracy_noise.png", "sensor / probe noise (m)"),
        ("n_configs", "accuracy_configs.png", "number of configurations"),
    ):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        plotted = False
        for (method, solver), entries in sorted(series.items()):
            points = sorted(
                (e[axis_key], e["final_rms_median_m"])
                for e in entries
                if e["final_rms_median_m"] is not None and e[axis_key] > 0
            )
            if len({p[0] for p in points}) >= 2:
                # Several error levels per abscissa: keep the smallest level's row.
                best = {}
                for xv, yv in points:
                    best.setdefault(xv, yv)
                x, y = zip(*sorted(best.items()), strict=True)
                ax.loglog(x, y, "o-", label=f"{method} / {solver}")
                plotted = True
        ax.set_xlabel(label)
        ax.set_ylabel("median held-out residual RMS (m)")
        ax.set_title(f"accuracy against {label.split(' (')[0]}")
        ax.grid(True, which="both", alpha=0.3)
        if plotted:
            ax.legend(fontsize=8)
        else:
            ax.text(
                0.5, 0.5, "this study varies no " + axis_key, ha="center", transform=ax.transAxes
            )
        save(fig, name)


def run_command(args) -> int:
    """`jaxcal sweep STUDY.toml --out DIR [--trials N] [--seed S]`."""
    study = load_study(args.study, trials=args.trials, seed=args.seed)
    out_dir = Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir}: exists and is not a folder; give a folder for --out")
    if out_dir.resolve() in (study.path.resolve().parent,) and not args.force:
        raise ValueError(f"{out_dir}: is the study's own folder; write results elsewhere")
    started = time.perf_counter()
    summary = run_study(study, out_dir, quiet=args.quiet)
    print(
        f"{'method':<14} {'solver':<6} {'level':>7} {'N':>5} {'noise':>8} {'trials':>6} "
        f"{'conv %':>7} {'init err m':>11} {'final rms m':>12} {'std ratio':>9}"
    )

    def fmt(v, spec):
        return format(v, spec) if v is not None else "-"

    for e in summary:
        rate = 100 * e["converged_rate"] if e["converged_rate"] is not None else None

        print(
            f"{e['method']:<14} {e['solver']:<6} {e['error_level']:>7g} {e['n_configs']:>5} "
            f"{e['noise']:>8g} {e['trials']:>6} "
            f"{fmt(rate, '7.1f'):>7} "
            f"{fmt(e['initial_error_median_m'], '11.4g'):>11} "
            f"{fmt(e['final_rms_median_m'], '12.3g'):>12} {fmt(e['std_ratio'], '9.3f'):>9}"
        )
    print(
        f"wrote {out_dir}/trials.csv, summary.json, convergence.png, accuracy_noise.png, "
        f"accuracy_configs.png in {time.perf_counter() - started:.1f} s on "
        f"{len(jax.devices())} device(s)"
    )
    return 0
