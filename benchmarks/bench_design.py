"""Benchmark of `jaxcal design` (issue 13): designing K configurations, compile included.

    .venv/bin/python benchmarks/bench_design.py [--json FILE] [--configs K] [--repeats R]

Standalone (it does not import benchmarks/run.py); run.py can take its rows with
``import bench_design; rows += bench_design.measure()``. Rows follow run.py's format:
``name`` ("design"), ``robot``, ``method``, ``n_configs``, ``seconds`` (median of warm calls),
``compile_seconds`` (the first call minus that median: tracing and XLA compilation),
``us_per_config``, ``compile_included_seconds`` (the first call itself), ``peak_rss_mb``, plus
``criterion``, ``steps``, ``n_candidates``, the design's stage times and its trace of the
covariance against random sets; then a ``cli`` row (``jaxcal design`` in a fresh process,
import and file writing included) and a ``target`` row: 40 plane touches for a 6-axis arm
in under 20 s, compile included. The persistent compilation cache is off
(``JAXCAL_CACHE_DIR=off``) so compile times are honest. Default output:
benchmarks/results/bench_design.json (git-ignored).
"""

from __future__ import annotations

import os

os.environ.setdefault("JAXCAL_CACHE_DIR", "off")  # honest compile times

import argparse  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))  # jaxcal from this checkout

import numpy as np  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal._methods import Context  # noqa: E402
from jaxcal._planes import parse_planes  # noqa: E402

PUMA = ROOT / "configs" / "puma560.toml"
PLANE = "0.3,0.2,-1.5"
TARGET_SECONDS = 20.0


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def measure(k: int = 40, repeats: int = 3, methods=("plane-known", "position")) -> list[dict]:
    """One row per method: the first call (compile included) and warm repeats (new seeds,
    so nothing but the compiled programs is reused)."""
    jaxcal.configure_runtime(cache_dir=None)
    robot = jaxcal.load_robot(PUMA)
    rows = []
    for method in methods:
        planes = parse_planes([PLANE]) if method.startswith("plane") else {}
        context = Context(planes=planes)
        started = time.perf_counter()
        first = jaxcal.design(robot, method, k, context, seed=0)
        cold = time.perf_counter() - started
        warm = []
        for seed in range(1, repeats + 1):
            started = time.perf_counter()
            jaxcal.design(robot, method, k, context, seed=seed)
            warm.append(time.perf_counter() - started)
        seconds = float(np.median(warm))
        rows.append(
            {
                "name": "design",
                "robot": robot.name,
                "method": method,
                "n_configs": k,
                "seconds": seconds,
                "us_per_config": 1e6 * seconds / k,
                "compile_seconds": cold - seconds,
                "compile_included_seconds": cold,
                "peak_rss_mb": _rss_mb(),
                "repeats": repeats,
                "criterion": first.criterion,
                "steps": first.n_iterations,
                "n_candidates": first.n_candidates,
                "stages_first_call": first.seconds,
                "trace_covariance": first.trace_covariance,
                "detail": f"plane {PLANE}" if planes else "within the joint ranges",
            }
        )
    return rows


def measure_cli(k: int = 40) -> dict:
    """``jaxcal design`` for 40 plane touches in a fresh process: everything included."""
    env = dict(os.environ, JAXCAL_CACHE_DIR="off", PYTHONPATH=str(ROOT))
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "design.csv"
        command = [sys.executable, "-m", "jaxcal.cli", "design", str(PUMA)]
        command += ["--method", "plane-known", "--configs", str(k), f"--plane={PLANE}"]
        command += ["--out", str(out), "--quiet"]
        started = time.perf_counter()
        done = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
        seconds = time.perf_counter() - started
    return {
        "name": "design_cli",
        "robot": "PUMA 560",
        "method": "plane-known",
        "n_configs": k,
        "seconds": seconds,
        "us_per_config": 1e6 * seconds / k,
        "compile_seconds": None,
        "peak_rss_mb": None,
        "status": done.returncode,
        "detail": "jaxcal design in a fresh process (import, compile, write), cache off",
    }


def run(h, bench_data, args) -> None:
    """run.py's "design" section: the library rows (compile included in the first call), then
    the command line in a fresh process (the issue's target: 40 plane touches under 20 s)."""
    h.section("design: 40 configurations, PUMA 560 (jaxcal.design; the CLI, fresh process)",
              "design")  # fmt: skip
    for row in measure(40, repeats=1 if h.quick else 3):
        row["section"] = "design"
        row["notes"] = (
            f"first call {row['compile_included_seconds']:.2f} s; {row['n_candidates']} "
            f"candidates, {row['steps']} optax steps"
        )
        h.adopt(row)
    row = measure_cli(40)
    row["section"] = "design"
    row["notes"] = f"exit status {row['status']}"
    h.adopt(row)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=str(HERE / "results" / "bench_design.json"))
    parser.add_argument("--configs", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    rows = measure(args.configs, args.repeats)
    rows.append(measure_cli(args.configs))
    plane = next(r for r in rows if r["name"] == "design" and r["method"] == "plane-known")
    worst = max(plane["compile_included_seconds"], rows[-1]["seconds"])
    rows.append(
        {
            "name": "target",
            "detail": f"design {args.configs} plane touches (6-axis arm), compile included, "
            f"< {TARGET_SECONDS:g} s",
            "seconds": worst,
            "verdict": "PASS" if worst < TARGET_SECONDS and rows[-1]["status"] == 0 else "MISS",
        }
    )
    from harness import HEADER, Harness, write_json_rows

    print(HEADER)
    for r in rows:
        if r["name"] == "target":
            print(f"target: {r['detail']}: {r['seconds']:.1f} s {r['verdict']}")
        else:
            Harness.print_row(r)

    print(f"wrote {write_json_rows(Path(args.json), rows)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
