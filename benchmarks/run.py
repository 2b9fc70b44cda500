"""jaxcal benchmarks (issues 5, 14 and 16): `make bench` (full) or `make bench-quick`.

    .venv/bin/python benchmarks/run.py [--quick] [--json FILE] [--sections a,b,...] [--tuned]
        [--peer-sizes 100,1000] [--gate [--baseline FILE] [--tolerance 1.5]]
        [--markdown FILE] [--update-readme]

Prints one table row per measurement as it is taken, then every target with PASS/MISS and the
NumPy baseline of the same run beside it, and writes the rows as a JSON list (default
``benchmarks/results/bench[-quick][-tuned].json``). ``--gate`` compares this run's rows with a
baseline run (default ``benchmarks/baseline.json``) and exits 1 when a row is slower than
tolerance x its baseline. ``--markdown`` writes the README's performance table from this run's
rows; ``--update-readme`` rewrites README.md between its perf-table markers. Sections: one
file each (bench_*.py), jaxcal's public API only; see benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SECTION_NAMES = (
    "dgm", "observation", "identifiable", "calibrate", "real", "peers", "sweep", "memory",
    "axes", "distributed", "design",
)  # fmt: skip
# --tuned: two process settings made in the environment before NumPy and JAX load (the child
# processes inherit them).
TUNED_ENV = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=false", "OPENBLAS_NUM_THREADS": "1"}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sizes; about a minute")
    parser.add_argument(
        "--json", nargs="?", const="", metavar="FILE",
        help="where to write the rows (default, and with --json alone: benchmarks/results/); "
        "'-' writes them to stdout and the table to stderr",
    )  # fmt: skip
    parser.add_argument(
        "--tuned", action="store_true",
        help="run with " + ", ".join(f"{k}={v}" for k, v in TUNED_ENV.items()),
    )  # fmt: skip
    parser.add_argument(
        "--sections", default=",".join(SECTION_NAMES),
        help=f"comma-separated subset to run (default: all of {', '.join(SECTION_NAMES)})",
    )  # fmt: skip
    parser.add_argument(
        "--peer-sizes", default="100",
        help="N for the peer-library calibration, comma-separated (default 100; 1000 takes "
        "minutes)",
    )  # fmt: skip
    parser.add_argument("--gate", action="store_true",
                        help="compare with --baseline and exit 1 on a row slower than "
                        "--tolerance x its baseline")  # fmt: skip
    parser.add_argument(
        "--baseline",
        default=str(HERE / "baseline.json"),
        help="baseline rows for --gate (default benchmarks/baseline.json)",
    )
    parser.add_argument(
        "--tolerance",
        type=float,
        default=1.5,
        help="--gate fails above this ratio to the baseline (default 1.5)",
    )
    parser.add_argument("--markdown", help="write the README's performance table here")
    parser.add_argument(
        "--update-readme",
        action="store_true",
        help="rewrite README.md between <!-- perf-table:begin/end -->",
    )
    parser.add_argument("--child-chunked", nargs=4, help=argparse.SUPPRESS)
    parser.add_argument("--child-axes", help=argparse.SUPPRESS)
    parser.add_argument("--child-distributed", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    unknown = set(args.sections.split(",")) - set(SECTION_NAMES)
    if unknown:
        parser.error(f"unknown section(s) {', '.join(sorted(unknown))}; use {SECTION_NAMES}")
    if args.tolerance <= 1.0:
        parser.error("--tolerance must be above 1")
    return args


def _tune_environment() -> None:
    for key, value in TUNED_ENV.items():
        old = os.environ.get(key, "")
        if value not in old:
            os.environ[key] = f"{old} {value}".strip() if key == "XLA_FLAGS" else value


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.tuned:
        _tune_environment()
    sys.path.insert(0, str(HERE))
    sys.path.insert(1, str(ROOT))  # jaxcal from this checkout when it is not installed
    import jaxcal

    # First thing, before any JAX computation: float64, the measured XLA flags and BLAS
    # threads; no persistent compilation cache, so compile times are honest.
    jaxcal.configure_runtime(cache_dir=None)
    import harness

    if args.child_chunked:
        import bench_memory

        n, chunk, method, pool_path = args.child_chunked
        bench_memory.child(int(n), int(chunk), method, pool_path)
        return 0
    if args.child_axes:
        import bench_axes

        bench_axes.child(harness.Harness(quick=False, echo_rows=True), args.child_axes)
        return 0
    if args.child_distributed:
        import bench_distributed

        process, n_processes, port, study, out = args.child_distributed
        bench_distributed.child(int(process), int(n_processes), int(port), study, out)
        return 0
    if args.json == "-":
        import contextlib

        with contextlib.redirect_stdout(sys.stderr):
            code = run(args, harness)
        return code
    return run(args, harness)


def run(args, harness) -> int:
    import importlib

    import jax
    import numpy as np
    import targets
    import workbench

    import jaxcal

    h = harness.Harness(quick=args.quick)
    env = harness.environment_row(args.quick, args.tuned)
    h.rows.append(env)
    print(
        f"jaxcal {jaxcal.__version__} benchmarks ({env['detail']}): jax {jax.__version__} "
        f"{env['backend']}, float64, {os.cpu_count()} CPUs, numpy {np.__version__}, "
        f"load average {env['load_average_start']}, git {env['git']}"
    )
    print(
        f"XLA_FLAGS={env['xla_flags'] or '-'}, OPENBLAS_NUM_THREADS="
        f"{env['openblas_num_threads'] or '-'}, persistent compilation cache off"
    )
    print(
        "seconds: median after warm-up; compile s: first call - median; vs numpy: NumPy s / "
        "jaxcal s, same run and data; RSS MB: process peak so far\n"
    )
    print(harness.HEADER)
    bench_data = workbench.Workbench()
    chosen = set(args.sections.split(","))
    for name in SECTION_NAMES:
        if name in chosen:
            importlib.import_module(f"bench_{name}").run(h, bench_data, args)

    h.section("targets (float64; NumPy baseline of the same run in brackets)", "targets")
    for target in targets.TARGETS:
        entry = target.evaluate(h)
        h.rows.append(entry)
        harness.print_verdict(entry)
    env["total_seconds"] = time.perf_counter() - h.started
    env["load_average_end"] = harness.load_average()
    stem = ("bench-quick" if args.quick else "bench") + ("-tuned" if args.tuned else "")
    if args.json == "-":
        path = "stdout"
        sys.__stdout__.write(json.dumps(h.rows, default=harness.json_default) + "\n")
        sys.__stdout__.flush()
    else:
        path = Path(args.json) if args.json else HERE / "results" / f"{stem}.json"
        h.write_json(path)
    print(
        f"\nwrote {len(h.rows)} rows to {path}; total {env['total_seconds']:.0f} s; "
        f"load average at the end {env['load_average_end']}"
    )
    if args.markdown or args.update_readme:
        table = harness.markdown_table(h.rows, list(targets.TABLE), env)
        if args.markdown:
            harness.write_atomic(Path(args.markdown), table)
            print(f"wrote the performance table to {args.markdown}")
        if args.update_readme:
            readme = ROOT / "README.md"
            harness.write_atomic(readme, harness.replace_between_markers(readme.read_text(), table))
            print(f"updated the performance table in {readme}")
    if args.gate:
        baseline = json.loads(Path(args.baseline).read_text())
        base_env = next((r for r in baseline if r.get("name") == "environment"), {})
        print(
            f"\ngate: this run against {args.baseline} (git {base_env.get('git')}, "
            f"{base_env.get('date')}, load average {base_env.get('load_average_start')}); "
            f"tolerance {args.tolerance:g}x"
        )
        failures = harness.gate(h.rows, baseline, args.tolerance)
        if failures:
            print(f"gate: FAIL, {len(failures)} row(s) slower than {args.tolerance:g}x baseline")
            return 1
        print("gate: ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
