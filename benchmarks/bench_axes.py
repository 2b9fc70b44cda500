"""Scaling with the number of axes: DGM, W (position) and calibrate for the 6-axis PUMA, the
7-axis iiwa and a synthetic 12-axis chain, each robot in a child process that is killed after
AXES_TIMEOUT (a compile that blows up is reported, not waited for)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import bench_calibrate
import bench_dgm
import bench_observation
import numpy as np
from harness import ROOT, ROW_PREFIX, peak_rss_mb
from workbench import ERRORS, POOL, load, simulate, synthetic_robot

import jaxcal

AXES_ROBOTS = ("puma560", "iiwa7", "synth12")
AXES_TIMEOUT = 120.0  # s per robot


def axes_robot(name: str) -> jaxcal.Robot:
    return synthetic_robot(int(name[5:])) if name.startswith("synth") else load(name)


class _Bench:
    """The little of a Workbench the sections need, for another robot."""

    def __init__(self, robot, rng):
        self.puma, self.rng = robot, rng
        self.real = jaxcal.perturb(robot, ERRORS, rng)
        self.plane = None
        self._idents = {}

    def data(self, method, n):
        return simulate(self.real, self.puma, method, n, self.rng, None)

    def identifiability(self, method):
        if method not in self._idents:
            d = self.data(method, 100)
            from workbench import jax_term

            problem = jaxcal.Problem(self.puma.structure, (jax_term(self.puma, d),))
            self._idents[method] = jaxcal.structural_identifiability(self.puma, problem)
        return self._idents[method]


def child(h, name: str) -> None:
    """Child: DGM, W (position) and calibrate for one robot; each row also as a ROW line."""
    h.section_key = "axes"
    robot = axes_robot(name)
    rng = np.random.default_rng(11)
    work = _Bench(robot, rng)
    # jaxcal.dgm compiles once per size (for 12 axes that took about a minute): one size.
    bench_dgm.bench(h, name, robot, (10_000, 100_000), (10_000,), rng, transform_sizes=(10_000,))
    pool = {"position": simulate(work.real, robot, "position", POOL, rng, None)}
    bench_observation.bench(
        h, name, robot, pool, ("position",), (10_000, 100_000), {"position": (10_000,)}
    )
    bench_calibrate.bench(h, name, robot, work, [("position", 1000, "lm")], [("position", 1000)])


def in_child(h, name: str, timeout: float) -> None:
    cmd = [sys.executable, str(Path(__file__).resolve().parent / "run.py"), "--child-axes", name]
    timed_out = False
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=timeout)
        output = proc.stdout
    except subprocess.TimeoutExpired as err:
        timed_out = True
        output = err.stdout.decode() if isinstance(err.stdout, bytes) else (err.stdout or "")
    last = None
    for line in output.splitlines():
        if line.startswith(ROW_PREFIX):
            row = json.loads(line[len(ROW_PREFIX) :])
            row["child_peak_rss_mb"] = row.pop("peak_rss_mb")
            row["peak_rss_mb"] = round(peak_rss_mb(), 1)
            h.adopt(row)
            last = row
    if timed_out:
        after = "nothing"
        if last is not None:
            after = f"{last['name']} {last['method']} N={last['n_configs']}"
        h.add(
            "axes_timeout", name, "position", None, None, timed_out_seconds=timeout,
            notes=f"child killed after {timeout:g} s; last row done: {after}",
        )  # fmt: skip


def run(h, bench_data, args) -> None:
    if h.quick:
        return
    h.section("scaling with the number of axes (position method; a child process each)", "axes")
    for name in AXES_ROBOTS:
        in_child(h, name, AXES_TIMEOUT)
