"""The observation matrix W of eq. (3)-(4): `jax.jacfwd` of a problem's stacked residuals.

Row blocks are the Jacobians J(q^i) of eq. (2) for each configuration (3 rows for position, 6
for pose, 1 for a plane, eq. 9 and 11, 3 for a point), columns follow `Problem.parameter_names`.
Forward mode is the right one: W has many rows and few columns, and jacfwd pushes one tangent
per column through the batched DGM.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._problem import Problem
from ._runtime import QUICK_COMPILE, require_x64


@jax.jit
def _jacobian(problem: Problem, x: jax.Array) -> jax.Array:
    return jax.jacfwd(problem.residuals)(x)


# A structural analysis's W is computed once per calibration at a few dozen configurations,
# so its compile time is what counts: without LLVM's optimisation passes it compiles in half
# the time (the Panda's point form, measured: 1.9 -> 1.0 s, tracing included) and runs in
# ~1 ms instead of ~0.5; its entries agree with the optimised program's to 1 ulp.
analysis_jacobian = jax.jit(_jacobian, compiler_options=QUICK_COMPILE)


def observation_matrix(problem: Problem, x=None, robot=None) -> jax.Array:
    """W = d(residuals)/dx at ``x`` (default: the problem's start from ``robot``), (m, P).

    Args:
        problem: the data terms and robot structure.
        x: stacked unknowns ``[method unknowns, robot parameters]``; or give ``robot``.
    """
    require_x64("observation_matrix")
    if x is None:
        if robot is None:
            raise ValueError("give either x (stacked unknowns) or robot")
        x = problem.initial_vector(robot)
    return _jacobian(problem, jnp.asarray(x, dtype=jnp.float64))


_residuals = jax.jit(Problem.residuals)


def residuals(problem: Problem, x) -> jax.Array:
    """Stacked weighted residuals (model minus measurement) at ``x``."""
    return _residuals(problem, jnp.asarray(x, dtype=jnp.float64))
