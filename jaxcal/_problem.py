"""A calibration problem: data terms over one robot structure, an optional prior, and its
restriction to the identifiable (base) parameters. The composable, jittable core.

The unknown vector is ``x = [term unknowns in term order ..., robot parameters ...]`` named by
`Problem.parameter_names` (INTERFACE.md section 3: method unknowns first). The stacked residual

    r(x) = [ w_i (model_i(x) - measurement_i) ... ,  (x_j - x0_j) / sigma_j ... ]

holds the weighted data rows (eq. 3: W = dr/dx by `jax.jacfwd`) and, with a prior, one row per
parameter that has one, so the maximum a posteriori estimate of INTERFACE.md section 8 is the
least-squares solution of the same stacked system and the solvers and the covariance stay one
code path (with data rows weighted by 1 / noise, (J^T J)^-1 is the posterior covariance).

`Problem.restrict(kept, x_ref)` is the problem over the identifiable columns only: the others
are held at ``x_ref`` (the nominal robot), which is what eq. (5) asks of a rank-deficient W.
`solve_base` solves it with Gauss-Newton or Levenberg-Marquardt in one `lax.while_loop`: pure,
so ``jax.jit(jax.vmap(solve_base))`` over a batch of problems runs Monte Carlo studies.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ._host import device_array
from ._measurements import Term, term_models, weighted_rows
from ._robot import Robot, RobotStructure
from ._runtime import require_x64
from ._solvers import SOLVERS, Solution, SolverOptions


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Prior:
    """Gaussian prior rows (x_j - center_j) / sigma_j for the entries where ``mask`` is True.

    ``center`` and ``inv_sigma`` span the whole unknown vector (leaves: a study can vary
    them without recompiling); ``mask`` is static (it decides the number of rows).
    """

    center: jax.Array
    inv_sigma: jax.Array
    mask: tuple[bool, ...]

    def tree_flatten(self):
        return (self.center, self.inv_sigma), self.mask

    @classmethod
    def tree_unflatten(cls, mask, leaves):
        return cls(*leaves, mask)

    @property
    def n_rows(self) -> int:
        return int(sum(self.mask))

    def rows(self, x: jax.Array) -> jax.Array:
        index = np.flatnonzero(np.asarray(self.mask, dtype=bool))
        if index.size == 0:
            return jnp.zeros(0, dtype=x.dtype)
        return (x[index] - self.center[index]) * self.inv_sigma[index]


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Problem:
    """A robot structure, the data terms it is calibrated from, and an optional prior."""

    structure: RobotStructure
    terms: tuple[Term, ...]
    prior: Prior | None = None

    def tree_flatten(self):
        return (self.terms, self.prior), self.structure

    @classmethod
    def tree_unflatten(cls, structure, leaves):
        terms, prior = leaves
        return cls(structure, tuple(terms), prior)

    @property
    def unknown_names(self) -> tuple[str, ...]:
        return tuple(name for term in self.terms for name in term.unknown_names())

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return self.unknown_names + self.structure.parameter_names

    @property
    def n_unknowns(self) -> int:
        return len(self.unknown_names)

    @property
    def n_data_rows(self) -> int:
        return sum(term.n_rows for term in self.terms)

    @property
    def n_rows(self) -> int:
        return self.n_data_rows + (self.prior.n_rows if self.prior is not None else 0)

    @property
    def dof_used(self) -> int:
        return sum(term.dof_used for term in self.terms)

    def with_terms(self, terms) -> Problem:
        return dataclasses.replace(self, terms=tuple(terms))

    def with_prior(self, prior: Prior | None) -> Problem:
        return dataclasses.replace(self, prior=prior)

    def initial_vector(self, robot: Robot) -> jax.Array:
        """``[initial method unknowns, robot parameters]``."""
        unknowns = [term.initial_unknowns() for term in self.terms]
        head = np.concatenate(unknowns) if unknowns else np.zeros(0)
        # Assembled in NumPy and copied: no eager device operation (`_host`).
        return device_array(np.concatenate([head, np.asarray(robot.params)]))

    def split(self, x: jax.Array) -> tuple[list[jax.Array], jax.Array]:
        """Per-term unknowns and the robot parameters of a stacked unknown vector."""
        expected = self.n_unknowns + self.structure.n_params
        if x.shape != (expected,):
            raise ValueError(
                f"unknown vector has shape {x.shape}; this problem has {expected} unknowns "
                f"({self.n_unknowns} method unknowns + {self.structure.n_params} robot "
                "parameters), in the order of parameter_names"
            )
        parts, cursor = [], 0
        for term in self.terms:
            parts.append(x[cursor : cursor + term.n_unknowns])
            cursor += term.n_unknowns
        return parts, x[cursor:]

    def data_residuals(self, x: jax.Array) -> jax.Array:
        """Stacked weighted data rows, shape (n_data_rows,): the -dY of eq. (3)."""
        unknowns, params = self.split(x)
        models = term_models(self.structure, params, self.terms)
        blocks = [
            weighted_rows(self.structure, params, u, term, model)
            for term, u, model in zip(self.terms, unknowns, models, strict=True)
        ]
        return jnp.concatenate(blocks)

    def residuals(self, x: jax.Array) -> jax.Array:
        """Data rows, then prior rows: shape (n_rows,)."""
        data = self.data_residuals(x)
        if self.prior is None or self.prior.n_rows == 0:
            return data
        return jnp.concatenate([data, self.prior.rows(x)])

    def restrict(self, kept, x_ref) -> BaseProblem:
        """The problem over the columns ``kept`` (indices into `parameter_names`), the others
        held at ``x_ref``: its residual is ``BaseProblem.residual(x_base, base_problem)``."""
        kept = tuple(int(i) for i in kept)
        size = len(self.parameter_names)
        if any(not 0 <= i < size for i in kept) or len(set(kept)) != len(kept):
            raise ValueError(f"kept indices must be distinct and within 0..{size - 1}")
        return BaseProblem(self, jnp.asarray(x_ref, dtype=jnp.float64), kept)


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class BaseProblem:
    """A `Problem` restricted to its identifiable columns ``kept`` (static); the other
    unknowns stay at ``x_ref``. A pytree: vmap it over trials, jit functions of it."""

    problem: Problem
    x_ref: jax.Array
    kept: tuple[int, ...]

    def tree_flatten(self):
        return (self.problem, self.x_ref), self.kept

    @classmethod
    def tree_unflatten(cls, kept, leaves):
        return cls(*leaves, kept)

    @property
    def names(self) -> tuple[str, ...]:
        names = self.problem.parameter_names
        return tuple(names[i] for i in self.kept)

    def start(self) -> jax.Array:
        """The base vector at ``x_ref``."""
        return self.x_ref[jnp.asarray(self.kept)]

    def full(self, x_base: jax.Array) -> jax.Array:
        """The whole unknown vector for base values ``x_base``."""
        return self.x_ref.at[jnp.asarray(self.kept)].set(x_base)

    def residuals(self, x_base: jax.Array) -> jax.Array:
        return self.problem.residuals(self.full(x_base))

    @staticmethod
    def residual(x_base: jax.Array, base_problem: BaseProblem) -> jax.Array:
        """``fn(x, args)`` form for solvers (`levenberg_marquardt`, optimistix, ...)."""
        return base_problem.residuals(x_base)


def solve_base(
    base: BaseProblem, options: SolverOptions | None = None, solver: str = "lm", x0=None
) -> Solution:
    """Solve the restricted problem from ``x0`` (default: its reference values) by
    Levenberg-Marquardt (``"lm"``) or Gauss-Newton (``"gn"``); pure and traceable, so it can
    be jitted and vmapped over problems (``jax.jit(jax.vmap(solve_base))``)."""
    require_x64("solve_base")
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; use 'lm' or 'gn'")
    start = base.start() if x0 is None else jnp.asarray(x0)
    return SOLVERS[solver](BaseProblem.residual, start, base, options or SolverOptions())


solve_base_jit = jax.jit(solve_base, static_argnames=("solver",))


@partial(jax.jit, static_argnames=("kept",))
def base_jacobian(problem: Problem, x: jax.Array, kept) -> jax.Array:
    """The observation matrix's kept columns at ``x`` (jacfwd of the restricted residual)."""
    base = problem.restrict(kept, x)
    return jax.jacfwd(base.residuals)(base.start())
