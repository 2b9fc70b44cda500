"""The independent derivatives every observation-matrix test compares jacfwd with: reverse mode
and central finite differences of a problem's residuals, each one jitted batched evaluation."""

from __future__ import annotations

import jax
import numpy as np

FD_STEP = 1e-6


@jax.jit
def jacobian_rev(problem, x):
    return jax.jacrev(problem.residuals)(x)


@jax.jit
def central_differences(problem, x):
    """(r(x + h e_i) - r(x - h e_i)) / 2h for every i, as one batched evaluation."""
    steps = FD_STEP * np.eye(x.shape[0])
    plus = jax.vmap(problem.residuals)(x + steps)
    minus = jax.vmap(problem.residuals)(x - steps)
    return ((plus - minus) / (2 * FD_STEP)).T
