"""DGM: jaxcal.dgm (N, 4, 4) and terminal_point, jitted over (params, q), against the NumPy
baseline's chain of 4x4 matrix products, on the same configurations."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import numpy_baseline as nb
from workbench import layout, random_joints

import jaxcal


def jitted_kinematics(robot):
    """(jaxcal.dgm, jaxcal.terminal_point), each jitted over (params, q) for this structure."""
    structure = robot.structure
    return (
        jax.jit(lambda p, q: jaxcal.dgm(jaxcal.Robot(structure, p), q)),
        jax.jit(lambda p, q: jaxcal.terminal_point(jaxcal.Robot(structure, p), q)),
    )


def bench(h, name, robot, sizes, numpy_sizes, rng, transform_sizes=None):
    """``transform_sizes``: where to time jaxcal.dgm (default: all sizes; each size compiles)."""
    transform_sizes = sizes if transform_sizes is None else transform_sizes
    jit_dgm, jit_point = jitted_kinematics(robot)
    lay, params = layout(robot), np.asarray(robot.params)
    for n in sizes:
        joints = random_joints(robot, n, rng)
        q = jnp.asarray(joints)
        timed = {}
        for method, fn in (("transform", jit_dgm), ("terminal_point", jit_point)):
            if method == "transform" and n not in transform_sizes:
                continue
            timed[method] = h.measure(lambda fn=fn, q=q: fn(robot.params, q))
        base = None
        if n in numpy_sizes:
            seconds, reps = h.measure_numpy(lambda joints=joints: nb.dgm(lay, params, joints))
            reference = nb.dgm(lay, params, joints[:1000])[:, :3, 3]
            points = np.asarray(jit_point(robot.params, q[:1000]))
            err = float(np.max(np.abs(reference - points)))
            base = h.add(
                "numpy_dgm", name, "transform", n, seconds, detail="4x4 matmul chain",
                repeats=reps, notes=f"max |P_numpy - P_jaxcal| = {err:.1e} m",
            )  # fmt: skip
        for method, (first, seconds, reps) in timed.items():
            h.add(
                "dgm", name, method, n, seconds, first - seconds, repeats=reps,
                detail="jaxcal.dgm (N,4,4)" if method == "transform" else "terminal_point",
                speedup_vs_numpy=base["seconds"] / seconds if base else None,
            )  # fmt: skip


def run(h, bench_data, args) -> None:
    title = "DGM (PUMA 560): jaxcal.dgm (N,4,4) and terminal point; NumPy 4x4 matmul chain"
    h.section(title, "dgm")
    sizes = (1000, 100_000) if h.quick else (100, 1000, 10_000, 100_000)
    bench(h, "puma560", bench_data.puma, sizes, sizes, bench_data.rng)
