"""Gauss-Newton and Levenberg-Marquardt: one jit-compiled `lax.while_loop`, vmappable.

Both solve min_x 0.5 |r(x)|^2 by repeatedly linearising r (the differential model dY = W dX of
eq. (3), iterated as the paper prescribes for large errors). Gauss-Newton takes the least-squares
step of the linear model; Levenberg-Marquardt damps it, min |J s + r|^2 + lambda |D s|^2, and
adapts lambda by the ratio of actual to predicted decrease (Nielsen's update). Columns are
scaled by their norms D at the start (Marquardt's scaling). The damped step solves the normal
equations (D^-1 J^T J D^-1 + lambda I) s = -D^-1 J^T r by Cholesky when their condition number
is at most 1 / sqrt(eps) (an exact 1-norm condition number from the factor), and otherwise the
stacked system [J D^-1; sqrt(lambda) I] by QR, which does not square the condition number: one
pass over J per evaluation instead of a QR of the m x b stack (see `_damped_step`).

Every tolerance is a traced value (`SolverOptions` is a pytree), so sweeping them does not
recompile; the loop state is a pytree of arrays with no host synchronisation, so the whole solve
can be vmapped over Monte Carlo trials. Values problems come back as a status code, never as
an exception from inside the loop.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

RUNNING, CONVERGED, STALLED, DIVERGED, MAX_ITERATIONS = 0, 1, 2, 3, 4
STATUS_NAMES = {
    RUNNING: "running",
    CONVERGED: "converged",
    STALLED: "stalled",
    DIVERGED: "diverged",
    MAX_ITERATIONS: "max_iterations",
}
STATUS_MESSAGES = {
    CONVERGED: "converged: the step or the cost change fell below tolerance",
    STALLED: "stalled: no step decreases the cost (damping at its limit or the cost stopped "
    "falling); the data may not excite the parameters, or the start is too far",
    DIVERGED: "diverged: the cost became non-finite or grew without bound; start closer to "
    "the truth or use --solver lm",
    MAX_ITERATIONS: "hit the iteration limit before converging; raise max_iterations or "
    "check the data",
}


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """Termination and damping settings, all traced (changing them does not recompile).

    step_tol: converged when |D dx| <= step_tol (|D x| + step_tol), D the column scaling.
    cost_tol: converged when an accepted step lowers the cost by at most cost_tol * cost.
    cost_floor: converged when 0.5 |r|^2 <= cost_floor (an exact fit).
    max_iterations: iteration limit (status ``max_iterations``).
    initial_damping, max_damping: Levenberg-Marquardt lambda (scaled columns have unit norm,
        so lambda is relative to the largest curvature); above max_damping it is ``stalled``.
    divergence_factor: ``diverged`` when the cost exceeds this times the initial cost.
    """

    step_tol: float = 1e-10
    cost_tol: float = 1e-14
    cost_floor: float = 1e-30
    max_iterations: int = 100
    initial_damping: float = 1e-3
    max_damping: float = 1e12
    divergence_factor: float = 1e8

    def tree_flatten(self):
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self)), None

    @classmethod
    def tree_unflatten(cls, _, leaves):
        return cls(*leaves)


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Solution:
    """What a solve returns (a pytree: vmapped solves give batched fields).

    x: final estimate; residuals, jacobian: at x; normal: J^T J at x (the Gauss-Newton
    Hessian, unscaled); normal_initial: J^T J at the start (the data's excitation there,
    without another pass over J); status: one of the status codes; iterations; cost_initial, cost:
    0.5 |r|^2 at the start and at x; scale: column norms used; cholesky_steps: how many of the
    steps were solved by the normal equations (the others by QR, see `_damped_step`).
    """

    x: jax.Array
    residuals: jax.Array
    jacobian: jax.Array
    normal: jax.Array
    normal_initial: jax.Array
    status: jax.Array
    iterations: jax.Array
    cost_initial: jax.Array
    cost: jax.Array
    scale: jax.Array
    cholesky_steps: jax.Array

    def tree_flatten(self):
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self)), None

    @classmethod
    def tree_unflatten(cls, _, leaves):
        return cls(*leaves)


def _evaluate(fn, x, args):
    """Residuals and the transposed Jacobian J^T (b, m), by forward mode (the many-rows,
    few-columns case): one pushforward per unknown, the tangents on the first axis.

    Why J^T: that is the layout the pushforwards produce, and the one the products J^T J and
    J^T r read. Kept as J (what `jax.jacfwd` returns), XLA's CPU backend computed the whole
    Jacobian twice per iteration, once per layout, since the two are the same numbers under
    a transpose it would rather recompute than copy (profiled: a method-2 sweep trial).
    """
    basis = jnp.eye(x.shape[0], dtype=x.dtype)
    residuals, jacobian_t = jax.vmap(
        lambda t: jax.jvp(lambda v: fn(v, args), (x,), (t,)), out_axes=(None, 0)
    )(basis)
    return residuals, jacobian_t


def _qr_step(jacobian, residuals, scale, damping):
    """Solve min |J D^-1 s + r|^2 + damping |s|^2 by QR; return s (the scaled step)."""
    scaled = jacobian / scale
    n = scaled.shape[1]
    stacked = jnp.concatenate([scaled, jnp.sqrt(damping) * jnp.eye(n, dtype=scaled.dtype)])
    rhs = jnp.concatenate([-residuals, jnp.zeros(n, dtype=residuals.dtype)])
    # The right-hand side rides along as one more column: the triangular factor of [A | b]
    # holds R and Q^T b, so Q is never formed (a few % off an iteration, measured).
    factor = jnp.linalg.qr(jnp.concatenate([stacked, rhs[:, None]], axis=1), mode="r")
    r, qt_rhs = factor[:n, :n], factor[:n, n]
    # A tiny diagonal floor keeps a rank-deficient Gauss-Newton system finite; a solve with
    # identifiable columns never reaches it.
    diag = jnp.diagonal(r)
    tiny = jnp.finfo(r.dtype).eps * jnp.max(jnp.abs(diag))
    r = r + jnp.diag(jnp.where(jnp.abs(diag) < tiny, tiny, 0.0))
    return jax.scipy.linalg.solve_triangular(r, qt_rhs, lower=False)


def normal_equations_limit(dtype=jnp.float64) -> float:
    """The largest 1-norm condition number of the damped normal matrix for which a step is
    taken by Cholesky: 1 / sqrt(eps) (6.7e7 in float64). The step's relative error is then at
    most about eps * cond = sqrt(eps) (1.5e-8), while the fixed point, where the gradient
    D^-1 J^T r vanishes, does not depend on how the steps are solved."""
    return float(1.0 / np.sqrt(np.finfo(dtype).eps))


def inverse_cholesky_factor(a: jax.Array) -> tuple[jax.Array, jax.Array]:
    """L^-1 for the Cholesky factor L of the symmetric matrix ``a`` (a = L L^T), and whether
    solving with it is accurate: a bound on the 1-norm condition number of ``a``,
    |a|_1 |L^-1|_inf |L^-1|_1 >= |a|_1 |a^-1|_1, is finite and at most
    `normal_equations_limit` (a result's relative error is then at most about sqrt(eps)).

    L^-1 once (one triangular solve): it bounds the condition number and gives solves and the
    inverse by small products. The test is conservative (it may refuse a little early, never
    accept too late). Why not cho_solve: on the 23 x 23 systems of a sweep trial each LAPACK
    call costs more in overhead than in arithmetic (docs/performance.md).
    """
    eye = jnp.eye(a.shape[0], dtype=a.dtype)
    chol = jnp.linalg.cholesky(a)
    l_inv = jax.scipy.linalg.solve_triangular(chol, eye, lower=True)
    condition = condition_bound(a, l_inv, jnp)
    return l_inv, jnp.isfinite(condition) & (condition <= normal_equations_limit(a.dtype))


def condition_bound(a, l_inv, xp=jnp):
    """|a|_1 |L^-1|_inf |L^-1|_1, an upper bound on the 1-norm condition number of a = L L^T
    (|a^-1|_1 = |L^-T L^-1|_1 <= |L^-1|_inf |L^-1|_1); ``xp``: jax.numpy, or NumPy for
    matrices read back to the host (`_calibrate`)."""
    inverse_norm = xp.max(xp.sum(xp.abs(l_inv), axis=1)) * xp.max(xp.sum(xp.abs(l_inv), axis=0))
    return xp.max(xp.sum(xp.abs(a), axis=0)) * inverse_norm


def _damped_step(jacobian_t, residuals, normal, gradient, scale, damping):
    """The scaled step s of min |J D^-1 s + r|^2 + damping |s|^2, and whether it came from
    the normal equations.

    ``normal`` = J^T J and ``gradient`` = J^T r (unscaled). The normal equations
    (D^-1 J^T J D^-1 + damping I) s = -D^-1 J^T r are solved by Cholesky when their 1-norm
    condition number, computed exactly from the factor (|A|_1 |L^-T L^-1|_1), is at most
    `normal_equations_limit`; otherwise (or when the factor fails: a rank-deficient
    Gauss-Newton system) by QR of the stacked system [J D^-1; sqrt(damping) I], which does not
    square the condition number. Why: forming J^T J costs one pass over J (a matrix product)
    and leaves a b x b problem, where the QR of the m x b stack costs several passes. Measured
    on the solve alone (PUMA 560, N = 10,000, the same run): position 1.37 -> 0.98 s, plane
    (method 1) 0.36 -> 0.23 s, same iterates to 1e-12 (a loaded machine: compare the ratios;
    docs/performance.md has the calibrate rows).
    """
    n = normal.shape[0]
    a = normal / jnp.outer(scale, scale) + damping * jnp.eye(n, dtype=normal.dtype)
    g = gradient / scale
    l_inv, by_cholesky = inverse_cholesky_factor(a)

    def cholesky_step(_):
        return -(l_inv.T @ (l_inv @ g))

    def qr_step(_):
        return _qr_step(jacobian_t.T, residuals, scale, damping)

    step = jax.lax.cond(by_cholesky, cholesky_step, qr_step, None)
    return step, by_cholesky


def _solve(fn, x0, args, options: SolverOptions, damped: bool) -> Solution:
    """The shared loop. Each pass evaluates r and J once, at the trial point, then accepts or
    rejects it and proposes the next trial; the first pass evaluates the start. Writing the
    evaluation once keeps a single copy of the (large) Jacobian code in the compiled program."""
    dtype = x0.dtype
    m = jax.eval_shape(fn, x0, args).shape[0]
    b = x0.shape[0]
    zero = jnp.zeros((), dtype)
    state0 = dict(
        x=x0,
        trial=x0,
        r=jnp.zeros(m, dtype),
        jt=jnp.zeros((b, m), dtype),
        normal=jnp.zeros((b, b), dtype),
        normal_initial=jnp.zeros((b, b), dtype),
        gradient=jnp.zeros(b, dtype),
        cost=jnp.asarray(jnp.inf, dtype),
        cost_initial=jnp.asarray(jnp.inf, dtype),
        predicted=zero,
        step_norm=zero,
        scale=jnp.ones(b, dtype),
        damping=jnp.asarray(options.initial_damping, dtype) if damped else zero,
        nu=jnp.asarray(2.0, dtype),
        iteration=jnp.asarray(-1),
        status=jnp.asarray(RUNNING),
        not_falling=jnp.asarray(0),
        cholesky_steps=jnp.asarray(0),
    )

    def cond(state):
        return state["status"] == RUNNING

    def body(state):
        first = state["iteration"] < 0
        r_new, jt_new = _evaluate(fn, state["trial"], args)
        cost_new = 0.5 * jnp.sum(r_new**2)

        # J^T J and J^T r: the one pass over J the step needs; the finiteness check and the
        # column norms come from them (a non-finite entry of J makes its diagonal non-finite).
        # Formed in a branch (skipped when the residuals are already non-finite) that J^T
        # passes through, so that it is one stored operand: XLA's CPU backend otherwise fused
        # the whole Jacobian computation into each of its consumers (the products, the pick
        # below), computing W two or three times per iteration (profiled: a method-2 sweep
        # trial of 100 configurations, 91 -> 164 trials/s with the branches and J^T).
        def normal_system(jac_t):
            return jac_t @ jac_t.T, jac_t @ r_new, jac_t

        def not_formed(jac_t):
            nan = jnp.asarray(jnp.nan, dtype)
            return jnp.full((b, b), nan), jnp.full(b, nan), jac_t

        normal_new, gradient_new, jt_new = jax.lax.cond(
            jnp.isfinite(cost_new), normal_system, not_formed, jt_new
        )
        finite = (
            jnp.isfinite(cost_new)
            & jnp.all(jnp.isfinite(normal_new))
            & jnp.all(jnp.isfinite(gradient_new))
        )
        cost_new = jnp.where(finite, cost_new, jnp.inf)
        cost = state["cost"]
        actual = jnp.where(first, 0.0, cost - cost_new)
        predicted = state["predicted"]
        if damped:
            ratio = jnp.where(
                predicted > 0, actual / jnp.where(predicted > 0, predicted, 1.0), -1.0
            )
            accept = first | (finite & (ratio > 1e-4))
            grow = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3)
            damping = jnp.where(
                first,
                state["damping"],
                jnp.where(accept, state["damping"] * grow, state["damping"] * state["nu"]),
            )
            nu = jnp.where(accept, 2.0, state["nu"] * 2.0)
        else:
            accept = first | finite
            damping, nu = state["damping"], state["nu"]

        def pick(new, old):
            return jnp.where(accept, new, old)

        x = pick(state["trial"], state["x"])
        r = pick(r_new, state["r"])
        # A branch, not a select, for the same reason (see normal_system).
        jt = jax.lax.cond(accept, lambda: jt_new, lambda: state["jt"])
        normal = pick(normal_new, state["normal"])
        gradient = pick(gradient_new, state["gradient"])
        cost_kept = pick(cost_new, cost)
        norms = jnp.sqrt(jnp.diagonal(normal_new))
        scale = jnp.where(first, jnp.where(norms > 0, norms, 1.0), state["scale"])
        cost_initial = jnp.where(first, cost_new, state["cost_initial"])
        iteration = state["iteration"] + 1

        small_step = state["step_norm"] <= options.step_tol * (
            jnp.linalg.norm(scale * state["x"]) + options.step_tol
        )
        small_change = jnp.abs(actual) <= options.cost_tol * cost
        exact = cost_kept <= options.cost_floor
        not_falling = jnp.where(accept & (actual > 0), 0, state["not_falling"] + 1)
        not_falling = jnp.where(first, 0, not_falling)

        status = jnp.where(first & ~finite, DIVERGED, RUNNING)
        status = jnp.where(first & exact, CONVERGED, status)
        later = ~first & (status == RUNNING)
        status = jnp.where(later & accept & (small_step | small_change | exact), CONVERGED, status)
        later = ~first & (status == RUNNING)
        if damped:
            # A rejected step that is already negligible: the current point is the optimum.
            status = jnp.where(later & ~accept & small_step, CONVERGED, status)
            later = ~first & (status == RUNNING)
            status = jnp.where(later & (damping > options.max_damping), STALLED, status)
        else:
            status = jnp.where(later & ~finite, DIVERGED, status)
        if not damped:
            # Gauss-Newton accepts every finite step: five without a decrease is a stall.
            # (Levenberg-Marquardt rejects such steps and stalls through its damping.)
            later = ~first & (status == RUNNING)
            status = jnp.where(later & (not_falling >= 5), STALLED, status)
        later = ~first & (status == RUNNING)
        status = jnp.where(
            later & (cost_kept > options.divergence_factor * cost_initial), DIVERGED, status
        )
        later = status == RUNNING
        status = jnp.where(later & (iteration >= options.max_iterations), MAX_ITERATIONS, status)

        step_scaled, by_cholesky = _damped_step(jt, r, normal, gradient, scale, damping)
        dx = step_scaled / scale
        # The linear model's decrease, 0.5 |r|^2 - 0.5 |r + J dx|^2, from the normal matrix
        # (no pass over J; and no cancellation between two nearly equal costs).
        predicted_next = -(gradient @ dx + 0.5 * dx @ (normal @ dx))
        return dict(
            x=x,
            trial=x + dx,
            r=r,
            jt=jt,
            normal=normal,
            normal_initial=jnp.where(first, normal_new, state["normal_initial"]),
            gradient=gradient,
            cost=cost_kept,
            cost_initial=cost_initial,
            predicted=predicted_next,
            step_norm=jnp.linalg.norm(step_scaled),
            scale=scale,
            damping=damping,
            nu=nu,
            iteration=iteration,
            status=status,
            not_falling=not_falling,
            cholesky_steps=state["cholesky_steps"] + (by_cholesky & (status == RUNNING)),
        )

    final = jax.lax.while_loop(cond, body, state0)
    return Solution(
        x=final["x"],
        residuals=final["r"],
        jacobian=final["jt"].T,
        normal=final["normal"],
        normal_initial=final["normal_initial"],
        status=final["status"],
        iterations=final["iteration"],
        cost_initial=final["cost_initial"],
        cost=final["cost"],
        scale=final["scale"],
        cholesky_steps=final["cholesky_steps"],
    )


def levenberg_marquardt(
    fn: Callable, x0: jax.Array, args=None, options: SolverOptions | None = None
) -> Solution:
    """Minimise 0.5 |fn(x, args)|^2 by Levenberg-Marquardt from x0.

    ``fn`` must be a pure function; wrap the call in `jax.jit` (with ``fn`` static) or
    `jax.vmap` over ``x0`` / ``args`` as needed: the loop is a single `lax.while_loop`.
    """
    return _solve(fn, jnp.asarray(x0), args, options or SolverOptions(), damped=True)


def gauss_newton(
    fn: Callable, x0: jax.Array, args=None, options: SolverOptions | None = None
) -> Solution:
    """Minimise 0.5 |fn(x, args)|^2 by undamped Gauss-Newton from x0 (eq. 3, iterated)."""
    return _solve(fn, jnp.asarray(x0), args, options or SolverOptions(), damped=False)


SOLVERS = {"lm": levenberg_marquardt, "gn": gauss_newton}


def parameter_covariance(solution: Solution, dof_used: int = 0) -> tuple[jax.Array, jax.Array]:
    """sigma^2 (W_b^T W_b)^-1 with sigma^2 = |r|^2 / (m - b - dof_used); returns (cov, sigma^2).

    Computed from the QR factor R of the scaled Jacobian ((W^T W)^-1 = R^-1 R^-T), then
    unscaled. ``dof_used`` counts degrees of freedom eliminated in closed form (3 per common
    point of the point method).
    """
    jacobian, residuals, scale = solution.jacobian, solution.residuals, solution.scale
    m, b = jacobian.shape
    dof = m - b - dof_used
    sigma2 = jnp.sum(residuals**2) / dof
    r = jnp.linalg.qr(jacobian / scale, mode="r")
    r_inv = jax.scipy.linalg.solve_triangular(r, jnp.eye(b, dtype=r.dtype), lower=False)
    cov_scaled = r_inv @ r_inv.T
    cov = cov_scaled / jnp.outer(scale, scale)
    return sigma2 * cov, sigma2
