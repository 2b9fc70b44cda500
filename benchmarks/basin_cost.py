"""Cost per trial of the plain and robust strategies on the same sweep trials (issue 12).

    python benchmarks/basin_cost.py STUDY.toml [--repeats 2] [--levels 0.01,0.2] [--out F.json]

For each planar LM cell of the study (levels restricted to ``--levels`` when given) and each
strategy, the cell's trials run as one chunk through `_sweep.run_chunk` (as `jaxcal sweep`
runs them). The first call of each setup compiles (its wall time is reported as the compile
time, minus one run); then the best of ``repeats`` runs gives the CPU seconds per trial
(process time, robust to other jobs on a shared machine) and the wall seconds per trial, with
the mean solver iterations. The two strategies alternate cell by cell, so both see the same
machine load.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal._solvers import SolverOptions  # noqa: E402
from jaxcal._study import load_study  # noqa: E402
from jaxcal._sweep import method_setup, run_chunk, trial_keys  # noqa: E402

STRATEGIES = ("plain", "robust")


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("study")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--levels", default="")
    parser.add_argument("--trials", type=int, default=None)
    parser.add_argument("--out", default="")
    args = parser.parse_args(argv)
    jaxcal.configure_runtime(cache_dir=None)
    study = load_study(args.study, trials=args.trials)
    levels = {float(v) for v in args.levels.split(",") if v}
    options = SolverOptions(max_iterations=study.max_iterations)
    variants = {s: dataclasses.replace(study, strategy=s) for s in STRATEGIES}
    setups: dict = {}
    compiled: dict = {}
    rows = []
    for cell in study.cells():
        if not cell.method.startswith("plane") or cell.solver != "lm":
            continue
        if levels and cell.error_level not in levels:
            continue
        keys = trial_keys(study.seed, cell.index, 0, study.trials)
        row = dict(method=cell.method, level=cell.error_level)
        for strategy, variant in variants.items():
            key = (strategy, cell.method, cell.solver, cell.n_configs)
            if key not in setups:
                setups[key] = method_setup(variant, cell.method, cell.solver, cell.n_configs)
            setup, regroup, planes_rows, _ = setups[key]

            def run(setup=setup, regroup=regroup, planes_rows=planes_rows, cell=cell, keys=keys):
                return run_chunk(
                    setup, study.robot, planes_rows, regroup, keys, cell, options,
                    size=study.trials,
                )  # fmt: skip

            if key not in compiled:
                start = time.perf_counter()
                run()
                compiled[key] = time.perf_counter() - start
            cpu, wall = [], []
            for _ in range(args.repeats):
                c0, w0 = time.process_time(), time.perf_counter()
                out = run()
                cpu.append(time.process_time() - c0)
                wall.append(time.perf_counter() - w0)
            n = study.trials
            row[strategy] = dict(
                cpu_ms=1e3 * min(cpu) / n,
                wall_ms=1e3 * min(wall) / n,
                iterations=float(np.mean(out["iterations"])),
                first_call_s=compiled[key],
            )
        ratio = row["robust"]["cpu_ms"] / row["plain"]["cpu_ms"]
        row["ratio"] = ratio
        rows.append(row)
        print(
            f"{cell.method:<14} {cell.error_level:<6g} plain {row['plain']['cpu_ms']:7.1f} ms"
            f" ({row['plain']['iterations']:5.1f} it)  robust {row['robust']['cpu_ms']:7.1f} ms"
            f" ({row['robust']['iterations']:5.1f} it)  x{ratio:.2f}",
            flush=True,
        )
    for key, seconds in compiled.items():
        print(f"first call (compile + one run) {key[0]:<7} {key[1]:<14} {seconds:6.1f} s")
    if args.out:
        Path(args.out).write_text(
            json.dumps(
                dict(
                    rows=rows, first_call_s={"/".join(map(str, k)): v for k, v in compiled.items()}
                ),
                indent=2,
            )
            + "\n"
        )
    return rows


if __name__ == "__main__":
    main()
