"""Plane touches of three tables by a Motoman-like arm, taken the way a probe takes them.

    .venv/bin/python benchmarks/table_touches.py [--trials 4] [--seed 0] [--json FILE]

The measured Motoman of issue 10 is not among the shared data; this is its experiment, built
as close as simulation gets. The arm (benchmarks/motoman_like.toml) touches three horizontal
tables at different heights, every touch within 0.28 m of the centre of a patch of its
table, with the probe within 35 degrees of vertical (not touches spread over the whole
reachable plane with the wrist at any angle, which pin the geometry much better). There are
276 touches in all. The real robot is the nominal one moved by 2 mm / 2 mrad per parameter;
each touch lands 0.3 mm (one sigma) off its table, and the encoders read with 2e-5 rad noise.

Each trial writes the data file and the real robot with `jaxcal simulate --patch` and runs
`jaxcal calibrate --method plane-unknown --holdout 0.25` in a fresh process with an empty
compilation cache (so the time includes compiling), three ways: with a prior (`--prior
length=0.002,angle=0.002`), with the touch noise known (`--noise 3e-4`), and with neither.
The residuals on the fitted touches reward a collapsed robot, so each calibration is judged
by what it was not fitted to:
* the held-out plane distance (the report's `holdout`, against its nominal value);
* the largest relative change of a link length (the issue's target: under 1% with a prior);
* the largest error of a length against the real robot that made the data.
A calibration that ends `converged` with a length more than 1 cm from the real robot is a
collapsed robot written as a good one: the run prints FAIL for it.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import jaxcal

HERE = Path(__file__).resolve().parent
ROBOT = HERE / "motoman_like.toml"
# The centre of each table's patch (its z: the table's height in the base frame), metres:
# three tables around the arm, touched within PATCH_RADIUS of the centre.
TABLES = ((0.95, 0.0, 0.30), (0.0, 0.85, 0.50), (0.10, -0.85, 0.10))
PATCH_RADIUS = 0.28
TOUCHES_PER_TABLE = 92
ERROR_SCALE = 2e-3  # m and rad, one sigma per parameter of the real robot
TOUCH_NOISE = 3e-4  # m, one sigma off the table
JOINT_NOISE = 2e-5  # rad
VARIANTS = {
    "prior": ["--prior", "length=0.002,angle=0.002"],
    "noise": ["--noise", str(TOUCH_NOISE)],
    "none": [],
}
COLLAPSED = 0.01  # m: a length this far from the real robot is not a calibration
LENGTH = re.compile(r"^[drxyz]\d+(\.|$)")  # d2, r4, z7, x7.probe: the robot's lengths


def _jaxcal() -> str:
    return str(Path(sys.executable).parent / "jaxcal")


def write_data(folder: Path, trial: int, seed: int) -> tuple[Path, Path]:
    """The trial's touches and real robot, by `jaxcal simulate --patch` (one per table)."""
    data, truth = folder / f"touches{trial}.csv", folder / f"truth{trial}.toml"
    command = [_jaxcal(), "simulate", str(ROBOT), "--method", "plane-unknown"]
    command += ["--configs", str(3 * TOUCHES_PER_TABLE), "--out", str(data)]
    command += ["--truth", str(truth), "--error-scale", f"{ERROR_SCALE},{ERROR_SCALE},0"]
    command += ["--noise", str(TOUCH_NOISE), "--joint-noise", str(JOINT_NOISE)]
    command += ["--seed", str(1000 * seed + trial), "--force"]
    for k, (x, y, z) in enumerate(TABLES, start=1):
        command += [f"--plane={k}:0,0,1,{z}", f"--patch={k}:{x},{y},{z},{PATCH_RADIUS},35"]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed: {done.stderr.strip()}")
    return data, truth


def _lengths(robot) -> dict[str, float]:
    return {name: float(robot.param(name)) for name in robot.parameter_names if LENGTH.match(name)}


def judge(nominal, real, calibrated_path: Path, report: dict) -> dict:
    """The calibration against what it was not fitted to."""
    calibrated = jaxcal.load_robot(calibrated_path)
    before, after, truth = _lengths(nominal), _lengths(calibrated), _lengths(real)
    long_ones = [n for n in before if abs(before[n]) > 0.05]  # the relative change of a link
    relative = {n: abs(after[n] - before[n]) / abs(before[n]) for n in long_ones}
    worst_rel = max(relative, key=relative.get)
    error = {n: abs(after[n] - truth[n]) for n in before}
    worst_err = max(error, key=error.get)
    held = report["holdout"]
    collapsed = report["status"] == "converged" and error[worst_err] > COLLAPSED
    return dict(
        status=report["status"],
        iterations=report["iterations"],
        strategy=report.get("strategy"),
        holdout_mean_mm=1e3 * held["mean"],
        holdout_nominal_mm=1e3 * held["nominal_mean"],
        largest_length_change_percent=100 * relative[worst_rel],
        largest_length_change_name=worst_rel,
        largest_length_error_mm=1e3 * error[worst_err],
        largest_length_error_name=worst_err,
        verdict="FAIL (collapsed robot written as converged)" if collapsed else "ok",
    )


def run_cli(folder: Path, data: Path, name: str, extra: list[str]) -> tuple[dict, Path, float]:
    out, report = folder / f"{name}.toml", folder / f"{name}.json"
    cache = folder / f"cache-{name}"
    env = dict(os.environ, JAXCAL_CACHE_DIR=str(cache))
    command = [_jaxcal(), "calibrate", str(ROBOT), str(data)]
    command += ["--method", "plane-unknown", "--holdout", "0.25", "--out", str(out)]
    command += ["--report", str(report), "--force", *extra]
    started = time.perf_counter()
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - started
    if done.returncode not in (0, 1) or not report.exists():
        raise RuntimeError(f"{' '.join(command)} failed: {done.stderr.strip()}")
    return json.loads(report.read_text()), out, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()
    jaxcal.configure_runtime(cpu_devices=1)
    nominal = jaxcal.load_robot(ROBOT)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for trial in range(args.trials):
            data, truth = write_data(folder, trial, args.seed)
            real = jaxcal.load_robot(truth)
            for name, extra in VARIANTS.items():
                report, out, seconds = run_cli(folder, data, f"{name}{trial}", extra)
                row = dict(trial=trial, variant=name, seconds=seconds)
                row.update(judge(nominal, real, out, report))
                rows.append(row)
                print(
                    f"trial {trial} {name:<5} {row['status']:<11} {row['iterations']:>4} it "
                    f"{seconds:5.1f} s  held-out {row['holdout_nominal_mm']:.3f} -> "
                    f"{row['holdout_mean_mm']:.3f} mm  largest change "
                    f"{row['largest_length_change_percent']:.2f}% "
                    f"({row['largest_length_change_name']})  largest error "
                    f"{row['largest_length_error_mm']:.2f} mm "
                    f"({row['largest_length_error_name']})  {row['verdict']}",
                    flush=True,
                )
    for name in VARIANTS:
        mine = [r for r in rows if r["variant"] == name]
        statuses = sorted({r["status"] for r in mine})
        print(
            f"{name:<5}: {', '.join(statuses)}; held-out median "
            f"{np.median([r['holdout_mean_mm'] for r in mine]):.3f} mm (nominal "
            f"{np.median([r['holdout_nominal_mm'] for r in mine]):.3f}); largest length "
            f"change {max(r['largest_length_change_percent'] for r in mine):.2f}%; "
            f"{min(r['seconds'] for r in mine):.1f}-{max(r['seconds'] for r in mine):.1f} s cold"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
