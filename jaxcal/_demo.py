"""`jaxcal demo` (what `make demo` runs): the whole calibration process, simulated, on the
bundled PUMA 560, by the classical method, method 1 (known plane) and method 2 (unknown plane);
then a calibration on measured data (a Franka Panda of the MUKCa data set) scored on data it
never saw.

A "real" robot (nominal plus errors) takes the data: an external sensor measures positions for
the classical method; for the planar methods the real robot is driven until its terminal point
touches the plane and only the joint readings are kept (encoder noise 1e-5 rad, probe 0.01 mm).
Each method identifies its base parameters; accuracy is then scored on held-out data the
calibration never saw.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ._bundled import bundled_robot_path

ERRORS = (2e-3, 2e-3)  # parameter error std: metres, radians
ENCODER_NOISE = 1e-5  # rad
PROBE_NOISE = 1e-5  # m (0.01 mm)
SENSOR_NOISE = 1e-5  # m per axis, the classical method's external sensor
N_CONFIGS = 100
N_HELD_OUT = 200


def add_command(sub) -> None:
    p = sub.add_parser("demo", help="end-to-end calibrations: simulated PUMA 560, measured Panda")
    p.add_argument("--out", default="out", help="folder for the plot (default out/)")
    p.add_argument("--seed", type=int, default=7)
    p.set_defaults(run=run)


def run(args) -> int:
    from ._calibrate import calibrate
    from ._measurements import plane_term, position_term
    from ._methods import plane_starts
    from ._planes import Plane
    from ._robot_io import load_robot
    from ._sampling import generic_plane, terminal_points
    from ._simulate import ErrorScale, Noise, perturb, simulate_data

    started = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    nominal = load_robot(bundled_robot_path("puma560"))
    real = perturb(nominal, ErrorScale(*ERRORS), rng)
    plane = Plane.coerce(generic_plane(nominal, rng))
    planes = {0: plane}
    print(
        f"jaxcal demo: {nominal.name}, real robot = nominal + errors "
        f"({ERRORS[0] * 1e3:g} mm, {ERRORS[1] * 1e3:g} mrad per parameter), seed {args.seed}"
    )
    print(
        f"noise: encoders {ENCODER_NOISE:g} rad, probe {PROBE_NOISE * 1e3:g} mm, "
        f"position sensor {SENSOR_NOISE * 1e3:g} mm; {N_CONFIGS} configurations per method, "
        f"{N_HELD_OUT} held out"
    )
    rows, plots = [], []

    # Classical: an external sensor measures the terminal point.
    data, _ = simulate_data(
        real,
        nominal,
        "position",
        N_CONFIGS,
        rng,
        Noise(sensor=SENSOR_NOISE, joints=ENCODER_NOISE),
    )
    result = calibrate(nominal, position_term(nominal, data.joints, data.targets))
    held, _ = simulate_data(real, nominal, "position", N_HELD_OUT, rng, Noise())
    truth = held.targets
    before = np.linalg.norm(terminal_points(nominal, held.joints) - truth, axis=1)
    after = np.linalg.norm(terminal_points(result.robot, held.joints) - truth, axis=1)
    rows.append(("classical (position)", result, "position error", before, after))

    # Planar held-out touches, shared by both planar methods.
    held_planar, _ = simulate_data(
        real,
        nominal,
        "plane-known",
        N_HELD_OUT,
        rng,
        Noise(sensor=PROBE_NOISE, joints=ENCODER_NOISE),
        planes,
    )
    for method in ("plane-known", "plane-unknown"):
        data, _ = simulate_data(
            real,
            nominal,
            method,
            N_CONFIGS,
            rng,
            Noise(sensor=PROBE_NOISE, joints=ENCODER_NOISE),
            planes,
        )
        unknown = method == "plane-unknown"
        start = plane_starts(nominal, data.joints) if unknown else planes
        term = plane_term(nominal, data.joints, start, unknown=unknown)
        result = calibrate(nominal, term)
        # Before: the nominal robot against the known plane (method 1) or against the plane
        # fitted to its own touches (eq. 12, method 2); after: the calibrated robot against
        # the known or identified plane.
        unknowns, _ = result.problem.split(np.asarray(result.x))
        ((_, identified, _),) = result.problem.terms[0].planes_at(unknowns[0])
        before = start[0].distance(terminal_points(nominal, held_planar.joints))
        after = identified.distance(terminal_points(result.robot, held_planar.joints))
        label = "method 1 (known plane)" if not unknown else "method 2 (unknown plane)"
        rows.append((label, result, "distance to plane", before, after))

    print()
    print(
        f"{'method':<26} {'status':<10} {'iter':>4} {'rank':>4} {'held-out':<18} "
        f"{'RMS before':>11} {'RMS after':>11} {'max after':>10}"
    )
    for label, result, what, before, after in rows:
        print(
            f"{label:<26} {result.status:<10} {result.iterations:>4} "
            f"{result.identifiability.rank:>4} {what:<18} "
            f"{_mm(np.sqrt(np.mean(before**2))):>11} {_mm(np.sqrt(np.mean(after**2))):>11} "
            f"{_mm(np.max(np.abs(after))):>10}"
        )
        plots.append((label, what, before, after))
    print("(lengths in mm; planar methods are scored on held-out touches with the same noise)")
    for label, result, *_ in rows:
        dropped = ", ".join(result.identifiability.non_identifiable)
        print(f"  {label}: non-identifiable {dropped}")
    path = _plot(plots, Path(args.out))
    print(f"\nplot of held-out residuals before/after: {path}")
    measured_panda()
    print(f"done in {time.perf_counter() - started:.1f} s")
    return 0


# The measured part: a Franka Panda of the MUKCa data (MIT licence, jaxcal/data/mukca/), a ball
# on the flange seated by hand in two sockets 50 mm apart, at two positions of the tool.
PANDA_TRAIN, PANDA_TEST = "front.csv", "right.csv"
SOCKETS = {(0, 1): 0.050}
PANDA_PRIOR = (2e-3, 5e-3)  # m, rad: how far a Panda's geometry plausibly is from its URDF


def measured_panda() -> dict:
    """Calibrate the MUKCa Panda on one position of the two-socket tool (point method, the
    50 mm socket distance, a prior), then score it on the other position, which it never
    saw: the mean distance of each predicted ball centre to the mean of its socket (the
    source's metric) and the distance between the two sockets."""
    from ._bundled import bundled_path
    from ._calibrate import calibrate
    from ._data import load_data
    from ._methods import Context, get_method
    from ._priors import PriorSpec
    from ._robot_io import load_robot
    from ._validate import validate

    robot = load_robot(bundled_robot_path("panda_mukca"))
    method = get_method("point")
    context = Context(distances=SOCKETS)

    def term(name):
        data = load_data(bundled_path("data", "mukca", name), robot, "point")
        return method.build_term(robot, data, context)

    train, test = term(PANDA_TRAIN), term(PANDA_TEST)
    result = calibrate(robot, train, prior=PriorSpec(length=PANDA_PRIOR[0], angle=PANDA_PRIOR[1]))
    before, after = validate(robot, test), validate(result.robot, test)
    gap_before = before["point_distances"][0]["distance"]
    gap_after = after["point_distances"][0]["distance"]
    print(
        f"\nmeasured: {robot.name} (MUKCa data, MIT licence), ball seated by hand in two "
        f"sockets 50 mm apart; calibrated on {PANDA_TRAIN} ({train.n_configs} configurations, "
        f"point method + the 50 mm distance, prior {PANDA_PRIOR[0] * 1e3:g} mm / "
        f"{PANDA_PRIOR[1] * 1e3:g} mrad), {result.status} after {result.iterations} iterations"
    )
    print(
        f"  scored on {PANDA_TEST} ({test.n_configs} configurations it never saw): mean ball "
        f"error {_mm(before['mean'])} -> {_mm(after['mean'])} mm, socket distance "
        f"{_mm(gap_before)} -> {_mm(gap_after)} mm (caliper: 50 mm)"
    )
    return {"result": result, "before": before, "after": after}


def _mm(value: float) -> str:
    return f"{value * 1e3:.4g}"


def _plot(plots, folder: Path) -> Path:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._files import write_bytes_atomic

    folder.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(plots), figsize=(5 * len(plots), 4), sharey=True)
    for ax, (label, what, before, after) in zip(np.atleast_1d(axes), plots, strict=True):
        index = np.arange(len(before))
        ax.semilogy(index, np.abs(before) * 1e3, ".", label="before (nominal model)")
        ax.semilogy(index, np.maximum(np.abs(after), 1e-12) * 1e3, ".", label="after calibration")
        ax.set_title(label)
        ax.set_xlabel("held-out configuration")
        ax.set_ylabel(f"|{what}| (mm)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.suptitle("jaxcal demo: PUMA 560, held-out residuals")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    path = folder / "demo_residuals.png"
    write_bytes_atomic(path, buffer.getvalue())
    return path
