"""Peer library on the same problem (optional): pybotics, a calibration toolbox on NumPy.

pybotics (https://github.com/nnadeau/pybotics) models a robot in modified Denavit-Hartenberg
form (alpha, a, theta, d per link, the same elementary factors as Khalil-Kleinfinger without
beta), plus a world frame and a tool frame as 4x4 matrices. Its calibration workflow, as its
documentation shows it, is `scipy.optimize.least_squares` on `optimize_accuracy`: one residual
per configuration (the norm of the position error), the Jacobian by finite differences, the
forward kinematics one configuration at a time. That is what is timed here, on the same
PUMA 560 data as jaxcal.

Not a dependency of jaxcal or of CI. Install it next to jaxcal with

    .venv/bin/pip install --no-deps pybotics attrs

(``--no-deps``: pybotics 3.1.2 pins numpy < 2, which jax cannot use; it runs on numpy 2.)
Without it, `available()` is False and the benchmark says so in a row.

The model is built from jaxcal's nominal parameters by name (world = Rz(theta0) Tz(r0); tool =
[Rz(gamma7) Tz(b7)] Rx(alpha7) Tx(d7) Rz(theta7) Tz(r7), with the NumPy baseline's
elementary matrices); nothing of jaxcal's kinematics is used.
The data must come from a robot without beta deviations, which pybotics cannot represent.
"""

from __future__ import annotations

import importlib.util
import time

import numpy as np
from numpy_baseline import _link, _rz_tz  # the baseline's elementary 4x4 matrices

INSTALL_HINT = ".venv/bin/pip install --no-deps pybotics attrs"
# scipy's cap on its iterations' evaluations (its default is 100 x unknowns), so one slow
# peer run cannot take the whole benchmark; reaching it is reported as not converged.
MAX_EVALUATIONS = 500


def available() -> bool:
    return importlib.util.find_spec("pybotics") is not None


def _pybotics():
    """The pybotics pieces, imported on first use: SciPy comes with them, and its OpenBLAS
    (which also runs XLA's LAPACK calls) must not start before jaxcal has set
    OPENBLAS_NUM_THREADS=1 (loaded first, it starts a thread per core: QR 2-3x slower)."""
    import scipy.optimize
    from pybotics.kinematic_chain import MDHKinematicChain
    from pybotics.optimization import OptimizationHandler, optimize_accuracy
    from pybotics.robot import Robot
    from pybotics.tool import Tool

    return scipy.optimize, MDHKinematicChain, OptimizationHandler, optimize_accuracy, Robot, Tool


def peer_robot(values: dict[str, float], n_joints: int):
    """pybotics robot from KK parameter values by name (revolute joints only)."""
    _, chain_class, _, _, robot_class, tool_class = _pybotics()
    links = np.array(
        [[values[f"{k}{j}"] for k in ("alpha", "d", "theta", "r")] for j in range(1, n_joints + 1)]
    )
    world = _rz_tz(values["theta0"], values["r0"])
    t = n_joints + 1
    tool = _rz_tz(values.get(f"gamma{t}", 0.0), values.get(f"b{t}", 0.0)) @ _link(
        values[f"alpha{t}"], values[f"d{t}"], values[f"theta{t}"], values[f"r{t}"]
    )
    return robot_class(
        chain_class.from_parameters(links), tool=tool_class(matrix=tool), world_frame=world
    )


def masks(identifiable: tuple[str, ...], values: dict[str, float], n_joints: int):
    """pybotics masks for the parameters jaxcal identifies: link parameters of joints 1..n,
    the world frame's z and rotation about z for r0 / theta0, and the tool position's x / z
    for d / r of the tool frame (its position is (d, 0, r) when its alpha and gamma are 0;
    otherwise all three coordinates are freed). beta has no pybotics counterpart. Freeing
    only these keeps the peer's problem free of redundant unknowns, as jaxcal's is."""
    ident = set(identifiable)
    chain = [
        f"{k}{j}" in ident for j in range(1, n_joints + 1) for k in ("alpha", "d", "theta", "r")
    ]
    world = [False, False, "r0" in ident, False, False, "theta0" in ident]
    t = n_joints + 1
    plain_tool = abs(values[f"alpha{t}"]) < 1e-12 and abs(values.get(f"gamma{t}", 0.0)) < 1e-12
    if plain_tool:
        tool = [f"d{t}" in ident, False, f"r{t}" in ident, False, False, False]
    else:
        tool = [True, True, True, False, False, False]
    return chain, tool, world


def calibrate(values, n_joints, identifiable, joints, targets, method="trf"):
    """pybotics' least-squares calibration from position data, with scipy's ``method``
    ("trf", its default, or "lm", MINPACK's Levenberg-Marquardt); returns a dict with
    seconds, rms (per coordinate of the position error, metres), n_unknowns, evaluations
    (finite-difference ones included), success."""
    optimize, _, handler_class, optimize_accuracy, _, _ = _pybotics()
    robot = peer_robot(values, n_joints)
    chain, tool, world = masks(identifiable, values, n_joints)
    handler = handler_class(
        robot=robot, kinematic_chain_mask=chain, tool_mask=tool, world_mask=world
    )
    x0 = handler.generate_optimization_vector()
    qs, positions = np.asarray(joints), np.asarray(targets)
    evaluations = [0]  # scipy's nfev leaves out the finite-difference Jacobian's evaluations

    def residual(x, *args):
        evaluations[0] += 1
        return optimize_accuracy(x, *args)

    start = time.perf_counter()
    result = optimize.least_squares(
        residual, x0, args=(handler, qs, positions), max_nfev=MAX_EVALUATIONS, method=method
    )
    seconds = time.perf_counter() - start
    handler.apply_optimization_vector(result.x)
    errors = np.array([handler.robot.fk(q)[:3, 3] for q in qs]) - positions
    return {
        "seconds": seconds,
        "rms": float(np.sqrt(np.mean(errors**2))),
        "n_unknowns": int(x0.size),
        "nfev": int(result.nfev),
        "evaluations": evaluations[0],
        "success": bool(result.success),
    }


def dgm_seconds(values, n_joints, joints) -> tuple[float, np.ndarray]:
    """pybotics forward kinematics over the configurations, one call each (its API takes one
    configuration); returns (seconds, terminal points)."""
    robot = peer_robot(values, n_joints)
    start = time.perf_counter()
    poses = [robot.fk(q) for q in np.asarray(joints)]
    seconds = time.perf_counter() - start
    return seconds, np.array([p[:3, 3] for p in poses])
