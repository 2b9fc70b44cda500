"""jaxcal benchmarks (issue 5): `make bench` (full, a few minutes) or `make bench-quick` (< 60 s).

    .venv/bin/python benchmarks/run.py [--quick] [--json FILE] [--sections a,b,...]

Prints one table row per measurement as it is taken, then the targets with PASS/MISS, and
writes the rows as a JSON list (default ``benchmarks/results/bench.json``, or
``bench-quick.json`` with --quick). Every row has ``name, robot, method, n_configs, seconds,
us_per_config, compile_seconds, peak_rss_mb`` (None where not applicable) plus extras
(``detail``, ``repeats``, ``speedup_vs_numpy``, ...). The first row (``environment``) records
versions and the machine; rows named ``target`` record each target and its verdict.

Timing rules: ``seconds`` is the median over repeats after a warm-up call, with
`jax.block_until_ready` on every JAX output; ``compile_seconds`` is the first call minus that
median (tracing + XLA compilation), or `.lower().compile()` where stated. jaxcal's persistent
compilation cache is switched off here (``JAXCAL_CACHE_DIR=off``) so compile times are honest.
``peak_rss_mb`` is the process's peak resident set so far (ru_maxrss); the 1,000,000-
configuration test runs in a child process so that its peak is its own.

The NumPy baseline (benchmarks/numpy_baseline.py) is measured in the same run on the same data;
``speedup_vs_numpy`` = NumPy seconds / jaxcal seconds. NumPy calls are not warmed up (nothing
to compile) and are repeated fewer times when slow.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("JAXCAL_CACHE_DIR", "off")  # honest compile times: no persistent cache
# --tuned: two process settings that must be made before NumPy and JAX load (see README).
TUNED_ENV = {
    "XLA_FLAGS": "--xla_cpu_use_fusion_emitters=false",
    "OPENBLAS_NUM_THREADS": "1",
}
if "--tuned" in sys.argv:
    for _key, _value in TUNED_ENV.items():
        _old = os.environ.get(_key, "")
        if _value not in _old:
            os.environ[_key] = f"{_old} {_value}".strip() if _key == "XLA_FLAGS" else _value

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(1, str(ROOT))  # jaxcal from this checkout when it is not installed

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy_baseline as nb  # noqa: E402
import peers  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal import _sampling, _simulate, _sweep  # noqa: E402
from jaxcal._calibrate import _solve_problem, plane_start_from_points  # noqa: E402

METHODS = ("position", "pose", "plane-known", "plane-unknown", "point")
SOLVERS = ("lm", "gn")
NOISE = _simulate.Noise(sensor=1e-5, orientation=1e-5, joints=1e-5)
ERRORS = _simulate.ErrorScale(1e-3, 1e-3)
POOL = 2000  # constraint-satisfying configurations drawn per method, tiled to larger N
GROUP = 5  # configurations per common point (point method)
TARGETS_MB = 2048.0

ROWS: list[dict] = []
STARTED = time.perf_counter()
BUDGET = 3.0  # seconds of repeats per measurement at most (at least one repeat)
QUICK = False
CHILD_ROWS = "--child-axes" in sys.argv  # a child also prints each row as JSON
ROW_PREFIX = "ROW "
SLOW_OBSERVATION = 20.0  # s a call projected from the smaller N: skip the larger N
SLOW_CALIBRATE = 1.0  # s at N=1,000: then N=10,000 is skipped (keeps `make bench` ~10 min)
SECTION = ""  # the section a row belongs to (rows carry it as "section")


# ----------------------------------------------------------------------------- measuring


def peak_rss_mb() -> float:
    """Peak resident set of this process, MB: VmHWM (Linux), else ru_maxrss.

    VmHWM belongs to the current address space; ru_maxrss of a child started by fork + exec
    also counts the parent's resident set at the fork, so it would overstate a child's peak."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def block(value):
    return jax.block_until_ready(value)


def measure(fn, warmup=True, min_repeats=5, min_seconds=0.3, max_repeats=200, budget=None):
    """(first-call seconds or None, median seconds, repeats).

    Repeats at least ``min_repeats`` times and for at least ``min_seconds``; ``budget`` (s)
    caps the repeats of slow calls (at least one repeat is always taken)."""
    budget = BUDGET if budget is None else budget
    first = None
    if warmup:
        t0 = time.perf_counter()
        block(fn())
        first = time.perf_counter() - t0
    times = []
    begin = time.perf_counter()
    while True:
        t0 = time.perf_counter()
        block(fn())
        times.append(time.perf_counter() - t0)
        spent = time.perf_counter() - begin
        if len(times) >= max_repeats:
            break
        if len(times) >= min_repeats and spent >= min_seconds:
            break
        if spent + times[-1] > budget and spent >= min_seconds:
            break
    return first, float(np.median(times)), len(times)


def measure_numpy(fn, budget=None):
    """NumPy calls (nothing to compile, so no warm-up): 1 to 5 repeats within ``budget``."""
    _, median, n = measure(fn, warmup=False, min_repeats=5, min_seconds=0.2, budget=budget)
    return median, n


HEADER = (
    f"{'name':<26} {'robot':<8} {'method':<14} {'detail':<20} {'N':>8} {'seconds':>10} "
    f"{'us/config':>10} {'compile s':>9} {'vs numpy':>9} {'RSS MB':>7}  notes"
)


def _fmt(value, spec):
    return format(value, spec) if isinstance(value, int | float) and value is not None else "-"


def add(name, robot, method, n, seconds, compile_seconds=None, detail="", notes="", **extra):
    us = seconds / n * 1e6 if (seconds is not None and n) else None
    row = dict(
        name=name,
        robot=robot,
        method=method,
        n_configs=n,
        seconds=seconds,
        us_per_config=us,
        compile_seconds=None if compile_seconds is None else max(compile_seconds, 0.0),
        peak_rss_mb=round(peak_rss_mb(), 1),
        detail=detail,
        section=SECTION,
        **extra,
    )
    if notes:
        row["notes"] = notes
    ROWS.append(row)
    if CHILD_ROWS:
        print(ROW_PREFIX + json.dumps(row, default=_json_default), flush=True)
    speed = row.get("speedup_vs_numpy")
    print(
        f"{name:<26} {robot or '-':<8} {method or '-':<14} {detail:<20} {_fmt(n, '>8d')} "
        f"{_fmt(seconds, '>10.4g')} {_fmt(us, '>10.4g')} {_fmt(row['compile_seconds'], '>9.3g')}"
        f" {(_fmt(speed, '>8.3g') + 'x') if speed else '        -'} "
        f"{row['peak_rss_mb']:>7.0f}  {notes}",
        flush=True,
    )
    return row


def find(name, **keys):
    for row in reversed(ROWS):
        if row["name"] == name and all(row.get(k) == v for k, v in keys.items()):
            return row
    return None


def section(title, key):
    global SECTION
    SECTION = key
    print(f"\n== {title}  (t = {time.perf_counter() - STARTED:.0f} s)", flush=True)


# ----------------------------------------------------------------------------- robots and data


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


def layout(robot) -> nb.Layout:
    return nb.Layout.from_names(robot.parameter_names, robot.structure.joint_types)


def point_data(real, nominal, n, rng, noise=NOISE):
    """Point-method data in blocks of 50 common points, a block redrawn when one of its points
    is out of reach (jaxcal's simulate_data raises for the whole set then)."""
    joints, ids, groups = [], [], 0
    block_configs = 50 * GROUP
    while sum(len(j) for j in joints) < n:
        m = min(block_configs, n - sum(len(j) for j in joints))
        m = max(GROUP * 2, m - m % GROUP)
        for _attempt in range(10):
            try:
                data, _ = _simulate.simulate_data(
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


class Data:
    """One method's data for a robot: joints, targets, point ids, plane (known or start)."""

    def __init__(self, method, joints, targets=None, ids=None, plane=None):
        self.method, self.joints, self.targets, self.ids, self.plane = (
            method,
            np.asarray(joints),
            targets,
            ids,
            plane,
        )

    @property
    def n(self):
        return len(self.joints)

    def tiled(self, n) -> Data:
        """The first n configurations, cycling over the pool (groups stay whole)."""
        p = self.n
        idx = np.arange(n) % p
        targets = None if self.targets is None else self.targets[idx]
        ids = None
        if self.ids is not None:
            ids = self.ids[idx] + (np.arange(n) // p) * (int(self.ids.max()) + 1)
        return Data(self.method, self.joints[idx], targets, ids, self.plane)


def simulate(real, nominal, method, n, rng, plane) -> Data:
    if method == "point":
        joints, ids = point_data(real, nominal, n, rng)
        return Data(method, joints, ids=ids)
    data, _ = _simulate.simulate_data(real, nominal, method, n, rng, noise=NOISE, planes={0: plane})
    if method == "plane-unknown":
        return Data(method, data.joints, plane=plane_start_from_points(nominal, data.joints)[0])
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


# ----------------------------------------------------------------------------- sections


def jitted_kinematics(robot):
    """(jaxcal.dgm, jaxcal.terminal_point), each jitted over (params, q) for this structure."""
    structure = robot.structure
    return (
        jax.jit(lambda p, q: jaxcal.dgm(jaxcal.Robot(structure, p), q)),
        jax.jit(lambda p, q: jaxcal.terminal_point(jaxcal.Robot(structure, p), q)),
    )


def bench_dgm(name, robot, sizes, numpy_sizes, rng, transform_sizes=None):
    """jaxcal.dgm (N, 4, 4) and terminal_point, jitted over (params, q), vs NumPy's 4x4 chain.
    ``transform_sizes``: where to time jaxcal.dgm (default: all sizes; each size compiles)."""
    transform_sizes = sizes if transform_sizes is None else transform_sizes
    jit_dgm, jit_point = jitted_kinematics(robot)
    lay, params = layout(robot), np.asarray(robot.params)
    for n in sizes:
        joints = _sampling.random_joints(robot, n, rng)
        q = jnp.asarray(joints)
        timed = {}
        for method, fn in (("transform", jit_dgm), ("terminal_point", jit_point)):
            if method == "transform" and n not in transform_sizes:
                continue
            timed[method] = measure(lambda fn=fn, q=q: fn(robot.params, q))
        base = None
        if n in numpy_sizes:
            seconds, reps = measure_numpy(lambda joints=joints: nb.dgm(lay, params, joints))
            reference = nb.dgm(lay, params, joints[:1000])[:, :3, 3]
            points = np.asarray(jit_point(robot.params, q[:1000]))
            err = float(np.max(np.abs(reference - points)))
            base = add(
                "numpy_dgm", name, "transform", n, seconds, detail="4x4 matmul chain",
                repeats=reps, notes=f"max |P_numpy - P_jaxcal| = {err:.1e} m",
            )  # fmt: skip
        for method, (first, seconds, reps) in timed.items():
            add(
                "dgm", name, method, n, seconds, first - seconds, repeats=reps,
                detail="jaxcal.dgm (N,4,4)" if method == "transform" else "terminal_point",
                speedup_vs_numpy=base["seconds"] / seconds if base else None,
            )  # fmt: skip


def bench_observation(name, robot, pools, methods, sizes, numpy_sizes):
    """jaxcal.observation_matrix (jitted jacfwd) vs NumPy forward differences, same data."""
    for method in methods:
        previous = None  # (n, seconds) of the last size measured
        for n in sizes:
            if previous and previous[1] * n / previous[0] > SLOW_OBSERVATION:
                add(
                    "observation_matrix", name, method, n, None, skipped=True,
                    notes=f"skipped: {previous[1]:.2g} s at N={previous[0]:,} projects to "
                    f"{previous[1] * n / previous[0]:.3g} s a call",
                )  # fmt: skip
                continue
            d = pools[method].tiled(n)
            problem = jaxcal.Problem(robot.structure, (jax_term(robot, d),))
            x = problem.initial_vector(robot)
            first, seconds, reps = measure(
                lambda problem=problem, x=x: jaxcal.observation_matrix(problem, x),
                min_repeats=3 if n >= 100_000 else 5,
            )
            previous = (n, seconds)
            base = None
            if n in numpy_sizes.get(method, ()):
                residual, x0 = numpy_problem(robot, d)
                np_seconds, np_reps = measure_numpy(
                    lambda residual=residual, x0=x0: nb.observation_matrix(residual, x0)
                )
                small = d.tiled(min(n, 1000))
                r_small, _ = numpy_problem(robot, small)
                p_small = jaxcal.Problem(robot.structure, (jax_term(robot, small),))
                w_np = nb.observation_matrix(r_small, x0)
                w_jax = np.asarray(jaxcal.observation_matrix(p_small, x))
                err = float(np.max(np.abs(w_np - w_jax)) / max(np.max(np.abs(w_jax)), 1e-300))
                base = add(
                    "numpy_observation_matrix", name, method, n, np_seconds, repeats=np_reps,
                    detail=f"forward FD, {len(x0)} cols",
                    notes=f"max |W_fd - W_jax| / max |W| = {err:.1e}",
                )  # fmt: skip
            add(
                "observation_matrix", name, method, n, seconds, first - seconds, repeats=reps,
                detail=f"jacfwd, {problem.n_rows // n} row x {len(x)} col",
                speedup_vs_numpy=base["seconds"] / seconds if base else None,
            )  # fmt: skip


def bench_identifiable(name, robot, pools, methods):
    """structural_identifiability (draws constraint-satisfying configurations, W, QR), and
    identify_base_parameters alone on a precomputed W of the same size."""
    idents = {}
    for method in methods:
        problem = jaxcal.Problem(robot.structure, (jax_term(robot, pools[method].tiled(100)),))
        result = {}

        def run(problem=problem, result=result):
            result["ident"] = jaxcal.structural_identifiability(robot, problem)

        first, seconds, reps = measure(run, min_repeats=3, min_seconds=0.5)
        ident = result["ident"]
        idents[method] = ident
        n = jaxcal._calibrate.analysis_configs(robot)
        add(
            "identifiable", name, method, n, seconds, first - seconds, repeats=reps,
            detail="structural (draw+W+QR)",
            notes=f"rank {ident.rank}/{len(ident.parameters)}",
        )  # fmt: skip
        synthetic = jaxcal.Problem(
            robot.structure,
            (
                jaxcal._calibrate.synthetic_term(
                    robot, problem.terms[0], n, np.random.default_rng(0)
                ),
            ),
        )
        w = np.asarray(jaxcal.observation_matrix(synthetic, synthetic.initial_vector(robot)))
        names = synthetic.parameter_names
        _, seconds, reps = measure(
            lambda w=w, names=names: jaxcal.identify_base_parameters(w, names)
        )
        add(
            "identifiable", name, method, n, seconds, None, repeats=reps,
            detail="identify_base_parameters", notes=f"W {w.shape[0]}x{w.shape[1]}",
        )  # fmt: skip
    return idents


def bench_calibrate(name, robot, real, plane, idents, combos, numpy_combos, rng):
    """jaxcal.calibrate (precomputed identifiability) and the jitted solve alone, per method,
    size and solver; NumPy Gauss-Newton on the same data. combos: (method, n, solver)."""
    datasets = {}
    for method, n in list(dict.fromkeys([(m, n) for m, n, _ in combos] + list(numpy_combos))):
        datasets[method, n] = simulate(real, robot, method, n, rng, plane)
    numpy_rows = {}
    for method, n in numpy_combos:
        d = datasets[method, n]
        residual, x0 = numpy_problem(robot, d)
        free = numpy_free(robot, d, idents[method])
        out = {}

        def run(residual=residual, x0=x0, free=free, out=out):
            out["result"] = nb.gauss_newton(residual, x0, free)

        seconds, reps = measure_numpy(run)
        x, iterations, converged = out["result"]
        rms = float(np.sqrt(np.mean(residual(x) ** 2)))
        numpy_rows[method, n] = add(
            "numpy_calibrate", name, method, n, seconds, repeats=reps,
            detail="gn (FD + lstsq)", iterations=iterations, converged=bool(converged),
            rms_after=rms, n_unknowns=len(free),
            notes=f"{'converged' if converged else 'NOT converged'}, {iterations} it, rms "
            f"{rms:.2g}, {len(free)} unknowns",
        )  # fmt: skip
    taken = {}  # (method, solver) -> seconds at the largest N so far
    for method, n, solver in combos:
        before = taken.get((method, solver))
        if n >= 10_000 and before is not None and before > SLOW_CALIBRATE:
            add(
                "calibrate", name, method, n, None, detail=f"{solver}, jaxcal.calibrate",
                solver=solver, skipped=True,
                notes=f"skipped: {before:.2g} s at the smaller N (> {SLOW_CALIBRATE:g} s), so "
                "about 10x that here",
            )  # fmt: skip
            continue
        term = jax_term(robot, datasets[method, n])
        ident = idents[method]
        out = {}

        def run(term=term, solver=solver, ident=ident, out=out):
            out["result"] = jaxcal.calibrate(robot, term, solver=solver, identifiability=ident)

        first, seconds, reps = measure(run, min_repeats=3, min_seconds=0.5)
        taken[method, solver] = seconds
        result = out["result"]
        base = numpy_rows.get((method, n))
        add(
            "calibrate", name, method, n, seconds, first - seconds, repeats=reps,
            detail=f"{solver}, jaxcal.calibrate", solver=solver, status=result.status,
            iterations=result.iterations, rms_after=result.rms_after,
            speedup_vs_numpy=base["seconds"] / seconds if base else None,
            notes=f"{result.status}, {result.iterations} it, rms {result.rms_after:.2g}",
        )  # fmt: skip
        # The jitted solve alone (no excitation check, covariance, SVD or report); its compile
        # time is taken apart with .lower().compile().
        problem = jaxcal.Problem(robot.structure, (term,))
        x0 = problem.initial_vector(robot)
        kept = tuple(int(i) for i in np.flatnonzero(ident.kept_mask))
        options = jaxcal.SolverOptions()
        compile_seconds = None
        if not QUICK and n == 1000:  # compile time barely depends on N
            # .lower().compile() would hit the in-memory cache filled by the calls above.
            jax.clear_caches()
            t0 = time.perf_counter()
            _solve_problem.lower(problem, x0, options, kept, solver).compile()
            compile_seconds = time.perf_counter() - t0
        _, seconds, reps = measure(
            lambda problem=problem, x0=x0, opts=options, kept=kept, solver=solver: _solve_problem(
                problem, x0, opts, kept, solver
            ),
            warmup=True,  # jaxcal.calibrate compiles its own program, not this one
            min_repeats=3,
            min_seconds=0.5,
        )
        add(
            "calibrate_solve", name, method, n, seconds, compile_seconds, repeats=reps,
            detail=f"{solver}, _solve_problem", solver=solver,
            speedup_vs_numpy=base["seconds"] / seconds if base else None,
            notes=f"{seconds / max(result.iterations, 1) * 1e3:.3g} ms/iteration"
            + ("" if compile_seconds is None else "; compile = .lower().compile()"),
        )  # fmt: skip


def bench_sweep(name, robot, n_trials, n_configs, chunk, n_sequential, n_numpy, rng):
    """Many calibrations at once: jax.vmap of jaxcal.levenberg_marquardt over simulated
    method-2 problems (each trial its own real robot and data), in chunks of ``chunk``."""
    plane = _sampling.generic_plane(robot, rng)
    problems, x_full, dats = [], [], []
    t0 = time.perf_counter()
    for _ in range(n_trials):
        real = _simulate.perturb(robot, ERRORS, rng)
        d = simulate(real, robot, "plane-unknown", n_configs, rng, plane)
        problem = jaxcal.Problem(robot.structure, (jax_term(robot, d),))
        problems.append(problem)
        x_full.append(np.asarray(problem.initial_vector(robot)))
        dats.append(d)
    setup = time.perf_counter() - t0
    charts = {p.terms[0].charts for p in problems}
    if len(charts) != 1:
        raise RuntimeError(f"trials use different plane charts: {charts}")
    ident = jaxcal.structural_identifiability(robot, problems[0])
    kept = tuple(int(i) for i in np.flatnonzero(ident.kept_mask))
    kept_idx = jnp.asarray(kept)
    options = jaxcal.SolverOptions()

    def residual_fn(x_kept, args):
        prob, base = args
        return prob.residuals(base.at[kept_idx].set(x_kept))

    @jax.jit
    def solve_batch(xs, probs, options):
        def one(x, prob):
            sol = jaxcal.levenberg_marquardt(residual_fn, x[kept_idx], (prob, x), options)
            return sol.x, sol.status, sol.iterations, sol.cost

        return jax.vmap(one)(xs, probs)

    @jax.jit
    def solve_mapped(xs, probs, options):
        def one(args):
            x, prob = args
            sol = jaxcal.levenberg_marquardt(residual_fn, x[kept_idx], (prob, x), options)
            return sol.x, sol.status, sol.iterations, sol.cost

        return jax.lax.map(one, (xs, probs))

    chunks = []
    for start in range(0, n_trials, chunk):
        stop = min(start + chunk, n_trials)
        idx = list(range(start, stop)) + [stop - 1] * (chunk - (stop - start))  # pad the last
        probs = jax.tree.map(lambda *leaves: jnp.stack(leaves), *[problems[i] for i in idx])
        chunks.append((jnp.asarray(np.stack([x_full[i] for i in idx])), probs, stop - start))

    def timed(solver_fn):
        """(outputs, first-call seconds, median seconds over all chunks, repeats)."""
        outputs = []

        def run_all():
            outputs[:] = block([solver_fn(xs, probs, options) for xs, probs, _ in chunks])

        t0 = time.perf_counter()
        block(solver_fn(chunks[0][0], chunks[0][1], options))
        first_call = time.perf_counter() - t0
        _, median, repeats = measure(run_all, warmup=False, min_repeats=3, min_seconds=0.0)
        return outputs, first_call, median, repeats

    outs, first, seconds, reps = timed(solve_batch)
    one_chunk = seconds / len(chunks)
    status = np.concatenate([np.asarray(o[1])[: c[2]] for o, c in zip(outs, chunks, strict=True)])
    iters = np.concatenate([np.asarray(o[2])[: c[2]] for o, c in zip(outs, chunks, strict=True)])
    converged = float(np.mean(status == 1))

    # The same chunks with lax.map: one compiled loop over the trials, each trial's solve
    # stopping on its own (vmap runs every trial for as many iterations as the slowest).
    mapped, first_mapped, seconds_mapped, reps_mapped = timed(solve_mapped)
    agree = max(
        float(np.max(np.abs(np.asarray(a[0]) - np.asarray(b[0]))))
        for a, b in zip(outs, mapped, strict=True)
    )

    # The same solves one after the other (the path jaxcal.calibrate takes), and NumPy GN.
    seq_times = []
    for i in range(n_sequential + 1):
        t1 = time.perf_counter()
        block(_solve_problem(problems[i], jnp.asarray(x_full[i]), options, kept, "lm"))
        if i:  # the first call compiles
            seq_times.append(time.perf_counter() - t1)
    seq_per_trial = float(np.median(seq_times))
    np_times = []
    for i in range(n_numpy):
        residual, x0 = numpy_problem(robot, dats[i])
        free = numpy_free(robot, dats[i], ident)
        t1 = time.perf_counter()
        nb.gauss_newton(residual, x0, free)
        np_times.append(time.perf_counter() - t1)
    np_per_trial = float(np.median(np_times))
    add(
        "numpy_sweep", name, "plane-unknown", n_configs, np_per_trial * n_trials,
        detail="gn per trial (FD+lstsq)", n_trials=n_trials, repeats=n_numpy,
        trials_per_second=1.0 / np_per_trial,
        notes=f"{1.0 / np_per_trial:.3g} trials/s (median of {n_numpy} trials) x {n_trials}",
    )  # fmt: skip
    add(
        "sweep", name, "plane-unknown", n_configs, seq_per_trial * n_trials,
        detail="sequential solves", n_trials=n_trials, repeats=n_sequential,
        trials_per_second=1.0 / seq_per_trial, speedup_vs_numpy=np_per_trial / seq_per_trial,
        notes=f"{1.0 / seq_per_trial:.4g} trials/s (_solve_problem, median of {n_sequential})"
        f" x {n_trials}",
    )  # fmt: skip
    add(
        "sweep", name, "plane-unknown", n_configs, seconds, first - one_chunk,
        detail=f"vmap LM, chunk {chunk}", n_trials=n_trials, chunk=chunk, repeats=reps,
        trials_per_second=n_trials / seconds,
        speedup_vs_numpy=np_per_trial * n_trials / seconds,
        converged_fraction=converged, median_iterations=float(np.median(iters)),
        setup_seconds=setup,
        notes=f"{n_trials / seconds:.4g} trials/s; {100 * converged:.0f}% converged, "
        f"median {np.median(iters):.0f} it (max {iters.max()})",
    )  # fmt: skip
    add(
        "sweep", name, "plane-unknown", n_configs, seconds_mapped,
        first_mapped - seconds_mapped / len(chunks), detail=f"lax.map LM, chunk {chunk}",
        n_trials=n_trials, chunk=chunk, repeats=reps_mapped,
        trials_per_second=n_trials / seconds_mapped,
        speedup_vs_numpy=np_per_trial * n_trials / seconds_mapped,
        notes=f"{n_trials / seconds_mapped:.4g} trials/s; max |x_map - x_vmap| = {agree:.1e}",
    )  # fmt: skip


def bench_sweep_trials(name, n_trials, n_configs, chunk, modes=("map", "vmap")):
    """Whole Monte Carlo trials as `jaxcal sweep` runs them (real-robot draw, data generation
    on the plane, the noisy solve and its noise-free twin, held-out scoring), method 2 LM,
    through `_sweep.run_chunk` with each batching mode; trials/s over ``n_trials``."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(
            f'robot = "{ROOT / "configs" / "puma560.toml"}"\nmethods = ["plane-unknown"]\n'
            f'solvers = ["lm"]\nerror_levels = [0.001]\nnoise = [[1e-5, 1e-5]]\n'
            f'n_configs = [{n_configs}]\nplanes = ["0.3,0.2,-1.5"]\ntrials = {n_trials}\n'
            f"chunk = {chunk}\nseed = 0\n"
        )
        study = _sweep.load_study(path)
    cell = study.cells()[0]
    setup, regroup, planes_rows, _ = _sweep._method_setup(
        study, cell.method, cell.solver, n_configs
    )
    options = jaxcal.SolverOptions(max_iterations=study.max_iterations)
    mesh = _sweep.device_mesh()
    default = _sweep.batching(mesh)
    outs = {}
    for mode in modes:
        starts = range(0, n_trials, chunk)

        def run_all(mode=mode, starts=starts):
            outs[mode] = [
                _sweep.run_chunk(
                    setup, study.robot, planes_rows, regroup,
                    _sweep.trial_keys(0, 0, start, min(chunk, n_trials - start)),
                    cell, options, mesh, mode=mode,
                )
                for start in starts
            ]  # fmt: skip

        first, seconds, reps = measure(run_all, min_repeats=1, min_seconds=0.0)
        merged = {k: np.concatenate([o[k] for o in outs[mode]]) for k in outs[mode][0]}
        outs[mode] = merged
        converged = float(np.mean(merged["status"] == 1))
        add(
            "sweep", name, "plane-unknown", n_configs, seconds, first - seconds,
            detail=f"whole trials, {mode}", n_trials=n_trials, chunk=chunk, repeats=reps,
            trials_per_second=n_trials / seconds, batching=mode, default=mode == default,
            converged_fraction=converged,
            notes=f"{n_trials / seconds:.4g} trials/s (data, noisy + noise-free solves, "
            f"scoring); {100 * converged:.0f}% converged"
            + ("; jaxcal sweep's default here" if mode == default else ""),
        )  # fmt: skip
    if len(outs) == 2:
        gap = float(np.max(np.abs(outs["map"]["final_rms"] - outs["vmap"]["final_rms"])))
        print(f"  map vs vmap: max |final rms difference| = {gap:.1e} m")


def bench_peers(name, robot, sizes, rng):
    """pybotics (optional, see peers.py) on the same PUMA 560 data as jaxcal: its forward
    kinematics one configuration at a time, and its scipy least-squares calibration from
    position data; jaxcal.calibrate (LM) timed on exactly those data."""
    if not peers.available():
        add(
            "peer_calibrate", name, "position", None, None, detail="pybotics", skipped=True,
            notes=f"pybotics not installed; {peers.INSTALL_HINT}",
        )  # fmt: skip
        return
    index = robot.structure.index
    values = {n: float(robot.params[index[n]]) for n in robot.structure.parameter_names}
    n_joints = robot.n_joints
    # pybotics has no beta: the "real" robot keeps its nominal betas (zero deviation).
    real = _simulate.perturb(robot, ERRORS, rng)
    params = np.asarray(real.params).copy()
    for pname in robot.structure.parameter_names:
        if pname.startswith("beta"):
            params[index[pname]] = values[pname]
    real = real.with_params(params)

    joints = _sampling.random_joints(robot, 1000, rng)
    seconds, points = peers.dgm_seconds(values, n_joints, joints)
    jit_dgm, jit_point = jitted_kinematics(robot)
    err = float(np.max(np.abs(points - np.asarray(jit_point(robot.params, jnp.asarray(joints))))))
    _, ours, _ = measure(lambda: jit_dgm(robot.params, jnp.asarray(joints)))
    add(
        "peer_dgm", name, "transform", len(joints), seconds, detail="pybotics fk, per call",
        speedup_vs_peer=None,
        notes=f"max |P_peer - P_jaxcal| = {err:.1e} m; jaxcal.dgm on the same configurations "
        f"{ours / len(joints) * 1e6:.3g} us/config ({seconds / ours:.0f}x faster)",
    )  # fmt: skip

    probe = simulate(real, robot, "position", 100, rng, None)
    problem = jaxcal.Problem(robot.structure, (jax_term(robot, probe),))
    ident = jaxcal.structural_identifiability(robot, problem)
    for n in sizes:
        d = simulate(real, robot, "position", n, rng, None)
        peer_rows = []
        # scipy's default 'trf' is what a least_squares call gets; MINPACK's 'lm' is the
        # peer's fastest setting here (both timed; the comparison uses the faster).
        for method in ("lm", "trf"):
            peer = peers.calibrate(
                values, n_joints, ident.identifiable, d.joints, d.targets, method=method
            )
            peer_rows.append(
                add(
                    "peer_calibrate",
                    name,
                    "position",
                    n,
                    peer["seconds"],
                    detail=f"pybotics, scipy {method}",
                    repeats=1,
                    rms_after=peer["rms"],
                    n_unknowns=peer["n_unknowns"],
                    evaluations=peer["evaluations"],
                    peer_method=method,
                    converged=peer["success"],
                    notes=f"{'converged' if peer['success'] else 'NOT converged'}, "
                    f"{peer['evaluations']} residual evaluations (FD Jacobian included), "
                    f"position rms {peer['rms']:.2g} m, {peer['n_unknowns']} unknowns",
                )  # fmt: skip
            )
        best = min(peer_rows, key=lambda r: r["seconds"])
        term = jax_term(robot, d)
        out = {}

        def run(term=term, out=out):
            out["result"] = jaxcal.calibrate(robot, term, identifiability=ident)

        first, ours, reps = measure(run, min_repeats=3, min_seconds=0.5)
        result = out["result"]
        add(
            "calibrate", name, "position", n, ours, first - ours, repeats=reps,
            detail="lm, peer's data", solver="lm", status=result.status,
            iterations=result.iterations, rms_after=result.rms_after,
            speedup_vs_peer=best["seconds"] / ours,
            notes=f"{result.status}, {result.iterations} it, residual rms "
            f"{result.rms_after:.2g} m, {ident.rank} unknowns; "
            f"{best['seconds'] / ours:.0f}x faster than pybotics ({best['detail']})",
        )  # fmt: skip


def bench_memory(pool: Data, n_total, chunk, method):
    """Observation matrices for n_total configurations in chunks, in a child process."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "pool.npz"
        np.savez(
            path,
            joints=pool.joints,
            targets=np.zeros((pool.n, 0)) if pool.targets is None else pool.targets,
            normal=np.asarray(pool.plane[0]) if pool.plane else np.zeros(3),
            offset=float(pool.plane[1]) if pool.plane else 0.0,
        )
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child-chunked"]
        cmd += [str(n_total), str(chunk), method, str(path)]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=900)
    if proc.returncode != 0:
        print(proc.stderr[-3000:], file=sys.stderr)
        raise RuntimeError("chunked child failed")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    return add(
        "memory_observation_matrix", "puma560", method, n_total, out["seconds"],
        out["compile_seconds"], detail=f"chunks of {chunk:,}", chunk=chunk,
        child_peak_rss_mb=out["peak_rss_mb"], child_rss_before_mb=out["rss_before_mb"],
        notes=f"child peak RSS {out['peak_rss_mb']:.0f} MB (after import and data "
        f"{out['rss_before_mb']:.0f} MB); W folded into R by QR: rank "
        f"{out['rank']}/{out['columns']}",
    )  # fmt: skip


def child_chunked(n_total: int, chunk: int, method: str, pool_path: str) -> None:
    """Child: W for n_total configurations in chunks, each reduced into the R factor of the
    whole W (QR of [R; W_chunk]), so the whole W never exists. Prints one JSON line."""
    robot = jaxcal.load_robot(ROOT / "configs" / "puma560.toml")
    saved = np.load(pool_path)
    plane = (saved["normal"], float(saved["offset"]))
    targets = saved["targets"] if saved["targets"].shape[1] else None
    pool = Data(method, saved["joints"], targets=targets, plane=plane)
    before = peak_rss_mb()
    r_factor, times = None, []
    n_chunks = math.ceil(n_total / chunk)
    for k in range(n_chunks):
        d = pool.tiled(min(chunk, n_total - k * chunk))
        t0 = time.perf_counter()
        problem = jaxcal.Problem(robot.structure, (jax_term(robot, d),))
        w = np.asarray(jaxcal.observation_matrix(problem, problem.initial_vector(robot)))
        stacked = w if r_factor is None else np.vstack([r_factor, w])
        r_factor = np.linalg.qr(stacked, mode="r")
        del w, stacked, problem
        times.append(time.perf_counter() - t0)
    singular = np.linalg.svd(r_factor, compute_uv=False)
    steady = float(np.median(times[1:])) if len(times) > 1 else times[0]
    doc = dict(
        seconds=float(sum(times[1:]) + steady) if len(times) > 1 else times[0],
        compile_seconds=max(times[0] - steady, 0.0) if len(times) > 1 else None,
        peak_rss_mb=peak_rss_mb(),
        rss_before_mb=before,
        rank=int(np.sum(singular > 1e-9 * singular[0])),
        columns=int(r_factor.shape[1]),
    )
    print(json.dumps(doc))


AXES_ROBOTS = ("puma560", "iiwa7", "synth12")
AXES_TIMEOUT = 120.0  # s per robot; a compile that blows up is reported, not waited for


def axes_robot(name: str) -> jaxcal.Robot:
    if name.startswith("synth"):
        return synthetic_robot(int(name[5:]))
    return jaxcal.load_robot(ROOT / "configs" / f"{name}.toml")


def child_axes(name: str) -> None:
    """Child: DGM, W (position) and calibrate for one robot; each row also as a ROW line."""
    global SECTION
    SECTION = "axes"
    robot = axes_robot(name)
    rng = np.random.default_rng(11)
    r_real = _simulate.perturb(robot, ERRORS, rng)
    # jaxcal.dgm compiles once per size (for 12 axes that took about a minute): one size.
    bench_dgm(name, robot, (10_000, 100_000), (10_000,), rng, transform_sizes=(10_000,))
    pool = {"position": simulate(r_real, robot, "position", POOL, rng, None)}
    bench_observation(name, robot, pool, ("position",), (10_000, 100_000), {"position": (10_000,)})
    d = simulate(r_real, robot, "position", 100, rng, None)
    problem = jaxcal.Problem(robot.structure, (jax_term(robot, d),))
    ident = {"position": jaxcal.structural_identifiability(robot, problem)}
    bench_calibrate(
        name, robot, r_real, None, ident, [("position", 1000, "lm")], [("position", 1000)], rng
    )


def bench_axes_in_child(name: str, timeout: float) -> None:
    """Runs child_axes in a child process (its own peak RSS; a hang costs at most timeout)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child-axes", name]
    timed_out = False
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=timeout)
        output = proc.stdout
    except subprocess.TimeoutExpired as err:
        timed_out = True
        output = err.stdout.decode() if isinstance(err.stdout, bytes) else (err.stdout or "")
    last = None
    for line in output.splitlines():
        if line.startswith(ROW_PREFIX):
            row = json.loads(line[len(ROW_PREFIX) :])
            row["child_peak_rss_mb"] = row.pop("peak_rss_mb")
            row["peak_rss_mb"] = round(peak_rss_mb(), 1)
            ROWS.append(row)
            last = row
        elif line.strip():
            print(line, flush=True)
    if timed_out:
        after = (
            "nothing" if last is None else f"{last['name']} {last['method']} N={last['n_configs']}"
        )
        add(
            "axes_timeout", name, "position", None, None, timed_out_seconds=timeout,
            notes=f"child killed after {timeout:g} s; last row done: {after}",
        )  # fmt: skip


# ----------------------------------------------------------------------------- targets


def check_targets() -> list[dict]:
    targets = []

    def target(text, row, key, limit, better="lower", unit=""):
        value = None if row is None else row.get(key)
        if value is None:
            verdict = "n/a"
        elif better == "lower":
            verdict = "PASS" if value <= limit else "MISS"
        else:
            verdict = "PASS" if value >= limit else "MISS"
        ratio = None if value is None else (value / limit if better == "lower" else limit / value)
        entry = dict(
            name="target", robot="puma560", method=row and row.get("method"),
            n_configs=row and row.get("n_configs"), seconds=row and row.get("seconds"),
            us_per_config=row and row.get("us_per_config"),
            compile_seconds=row and row.get("compile_seconds"),
            peak_rss_mb=round(peak_rss_mb(), 1), detail=text, target=text, measured=value,
            limit=limit, unit=unit, verdict=verdict, off_by=ratio,
        )  # fmt: skip
        targets.append(entry)
        shown = "-" if value is None else f"{value:.4g} {unit}"
        factor = "" if ratio is None or verdict != "MISS" else f"  ({ratio:.3g}x off)"
        print(f"  {verdict:<5} {text:<62} measured {shown:<16} limit {limit:g} {unit}{factor}")

    w = find("observation_matrix", section="observation", method="plane-known", n_configs=100_000)
    target("W, method 1 (plane-known), N=100,000: us/config", w, "us_per_config", 1.0, unit="us")
    target(
        "W, method 1, N=100,000: speedup vs NumPy FD (same run)",
        w, "speedup_vs_numpy", 20.0, better="higher", unit="x",
    )  # fmt: skip
    dgm = find("dgm", section="dgm", method="transform", n_configs=100_000)
    target("DGM jaxcal.dgm (N,4,4), N=100,000: us/config", dgm, "us_per_config", 0.3, unit="us")
    point = find("dgm", section="dgm", method="terminal_point", n_configs=100_000)
    target("DGM terminal point only (info), N=100,000: us/config", point, "us_per_config", 0.3,
           unit="us")  # fmt: skip
    cal = find(
        "calibrate", section="calibrate", method="plane-unknown", n_configs=1000, solver="lm"
    )
    target("calibrate LM, method 2 (plane-unknown), N=1,000: seconds", cal, "seconds", 0.020,
           unit="s")  # fmt: skip
    target("calibrate LM, method 2, N=1,000: compile seconds", cal, "compile_seconds", 3.0,
           unit="s")  # fmt: skip
    mem = find("memory_observation_matrix", method="plane-known", chunk=100_000)
    target("W for 1,000,000 configs in chunks: child peak RSS", mem, "child_peak_rss_mb",
           TARGETS_MB, unit="MB")  # fmt: skip
    return targets


# ----------------------------------------------------------------------------- main


def environment(quick: bool) -> dict:
    return dict(
        name="environment", robot=None, method=None, n_configs=None, seconds=None,
        us_per_config=None, compile_seconds=None, peak_rss_mb=round(peak_rss_mb(), 1),
        detail=("quick" if quick else "full") + (" tuned" if "--tuned" in sys.argv else ""),
        jax=jax.__version__, numpy=np.__version__,
        jaxcal=jaxcal.__version__, python=platform.python_version(),
        machine=platform.processor() or platform.machine(), cpu_count=os.cpu_count(),
        backend=jax.default_backend(), x64=bool(jax.config.jax_enable_x64),
        jaxcal_cache_dir=os.environ.get("JAXCAL_CACHE_DIR"),
        xla_flags=os.environ.get("XLA_FLAGS"),
        openblas_num_threads=os.environ.get("OPENBLAS_NUM_THREADS"),
        load_average_start=_load(),
        git=_git_state(),
        date=time.strftime("%Y-%m-%d %H:%M:%S"),
    )  # fmt: skip


def main(argv=None) -> int:
    global BUDGET, QUICK
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sizes; under 60 s")
    parser.add_argument("--json", help="where to write the rows (default benchmarks/results/)")
    parser.add_argument(
        "--tuned",
        action="store_true",
        help="run with " + ", ".join(f"{k}={v}" for k, v in TUNED_ENV.items()),
    )
    parser.add_argument(
        "--sections",
        default="dgm,observation,identifiable,calibrate,peers,sweep,memory,axes",
        help="comma-separated subset to run (default: all)",
    )
    parser.add_argument(
        "--peer-sizes",
        default="100",
        help="N for the peer-library calibration, comma-separated (default 100; 1000 takes "
        "minutes)",
    )
    parser.add_argument("--child-chunked", nargs=4, help=argparse.SUPPRESS)
    parser.add_argument("--child-axes", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child_chunked:
        n, chunk, method, pool_path = args.child_chunked
        child_chunked(int(n), int(chunk), method, pool_path)
        return 0
    if args.child_axes:
        child_axes(args.child_axes)
        return 0

    quick = QUICK = args.quick
    BUDGET = 3.0
    sections = set(args.sections.split(","))
    env = environment(quick)
    ROWS.append(env)
    print(
        f"jaxcal {jaxcal.__version__} benchmarks ({env['detail']}): jax {jax.__version__} "
        f"{env['backend']}, float64, {os.cpu_count()} CPUs, numpy {np.__version__}, "
        f"load average {env['load_average_start']}, git {env['git']}"
    )
    print(
        f"JAXCAL_CACHE_DIR={env['jaxcal_cache_dir']} (persistent XLA cache off), "
        f"XLA_FLAGS={env['xla_flags'] or '-'}, OPENBLAS_NUM_THREADS="
        f"{env['openblas_num_threads'] or '-'}"
    )
    print(
        "seconds: median after warm-up; compile s: first call - median; vs numpy: NumPy s / "
        "jaxcal s, same run and data; RSS MB: process peak so far\n"
    )
    print(HEADER)

    rng = np.random.default_rng(2024)
    puma = jaxcal.load_robot(ROOT / "configs" / "puma560.toml")
    real = _simulate.perturb(puma, ERRORS, rng)
    plane = _sampling.generic_plane(puma, rng)

    if "dgm" in sections:
        section(
            "DGM (PUMA 560): jaxcal.dgm (N,4,4) and terminal point; NumPy 4x4 matmul chain", "dgm"
        )
        sizes = (1000, 100_000) if quick else (100, 1000, 10_000, 100_000)
        bench_dgm("puma560", puma, sizes, sizes, rng)

    pools = {}
    if sections & {"observation", "identifiable", "memory"}:
        methods = ("plane-known", "position") if quick else METHODS
        if "identifiable" in sections:
            methods = tuple(dict.fromkeys(methods + ("plane-unknown",)))
        for method in methods:
            pools[method] = simulate(real, puma, method, 500 if quick else POOL, rng, plane)

    if "observation" in sections:
        section(
            f"observation matrix W (PUMA 560): jacfwd vs NumPy forward differences "
            f"(a pool of {pools['position'].n} constraint-satisfying configurations, tiled)",
            "observation",
        )
        if quick:
            methods, sizes = ("plane-known", "position"), (1000, 100_000)
            numpy_sizes = {"plane-known": sizes, "position": (1000,)}
        else:
            methods, sizes = METHODS, (100, 1000, 10_000, 100_000)
            numpy_sizes = {m: sizes for m in METHODS}
        bench_observation("puma560", puma, pools, methods, sizes, numpy_sizes)

    idents = {}
    if "identifiable" in sections:
        section("identifiability analysis (PUMA 560)", "identifiable")
        methods = ("plane-unknown",) if quick else METHODS
        idents = bench_identifiable("puma560", puma, pools, methods)

    if "calibrate" in sections:
        section(
            "calibrate (PUMA 560): latency after compilation; NumPy Gauss-Newton baseline",
            "calibrate",
        )
        if quick:
            combos = [("plane-unknown", 1000, "lm"), ("position", 1000, "lm")]
            numpy_combos = [("plane-unknown", 1000), ("position", 1000)]
        else:
            combos = [(m, n, s) for m in METHODS for n in (100, 1000, 10_000) for s in SOLVERS]
            numpy_combos = [(m, n) for m in METHODS for n in (100, 1000)]
            numpy_combos += [("position", 10_000), ("plane-unknown", 10_000)]
        for method in sorted({m for m, _, _ in combos} - set(idents)):
            d = simulate(real, puma, method, 100, rng, plane)
            problem = jaxcal.Problem(puma.structure, (jax_term(puma, d),))
            idents[method] = jaxcal.structural_identifiability(puma, problem)
        bench_calibrate("puma560", puma, real, plane, idents, combos, numpy_combos, rng)

    if "peers" in sections:
        section("peer library (optional): pybotics on the same PUMA 560 position data", "peers")
        # pybotics needs ~20 s at N=100 (see peers.py): the quick run times its DGM only.
        sizes = () if quick else tuple(int(n) for n in args.peer_sizes.split(",") if n)
        bench_peers("puma560", puma, sizes, rng)

    if "sweep" in sections:
        section("sweep: many calibrations at once (vmap of jaxcal.levenberg_marquardt)", "sweep")
        if quick:
            bench_sweep("puma560", puma, 64, 100, 32, 10, 2, rng)
            bench_sweep_trials(
                "puma560", 64, 100, 32, modes=(_sweep.batching(_sweep.device_mesh()),)
            )
        else:
            bench_sweep("puma560", puma, 1000, 100, 250, 30, 5, rng)
            bench_sweep_trials("puma560", 1000, 100, 250)

    if "memory" in sections:
        section(
            "memory: observation matrices for 1,000,000 configurations (child process)", "memory"
        )
        bench_memory(pools["plane-known"], 1_000_000, 100_000, "plane-known")
        if not quick:
            bench_memory(pools["position"], 1_000_000, 100_000, "position")
            bench_memory(pools["plane-known"], 1_000_000, 1_000_000, "plane-known")

    if "axes" in sections and not quick:
        section("scaling with the number of axes (position method; a child process each)", "axes")
        for name in AXES_ROBOTS:
            bench_axes_in_child(name, AXES_TIMEOUT)

    section("targets (PUMA 560, float64)", "targets")
    ROWS.extend(check_targets())
    env["total_seconds"] = time.perf_counter() - STARTED
    env["load_average_end"] = _load()
    stem = ("bench-quick" if quick else "bench") + ("-tuned" if args.tuned else "")
    path = Path(args.json) if args.json else HERE / "results" / f"{stem}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(ROWS, indent=1, default=_json_default) + "\n")
    print(
        f"\nwrote {len(ROWS)} rows to {path}; total {env['total_seconds']:.0f} s; "
        f"load average at the end {env['load_average_end']}"
    )
    return 0


def _git_state() -> str:
    """The measured jaxcal: commit, and "+dirty" when the working tree has changes."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty=+dirty"],
            capture_output=True, text=True, cwd=ROOT, timeout=10,
        )  # fmt: skip
        return out.stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def _load() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "?"


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


if __name__ == "__main__":
    sys.exit(main())
