"""Scale-out for real: one study over two processes with `jax.distributed` (a localhost
coordinator, JAX's CPU collectives, one CPU device per process), each process pinned to one
core, against one process with both cores; the same trials.csv either way.

Each run is a child process (`run.py --child-distributed`): it runs the study once with
`jaxcal.run_study` (compiling it, and writing trials.csv from process 0 only), then times
`jaxcal.TrialRunner.run` over all its trials again (steady state, no file output).
Pinning uses `taskset` (Linux); without it the section leaves a `skipped` row.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from harness import ROOT

STUDY = """robot = "{robot}"
methods = ["plane-unknown"]
solvers = ["lm"]
error_levels = [0.001]
noise = [[1e-5, 1e-5]]
n_configs = [100]
planes = ["0.3,0.2,-1.5"]
trials = {trials}
chunk = {chunk}
seed = 0
"""
TIMEOUT = 900.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child(process: int, n_processes: int, port: int, study_path: str, out: str) -> None:
    """One process of a run: initialise jax.distributed when there are several."""
    import jax

    import jaxcal

    if n_processes > 1:
        jax.distributed.initialize(
            coordinator_address=f"127.0.0.1:{port}", num_processes=n_processes,
            process_id=process, initialization_timeout=300,
        )  # fmt: skip
    study = jaxcal.load_study(study_path)
    t0 = time.perf_counter()
    jaxcal.run_study(study, Path(out), quiet=True)
    first = time.perf_counter() - t0
    runner = jaxcal.TrialRunner(study)
    t0 = time.perf_counter()
    for cell in study.cells():
        runner.run(cell)
    seconds = time.perf_counter() - t0
    doc = dict(
        process=jax.process_index(), processes=jax.process_count(), devices=len(jax.devices()),
        mode=runner.mode, first_seconds=first, seconds=seconds, trials=study.trials,
        cpus=sorted(os.sched_getaffinity(0)),
    )  # fmt: skip
    print("RESULT " + json.dumps(doc), flush=True)
    if n_processes > 1:
        jax.distributed.shutdown()


def _launch(n_processes, cores, study_path, out, env):
    port = _free_port()
    run_py = str(Path(__file__).resolve().parent / "run.py")
    procs = []
    for i in range(n_processes):
        cmd = ["taskset", "-c", cores[i], sys.executable, run_py, "--child-distributed"]
        cmd += [str(i), str(n_processes), str(port), str(study_path), str(out)]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True, cwd=ROOT, env=env))  # fmt: skip
    results = []
    for p in procs:
        try:
            stdout, stderr = p.communicate(timeout=TIMEOUT)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise RuntimeError(f"distributed child timed out after {TIMEOUT:g} s") from None
        if p.returncode != 0:
            raise RuntimeError(f"distributed child failed:\n{stderr[-3000:]}")
        lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT ")]
        results.append(json.loads(lines[-1][len("RESULT ") :]))
    return results


def _rows(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def bench(h, n_trials, chunk):
    if shutil.which("taskset") is None or (os.cpu_count() or 1) < 2:
        h.add("distributed", "puma560", "plane-unknown", 100, None, skipped=True,
              notes="needs taskset and two cores")  # fmt: skip
        return
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)  # the child's configure_runtime sets its flags; one device each
    with tempfile.TemporaryDirectory() as tmp:
        study = Path(tmp) / "study.toml"
        robot = ROOT / "configs" / "puma560.toml"
        study.write_text(STUDY.format(robot=robot, trials=n_trials, chunk=chunk))
        runs = {}
        for label, n, cores in (("1 process x 2 cores", 1, ["0,1"]),
                                ("2 processes x 1 core", 2, ["0", "1"])):  # fmt: skip
            out = Path(tmp) / label.replace(" ", "_")
            results = _launch(n, cores, study, out, env)
            runs[label] = (results, _rows(out / "trials.csv"))
        one_rows, two_rows = runs["1 process x 2 cores"][1], runs["2 processes x 1 core"][1]
        same = len(one_rows) == len(two_rows) and all(
            all(
                abs(float(a[k]) - float(b[k])) <= 1e-9 * max(1.0, abs(float(a[k])))
                if k in ("initial_error_median_m", "final_rms_m", "base_error_max", "z_rms")
                else (k == "iterations" or a[k] == b[k])
                for k in a
            )
            for a, b in zip(one_rows, two_rows, strict=False)
        )
        base = None
        for label, (results, _) in runs.items():
            seconds = max(r["seconds"] for r in results)
            first = max(r["first_seconds"] for r in results)
            row = h.add(
                "distributed", "puma560", "plane-unknown", 100, seconds, None,
                detail=label, n_trials=n_trials, chunk=chunk, processes=results[0]["processes"],
                devices=results[0]["devices"], batching=results[0]["mode"],
                trials_per_second=n_trials / seconds, first_run_seconds=first,
                same_trials_csv=same if label != "1 process x 2 cores" else None,
                speedup_vs_one_process=(base["seconds"] / seconds) if base else None,
                notes=f"{n_trials / seconds:.4g} trials/s steady (first run with compile "
                f"{first:.1f} s); {results[0]['devices']} device(s), {results[0]['mode']}"
                + ("" if base is None else f"; trials.csv same as 1 process: {same}"),
            )  # fmt: skip
            base = base or row


def run(h, bench_data, args) -> None:
    if h.quick:
        return
    h.section("distributed: 2 processes x 1 core (jax.distributed) vs 1 process x 2 cores",
              "distributed")  # fmt: skip
    bench(h, 256, 64)
