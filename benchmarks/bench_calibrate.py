"""Calibration latency: jaxcal.calibrate (with a precomputed identifiability: excitation check,
solve, covariance and report) and the jitted solve alone (`Problem.restrict` + `solve_base`),
per method, size and solver; the NumPy baseline's Gauss-Newton on the same data."""

from __future__ import annotations

import time

import jax
import numpy as np
import numpy_baseline as nb
from workbench import METHODS, SOLVERS, jax_term, numpy_free, numpy_problem

import jaxcal

SLOW_CALIBRATE = 1.0  # s at N=1,000: then N=10,000 is skipped (keeps `make bench` ~10 min)

solve_jit = jax.jit(jaxcal.solve_base, static_argnames=("solver",))


def bench(h, name, robot, bench_data, combos, numpy_combos, solve_compile=False, solve_rows=None):
    """combos: (method, n, solver); numpy_combos: (method, n); ``solve_rows``: the combos that
    also get a `calibrate_solve` row (default all; each compiles the solve once more)."""
    datasets = {}
    for method, n in dict.fromkeys([(m, n) for m, n, _ in combos] + list(numpy_combos)):
        datasets[method, n] = bench_data.data(method, n)
    numpy_rows = {}
    for method, n in numpy_combos:
        d = datasets[method, n]
        residual, x0 = numpy_problem(robot, d)
        free = numpy_free(robot, d, bench_data.identifiability(method))
        out = {}

        def run(residual=residual, x0=x0, free=free, out=out):
            out["result"] = nb.gauss_newton(residual, x0, free)

        seconds, reps = h.measure_numpy(run)
        x, iterations, converged = out["result"]
        rms = float(np.sqrt(np.mean(residual(x) ** 2)))
        numpy_rows[method, n] = h.add(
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
            h.add(
                "calibrate", name, method, n, None, detail=f"{solver}, jaxcal.calibrate",
                solver=solver, skipped=True,
                notes=f"skipped: {before:.2g} s at the smaller N (> {SLOW_CALIBRATE:g} s), so "
                "about 10x that here",
            )  # fmt: skip
            continue
        term = jax_term(robot, datasets[method, n])
        ident = bench_data.identifiability(method)
        out = {}

        def run(term=term, solver=solver, ident=ident, out=out):
            out["result"] = jaxcal.calibrate(robot, term, solver=solver, identifiability=ident)

        first, seconds, reps = h.measure(run, min_repeats=3, min_seconds=0.5)
        taken[method, solver] = seconds
        result = out["result"]
        base = numpy_rows.get((method, n))
        h.add(
            "calibrate", name, method, n, seconds, first - seconds, repeats=reps,
            detail=f"{solver}, jaxcal.calibrate", solver=solver, status=result.status,
            iterations=result.iterations, rms_after=result.rms_after,
            speedup_vs_numpy=base["seconds"] / seconds if base else None,
            notes=f"{result.status}, {result.iterations} it, rms {result.rms_after:.2g}",
        )  # fmt: skip
        if solve_rows is not None and (method, n, solver) not in solve_rows:
            continue
        # The jitted solve alone (no excitation check, covariance, SVD or report).
        problem = jaxcal.Problem(robot.structure, (term,))
        kept = tuple(int(i) for i in np.flatnonzero(ident.kept_mask))
        restricted = problem.restrict(kept, problem.initial_vector(robot))
        options = jaxcal.SolverOptions()
        compile_seconds = None
        if solve_compile and n == 1000:  # compile time barely depends on N
            # .lower().compile() would hit the in-memory cache filled by the calls above.
            jax.clear_caches()
            t0 = time.perf_counter()
            solve_jit.lower(restricted, options, solver).compile()
            compile_seconds = time.perf_counter() - t0
        out_solve = {}

        def solve(restricted=restricted, options=options, solver=solver, out=out_solve):
            out["solution"] = solve_jit(restricted, options, solver)
            return out["solution"]

        _, seconds, reps = h.measure(solve, min_repeats=3, min_seconds=0.5)
        solution = out_solve["solution"]
        iterations = max(int(solution.iterations), 1)
        per_iteration = seconds / iterations
        w_row = h.find("observation_matrix", method=method, n_configs=n, section="observation")
        over_w = per_iteration / w_row["seconds"] if w_row and w_row.get("seconds") else None
        h.add(
            "calibrate_solve", name, method, n, seconds, compile_seconds, repeats=reps,
            detail=f"{solver}, solve_base", solver=solver,
            iterations=int(solution.iterations), cholesky_steps=int(solution.cholesky_steps),
            ms_per_iteration=per_iteration * 1e3, iteration_over_w=over_w,
            speedup_vs_numpy=base["seconds"] / seconds if base else None,
            notes=f"{per_iteration * 1e3:.3g} ms/iteration"
            + (f" ({over_w:.2g}x its full W)" if over_w else "")
            + f"; {int(solution.cholesky_steps)}/{iterations} steps by Cholesky"
            + ("" if compile_seconds is None else "; compile = .lower().compile()"),
        )  # fmt: skip


def run(h, bench_data, args) -> None:
    h.section(
        "calibrate (PUMA 560): latency after compilation; NumPy Gauss-Newton baseline",
        "calibrate",
    )
    if h.quick:
        combos = [("plane-unknown", 1000, "lm")]
        combos += [(m, 10_000, "lm") for m in ("position", "pose", "plane-known", "plane-unknown")]
        # NumPy's pose GN at 10,000 takes ~10 s: full run only
        numpy_combos = [(m, 10_000) for m in ("position", "plane-known", "plane-unknown")]
        numpy_combos.insert(0, ("plane-unknown", 1000))
    else:
        combos = [(m, n, s) for m in METHODS for n in (100, 1000, 10_000) for s in SOLVERS]
        numpy_combos = [(m, n) for m in METHODS for n in (100, 1000)]
        numpy_combos += [(m, 10_000) for m in METHODS if m != "point"]
    solve_rows = [] if h.quick else None  # each compiles the solve once more
    bench(h, "puma560", bench_data.puma, bench_data, combos, numpy_combos, not h.quick, solve_rows)
