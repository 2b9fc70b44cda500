"""Real-data-like calibrations: an IRB 120-like arm (benchmarks/irb120_like.toml) with a
general base frame ([base] xyz / rpy) and three spherical targets on the flange as point tools
([[tool]] point = [x, y, z]), measured by a laser tracker: position data with a tool column
(each configuration measured at each target), built the way `jaxcal calibrate` builds them
(`Method.build_term` from a `Dataset`), calibrated with and without a prior
(jaxcal.PriorSpec(length=1e-3, angle=1e-3): the maximum a posteriori estimate, the noise
estimated by empirical Bayes), with their compile times.

The simulated real robot keeps the nominal values of the non-identifiable parameters (its
deviations are ones the model can hold, as for a real robot whose redundant parameters are
defined by convention), so every calibration here ends converged and plausible.
"""

from __future__ import annotations

import numpy as np
from harness import HERE
from workbench import ERRORS

import jaxcal

NOISE = jaxcal.Noise(sensor=1e-5, joints=1e-5)
PRIOR = jaxcal.PriorSpec(length=1e-3, angle=1e-3)


def bench(h, sizes, variants, rng):
    robot = jaxcal.load_robot(HERE / "irb120_like.toml")
    tools = list(range(robot.structure.n_tools))
    method = jaxcal.get_method("position")
    probe, _ = jaxcal.simulate_data(robot, robot, "position", 100, rng, tools=tools)
    template = method.build_term(robot, probe, jaxcal.Context())
    ident = jaxcal.structural_identifiability(robot, jaxcal.Problem(robot.structure, (template,)))
    real = jaxcal.perturb(robot, ERRORS, rng)
    params, index = np.array(real.params), robot.structure.index
    for name in ident.non_identifiable:
        params[index[name]] = float(robot.params[index[name]])
    real = real.with_params(params)
    for n in sizes:
        data, _ = jaxcal.simulate_data(real, robot, "position", n, rng, noise=NOISE, tools=tools)
        term = method.build_term(robot, data, jaxcal.Context())
        for label, kwargs in variants:
            out = {}

            def run(term=term, kwargs=kwargs, out=out):
                out["result"] = jaxcal.calibrate(robot, term, identifiability=ident, **kwargs)

            first, seconds, reps = h.measure(run, min_repeats=3, min_seconds=0.5)
            result = out["result"]
            h.add(
                "calibrate", "irb120_like", "position", n, seconds, first - seconds,
                detail=f"lm, 3 point tools, {label}", solver="lm", repeats=reps,
                status=result.status, iterations=result.iterations, rms_after=result.rms_after,
                noise=result.noise, n_rows=term.n_rows, n_unknowns=ident.rank, tools=len(tools),
                notes=f"{result.status}, {result.iterations} it, rms {result.rms_after:.2g} m, "
                f"noise {result.noise:.2g} ({result.noise_source}); {term.n_rows} rows, "
                f"{ident.rank} unknowns, base xyz/rpy",
            )  # fmt: skip


def run(h, bench_data, args) -> None:
    h.section(
        "real-data-like: IRB 120-like, base xyz/rpy, 3 point tools, laser-tracker positions",
        "real",
    )
    variants = [("prior", dict(prior=PRIOR))]
    if not h.quick:
        variants += [
            ("no prior", {}),
            ("prior, noise given", dict(prior=PRIOR, noise=NOISE.sensor)),
        ]
    sizes = (1000,) if h.quick else (100, 1000, 3000)
    bench(h, sizes, variants, np.random.default_rng(7))
