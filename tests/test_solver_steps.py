"""The damped step (issue 16 item 2): Cholesky of the scaled normal equations when their
condition number is at most 1 / sqrt(eps), QR of the stacked system otherwise, and the same
step either way where both apply."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal._solvers import (
    _damped_step,
    _qr_step,
    inverse_cholesky_factor,
    normal_equations_limit,
)


def _system(rng, m, b, condition):
    """A Jacobian (m, b) with singular values spread log-evenly up to ``condition``."""
    u, _ = np.linalg.qr(rng.normal(size=(m, b)))
    v, _ = np.linalg.qr(rng.normal(size=(b, b)))
    singular = np.logspace(0, -np.log10(condition), b)
    jac = (u * singular) @ v.T * rng.uniform(0.1, 10.0, size=b)  # badly scaled columns too
    return jnp.asarray(jac), jnp.asarray(rng.normal(size=m))


def _step(jac, r, damping):
    scale = jnp.linalg.norm(jac, axis=0)
    return jax.jit(_damped_step)(jac.T, r, jac.T @ jac, jac.T @ r, scale, damping), scale


@pytest.mark.parametrize("damping", [0.0, 1e-6, 1e-3])
def test_well_conditioned_steps_are_cholesky_and_match_qr(damping):
    rng = np.random.default_rng(0)
    jac, r = _system(rng, 300, 23, 1e3)
    (step, by_cholesky), scale = _step(jac, r, damping)
    assert bool(by_cholesky)
    reference = _qr_step(jac, r, scale, damping)
    np.testing.assert_allclose(
        step, reference, rtol=1e-9, atol=1e-12 * float(jnp.abs(reference).max())
    )


def test_ill_conditioned_steps_fall_back_to_qr():
    rng = np.random.default_rng(1)
    jac, r = _system(rng, 300, 23, 1e7)  # cond(J^T J) ~ 1e14 > 1 / sqrt(eps)
    (step, by_cholesky), scale = _step(jac, r, 0.0)
    assert not bool(by_cholesky)
    np.testing.assert_array_equal(step, _qr_step(jac, r, scale, 0.0))
    assert normal_equations_limit() == pytest.approx(1.0 / np.sqrt(np.finfo(np.float64).eps))


def test_rank_deficient_gauss_newton_step_stays_finite():
    rng = np.random.default_rng(2)
    jac, r = _system(rng, 200, 10, 10.0)
    jac = jnp.concatenate([jac, jac[:, :1]], axis=1)  # a repeated column: J^T J singular
    (step, by_cholesky), _ = _step(jac, r, 0.0)
    assert not bool(by_cholesky)
    assert bool(jnp.all(jnp.isfinite(step)))


def test_a_calibration_takes_its_steps_by_cholesky_and_reports_them(puma, perturb):
    """Position data of a perturbed PUMA: every step by the normal equations, counted in the
    solution, and the fit reaches the noise."""
    rng = np.random.default_rng(3)
    real = perturb(puma, 4, scale=0.05)
    data, _ = jaxcal.simulate_data(real, puma, "position", 200, rng, noise=jaxcal.Noise(1e-5))
    term = jaxcal.position_term(puma, data.joints, data.targets)
    problem = jaxcal.Problem(puma.structure, (term,))
    ident = jaxcal.structural_identifiability(puma, problem)
    kept = tuple(int(i) for i in np.flatnonzero(ident.kept_mask))
    solution = jax.jit(jaxcal.solve_base)(problem.restrict(kept, problem.initial_vector(puma)))
    assert int(solution.status) == 1
    assert int(solution.cholesky_steps) == int(solution.iterations)
    rms = float(jnp.sqrt(2 * solution.cost / solution.residuals.shape[0]))
    assert rms < 2e-5


def test_small_problems_solve_by_the_quick_program_to_the_same_robot(puma, perturb):
    """A calibration of at most `SMALL_PROBLEM_ROWS` rows is compiled without LLVM's
    optimisation passes (compile time is what a one-shot calibration pays): its solve
    reaches the optimised program's solution to the solver's tolerance (1e-9 m or rad; the
    estimates' std is ~1e-6), and calibrate picks it by size."""
    from jaxcal._calibrate import (
        SMALL_PROBLEM_ROWS,
        _solve_optimised,
        _solve_program,
        _solve_quick,
    )

    rng = np.random.default_rng(5)
    real = perturb(puma, 6, scale=0.05)
    data, _ = jaxcal.simulate_data(real, puma, "position", 40, rng, noise=jaxcal.Noise(1e-5))
    problem = jaxcal.Problem(
        puma.structure, (jaxcal.position_term(puma, data.joints, data.targets),)
    )
    assert problem.n_rows <= SMALL_PROBLEM_ROWS and _solve_program(problem) is _solve_quick
    ident = jaxcal.structural_identifiability(puma, problem)
    kept = tuple(int(i) for i in np.flatnonzero(ident.kept_mask))
    x0 = problem.initial_vector(puma)
    args = (problem.restrict(kept, x0), jaxcal.SolverOptions(), "lm", x0[jnp.asarray(kept)])
    quick, optimised = _solve_quick(*args), _solve_optimised(*args)
    assert int(quick.status) == int(optimised.status) == 1
    np.testing.assert_allclose(np.asarray(quick.x), np.asarray(optimised.x), rtol=0, atol=1e-9)
    big = jaxcal.position_term(puma, np.tile(data.joints, (6, 1)), np.tile(data.targets, (6, 1)))
    assert _solve_program(jaxcal.Problem(puma.structure, (big,))) is _solve_optimised


@jax.tree_util.register_pytree_node_class
class _LinearProblem:
    """The linear model r(x) = J x + r0: what `_finish` and `_excitation` read of a problem."""

    def __init__(self, jac, r0):
        self.jac, self.r0 = jac, r0

    def data_residuals(self, x):
        return self.jac @ x + self.r0

    def with_prior(self, prior):
        assert prior is None
        return self

    @property
    def n_rows(self):
        return self.jac.shape[0]

    def tree_flatten(self):
        return (self.jac, self.r0), None

    @classmethod
    def tree_unflatten(cls, _, leaves):
        return cls(*leaves)


@pytest.mark.parametrize("condition", [1e2, 1e6])
def test_covariance_and_excitation_from_the_normal_matrix_match_numpy(condition):
    """`calibrate`'s covariance, singular values and excitation sines: from J^T J by Cholesky
    where the conditioning allows, by QR otherwise (cond(J) = 1e6 squares past 1/sqrt(eps));
    both against NumPy's SVD, inverse and QR of J."""
    from jaxcal._calibrate import _excitation, _finish

    rng = np.random.default_rng(4)
    jac, r = _system(rng, 400, 12, condition)
    b = jac.shape[1]
    # The column scale of a solve: the start's column norms, not the end's.
    scale = jnp.linalg.norm(jac, axis=0) * jnp.asarray(rng.uniform(0.5, 2.0, b))
    solution = jaxcal.Solution(
        x=jnp.zeros(b), residuals=r, jacobian=jac, normal=jac.T @ jac,
        normal_initial=jac.T @ jac, status=jnp.asarray(1), iterations=jnp.asarray(3),
        cost_initial=jnp.asarray(1.0), cost=jnp.asarray(0.5), scale=scale,
        cholesky_steps=jnp.asarray(3),
    )  # fmt: skip
    problem, x0, kept = _LinearProblem(jac, r), jnp.zeros(b), tuple(range(b))
    # Which path each case takes: Cholesky for cond(J) = 1e2, QR for 1e6.
    _, by_cholesky = inverse_cholesky_factor(solution.normal / jnp.outer(scale, scale))
    assert bool(by_cholesky) == (condition < 1e4)
    cov_unit, singular, _, rows = _finish(problem, solution, x0, kept)
    jac_np = np.asarray(jac)
    scaled = jac_np / np.asarray(scale)
    np.testing.assert_allclose(singular, np.linalg.svd(scaled, compute_uv=False), rtol=1e-8)
    # (J^T J)^-1 = V S^-2 V^T from the SVD of J (no squared condition number in the truth).
    _, sv, vt = np.linalg.svd(jac_np, full_matrices=False)
    inverse = (vt.T / sv**2) @ vt
    np.testing.assert_allclose(cov_unit, inverse, rtol=1e-6, atol=1e-9 * np.abs(inverse).max())
    np.testing.assert_array_equal(rows, r)
    sines, singular = _excitation(problem, x0, kept, solution.normal_initial)
    unit = jac_np / np.linalg.norm(jac_np, axis=0)
    qr_sines = np.abs(np.diagonal(np.linalg.qr(unit, mode="r")))
    np.testing.assert_allclose(sines, qr_sines, rtol=1e-7)
    np.testing.assert_allclose(singular, np.linalg.svd(unit, compute_uv=False), rtol=1e-7)
