"""The peer library (optional, see peers.py): pybotics on the same PUMA 560 data as jaxcal:
its forward kinematics one configuration at a time, and its scipy least-squares calibration
from position data; jaxcal.calibrate (LM) timed on exactly those data."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import peers
from bench_dgm import jitted_kinematics
from workbench import ERRORS, jax_term, random_joints, simulate

import jaxcal


def bench(h, name, robot, sizes, rng):
    if not peers.available():
        h.add(
            "peer_calibrate", name, "position", None, None, detail="pybotics", skipped=True,
            notes=f"pybotics not installed; {peers.INSTALL_HINT}",
        )  # fmt: skip
        return
    index = robot.structure.index
    values = {n: float(robot.params[index[n]]) for n in robot.structure.parameter_names}
    # pybotics has no beta: the "real" robot keeps its nominal betas (zero deviation).
    real = jaxcal.perturb(robot, ERRORS, rng)
    params = np.asarray(real.params).copy()
    for pname in robot.structure.parameter_names:
        if pname.startswith("beta"):
            params[index[pname]] = values[pname]
    real = real.with_params(params)

    joints = random_joints(robot, 1000, rng)
    seconds, points = peers.dgm_seconds(values, robot.n_joints, joints)
    jit_dgm, jit_point = jitted_kinematics(robot)
    err = float(np.max(np.abs(points - np.asarray(jit_point(robot.params, jnp.asarray(joints))))))
    _, ours, _ = h.measure(lambda: jit_dgm(robot.params, jnp.asarray(joints)))
    h.add(
        "peer_dgm", name, "transform", len(joints), seconds, detail="pybotics fk, per call",
        notes=f"max |P_peer - P_jaxcal| = {err:.1e} m; jaxcal.dgm on the same configurations "
        f"{ours / len(joints) * 1e6:.3g} us/config ({seconds / ours:.0f}x faster)",
    )  # fmt: skip

    probe = simulate(real, robot, "position", 100, rng, None)
    problem = jaxcal.Problem(robot.structure, (jax_term(robot, probe),))
    ident = jaxcal.structural_identifiability(robot, problem)
    for n in sizes:
        d = simulate(real, robot, "position", n, rng, None)
        peer_rows = []
        # scipy's default 'trf' is what a least_squares call gets; MINPACK's 'lm' is the
        # peer's fastest setting here (both timed; the comparison uses the faster).
        for method in ("lm", "trf"):
            peer = peers.calibrate(
                values, robot.n_joints, ident.identifiable, d.joints, d.targets, method=method
            )
            peer_rows.append(
                h.add(
                    "peer_calibrate",
                    name,
                    "position",
                    n,
                    peer["seconds"],
                    detail=f"pybotics, scipy {method}",
                    repeats=1,
                    rms_after=peer["rms"],
                    n_unknowns=peer["n_unknowns"],
                    evaluations=peer["evaluations"],
                    peer_method=method,
                    converged=peer["success"],
                    notes=f"{'converged' if peer['success'] else 'NOT converged'}, "
                    f"{peer['evaluations']} residual evaluations (FD Jacobian included), "
                    f"position rms {peer['rms']:.2g} m, {peer['n_unknowns']} unknowns",
                )  # fmt: skip
            )
        best = min(peer_rows, key=lambda r: r["seconds"])
        term = jax_term(robot, d)
        out = {}

        def run(term=term, out=out):
            out["result"] = jaxcal.calibrate(robot, term, identifiability=ident)

        first, ours, reps = h.measure(run, min_repeats=3, min_seconds=0.5)
        result = out["result"]
        h.add(
            "calibrate", name, "position", n, ours, first - ours, repeats=reps,
            detail="lm, peer's data", solver="lm", status=result.status,
            iterations=result.iterations, rms_after=result.rms_after,
            speedup_vs_peer=best["seconds"] / ours,
            notes=f"{result.status}, {result.iterations} it, residual rms "
            f"{result.rms_after:.2g} m, {ident.rank} unknowns; "
            f"{best['seconds'] / ours:.0f}x faster than pybotics ({best['detail']})",
        )  # fmt: skip


def run(h, bench_data, args) -> None:
    h.section("peer library (optional): pybotics on the same PUMA 560 position data", "peers")
    # pybotics needs ~20 s at N=100 (see peers.py): the quick run times its DGM only.
    sizes = () if h.quick else tuple(int(n) for n in args.peer_sizes.split(",") if n)
    bench(h, "puma560", bench_data.puma, sizes, bench_data.rng)
