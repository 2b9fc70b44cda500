"""The observation matrix W: jaxcal.observation_matrix (jitted jacfwd of the stacked residual)
against the NumPy baseline's forward differences, on the same data (a pool of
constraint-satisfying configurations, tiled to large N)."""

from __future__ import annotations

import numpy as np
import numpy_baseline as nb
from workbench import METHODS, jax_term, numpy_problem

import jaxcal

SLOW_OBSERVATION = 20.0  # s a call projected from the smaller N: skip the larger N


def bench(h, name, robot, pools, methods, sizes, numpy_sizes):
    """``numpy_sizes``: per method, where to time the NumPy baseline (its us/config is
    linear in N, so the quick run times it at a smaller N beside the large jaxcal row)."""
    for method in methods:
        previous = None  # (n, seconds) of the last size measured
        base = None
        for n in sorted(set(sizes) | set(numpy_sizes.get(method, ()))):
            d = pools[method].tiled(n)
            if n in numpy_sizes.get(method, ()):
                residual, x0 = numpy_problem(robot, d)
                np_seconds, np_reps = h.measure_numpy(
                    lambda residual=residual, x0=x0: nb.observation_matrix(residual, x0)
                )
                small = d.tiled(min(n, 1000))
                r_small, _ = numpy_problem(robot, small)
                p_small = jaxcal.Problem(robot.structure, (jax_term(robot, small),))
                w_np = nb.observation_matrix(r_small, x0)
                w_jax = np.asarray(
                    jaxcal.observation_matrix(p_small, p_small.initial_vector(robot))
                )
                err = float(np.max(np.abs(w_np - w_jax)) / max(np.max(np.abs(w_jax)), 1e-300))
                base = h.add(
                    "numpy_observation_matrix", name, method, n, np_seconds, repeats=np_reps,
                    detail=f"forward FD, {len(x0)} cols",
                    notes=f"max |W_fd - W_jax| / max |W| = {err:.1e}",
                )  # fmt: skip
            if n not in sizes:
                continue
            if previous and previous[1] * n / previous[0] > SLOW_OBSERVATION:
                h.add(
                    "observation_matrix", name, method, n, None, skipped=True,
                    notes=f"skipped: {previous[1]:.2g} s at N={previous[0]:,} projects to "
                    f"{previous[1] * n / previous[0]:.3g} s a call",
                )  # fmt: skip
                continue
            problem = jaxcal.Problem(robot.structure, (jax_term(robot, d),))
            x = problem.initial_vector(robot)
            first, seconds, reps = h.measure(
                lambda problem=problem, x=x: jaxcal.observation_matrix(problem, x),
                min_repeats=3 if n >= 100_000 else 5,
            )
            previous = (n, seconds)
            # The speedup per configuration, against the NumPy row of this size or the last
            # smaller one (same method, same run).
            speed = base["us_per_config"] / (seconds / n * 1e6) if base else None
            h.add(
                "observation_matrix", name, method, n, seconds, first - seconds, repeats=reps,
                detail=f"jacfwd, {problem.n_rows // n} row x {len(x)} col",
                speedup_vs_numpy=speed,
                numpy_n_configs=base["n_configs"] if base else None,
            )  # fmt: skip


def run(h, bench_data, args) -> None:
    methods = ("plane-known", "position", "pose") if h.quick else METHODS
    pools = {m: bench_data.pool(m) for m in methods}
    h.section(
        f"observation matrix W (PUMA 560): jacfwd vs NumPy forward differences (a pool of "
        f"{bench_data.pool_size} constraint-satisfying configurations, tiled)",
        "observation",
    )
    if h.quick:
        sizes = (100_000,)
        numpy_sizes = {"plane-known": (10_000,), "position": (10_000,), "pose": (10_000,)}
    else:
        sizes = (100, 1000, 10_000, 100_000)
        numpy_sizes = {m: sizes for m in METHODS}
    bench(h, "puma560", bench_data.puma, pools, methods, sizes, numpy_sizes)
