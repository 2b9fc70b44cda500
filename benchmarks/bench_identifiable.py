"""The structural identifiability analysis: jaxcal.structural_identifiability (draws
constraint-satisfying configurations of the nominal robot, W, QR), and
jaxcal.identify_base_parameters alone on a precomputed W of the same kind and size."""

from __future__ import annotations

import numpy as np
from workbench import METHODS, jax_term, simulate

import jaxcal


def bench(h, name, robot, bench_data, methods):
    for method in methods:
        d = bench_data.pool(method).tiled(100)
        problem = jaxcal.Problem(robot.structure, (jax_term(robot, d),))
        result = {}

        def run(problem=problem, result=result):
            result["ident"] = jaxcal.structural_identifiability(robot, problem)

        first, seconds, reps = h.measure(run, min_repeats=3, min_seconds=0.5)
        ident = result["ident"]
        bench_data.set_identifiability(method, ident)
        # W of the nominal robot's own constraint-satisfying data, as many configurations as
        # calibrate's analysis takes (2 (P + 6), at least 60), noise-free.
        n = max(60, 2 * (robot.structure.n_params + 6))
        rng = np.random.default_rng(0)
        own = simulate(robot, robot, method, n, rng, bench_data.plane, noise=jaxcal.Noise())
        synthetic = jaxcal.Problem(robot.structure, (jax_term(robot, own),))
        w = np.asarray(jaxcal.observation_matrix(synthetic, synthetic.initial_vector(robot)))
        h.add(
            "identifiable", name, method, n, seconds, first - seconds, repeats=reps,
            detail="structural (draw+W+QR)", notes=f"rank {ident.rank}/{len(ident.parameters)}",
        )  # fmt: skip
        names = synthetic.parameter_names
        _, seconds, reps = h.measure(
            lambda w=w, names=names: jaxcal.identify_base_parameters(w, names)
        )
        h.add(
            "identifiable", name, method, n, seconds, None, repeats=reps,
            detail="identify_base_parameters", notes=f"W {w.shape[0]}x{w.shape[1]}",
        )  # fmt: skip


def run(h, bench_data, args) -> None:
    h.section("identifiability analysis (PUMA 560)", "identifiable")
    methods = ("plane-unknown",) if h.quick else METHODS
    bench(h, "puma560", bench_data.puma, bench_data, methods)
