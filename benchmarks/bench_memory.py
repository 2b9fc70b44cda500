"""Memory: observation matrices for 1,000,000 configurations in chunks, in a child process
(so that its peak resident set is its own). Each chunk's W is folded into the R factor of the
whole W by QR, so the full W never exists."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from harness import ROOT, peak_rss_mb
from workbench import Data, jax_term, load

import jaxcal


def bench(h, pool: Data, n_total, chunk, method):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "pool.npz"
        np.savez(
            path,
            joints=pool.joints,
            targets=np.zeros((pool.n, 0)) if pool.targets is None else pool.targets,
            normal=np.asarray(pool.plane[0]) if pool.plane else np.zeros(3),
            offset=float(pool.plane[1]) if pool.plane else 0.0,
        )
        cmd = [sys.executable, str(Path(__file__).resolve().parent / "run.py"), "--child-chunked"]
        cmd += [str(n_total), str(chunk), method, str(path)]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=900)
    if proc.returncode != 0:
        print(proc.stderr[-3000:], file=sys.stderr)
        raise RuntimeError("chunked child failed")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    return h.add(
        "memory_observation_matrix", "puma560", method, n_total, out["seconds"],
        out["compile_seconds"], detail=f"chunks of {chunk:,}", chunk=chunk,
        child_peak_rss_mb=out["peak_rss_mb"], child_rss_before_mb=out["rss_before_mb"],
        notes=f"child peak RSS {out['peak_rss_mb']:.0f} MB (after import and data "
        f"{out['rss_before_mb']:.0f} MB); W folded into R by QR: rank "
        f"{out['rank']}/{out['columns']}",
    )  # fmt: skip


def child(n_total: int, chunk: int, method: str, pool_path: str) -> None:
    """Child: W for n_total configurations in chunks, each reduced into the R factor of the
    whole W (QR of [R; W_chunk]), so the whole W never exists. Prints one JSON line."""
    robot = load("puma560")
    saved = np.load(pool_path)
    plane = (saved["normal"], float(saved["offset"]))
    targets = saved["targets"] if saved["targets"].shape[1] else None
    pool = Data(method, saved["joints"], targets=targets, plane=plane)
    before = peak_rss_mb()
    r_factor, times = None, []
    for k in range(math.ceil(n_total / chunk)):
        d = pool.tiled(min(chunk, n_total - k * chunk))
        t0 = time.perf_counter()
        problem = jaxcal.Problem(robot.structure, (jax_term(robot, d),))
        w = np.asarray(jaxcal.observation_matrix(problem, problem.initial_vector(robot)))
        stacked = w if r_factor is None else np.vstack([r_factor, w])
        r_factor = np.linalg.qr(stacked, mode="r")
        del w, stacked, problem
        times.append(time.perf_counter() - t0)
    singular = np.linalg.svd(r_factor, compute_uv=False)
    steady = float(np.median(times[1:])) if len(times) > 1 else times[0]
    doc = dict(
        seconds=float(sum(times[1:]) + steady) if len(times) > 1 else times[0],
        compile_seconds=max(times[0] - steady, 0.0) if len(times) > 1 else None,
        peak_rss_mb=peak_rss_mb(),
        rss_before_mb=before,
        rank=int(np.sum(singular > 1e-9 * singular[0])),
        columns=int(r_factor.shape[1]),
    )
    print(json.dumps(doc))


def run(h, bench_data, args) -> None:
    h.section("memory: observation matrices for 1,000,000 configurations (child process)", "memory")
    bench(h, bench_data.pool("plane-known"), 1_000_000, 100_000, "plane-known")
    if not h.quick:
        bench(h, bench_data.pool("position"), 1_000_000, 100_000, "position")
        bench(h, bench_data.pool("plane-known"), 1_000_000, 1_000_000, "plane-known")
