"""Monte Carlo sweeps: whole trials as `jaxcal sweep` runs them (jaxcal.TrialRunner: the real
robot's draw, data generation on the plane, the noisy solve and its noise-free twin, held-out
scoring), method 2 with LM; in the full run also solver-only batches of
jaxcal.levenberg_marquardt over simulated method-2 problems (vmap, lax.map, one after the
other); the NumPy baseline's Gauss-Newton per trial."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import numpy_baseline as nb
from harness import ROOT
from workbench import ERRORS, jax_term, numpy_free, numpy_problem, simulate

import jaxcal

STUDY = """robot = "{robot}"
methods = ["plane-unknown"]
solvers = ["lm"]
error_levels = [0.001]
noise = [[1e-5, 1e-5]]
n_configs = [{n_configs}]
planes = ["0.3,0.2,-1.5"]
trials = {trials}
chunk = {chunk}
seed = 0
"""


def study(n_trials: int, n_configs: int, chunk: int) -> jaxcal.Study:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        robot = ROOT / "configs" / "puma560.toml"
        text = STUDY.format(robot=robot, n_configs=n_configs, trials=n_trials, chunk=chunk)
        path.write_text(text)
        return jaxcal.load_study(path)


def numpy_trials(h, name, robot, bench_data, n_configs, n_numpy):
    """NumPy Gauss-Newton per method-2 trial (its own real robot and data), the solve only."""
    ident = bench_data.identifiability("plane-unknown")
    times = []
    for _ in range(n_numpy):
        real = jaxcal.perturb(robot, ERRORS, bench_data.rng)
        d = simulate(real, robot, "plane-unknown", n_configs, bench_data.rng, bench_data.plane)
        residual, x0 = numpy_problem(robot, d)
        free = numpy_free(robot, d, ident)
        t0 = time.perf_counter()
        nb.gauss_newton(residual, x0, free)
        times.append(time.perf_counter() - t0)
    per_trial = float(np.median(times))
    return h.add(
        "numpy_sweep", name, "plane-unknown", n_configs, per_trial,
        detail="gn per trial (FD+lstsq)", repeats=n_numpy, trials_per_second=1.0 / per_trial,
        notes=f"{1.0 / per_trial:.3g} trials/s (median of {n_numpy} solves; no data generation)",
    )  # fmt: skip


def whole_trials(h, name, n_trials, n_configs, chunk, modes, base=None):
    runner_study = study(n_trials, n_configs, chunk)
    default = jaxcal.TrialRunner(runner_study).mode
    outs = {}
    for mode in [m or default for m in modes]:
        runner = jaxcal.TrialRunner(runner_study, mode=mode)
        result = {}

        def run_all(runner=runner, result=result):
            result["out"] = runner.run(0)
            return 0

        first, seconds, reps = h.measure(run_all, min_repeats=3, min_seconds=0.0)
        out = outs[mode] = result["out"]
        converged = float(np.mean(out["status"] == 1))
        per_chunk = seconds / -(-n_trials // chunk)
        h.add(
            "sweep", name, "plane-unknown", n_configs, seconds, first - seconds,
            detail=f"whole trials, {mode}", n_trials=n_trials, chunk=chunk, repeats=reps,
            trials_per_second=n_trials / seconds, batching=mode, default=mode == default,
            converged_fraction=converged, seconds_per_chunk=per_chunk,
            speedup_vs_numpy=(n_trials / seconds) / base["trials_per_second"] if base else None,
            notes=f"{n_trials / seconds:.4g} trials/s (data, noisy + noise-free solves, "
            f"scoring); {100 * converged:.0f}% converged, median "
            f"{np.median(out['iterations']):.0f} it"
            + ("; jaxcal sweep's default here" if mode == default else ""),
        )  # fmt: skip
    if len(outs) == 2:
        gap = float(np.max(np.abs(outs["map"]["final_rms"] - outs["vmap"]["final_rms"])))
        print(f"  map vs vmap: max |final rms difference| = {gap:.1e} m")


def solver_batches(h, name, robot, bench_data, n_trials, n_configs, chunk, n_sequential, base):
    """jax.vmap / lax.map of jaxcal.levenberg_marquardt over simulated method-2 problems (each
    trial its own real robot and data), in chunks; and the same solves one after the other."""
    problems = []
    ident = bench_data.identifiability("plane-unknown")
    kept = tuple(int(i) for i in np.flatnonzero(ident.kept_mask))
    t0 = time.perf_counter()
    for _ in range(n_trials):
        real = jaxcal.perturb(robot, ERRORS, bench_data.rng)
        d = simulate(real, robot, "plane-unknown", n_configs, bench_data.rng, bench_data.plane)
        problem = jaxcal.Problem(robot.structure, (jax_term(robot, d),))
        problems.append(problem.restrict(kept, problem.initial_vector(robot)))
    setup = time.perf_counter() - t0
    if len({p.problem.terms[0].charts for p in problems}) != 1:
        raise RuntimeError("trials use different plane charts")
    options = jaxcal.SolverOptions()
    residual = jaxcal.BaseProblem.residual

    @jax.jit
    def solve_vmap(bases, options):
        return jax.vmap(lambda b: jaxcal.levenberg_marquardt(residual, b.start(), b, options))(
            bases
        )

    @jax.jit
    def solve_map(bases, options):
        return jax.lax.map(
            lambda b: jaxcal.levenberg_marquardt(residual, b.start(), b, options), bases
        )

    chunks = []
    for start in range(0, n_trials, chunk):
        stop = min(start + chunk, n_trials)
        idx = list(range(start, stop)) + [stop - 1] * (chunk - (stop - start))  # pad the last
        chunks.append(jax.tree.map(lambda *leaves: jnp.stack(leaves), *[problems[i] for i in idx]))

    results = {}
    for label, fn in (("vmap", solve_vmap), ("lax.map", solve_map)):
        out = []

        def run_all(fn=fn, out=out):
            out[:] = [fn(c, options) for c in chunks]
            return out

        first, seconds, reps = h.measure(run_all, min_repeats=3, min_seconds=0.0)
        results[label] = out
        status = np.concatenate([np.asarray(o.status) for o in out])[:n_trials]
        iters = np.concatenate([np.asarray(o.iterations) for o in out])[:n_trials]
        h.add(
            "sweep", name, "plane-unknown", n_configs, seconds, first - seconds / len(chunks),
            detail=f"{label} LM, chunk {chunk}", n_trials=n_trials, chunk=chunk, repeats=reps,
            trials_per_second=n_trials / seconds, setup_seconds=setup,
            speedup_vs_numpy=(n_trials / seconds) / base["trials_per_second"],
            converged_fraction=float(np.mean(status == 1)),
            median_iterations=float(np.median(iters)),
            notes=f"{n_trials / seconds:.4g} trials/s (solves only); "
            f"{100 * np.mean(status == 1):.0f}% converged, median {np.median(iters):.0f} it "
            f"(max {iters.max()})",
        )  # fmt: skip
    agree = max(
        float(np.max(np.abs(np.asarray(a.x) - np.asarray(b.x))))
        for a, b in zip(results["vmap"], results["lax.map"], strict=True)
    )
    print(f"  vmap vs lax.map: max |x difference| = {agree:.1e}")
    times = []
    for i in range(n_sequential + 1):
        t1 = time.perf_counter()
        jax.block_until_ready(solve_jit(problems[i], options))
        if i:  # the first call compiles
            times.append(time.perf_counter() - t1)
    per_trial = float(np.median(times))
    h.add(
        "sweep", name, "plane-unknown", n_configs, per_trial * n_trials,
        detail="sequential solves", n_trials=n_trials, repeats=n_sequential,
        trials_per_second=1.0 / per_trial,
        speedup_vs_numpy=(1.0 / per_trial) / base["trials_per_second"],
        notes=f"{1.0 / per_trial:.4g} trials/s (jitted solve_base, median of {n_sequential})",
    )  # fmt: skip


solve_jit = jax.jit(jaxcal.solve_base, static_argnames=("solver",))


def run(h, bench_data, args) -> None:
    h.section("sweep: Monte Carlo trials (method 2, LM, 100 configurations)", "sweep")
    robot = bench_data.puma
    if h.quick:
        base = numpy_trials(h, "puma560", robot, bench_data, 100, 3)
        whole_trials(h, "puma560", 128, 100, 64, modes=(None,), base=base)
    else:
        base = numpy_trials(h, "puma560", robot, bench_data, 100, 10)
        solver_batches(h, "puma560", robot, bench_data, 1000, 100, 250, 30, base)
        whole_trials(h, "puma560", 1000, 100, 250, modes=("map", "vmap"), base=base)
