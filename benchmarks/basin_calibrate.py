"""The basin of convergence through `jaxcal.calibrate` itself (issue 12), as a user runs it.

    .venv/bin/python benchmarks/basin_calibrate.py [--trials 20] [--levels 0.07,0.2]
        [--methods plane-known,plane-unknown] [--json FILE]

For each method and error level: draw a real PUMA 560 (every parameter nominal + N(0, level^2),
metres and radians alike), let it touch the plane with 100 noise-free configurations and 50
held-out ones (`jaxcal.simulate_data`, the host simulator that `jaxcal simulate` uses), calibrate
from the nominal robot with `calibrate`'s defaults (LM, the robust planar strategy), and count a
trial as reaching the truth when the held-out touches of the calibrated robot lie within
1e-6 m RMS of the plane (the known plane for method 1, the identified one for method 2). The
sweep (`configs/sweeps/paper-practical.toml`) measures the same with its traced trial; this
script checks that the command-line path agrees. Prints one line per cell; the median initial
error is the terminal point's distance to its true position over the data configurations.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # jaxcal from this checkout when it is not installed

import jaxcal  # noqa: E402

PLANE = "0.3,0.2,-1.5"
REACHED = 1e-6  # m: held-out plane distance of a trial that reached the truth (noise-free)


def trial(robot, method, level, rng):
    """(initial error median m, held-out RMS m, status, seconds) of one trial."""
    planes = jaxcal.parse_planes([PLANE])
    real = jaxcal.perturb(robot, jaxcal.ErrorScale(level, level, level), rng)
    data, used = jaxcal.simulate_data(real, robot, method, 100, rng, planes=planes)
    held, _ = jaxcal.simulate_data(real, robot, method, 50, rng, planes=used)
    spec = jaxcal.get_method(method)
    context = jaxcal.Context(planes=used if method == "plane-known" else {})
    term = spec.build_term(robot, data, context)
    started = time.perf_counter()
    result = jaxcal.calibrate(robot, term)
    seconds = time.perf_counter() - started
    q = np.asarray(data.joints)
    initial = np.median(
        np.linalg.norm(
            np.asarray(jaxcal.terminal_point(robot, q))
            - np.asarray(jaxcal.terminal_point(real, q)),
            axis=1,
        )
    )
    # Held-out distance to the plane the calibration believes in (the known one for method 1,
    # the identified one for method 2: `CalibrationResult.planes` gives either).
    points = np.asarray(jaxcal.terminal_point(result.robot, np.asarray(held.joints)))
    (plane,) = result.planes()
    normal, offset = np.asarray(plane["normal"]), float(plane["offset"])
    distance = points @ normal - offset
    return float(initial), float(np.sqrt(np.mean(distance**2))), result.status, seconds


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--levels", default="0.07,0.2")
    parser.add_argument("--methods", default="plane-known,plane-unknown")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", default=str(HERE / "results" / "basin_calibrate.json"))
    args = parser.parse_args(argv)
    jaxcal.configure_runtime()
    robot = jaxcal.load_robot(jaxcal.bundled_robot_path("puma560"))
    cells = []
    for method in args.methods.split(","):
        for level in (float(v) for v in args.levels.split(",")):
            rng = np.random.default_rng([args.seed, int(level * 1e4)])
            rows = [trial(robot, method, level, rng) for _ in range(args.trials)]
            initial, final, status, seconds = zip(*rows, strict=True)
            reached = [f < REACHED for f in final]
            cell = dict(
                method=method, level=level, trials=args.trials,
                initial_error_median_m=float(np.median(initial)),
                reached_rate=float(np.mean(reached)),
                statuses={s: status.count(s) for s in set(status)},
                seconds_median=float(np.median(seconds)), seconds_max=float(np.max(seconds)),
                failed_final_rms_m=[f for f, ok in zip(final, reached, strict=True) if not ok],
            )  # fmt: skip
            cells.append(cell)
            print(
                f"{method:<14} level {level:<5g} initial {cell['initial_error_median_m']:.3f} m  "
                f"reached {100 * cell['reached_rate']:5.1f}% of {args.trials}  "
                f"statuses {cell['statuses']}  calibrate median {cell['seconds_median']:.2f} s "
                f"(max {cell['seconds_max']:.1f} s)",
                flush=True,
            )
    from harness import write_json_rows

    print(f"wrote {write_json_rows(Path(args.json), cells)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
