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
    measured_panda(h)


def measured_panda(h) -> None:
    """The measured data bundled with jaxcal (a Franka Panda of the MUKCa data, MIT licence):
    a ball on the flange seated by hand in two sockets 50 mm apart, the point method with the
    socket distance and a prior, exactly as `jaxcal demo` runs it; scored on the other tool
    position, which the fit never saw."""
    from jaxcal._bundled import bundled_path, bundled_robot_path
    from jaxcal._data import load_data
    from jaxcal._demo import PANDA_PRIOR, PANDA_TEST, PANDA_TRAIN, SOCKETS

    robot = jaxcal.load_robot(bundled_robot_path("panda_mukca"))
    method = jaxcal.get_method("point")
    context = jaxcal.Context(distances=SOCKETS)

    def term(name):
        data = load_data(bundled_path("data", "mukca", name), robot, "point")
        return method.build_term(robot, data, context)

    train, test = term(PANDA_TRAIN), term(PANDA_TEST)
    prior = jaxcal.PriorSpec(length=PANDA_PRIOR[0], angle=PANDA_PRIOR[1])
    out = {}

    def run():
        out["result"] = jaxcal.calibrate(robot, train, prior=prior)

    first, seconds, reps = h.measure(run, min_repeats=3, min_seconds=0.5)
    result = out["result"]
    held_out = jaxcal.validate(result.robot, test)["mean"]
    h.add(
        "calibrate", "panda_mukca", "point", train.n_configs, seconds, first - seconds,
        detail="measured, distance, prior", solver="lm", repeats=reps, status=result.status,
        iterations=result.iterations, rms_after=result.rms_after, held_out_mean_m=held_out,
        notes=f"{result.status}, {result.iterations} it, rms {result.rms_after:.2g} m; "
        f"held out ({PANDA_TEST}, {test.n_configs} configurations) mean ball error "
        f"{held_out * 1e3:.2f} mm",
    )  # fmt: skip
