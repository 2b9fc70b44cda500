"""A study spread over two processes with `jax.distributed` (issue 16 item 5): a localhost
coordinator, CPU collectives (JAX's default on CPU, Gloo), one CPU device per process. The
trials of each chunk are split over both processes' devices and gathered back; the same study
must give the same trials.csv as one process, and only process 0 writes files.

Skipped when the platform cannot run two JAX processes (no localhost sockets, no CPU
collectives): a tiny all-gather is tried first, and only its failure skips.
"""

from __future__ import annotations

import csv
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from small_study import study_text

import jaxcal

ROOT = Path(__file__).resolve().parents[1]


WORKER = """
import sys
from pathlib import Path
import jaxcal
jaxcal.configure_runtime(cache_dir=None, cpu_devices=1)
import jax
process, port, task = int(sys.argv[1]), sys.argv[2], sys.argv[3]
jax.distributed.initialize(
    coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=process,
    initialization_timeout=120,
)
if task == "probe":
    import numpy as np
    from jax.experimental import multihost_utils
    print(multihost_utils.process_allgather(np.array([process])).ravel().tolist())
else:
    jaxcal.run_study(jaxcal.load_study(sys.argv[4]), Path(sys.argv[5 + process]), quiet=True)
    print("devices", len(jax.devices()), "processes", jax.process_count())
jax.distributed.shutdown()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_processes(tmp_path, *args, timeout=600):
    script = tmp_path / "worker.py"
    script.write_text(textwrap.dedent(WORKER))
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    )
    env.pop("XLA_FLAGS", None)  # one CPU device per process
    port = str(_free_port())
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(i), port, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )  # fmt: skip
        for i in range(2)
    ]
    outs = []
    for p in procs:
        try:
            outs.append(p.communicate(timeout=timeout))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            return None
    return [(p.returncode, out, err) for p, (out, err) in zip(procs, outs, strict=True)]


def _rows(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


NUMBERS = ("initial_error_median_m", "final_rms_m", "base_error_max", "z_rms")


def test_two_processes_give_the_same_trials_as_one(tmp_path):
    probe = _two_processes(tmp_path, "probe", timeout=180)
    if probe is None or any(rc != 0 for rc, _, _ in probe):
        detail = "timed out" if probe is None else probe[0][2].strip().splitlines()[-1:]
        pytest.skip(f"two JAX processes cannot run here (jax.distributed on CPU): {detail}")
    assert [out.strip().splitlines()[-1] for _, out, _ in probe] == ["[0, 1]", "[0, 1]"]

    study = tmp_path / "study.toml"
    study.write_text(study_text())
    one = tmp_path / "one"
    jaxcal.run_study(jaxcal.load_study(study), one, quiet=True)
    # Each process gets its own --out, so that a write by process 1 would show.
    outs = [tmp_path / "p0", tmp_path / "p1"]
    done = _two_processes(tmp_path, "study", str(study), *map(str, outs))
    assert done is not None, "the two-process study timed out"
    for rc, out, err in done:
        assert rc == 0, err[-3000:]
        assert "devices 2 processes 2" in out
    assert not outs[1].exists() or not any(outs[1].iterdir()), "process 1 wrote files"
    reference, spread = _rows(one / "trials.csv"), _rows(outs[0] / "trials.csv")
    assert len(reference) == len(spread) == 8
    for a, b in zip(reference, spread, strict=True):
        for key in a:
            if key in NUMBERS:
                assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-9, abs=1e-12), key
            elif key != "iterations":  # rounding may move a stop by one iteration
                assert a[key] == b[key], key
    for name in ("summary.json", "convergence.png"):
        assert (outs[0] / name).exists()
