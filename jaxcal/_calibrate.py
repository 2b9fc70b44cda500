"""The calibration pipeline: structural identifiability, then identification, then a report.

1. The identifiable parameters are those of the *method*, found from W at random
   configurations that satisfy the method's constraint for the nominal robot (eq. 5, [15]); the
   same structural set is used during the solve, not the numerical rank of the data at the
   current iterate (near convergence the data's W becomes exactly rank-deficient in the
   directions the method cannot see).
2. Gauss-Newton or Levenberg-Marquardt over the identifiable parameters only (the others stay
   at their nominal values; the identified base parameters absorb them through the regrouping
   relations).
3. Residual RMS before and after, parameter standard deviations from sigma^2 (W_b^T W_b)^-1 with
   sigma^2 = |r|^2 / (m - b), and the calibrated robot.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ._identifiability import DEFAULT_NULL_TOL, Identifiability, identify_base_parameters
from ._measurements import (
    PLANE,
    POINT,
    POSE,
    POSITION,
    Problem,
    Term,
    abc_from_plane,
    plane_geometry,
    plane_term,
    point_term,
    pose_term,
    position_term,
)
from ._observation import observation_matrix
from ._observation import residuals as residuals_of
from ._robot import Robot
from ._sampling import (
    joints_meeting,
    joints_on_planes,
    random_joints,
    reachable_points,
    terminal_points,
)
from ._solvers import (
    CONVERGED,
    SOLVERS,
    STATUS_MESSAGES,
    STATUS_NAMES,
    SolverOptions,
    parameter_covariance,
)

POINT_GROUP_SIZE = 4


def analysis_configs(robot: Robot) -> int:
    """Default number of random configurations for a rank analysis: ample rows."""
    return max(60, 2 * (robot.structure.n_params + 6))


def synthetic_term(robot: Robot, like: Term, n_configs: int, rng: np.random.Generator) -> Term:
    """A term of the same method and planes as ``like``, at random configurations that satisfy
    the method's constraint for ``robot`` (planes truly touched, groups truly meeting)."""
    # Weights do not change the rank; keep the term's overall weight for the conditioning.
    weight = float(np.mean(np.asarray(like.weight)))
    if like.method in (POSITION, POSE):
        joints = random_joints(robot, n_configs, rng)
        rows = like.rows_per_config
        targets = np.zeros((n_configs, rows))
        make = position_term if like.method == POSITION else pose_term
        return make(robot, joints, targets, weight)
    if like.method == PLANE:
        planes = np.asarray(like.planes)
        plane_index = np.arange(n_configs) % like.n_labels
        joints = joints_on_planes(robot, planes[:, :3], planes[:, 3], n_configs, rng, plane_index)
        return dataclasses.replace(
            like,
            joints=jnp.asarray(joints),
            targets=jnp.zeros((n_configs, 0)),
            labels=jnp.asarray(plane_index, dtype=jnp.int32),
            weight=jnp.full(n_configs, weight),
        )
    if like.method == POINT:
        n_groups = max(3, n_configs // POINT_GROUP_SIZE)
        targets = reachable_points(robot, n_groups, rng)
        joints, ids = joints_meeting(robot, targets, POINT_GROUP_SIZE, rng)
        return point_term(robot, joints, ids, weight)
    raise ValueError(f"unknown method {like.method!r}")


def structural_identifiability(
    robot: Robot,
    problem: Problem,
    n_configs: int | None = None,
    seed: int = 0,
    prefer=None,
) -> Identifiability:
    """Identifiable parameters of the problem's methods (not of its particular data).

    W is built from synthetic terms mirroring each of the problem's terms (same method, same
    planes and charts) at ``n_configs`` random constraint-satisfying configurations each.
    """
    rng = np.random.default_rng(seed)
    n_configs = n_configs or analysis_configs(robot)
    synthetic = Problem(
        robot.structure, tuple(synthetic_term(robot, t, n_configs, rng) for t in problem.terms)
    )
    # The unknowns start from the problem's own reference planes, so charts and names agree.
    x = synthetic.initial_vector(robot)
    w = observation_matrix(synthetic, x)
    return identify_base_parameters(np.asarray(w), synthetic.parameter_names, prefer=prefer)


@partial(jax.jit, static_argnames=("kept", "solver"))
def _solve_problem(problem: Problem, x_full: jax.Array, options: SolverOptions, kept, solver):
    kept_idx = jnp.asarray(kept)

    def residual_fn(x_kept, args):
        prob, base = args
        return prob.residuals(base.at[kept_idx].set(x_kept))

    solution = SOLVERS[solver](residual_fn, x_full[kept_idx], (problem, x_full), options)
    return solution


def _unit_column_sines(w: jax.Array):
    """Sines of each column's angle to the span of the columns before it, and the singular
    values, of ``w`` with its columns scaled to unit norm: |diag R| and sv(R) of its QR.

    Equal to the Gram-Schmidt sines of `identify_base_parameters` while no column is dropped
    (every sine above its tolerance), which is all the fast excitation check relies on.
    Columns with no effect (norm <= DEFAULT_NULL_TOL x the largest) get sine 0.
    """
    norms = jnp.linalg.norm(w, axis=0)
    null = norms <= DEFAULT_NULL_TOL * jnp.max(norms)
    r = jnp.linalg.qr(w / jnp.where(null, 1.0, norms), mode="r")
    sines = jnp.where(null, 0.0, jnp.abs(jnp.diagonal(r)))
    return sines, jnp.linalg.svd(r, compute_uv=False)


@partial(jax.jit, static_argnames=("kept", "solver", "check"))
def _check_and_solve(problem: Problem, x0: jax.Array, options, kept, solver, check: bool):
    """One compiled call: the data's excitation at the start (when ``check``), then the solve.

    The excitation is the rank structure of the data's own W over the identifiable columns,
    at the nominal robot (see `_check_excitation`).
    """
    excitation = None
    if check:
        w = jax.jacfwd(problem.residuals)(x0)[:, jnp.asarray(kept)]
        excitation = _unit_column_sines(w)
    return excitation, _solve_problem(problem, x0, options, kept, solver)


@partial(jax.jit, static_argnames=("kept", "dof_used", "robust"))
def _finish(problem: Problem, solution, x0: jax.Array, kept, dof_used: int, robust: bool):
    """Covariance, singular values of the scaled final Jacobian, and the final residuals of
    the unweighted-by-loss problem (the solve's own residuals when the loss is linear)."""
    cov, sigma2 = parameter_covariance(solution, dof_used)
    r = jnp.linalg.qr(solution.jacobian / solution.scale, mode="r")
    singular = jnp.linalg.svd(r, compute_uv=False)
    x_final = x0.at[jnp.asarray(kept)].set(solution.x)
    final = problem.residuals(x_final) if robust else solution.residuals
    return cov, sigma2, singular, x_final, final


@dataclasses.dataclass(frozen=True)
class CalibrationResult:
    """Everything a calibration produced.

    Attributes:
        robot: the calibrated robot (identified base parameters; the others at nominal).
        problem: the data terms; x: the final stacked unknowns (planes, robot).
        identifiability: the structural analysis that chose the unknowns.
        status: 'converged', 'stalled', 'diverged' or 'max_iterations'; message: in words.
        iterations, rms_before, rms_after: residual RMS over all rows (metres for position,
            plane and point rows).
        std: standard deviation per identified name; sigma: residual standard deviation.
        solver: 'lm' or 'gn'.
    """

    robot: Robot
    nominal: Robot
    problem: Problem
    x: np.ndarray
    x_initial: np.ndarray
    identifiability: Identifiability
    status: str
    message: str
    iterations: int
    rms_before: float
    rms_after: float
    std: dict[str, float]
    sigma: float
    solver: str
    condition_number: float
    loss: str = "linear"
    downweighted: tuple = ()
    excitation: dict | None = None

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    def planes(self) -> list[dict]:
        """Per plane: id, paper coefficients a, b, c (None through the origin), normal, offset,
        and whether it was known or identified."""
        out = []
        unknowns, _ = self.problem.split(jnp.asarray(self.x))
        for term, u in zip(self.problem.terms, unknowns, strict=True):
            if term.method != PLANE:
                continue
            normals, offsets = plane_geometry(term, u)
            for p, plane_id in enumerate(term.label_ids):
                abc = abc_from_plane(normals[p], offsets[p])
                out.append(
                    {
                        "id": plane_id,
                        "a": abc[0] if abc else None,
                        "b": abc[1] if abc else None,
                        "c": abc[2] if abc else None,
                        "normal": [float(v) for v in normals[p]],
                        "offset": float(offsets[p]),
                        "known": term.charts[p] == "known",
                    }
                )
        return out

    def report(self, method: str) -> dict:
        """The JSON report of INTERFACE.md section 5."""
        names = self.problem.parameter_names
        index = {n: i for i, n in enumerate(names)}
        identified = {}
        for name in self.identifiability.identifiable:
            estimate = float(self.x[index[name]])
            std = self.std.get(name, float("nan"))
            relative = 100.0 * std / abs(estimate) if estimate != 0 else None
            identified[name] = {
                "nominal": float(self.x_initial[index[name]]),
                "estimate": estimate,
                "std": std,
                "relative_std_percent": relative,
            }
        return {
            "method": method,
            "solver": self.solver,
            "status": self.status,
            "message": self.message,
            "iterations": self.iterations,
            "rms_before": self.rms_before,
            "rms_after": self.rms_after,
            "sigma": self.sigma,
            "n_rows": self.problem.n_rows,
            "n_configs": sum(t.n_configs for t in self.problem.terms),
            "rank": self.identifiability.rank,
            "condition_number": self.condition_number,
            "units": "angles in radians, lengths in metres, gains dimensionless",
            "identified": identified,
            "non_identifiable": list(n for n in self.identifiability.non_identifiable),
            "regrouping": self.identifiability.regrouping,
            "planes": self.planes(),
            "loss": self.loss,
            "downweighted": list(self.downweighted),
            "data_excitation": self.excitation,
            "flagged": self.flagged(),
        }

    def flagged(self) -> list[str]:
        """Identified names whose relative standard deviation exceeds FLAG_RELATIVE_STD."""
        names = self.problem.parameter_names
        index = {n: i for i, n in enumerate(names)}
        out = []
        for name, std in self.std.items():
            estimate = abs(float(self.x[index[name]]))
            if not std <= FLAG_RELATIVE_STD * estimate:
                out.append(name)
        return out


LOSSES = ("linear", "huber", "cauchy")
# Robust scale and tuning constants (95% efficiency at Gaussian noise).
_MAD_TO_SIGMA = 1.4826
_HUBER_C = 1.345
_CAUCHY_C = 2.3849
_IRLS_MAX_ROUNDS = 20
# Weak data: an identifiable parameter whose column in the data's own W is within this sine of
# the span of the others (columns scaled to unit norm), or a condition number beyond
# WEAK_CONDITION, is not excited by the data.
WEAK_SINE = 1e-4
WEAK_CONDITION = 1e6
# After the solve, estimates with a relative standard deviation above this are flagged.
FLAG_RELATIVE_STD = 0.5


def data_excitation(problem: Problem, x: jax.Array, kept) -> Identifiability:
    """Rank analysis of the data's own W at ``x``, over the identifiable columns only."""
    w = np.asarray(observation_matrix(problem, x))[:, list(kept)]
    names = [problem.parameter_names[i] for i in kept]
    return identify_base_parameters(w, tuple(names), rank_tol=WEAK_SINE)


def _check_excitation(problem: Problem, x0, kept, fast=None) -> dict:
    """Refuse weak data (see WEAK_SINE); ``fast``: (sines, singular values) from the compiled
    QR of the data's W, trusted when every sine passes; otherwise, and without it, the full
    Gram-Schmidt analysis decides and names the weak parameters."""
    if fast is not None:
        sines, singular = (np.asarray(a) for a in fast)
        condition = float(singular[0] / singular[-1]) if singular[-1] > 0 else float("inf")
        if np.all(sines > WEAK_SINE) and condition <= WEAK_CONDITION:
            return {"condition_number": condition, "smallest_sine": float(np.min(sines))}
    excitation = data_excitation(problem, x0, kept)
    weak = list(excitation.non_identifiable)
    if weak or not excitation.condition_number <= WEAK_CONDITION:
        worst = sorted(excitation.sines.items(), key=lambda kv: kv[1])[:3]
        named = weak or [name for name, _ in worst]
        details = ", ".join(f"{n} (sine {excitation.sines[n]:.1e})" for n in named[:6])
        raise ValueError(
            f"weak data: the configurations do not excite {details}; condition number "
            f"{excitation.condition_number:.3g} (limit {WEAK_CONDITION:g}). Spread the "
            "configurations over the workspace and add more, or pass --allow-weak-data "
            "(allow_weak_data=True) to go on"
        )
    return {
        "condition_number": excitation.condition_number,
        "smallest_sine": min(excitation.sines.values()),
    }


def _robust_weights(problem: Problem, residuals: np.ndarray, base_weights, loss: str):
    """Per-configuration IRLS weights for the loss, from each term's robust residual scale
    (residual rows divided by the term's own weights first)."""
    out, cursor = [], 0
    for term, base in zip(problem.terms, base_weights, strict=True):
        rows = residuals[cursor : cursor + term.n_rows].reshape(term.n_configs, -1)
        cursor += term.n_rows
        size = np.linalg.norm(rows, axis=1) / np.maximum(np.asarray(base), 1e-300)
        scale = max(_MAD_TO_SIGMA * float(np.median(size)), 1e-12)
        if loss == "huber":
            limit = _HUBER_C * scale
            w = np.minimum(1.0, limit / np.maximum(size, 1e-300))
        else:
            limit = _CAUCHY_C * scale
            w = 1.0 / (1.0 + (size / limit) ** 2)
        out.append(w)
    return out


def calibrate(
    robot: Robot,
    terms: Term | list[Term] | tuple[Term, ...],
    solver: str = "lm",
    options: SolverOptions | None = None,
    prefer=None,
    identifiability: Identifiability | None = None,
    seed: int = 0,
    loss: str = "linear",
    allow_weak_data: bool = False,
) -> CalibrationResult:
    """Identify the robot's base parameters (and unknown planes) from data terms.

    Args:
        robot: the nominal robot (the starting point).
        terms: data, one `Term` per method block (see `position_term`, `plane_term`, ...).
        solver: ``"lm"`` (Levenberg-Marquardt) or ``"gn"`` (Gauss-Newton).
        options: termination settings.
        prefer: parameter names to keep in preference when choosing identifiable ones.
        identifiability: a precomputed structural analysis (default: computed here).
        seed: seed of the random configurations of the structural analysis.
        loss: ``"linear"`` (least squares), or ``"huber"`` / ``"cauchy"``: robust losses by
            iteratively reweighted least squares, each configuration weighted by its residual
            against the term's robust scale (1.4826 x median), so a few bad touches cannot
            pull the estimate; the down-weighted configurations are reported.
        allow_weak_data: solve even when the data do not excite every identifiable parameter
            (otherwise a ValueError names them).
    Raises:
        ValueError: for an unknown solver or loss, too few measurements for the unknowns, or
            weak data.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; use 'lm' or 'gn'")
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; use {', '.join(LOSSES)}")
    if isinstance(terms, Term):
        terms = (terms,)
    problem = Problem(robot.structure, tuple(terms))
    if identifiability is None:
        identifiability = structural_identifiability(robot, problem, seed=seed, prefer=prefer)
    names = problem.parameter_names
    if tuple(identifiability.parameters) != tuple(names):
        raise ValueError("the identifiability analysis is for another problem's parameters")
    kept = tuple(int(i) for i in np.flatnonzero(identifiability.kept_mask))
    m, b = problem.n_rows, len(kept)
    dof = m - b - problem.dof_used
    if dof <= 0:
        per_config = max(t.rows_per_config for t in problem.terms)
        need = math.ceil((b + problem.dof_used + 1) / per_config)
        raise ValueError(
            f"too few measurements: {m} residual rows for {b} identifiable unknowns"
            f"{f' and {problem.dof_used} point coordinates' if problem.dof_used else ''}; "
            f"give at least {need} configurations (many more for a useful calibration)"
        )
    x0 = problem.initial_vector(robot)
    options = options or SolverOptions()
    fast, solution = _check_and_solve(problem, x0, options, kept, solver, not allow_weak_data)
    # Refuse weak data before anything else is read back (the solve runs meanwhile).
    excitation = None if allow_weak_data else _check_excitation(problem, x0, kept, fast)
    cost_initial = float(solution.cost_initial)
    iterations = int(solution.iterations)
    robust_weights = None
    problem_solved = problem
    if loss != "linear":
        base_weights = [np.asarray(t.weight) for t in problem.terms]
        kept_idx = jnp.asarray(kept)
        for _ in range(_IRLS_MAX_ROUNDS):
            x_now = jnp.asarray(x0).at[kept_idx].set(solution.x)
            residuals = np.asarray(residuals_of(problem, x_now))
            new = _robust_weights(problem, residuals, base_weights, loss)
            if (
                robust_weights is not None
                and max(
                    float(np.max(np.abs(a - b))) for a, b in zip(new, robust_weights, strict=True)
                )
                < 1e-4
            ):
                break
            robust_weights = new
            problem_solved = Problem(
                problem.structure,
                tuple(
                    t.with_weight(base * np.sqrt(w))
                    for t, base, w in zip(problem.terms, base_weights, robust_weights, strict=True)
                ),
            )
            solution = _solve_problem(problem_solved, x_now, options, kept, solver)
            iterations += int(solution.iterations)
    finished = _finish(
        problem, solution, x0, kept, problem_solved.dof_used, robust_weights is not None
    )
    cov, sigma2, singular, x_final, final_residuals = jax.device_get(finished)
    status_code = int(solution.status)
    std_values = np.sqrt(np.maximum(np.diagonal(cov), 0.0))
    kept_names = [names[i] for i in kept]
    std = {n: float(s) for n, s in zip(kept_names, std_values, strict=True)}
    condition = float(singular[0] / singular[-1]) if singular[-1] > 0 else float("inf")
    robot_params = x_final[problem.n_unknowns :]
    downweighted = []
    if robust_weights is not None:
        for t_index, w in enumerate(robust_weights):
            for row in np.flatnonzero(w < 0.5):
                downweighted.append(
                    {"term": t_index, "configuration": int(row), "weight": float(w[row])}
                )
    return CalibrationResult(
        robot=robot.with_params(robot_params),
        nominal=robot,
        problem=problem,
        x=np.array(x_final),
        x_initial=np.asarray(x0),
        identifiability=identifiability,
        status=STATUS_NAMES[status_code],
        message=STATUS_MESSAGES.get(status_code, ""),
        iterations=iterations,
        rms_before=float(np.sqrt(2.0 * cost_initial / m)),
        rms_after=float(np.sqrt(np.mean(final_residuals**2))),
        std=std,
        sigma=float(np.sqrt(float(sigma2))),
        solver=solver,
        condition_number=condition,
        loss=loss,
        downweighted=tuple(downweighted),
        excitation=excitation,
    )


def is_converged(result: CalibrationResult) -> bool:
    return result.status == STATUS_NAMES[CONVERGED]


def plane_start_from_points(robot: Robot, joints, plane_ids=None) -> dict[int, tuple]:
    """Initial planes for method 2 (eq. 12): nearest plane to the nominal terminal points of
    each plane's configurations."""
    from ._measurements import fit_plane

    joints = np.asarray(joints, dtype=np.float64)
    plane_ids = np.zeros(len(joints), dtype=int) if plane_ids is None else np.asarray(plane_ids)
    points = terminal_points(robot, joints)
    planes = {}
    for p in np.unique(plane_ids):
        members = points[plane_ids == p]
        try:
            planes[int(p)] = fit_plane(members)
        except ValueError as err:
            raise ValueError(f"plane {int(p)}: {err}") from None
    return planes


__all__ = [
    "CalibrationResult",
    "calibrate",
    "plane_start_from_points",
    "plane_term",
    "structural_identifiability",
    "synthetic_term",
]
