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


def assert_tools_move_their_own_rows(w, names, tools, rows_per_config, tool_names):
    """Each named tool's parameters move the rows of its own configurations (a nonzero column
    there) and no other rows (exact zeros)."""
    rows = np.repeat(np.asarray(tools), rows_per_config)
    for tool in tool_names:
        k = 1 + list(tool_names).index(tool)  # tool 0 is the flange
        cols = [i for i, n in enumerate(names) if n.endswith("." + tool)]
        assert cols and np.all(w[rows != k][:, cols] == 0.0)
        assert np.all(np.abs(w[rows == k][:, cols]).max(axis=0) > 0.0)
