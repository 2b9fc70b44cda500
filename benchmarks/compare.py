"""Before / after, side by side in one run: the issue-16 measurements of two jaxcal revisions.

    .venv/bin/python benchmarks/compare.py [--before main] [--after WORKTREE] [--rounds 3]
        [--json FILE]

Exports ``--before`` (a git revision; ``git archive``, nothing in the repository changes) and
runs the same measurements against it and against ``--after`` (default: this working tree),
alternating the two in child processes (``--rounds`` times each), so both see the same load.
Prints per measurement the median over rounds of each side and the ratio before / after.

The measurements use jaxcal's public API where both revisions have it; the whole-trial sweep
of a revision without `jaxcal.TrialRunner` goes through its private `_sweep.run_chunk` (the
only way to run trials without writing files there).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _export(revision: str, folder: Path) -> Path:
    data = subprocess.run(
        ["git", "archive", revision], cwd=ROOT, capture_output=True, check=True
    ).stdout
    with tarfile.open(fileobj=BytesIO(data)) as tar:
        tar.extractall(folder, filter="data")
    return folder


def measurements(quick: bool) -> dict:
    """Run in a child whose jaxcal is the revision measured: name -> seconds (median)."""
    import numpy as np

    import jaxcal

    jaxcal.configure_runtime(cache_dir=None)
    import jax

    first_calls = {}

    def median(fn, repeats=5, label=None):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        if label:
            first_calls[label] = time.perf_counter() - t0
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times.append(time.perf_counter() - t0)
        return float(np.median(times))

    rng = np.random.default_rng(0)
    puma = jaxcal.load_robot(ROOT / "configs" / "puma560.toml")
    from jaxcal import _simulate  # both revisions have it; the older exports nothing of it

    real = _simulate.perturb(puma, _simulate.ErrorScale(1e-3, 1e-3), rng)
    noise = _simulate.Noise(1e-5, 1e-5, 1e-5)
    out = {}
    # W at N = 100,000 (a pool of 2,000 configurations, tiled)
    for method in ("pose", "position", "plane-known"):
        data, planes = _simulate.simulate_data(real, puma, method, 2000, rng, noise=noise)
        idx = np.arange(100_000) % 2000
        if method == "plane-known":
            term = jaxcal.plane_term(puma, data.joints[idx], planes, unknown=False)
        else:
            make = jaxcal.pose_term if method == "pose" else jaxcal.position_term
            term = make(puma, data.joints[idx], data.targets[idx])
        problem = jaxcal.Problem(puma.structure, (term,))
        x = problem.initial_vector(puma)
        out[f"W {method} N=100000 (s)"] = median(
            lambda p=problem, x=x: jaxcal.observation_matrix(p, x), 3
        )
    # calibrate, LM, N = 10,000 (and method 2 at N = 1,000)
    cases = [("position", 10_000), ("pose", 10_000), ("plane-known", 10_000)]
    cases += [("plane-unknown", 10_000), ("plane-unknown", 1000)]
    for method, n in cases:
        data, planes = _simulate.simulate_data(real, puma, method, n, rng, noise=noise)
        if method.startswith("plane"):
            unknown = method == "plane-unknown"
            start = jaxcal.plane_start_from_points(puma, data.joints) if unknown else planes
            term = jaxcal.plane_term(puma, data.joints, start, unknown=unknown)
        else:
            make = jaxcal.pose_term if method == "pose" else jaxcal.position_term
            term = make(puma, data.joints, data.targets)
        problem = jaxcal.Problem(puma.structure, (term,))
        ident = jaxcal.structural_identifiability(puma, problem)
        key = f"calibrate LM {method} N={n} (s)"
        out[key] = median(
            lambda t=term, i=ident: jaxcal.calibrate(puma, t, identifiability=i) and 0, 3, key
        )
        out[f"compile of calibrate LM {method} N={n} (s)"] = first_calls[key] - out[key]
    out["sweep whole trials, 128 (trials/s)"] = 128 / _sweep_seconds(puma)
    return out


def _sweep_seconds(puma) -> float:
    import numpy as np

    import jaxcal

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "study.toml"
        path.write_text(
            f'robot = "{ROOT / "configs" / "puma560.toml"}"\nmethods = ["plane-unknown"]\n'
            'solvers = ["lm"]\nerror_levels = [0.001]\nnoise = [[1e-5, 1e-5]]\n'
            'n_configs = [100]\nplanes = ["0.3,0.2,-1.5"]\ntrials = 128\nchunk = 64\nseed = 0\n'
        )
        study = jaxcal.load_study(path) if hasattr(jaxcal, "load_study") else None
        if study is None:
            from jaxcal import _sweep

            study = _sweep.load_study(path)
    if hasattr(jaxcal, "TrialRunner"):
        runner = jaxcal.TrialRunner(study)

        def run():
            return runner.run(0)
    else:
        from jaxcal import _sweep

        cell = study.cells()[0]
        setup, regroup, planes_rows, _ = _sweep.method_setup(study, cell.method, cell.solver, 100)
        options = jaxcal.SolverOptions(max_iterations=study.max_iterations)
        mesh = _sweep.device_mesh()

        def run():
            return [
                _sweep.run_chunk(
                    setup,
                    study.robot,
                    planes_rows,
                    regroup,
                    _sweep.trial_keys(0, 0, s, 64),
                    cell,
                    options,
                    mesh,
                    size=64,
                )  # fmt: skip
                for s in (0, 64)
            ]

    run()
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--before", default=None, help="git revision (default: where this branch left main)"
    )
    parser.add_argument("--after", default=str(ROOT), help="a checkout (default this one)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", help="write the comparison here")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print("RESULT " + json.dumps(measurements(quick=False)), flush=True)
        return 0
    if args.before is None:
        args.before = subprocess.run(
            ["git", "merge-base", "HEAD", "main"], cwd=ROOT, capture_output=True, text=True,
            check=True,
        ).stdout.strip()[:10]  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        before = _export(args.before, Path(tmp) / "before")
        trees = {"before": before, "after": Path(args.after)}
        results = {"before": [], "after": []}
        for round_ in range(args.rounds):
            for side in ("before", "after") if round_ % 2 == 0 else ("after", "before"):
                env = dict(os.environ, PYTHONPATH=str(trees[side]))
                env.pop("XLA_FLAGS", None)
                t0 = time.perf_counter()
                done = subprocess.run(
                    [sys.executable, str(Path(__file__).resolve()), "--child"],
                    cwd=trees[side], env=env, capture_output=True, text=True, timeout=1800,
                )  # fmt: skip
                if done.returncode != 0:
                    print(done.stderr[-3000:], file=sys.stderr)
                    return 1
                line = [ln for ln in done.stdout.splitlines() if ln.startswith("RESULT ")][-1]
                results[side].append(json.loads(line[len("RESULT ") :]))
                print(f"round {round_ + 1} {side}: {time.perf_counter() - t0:.0f} s", flush=True)
    import numpy as np

    rows = []
    print(f"\n{'measurement':<40} {'before':>10} {'after':>10} {'ratio':>7}   (medians of "
          f"{args.rounds} rounds; before = {args.before})")  # fmt: skip
    for key in results["after"][0]:
        b = float(np.median([r[key] for r in results["before"]]))
        a = float(np.median([r[key] for r in results["after"]]))
        ratio = a / b if "trials/s" in key else b / a  # > 1: after is better
        rows.append(dict(measurement=key, before=b, after=a, speedup=ratio))
        print(f"{key:<40} {b:>10.4g} {a:>10.4g} {ratio:>6.2f}x")
    if args.json:
        Path(args.json).write_text(json.dumps(dict(rows=rows, raw=results), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
