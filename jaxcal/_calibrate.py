"""The calibration pipeline: structural identifiability, then identification, then a report.

1. The identifiable parameters are those of the *method*, found from W at random
   configurations that satisfy the method's constraint for the nominal robot (eq. 5, [15]),
   among the free parameters (`_priors.fixed_names`); the same structural set is used during
   the solve, not the numerical rank of the data at the current iterate (near convergence
   the data's W becomes exactly rank-deficient in the directions the method cannot see).
2. Gauss-Newton or Levenberg-Marquardt over the identifiable parameters only
   (`_problem.solve_base`; the others stay at their nominal values, and the identified base
   parameters absorb them through the regrouping relations), with prior rows for a maximum a
   posteriori estimate when a prior is given (INTERFACE.md section 8).
3. Residual RMS before and after, parameter standard deviations (sigma^2 (W_b^T W_b)^-1 with
   sigma^2 = |r|^2 / (m - b), or the posterior covariance with a known or estimated noise),
   a plausibility check of the changes, and the calibrated robot.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math
import re
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ._basin import DEGENERATE_MESSAGE, STRATEGIES, applies, fit_is_plausible, robust_host
from ._host import device_array, take_entries, with_entries
from ._identifiability import DEFAULT_NULL_TOL, Identifiability, identify_base_parameters
from ._measurements import PLANE, POSE, POSITION, Term
from ._methods import analysis_configs, plane_starts, synthetic_term
from ._observation import analysis_jacobian
from ._outliers import (
    OUTLIER_POLICIES,
    TRIAL_RATIO,
    configuration_size,
    far_from_own_point,
    gross_outliers,
    outliers_among_all,
    sizes_about_medians,
)
from ._priors import Plausibility, PriorSpec, fixed_names, prior_vectors, split_patterns
from ._problem import Prior, Problem, solve_base
from ._robot import (
    BASE_LEVER_TOL,
    TOOL_LEVER_TOL,
    TOOL_POINT,
    Robot,
    kk_base_lever,
    kk_tool_lever,
    parameter_kind,
    point_form_jacobian,
    tool_transform,
    with_general_base,
    with_point_tools,
    with_tool_points_of,
    with_xyzrpy_tools,
)
from ._runtime import QUICK_COMPILE, require_x64
from ._so3 import exp_so3
from ._solvers import (
    CONVERGED,
    SOLVERS,
    STATUS_MESSAGES,
    STATUS_NAMES,
    SolverOptions,
    condition_bound,
    normal_equations_limit,
)
from ._validate import point_screen

IMPLAUSIBLE = "implausible"
DEGENERATE = "degenerate"
LOSSES = ("linear", "huber", "cauchy")
# Robust scale and tuning constants (95% efficiency at Gaussian noise).
_MAD_TO_SIGMA = 1.4826
_HUBER_C = 1.345
_CAUCHY_C = 2.3849
_IRLS_MAX_ROUNDS = 20
_OUTLIER_ROUNDS = 5  # reject-and-refit rounds at most (`_outliers`)
# Weak data: an identifiable parameter whose column in the data's own W is within this sine of
# the span of the others (columns scaled to unit norm), or a condition number beyond
# WEAK_CONDITION, is not excited by the data.
WEAK_SINE = 1e-4
WEAK_CONDITION = 1e6
# After the solve, estimates with a relative standard deviation above this are flagged,
# unless the standard deviation itself is below FLAG_FLOOR_STD (m, rad or a gain: 10 um at
# a metre's lever): a parameter known to micrometres is determined even where its value is
# near zero (a general base's base.y on a robot registered on its file's axis).
FLAG_RELATIVE_STD = 0.5
FLAG_FLOOR_STD = 1e-5
# Empirical-Bayes noise estimate with a prior and no --noise: at most this many solves, until
# the estimate moves by less than NOISE_TOL (relative).
_NOISE_ROUNDS = 12
_NOISE_TOL = 0.01


def structural_identifiability(
    robot: Robot,
    problem: Problem,
    n_configs: int | None = None,
    seed: int = 0,
    prefer=None,
    fixed=(),
    synthetic: tuple[Term, ...] | None = None,
) -> Identifiability:
    """Identifiable parameters of the problem's methods (not of its particular data), chosen
    among the names not in ``fixed``.

    W is built from synthetic terms mirroring each of the problem's terms (same method, same
    planes and charts, same tools, same known distances) at ``n_configs`` random
    constraint-satisfying configurations each (`synthetic_terms`), or at ``synthetic``: terms
    drawn so for a robot with the same nominal terminal points (the same arm with its tools
    written in another form).
    """
    require_x64("structural_identifiability")
    w, names = analysis_matrix(robot, problem, n_configs, seed, synthetic)
    return _base_choice(robot, w, names, prefer, fixed)


def analysis_matrix(
    robot: Robot,
    problem: Problem,
    n_configs: int | None = None,
    seed: int = 0,
    synthetic: tuple[Term, ...] | None = None,
) -> tuple[np.ndarray, tuple[str, ...]]:
    """The W of `structural_identifiability` and its column names (the problem's
    `parameter_names`), at the nominal robot and the synthetic terms."""
    if synthetic is None:
        synthetic = synthetic_terms(robot, problem, n_configs, seed)
    synthetic = Problem(robot.structure, tuple(synthetic))
    # The unknowns start from the problem's own reference planes, so charts and names agree.
    x = synthetic.initial_vector(robot)
    return np.asarray(analysis_jacobian(synthetic, x)), synthetic.parameter_names


def _base_choice(robot: Robot, w, names, prefer, fixed) -> Identifiability:
    """The rank analysis of an analysis W, with the point tools' coordinates preferred."""
    # Point tools first in the preference order (after the user's names): a point in frame n
    # moves with theta_n and r_n, so the analysis must drop those (they only turn or slide
    # the points about z_n) rather than a coordinate of a point, which would leave theta_n to
    # carry a tool offset by turning a point a few micrometres from the axis through whole
    # radians (seen on the MUKCa Panda: theta7 moved 1.2 rad).
    points = [
        n
        for n in robot.parameter_names
        if parameter_kind(n) in ("x", "y", "z") and not n.startswith("base.")
    ]
    prefer = list(prefer or []) + [n for n in points if n not in (prefer or [])]
    return identify_base_parameters(w, names, prefer=prefer, fixed=fixed)


def _analyses_through_points(
    robot: Robot, regular: Robot, problem: Problem, synthetic, prefer, free, fix
) -> tuple[Identifiability, Identifiability]:
    """The structural analyses of the file's tool form and of its point form
    (`with_point_tools`) from one compiled W, the point form's: for data that see only the
    terminal point, the file form's W is the point form's times `point_form_jacobian`
    (chain rule; equal to its own jacfwd to rounding, tests/test_real_robot_features.py).
    A second analysis program cost ~1 s of a cold calibration's compiling."""
    regular_problem = Problem(regular.structure, problem.terms)
    w_points, names_points = analysis_matrix(regular, regular_problem, synthetic=synthetic)
    k = problem.n_unknowns
    w_file = np.concatenate([w_points[:, :k], w_points[:, k:] @ point_form_jacobian(robot)], axis=1)
    file_fixed = fixed_names(problem.parameter_names, robot.parameter_names, free, fix)
    points_fixed = fixed_names(names_points, regular.parameter_names, free, fix)
    return (
        _base_choice(robot, w_file, problem.parameter_names, prefer, file_fixed),
        _base_choice(regular, w_points, names_points, prefer, points_fixed),
    )


def synthetic_terms(robot: Robot, problem: Problem, n_configs=None, seed: int = 0):
    """The synthetic terms of `structural_identifiability` (`synthetic_term` for each of the
    problem's terms, ``n_configs`` each, default `analysis_configs`)."""
    rng = np.random.default_rng(seed)
    n_configs = n_configs or analysis_configs(robot)
    return tuple(synthetic_term(robot, t, n_configs, rng) for t in problem.terms)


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


def _inverse_cholesky_host(a: np.ndarray) -> tuple[np.ndarray, bool]:
    """`inverse_cholesky_factor` in NumPy, for the b x b matrices read back after a solve (no
    compile: microseconds for b ~ 30, where compiling the same in XLA took ~0.2 s per use)."""
    try:
        l_inv = np.linalg.inv(np.linalg.cholesky(a))
    except np.linalg.LinAlgError:
        return np.full_like(a, np.nan), False
    condition = condition_bound(a, l_inv, np)
    return l_inv, bool(np.isfinite(condition) and condition <= normal_equations_limit())


def _gram_sines(normal) -> tuple[np.ndarray, np.ndarray, bool]:
    """`_unit_column_sines` from the Gram matrix W^T W instead of W (NumPy, b x b), and whether
    they are accurate: the unit-column Gram matrix G = R^T R, so Cholesky's diagonal is
    |diag R| and sqrt(eig G) the singular values. Accurate (relative error ~ eps cond(G) <=
    sqrt(eps)) when `inverse_cholesky_factor`'s test passes, which is where the QR is not
    needed."""
    normal = np.asarray(normal)
    norms = np.sqrt(np.diagonal(normal))
    null = norms <= DEFAULT_NULL_TOL * np.max(norms)
    if np.any(null) or not np.all(np.isfinite(normal)):
        return np.zeros(len(norms)), np.zeros(len(norms)), False
    gram = normal / np.outer(norms, norms)
    l_inv, accurate = _inverse_cholesky_host(gram)
    sines = 1.0 / np.abs(np.diagonal(l_inv))
    singular = np.sqrt(np.maximum(np.linalg.eigvalsh(gram)[::-1], 0.0))
    return sines, singular, accurate


@partial(jax.jit, static_argnames=("kept",))
def _excitation_by_qr(problem: Problem, x0: jax.Array, kept):
    w = jax.jacfwd(problem.data_residuals)(x0)[:, jnp.asarray(kept)]
    return _unit_column_sines(w)


def _excitation(problem: Problem, x0: jax.Array, kept, normal_initial: jax.Array):
    """The data's excitation at the start: the rank structure of the data's own W (data rows
    only) over the identifiable columns, at the nominal robot (see `_check_excitation`).

    From the solve's own W^T W at the start (``normal_initial``: no pass over W) when its
    conditioning allows (`_gram_sines`), else from the QR of W: at N = 10,000 (position,
    PUMA 560) the jacfwd and QR of the 30,000 x 27 W cost as much as two LM iterations
    (docs/performance.md). Decided on the host, so the QR path is compiled only when used."""
    sines, singular, accurate = _gram_sines(normal_initial)
    if accurate:
        return sines, singular
    return _excitation_by_qr(problem, x0, kept)


# Compile time matters as much as run time for a command-line calibration (a cold run on a
# measured data set was 25 s of compiling, for 0.1 s of solving): every solve of a
# calibration (the first, the noise and robust-loss rounds) goes through one compiled
# function, started from an explicit x0 so that the traced program is always the same.
_solve_optimised = jax.jit(solve_base, static_argnames=("solver",))
_solve_quick = jax.jit(solve_base, static_argnames=("solver",), compiler_options=QUICK_COMPILE)
# Up to this many rows (data and prior) a calibration's programs (the solve, the data rows,
# the report's sizes) are compiled without LLVM's optimisation passes. Measured on the PUMA
# 560 (LM, warm, one process per setting): 100 positions or a measured Panda's ~190 rows
# solve 3-60 ms slower and compile 0.7-1.9 s faster; at 1,000 plane touches the slower solve
# (14 -> 22 ms) would cost a study or a benchmark loop more than the compile saves once, and
# 10,000 poses' data rows take 26 ms instead of 9 at each of their three evaluations.
SMALL_PROBLEM_ROWS = 600
_rows_optimised = jax.jit(lambda problem, x: problem.data_residuals(x))
_rows_quick = jax.jit(lambda problem, x: problem.data_residuals(x), compiler_options=QUICK_COMPILE)


def _small(problem: Problem) -> bool:
    """Whether the problem is small enough for quickly compiled programs (`SMALL_PROBLEM_ROWS`)."""
    return problem.n_rows <= SMALL_PROBLEM_ROWS


def _solve_program(problem: Problem):
    """The compiled solve for this problem's size."""
    return _solve_quick if _small(problem) else _solve_optimised


def _data_rows(problem: Problem, x):
    """The problem's weighted data rows at x, by the program compiled for its size."""
    return (_rows_quick if _small(problem) else _rows_optimised)(problem, x)


@jax.jit
def _covariance_by_qr(solution):
    b = solution.x.shape[0]
    r = jnp.linalg.qr(solution.jacobian / solution.scale, mode="r")
    r_inv = jax.scipy.linalg.solve_triangular(r, jnp.eye(b, dtype=r.dtype), lower=False)
    return r_inv @ r_inv.T, jnp.linalg.svd(r, compute_uv=False)


def _finish(problem: Problem, solution, x0: jax.Array, kept):
    """(J^T J)^-1 of the scaled final Jacobian, its singular values, the final unknowns and
    the final data rows (weighted), as NumPy arrays.

    From the solver's own J^T J by Cholesky (in NumPy: b x b) when the test of
    `inverse_cholesky_factor` passes (relative error ~ sqrt(eps) at most), else from the QR
    of the scaled J, which does not square the condition number. Why: the QR of J cost
    ~10 ms at N = 10,000 (position), a fifth of the whole solve, and compiling it (or the
    small b x b algebra) ~0.2-0.3 s a calibration (docs/performance.md)."""
    x_final = with_entries(x0, kept, solution.x)
    # Without its prior: the data rows do not read it, and the same compiled program then
    # serves the problem with and without one.
    rows = _data_rows(problem.with_prior(None), x_final)
    scale = np.asarray(solution.scale)
    unit_normal = np.asarray(solution.normal) / np.outer(scale, scale)
    l_inv, accurate = _inverse_cholesky_host(unit_normal)
    if accurate:
        cov_scaled = l_inv.T @ l_inv
        singular = np.sqrt(np.maximum(np.linalg.eigvalsh(unit_normal)[::-1], 0.0))
    else:
        cov_scaled, singular = (np.asarray(a) for a in _covariance_by_qr(solution))
    cov_unit = cov_scaled / np.outer(scale, scale)
    return cov_unit, singular, np.asarray(x_final), np.asarray(rows)


# Rejected configurations (weight 0) get this weight for their sizes (`_sizes_at`): the points
# and planes fitted with the weights (w^2) then move by 1e-20 of their pull.
_TINY_WEIGHT = 1e-10


def _sizes_at(problem: Problem, x) -> list:
    """Per term, the configuration sizes (and pose orientation sizes, else None) at x, as
    `configuration_sizes` defines them (NumPy arrays): each configuration's weighted data rows
    divided by its weight, from the rows program the calibration compiled anyway
    (`_data_rows`). Why: a program of their own took 0.3-0.4 s to compile per calibration."""
    safe = [np.where(np.asarray(t.weight) > 0, np.asarray(t.weight), _TINY_WEIGHT)
            for t in problem.terms]  # fmt: skip
    weighted = problem.with_prior(None).with_terms(
        t.with_weight(w) for t, w in zip(problem.terms, safe, strict=True)
    )
    rows = np.asarray(_data_rows(weighted, jnp.asarray(x)))
    per_term, start = [], 0
    for term, w in zip(problem.terms, safe, strict=True):
        width = term.rows_per_config
        block = rows[start : start + term.n_configs * width].reshape(term.n_configs, width)
        block = block / w[:, None]
        start += term.n_rows  # the point method's known distances follow its rows
        if term.method == POSE:
            per_term.append((np.linalg.norm(block[:, :3], axis=1),
                             np.linalg.norm(block[:, 3:], axis=1)))  # fmt: skip
        else:
            per_term.append((np.linalg.norm(block, axis=1), None))
    return per_term


@dataclasses.dataclass(frozen=True)
class CalibrationResult:
    """Everything a calibration produced.

    Attributes:
        robot: the calibrated robot (identified base parameters; the others at nominal).
        nominal: the robot it started from.
        problem: the data terms (weights as the solver saw them); x: the final stacked unknowns
            (planes, robot); x_initial: their start.
        identifiability: the structural analysis that chose the unknowns.
        status: 'converged', 'stalled', 'diverged', 'max_iterations', 'implausible' or
            'degenerate' (a robot folded onto the plane); solver_status: what the solver
            said; message: in words.
        iterations, rms_before, rms_after: residual RMS over all data rows, in the data's
            units (metres for position, plane, point and distance rows).
        std: (posterior) standard deviation per identified name; covariance: their matrix.
        sigma: the residual standard deviation (estimated) or the noise given.
        noise, noise_source: the measurement noise the weights used, and "given",
            "estimated" (with a prior) or "residuals" (no prior: sigma from the fit).
        prior: identified name -> prior sigma; implausible: the parameters moved beyond their
            plausibility bound (name, change, bound; `plausibility_sigmas`).
        solver: 'lm' or 'gn'.
        strategy: the solve used, 'robust' or 'plain' (`_basin`); search: what the robust
            solve did (whether it searched, attempts, scale of the re-gauge), or None.
        moved_non_identifiable: non-identifiable parameters the solve moved off nominal
            (the robust solve's wide polish, when the base set cannot represent the real
            robot's base); the calibrated robot carries their values.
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
    outliers: str = "reject"
    rejected: tuple = ()
    excitation: dict | None = None
    solver_status: str = ""
    covariance: np.ndarray | None = None
    noise: float | None = None
    noise_source: str = "residuals"
    prior: dict = dataclasses.field(default_factory=dict)
    implausible: tuple = ()
    plausibility: Plausibility | None = None
    row_scale: float = 1.0
    tool_form: str = "file"
    base_form: str = "file"
    held_tool_tilt: float | None = None
    strategy: str = "plain"
    search: dict | None = None
    moved_non_identifiable: tuple = ()

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    def planes(self) -> list[dict]:
        """Per plane: id, paper coefficients a, b, c (None through the origin), normal, offset,
        and whether it was known or identified."""
        out = []
        unknowns, _ = self.problem.split(np.asarray(self.x))
        for term, u in zip(self.problem.terms, unknowns, strict=True):
            if term.method != PLANE:
                continue
            for plane_id, plane, known in term.planes_at(u):
                out.append(plane.to_json(plane_id, known))
        return out

    def anchors(self) -> list[dict]:
        out = []
        unknowns, _ = self.problem.split(np.asarray(self.x))
        for term, u in zip(self.problem.terms, unknowns, strict=True):
            if term.method == "distance":
                a = np.asarray(term.anchor if term.anchor_known else u)
                out.append(
                    {
                        "x": float(a[0]),
                        "y": float(a[1]),
                        "z": float(a[2]),
                        "offset": float(a[3]),
                        "known": term.anchor_known,
                    }
                )
        return out

    def configuration_residuals(self) -> dict:
        """Per configuration, the size of its residual before and after (data units)."""
        out = {k: [] for k in ("term", "method", "configuration", "label", "tool")}
        out.update(before=[], after=[])
        orientation = {"orientation_before": [], "orientation_after": []}
        names = self.robot.structure.tool_names
        before, after = (_sizes_at(self.problem, x) for x in (self.x_initial, self.x))
        for t, term in enumerate(self.problem.terms):
            size0, rot0 = before[t]
            size1, rot1 = after[t]
            labels = np.asarray(term.labels)
            tools = np.asarray(term.tools)
            for i in range(term.n_configs):
                out["term"].append(t)
                out["method"].append(term.method)
                out["configuration"].append(i)
                out["label"].append(
                    int(term.label_ids[labels[i]]) if term.method in (PLANE, "point") else None
                )
                out["tool"].append(names[int(tools[i])] or None)
            out["before"] += [float(v) for v in np.asarray(size0)]
            out["after"] += [float(v) for v in np.asarray(size1)]
            if rot0 is not None:
                orientation["orientation_before"] += [float(v) for v in np.asarray(rot0)]
                orientation["orientation_after"] += [float(v) for v in np.asarray(rot1)]
            else:
                orientation["orientation_before"] += [None] * term.n_configs
                orientation["orientation_after"] += [None] * term.n_configs
        if any(v is not None for v in orientation["orientation_after"]):
            out.update(orientation)
        return out

    def correlation(self) -> dict | None:
        if self.covariance is None:
            return None
        cov = np.asarray(self.covariance)
        d = np.sqrt(np.maximum(np.diagonal(cov), 0.0))
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov / np.outer(d, d)
        names = [n for n in self.std]
        return {"names": names, "matrix": [[float(v) for v in row] for row in corr]}

    def report(self, method: str) -> dict:
        """The JSON report of INTERFACE.md sections 5 and 8."""
        names = self.problem.parameter_names
        index = {n: i for i, n in enumerate(names)}
        identified = {}
        for name in self.identifiability.identifiable:
            estimate = float(self.x[index[name]])
            std = self.std.get(name, float("nan"))
            relative = 100.0 * std / abs(estimate) if estimate != 0 else None
            entry = {
                "nominal": float(self.x_initial[index[name]]),
                "estimate": estimate,
                "std": std,
                "relative_std_percent": relative,
            }
            if name in self.prior:
                sigma = self.prior[name]
                entry["prior_std"] = sigma
                entry["data_share"] = float(1.0 - (std / sigma) ** 2)
            identified[name] = entry
        tools = self.robot.structure.tool_names
        return {
            "method": method,
            "solver": self.solver,
            "status": self.status,
            "solver_status": self.solver_status,
            "message": self.message,
            "iterations": self.iterations,
            "rms_before": self.rms_before,
            "rms_after": self.rms_after,
            "sigma": self.sigma,
            "noise": self.noise,
            "noise_source": self.noise_source,
            "n_rows": self.problem.n_data_rows,
            "n_prior_rows": self.problem.n_rows - self.problem.n_data_rows,
            "n_configs": sum(t.n_configs for t in self.problem.terms),
            "rank": self.identifiability.rank,
            "condition_number": self.condition_number,
            "units": "angles in radians, lengths in metres, gains dimensionless",
            "identified": identified,
            "non_identifiable": list(self.identifiability.non_identifiable),
            "fixed": list(self.identifiability.fixed),
            "regrouping": self.identifiability.regrouping,
            "planes": self.planes(),
            "anchors": self.anchors(),
            "tools": [t for t in tools if t] if any(tools) else [],
            "tool_form": self.tool_form,
            "base_form": self.base_form,
            "held_tool_tilt_score": self.held_tool_tilt,
            "strategy": self.strategy,
            "search": dict(self.search) if self.search is not None else None,
            "moved_non_identifiable": list(self.moved_non_identifiable),
            "prior": dict(self.prior),
            "plausibility": self.plausibility.to_json() if self.plausibility else None,
            "implausible": [dict(e) for e in self.implausible],
            "loss": self.loss,
            "downweighted": list(self.downweighted),
            "outliers": self.outliers,
            "rejected": [dict(r) for r in self.rejected],
            "data_excitation": self.excitation,
            "flagged": self.flagged(),
            "correlation": self.correlation(),
            "residuals": self.configuration_residuals(),
        }

    def flagged(self) -> list[str]:
        """Identified names whose relative standard deviation exceeds FLAG_RELATIVE_STD and
        whose standard deviation is not below FLAG_FLOOR_STD (robot parameters; the
        method's unknowns, in their own units, by the relative rule alone)."""
        names = self.problem.parameter_names
        index = {n: i for i, n in enumerate(names)}
        robot_names = set(self.robot.parameter_names)
        out = []
        for name, std in self.std.items():
            estimate = abs(float(self.x[index[name]]))
            if name in robot_names and std < FLAG_FLOOR_STD:
                continue
            if not std <= FLAG_RELATIVE_STD * estimate:
                out.append(name)
        return out


def data_excitation(problem: Problem, x: jax.Array, kept) -> Identifiability:
    """Rank analysis of the data's own W at ``x`` (data rows), over the identifiable columns."""
    w = np.asarray(jax.jit(jax.jacfwd(problem.data_residuals))(jnp.asarray(x)))[:, list(kept)]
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
            "configurations over the workspace and add more, give a prior (--prior), fix "
            "parameters (--fix), or pass --allow-weak-data (allow_weak_data=True) to go on"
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
        rows = residuals[cursor : cursor + term.n_configs * term.rows_per_config]
        rows = rows.reshape(term.n_configs, -1)
        cursor += term.n_rows
        size = np.linalg.norm(rows, axis=1) / np.maximum(np.asarray(base), 1e-300)
        active = np.asarray(base) > 0  # rejected outliers carry no weight
        scale = max(_MAD_TO_SIGMA * float(np.median(size[active])), 1e-12)
        if loss == "huber":
            limit = _HUBER_C * scale
            w = np.minimum(1.0, limit / np.maximum(size, 1e-300))
        else:
            limit = _CAUCHY_C * scale
            w = 1.0 / (1.0 + (size / limit) ** 2)
        out.append(w)
    return out


def _configuration_sizes(problem: Problem, x) -> list[np.ndarray]:
    """Per term, each configuration's residual size at x, unweighted but measured against the
    points fitted with the term's weights (`configuration_sizes`; for pose data the position
    and orientation errors together, as their rows are)."""
    return [configuration_size(*parts) for parts in _sizes_at(problem, x)]


def _screened_points(problem: Problem, x0, rows: np.ndarray, base_weights) -> list[np.ndarray]:
    """Per term, the point data's configurations far from their point at the start (the
    nominal robot, x0): rows ``rows`` (`_data_rows` at x0: each terminal point minus its
    group's mean) about the group's median (`sizes_about_medians`) beyond the rule of
    `gross_outliers`, or nearer another point than their own (`filed_under_another_point`,
    which needs the terminal points themselves: evaluated only when some row is beyond its
    size condition, 0.15 s of compiling saved on clean data). Other terms: none."""
    _, params = problem.split(x0)
    sizes, also, cursor = [], [], 0
    for term, base in zip(problem.terms, base_weights, strict=True):
        block = rows[cursor : cursor + term.n_configs * term.rows_per_config]
        cursor += term.n_rows
        if term.method != "point":
            sizes.append(np.zeros(term.n_configs))
            also.append(None)
            continue
        block = block.reshape(term.n_configs, -1) / np.maximum(np.asarray(base), 1e-300)[:, None]
        size = sizes_about_medians(term, block)
        sizes.append(size)
        far = term.n_labels > 1 and bool(np.any(far_from_own_point(size)))
        also.append(point_screen(problem.structure, params, term)[1] if far else None)
    masks, _ = outliers_among_all(problem.terms, sizes, also)
    return masks


def _deletion_factors(problem: Problem, solution) -> list[np.ndarray]:
    """Per term, each configuration's factor from its residual to its deletion residual (the
    residual of a fit without it), linearised: 1 / (1 - h), h the largest eigenvalue of the
    configuration's block of the hat matrix J (J^T J)^-1 J^T of the solve's weighted rows
    (prior rows included), plus 1 / n for a point method's configuration (its group's mean,
    eliminated in closed form, is fitted to it too, over n configurations). h is capped at
    0.9: a configuration that alone determines a parameter cannot be tested. A configuration
    of weight 0 has h = 0 (the fit does not see it)."""
    q, _ = np.linalg.qr(np.asarray(solution.jacobian))
    out, cursor = [], 0
    for term in problem.terms:
        k = term.rows_per_config
        block = q[cursor : cursor + term.n_configs * k].reshape(term.n_configs, k, -1)
        cursor += term.n_rows
        h = np.linalg.eigvalsh(block @ np.swapaxes(block, 1, 2))[:, -1]
        if term.method == "point":
            labels = np.asarray(term.labels)
            counted = np.asarray(term.weight) > 0
            sizes = np.bincount(labels, weights=counted, minlength=term.n_labels)
            h = h + np.where(counted, 1.0 / np.maximum(sizes[labels], 1.0), 0.0)
        out.append(1.0 / (1.0 - np.minimum(h, 0.9)))
    return out


def _without(weights, masks) -> list[np.ndarray]:
    """The weights with the masked configurations' set to 0 (rejected outliers)."""
    return [np.where(o, 0.0, w) for o, w in zip(masks, weights, strict=True)]


def _rows_of(masks, problem: Problem) -> int:
    """How many data rows the masked configurations carry."""
    return sum(
        int(np.count_nonzero(o)) * t.rows_per_config
        for o, t in zip(masks, problem.terms, strict=True)
    )


def _rejected_entries(problem: Problem, masks, sizes) -> list[dict]:
    """The report's ``rejected``: term, configuration, its point or plane id, its residual
    size at the final fit, and the median size of the configurations kept."""
    out = []
    for t, (term, mask) in enumerate(zip(problem.terms, masks, strict=True)):
        labels = np.asarray(term.labels)
        grouped = term.method in (PLANE, "point")  # rows grouped by a plane or point id
        kept_sizes = sizes[t][~mask & (np.asarray(term.weight) > 0)]
        median = float(np.median(kept_sizes)) if kept_sizes.size else 0.0
        for row in np.flatnonzero(mask):
            label = int(term.label_ids[int(labels[row])]) if grouped else None
            out.append(
                {"term": t, "configuration": int(row), "label": label,
                 "size": float(sizes[t][row]), "median": median}
            )  # fmt: skip
    return out


def _scaled(problem: Problem, weights, factor: float) -> Problem:
    return problem.with_terms(
        t.with_weight(np.asarray(w) * factor) for t, w in zip(problem.terms, weights, strict=True)
    )


POINT_KINDS = ("position", "plane", "point", "distance")


def _tool_prior(robot: Robot, spec: PriorSpec, regular: Robot) -> PriorSpec:
    """A prior for the point-tool form: per-parameter entries of the frame tools' lengths
    become the tool point's (the largest of them), angles of the tool are dropped (a point's
    coordinates are lengths; the length class covers them otherwise)."""
    frame_names = set(robot.parameter_names) - set(regular.parameter_names)
    kept = {k: v for k, v in spec.per_parameter.items() if k not in frame_names}
    t = robot.n_joints + 1
    for tool in robot.structure.tools:
        suffix = f".{tool.name}" if tool.name else ""
        lengths = [
            spec.per_parameter[f"{kind}{t}{suffix}"]
            for kind in ("d", "r", "b")
            if f"{kind}{t}{suffix}" in spec.per_parameter
        ]
        if lengths:
            for axis in "xyz":
                kept[f"{axis}{t}{suffix}"] = max(lengths)
    return dataclasses.replace(spec, per_parameter=kept)


def _file_form_prior(robot: Robot, prior, regular: Robot):
    """A prior for the file's tool form: per-parameter entries naming a frame tool's point
    coordinates (x, y, z in frame n, the names a point-form calibration reports) become that
    tool's lengths (d, r, and b where the tool has it; the largest of them), `_tool_prior`'s
    inverse; the point form (`with_point_tools`) sees them as given."""
    if isinstance(prior, dict):
        prior = PriorSpec.from_table(prior)
    if prior is None or regular is robot:
        return prior
    t = robot.n_joints + 1
    per = dict(prior.per_parameter)
    for tool in robot.structure.tools:
        if tool.kind == TOOL_POINT:
            continue
        suffix = f".{tool.name}" if tool.name else ""
        sigmas = [per.pop(f"{axis}{t}{suffix}") for axis in "xyz" if f"{axis}{t}{suffix}" in per]
        if sigmas:
            for kind in ("d", "r", "b"):
                name = f"{kind}{t}{suffix}"
                if kind in tool.parameter_kinds():
                    per[name] = max([per.get(name, 0.0), *sigmas])
    return dataclasses.replace(prior, per_parameter=per)


def _polar_tool_floored(robot: Robot, identifiability: Identifiability) -> bool:
    """Whether a frame tool keeps alpha but drops d in the rank analysis: its terminal point
    sits at sqrt(d^2 + r^2 sin^2 alpha) from the flange axis, so with d held at nominal no
    estimate can bring it nearer than |d| (INTERFACE.md section 7; a measured IRB 120 point
    5 mm off the axis cannot be reached from a nominal 13 mm). The rank analysis cannot see
    this: the kept set is full-rank locally."""
    t = robot.n_joints + 1
    for tool in robot.structure.tools:
        if tool.kind == "point":
            continue
        suffix = f".{tool.name}" if tool.name else ""
        if (
            f"d{t}{suffix}" in identifiability.non_identifiable
            and f"alpha{t}{suffix}" in identifiability.identifiable
        ):
            return True
    return False


def _has_point_form(robot: Robot, regular: Robot, terms) -> bool:
    """Whether the robot has a frame tool whose point form (``regular``, `with_point_tools`)
    the terms could be identified in: every term sees only the terminal point."""
    return regular is not robot and all(t.method in POINT_KINDS for t in terms)


def point_form_analysis(
    robot: Robot, problem: Problem, identifiability: Identifiability, **analysis
) -> Identifiability | None:
    """The structural analysis `calibrate` uses in place of ``identifiability`` (the file
    form's) when the file's polar tool form is floored (`_polar_tool_floored`) and every term
    sees only the terminal point: the point form's (`with_point_tools`), or None when the
    file form is kept. ``analysis``: `structural_identifiability`'s keywords."""
    regular = with_point_tools(robot)
    if not _has_point_form(robot, regular, problem.terms) or not _polar_tool_floored(
        robot, identifiability
    ):
        return None
    return structural_identifiability(
        regular, Problem(regular.structure, problem.terms), **analysis
    )


SENSOR_KINDS = (POSITION, POSE)  # data in a sensor's frame: they see the base frame
# Names of the KK base that a user's pattern, preference or prior may mean in the file form.
_KK_BASE_NAMES = ("theta0", "r0")
GENERAL_BASE_NOTE = (
    "base identified as a general frame, [base] xyz/rpy: the file's KK base puts joint 1's "
    "axis on z0 (or within 1 cm of it), where no base parameter moves the axis sideways"
)


def sees_the_world_frame(term) -> bool:
    """Whether a term's data locate the robot in the world frame: a sensor's measurements
    (position, pose), known planes (method 1, eq. 7-9, their coefficients in that frame) or
    a known anchor. Unknown planes, points and anchors carry unknowns of their own, which
    take up the base's motion."""
    if term.method in SENSOR_KINDS:
        return True
    if term.method == PLANE:
        return any(chart == "known" for chart in term.charts)
    return term.method == "distance" and term.anchor_known


def uses_general_base(robot: Robot, terms, patterns=(), prior=None) -> bool:
    """Whether `calibrate` may identify the base as a general frame (`with_general_base`,
    the regular form of INTERFACE.md section 7): some term sees the world frame
    (`sees_the_world_frame`: position, pose, known planes, a known anchor; the others, with
    unknowns of their own, may come along: a tracker's positions with plane touches), the
    file's KK base is singular there (`kk_base_lever` below BASE_LEVER_TOL: a registration
    off sideways is not representable), and no pattern, preference or per-parameter prior
    names theta0 or r0 (the file form's own names). Without a sensor's data,
    `general_base_sees_more` decides by the structural ranks."""
    if not any(sees_the_world_frame(t) for t in terms):
        return False
    if kk_base_lever(robot) >= BASE_LEVER_TOL:
        return False
    named = set(PriorSpec.from_table(robot.info.prior).per_parameter)
    if isinstance(prior, dict):
        prior = PriorSpec.from_table(prior)
    if prior is not None:
        named |= set(prior.per_parameter)
    return not any(fnmatch.fnmatchcase(n, p) for n in _KK_BASE_NAMES for p in [*patterns, *named])


def general_base_sees_more(robot: Robot, terms, free=None, fix=None, seed: int = 0) -> bool:
    """Whether the data see more through the general base than through the file's singular
    KK base (`uses_general_base` holding): always with a sensor's data (position, pose),
    alone or with plane touches or points, which see a sideways registration (measured:
    RX-90 positions with three unknown planes, rank 33 -> 34); without them only when the
    general form's structural rank is higher, as with four known planes or more, where the
    base's three translations and the arm's scale are told apart (on three planes or fewer a
    scale change of the arm moves each plane's touches by a constant, which base
    translations do too, so both forms identify as much and the file's form is kept). Both
    analyses use the same synthetic terms (the forms have the same terminal points)."""
    # A sensor's rows see every rigid motion of the base, the one the KK form lacks too
    # (`kk_base_lever` 0), whatever else comes with them: the general rank is higher.
    if any(t.method in SENSOR_KINDS for t in terms):
        return True
    general = with_general_base(robot)
    problem = Problem(robot.structure, tuple(terms))
    general_problem = Problem(general.structure, tuple(terms))
    synthetic = synthetic_terms(robot, problem, seed=seed)
    ranks = [
        structural_identifiability(
            form, form_problem, synthetic=synthetic,
            fixed=fixed_names(form_problem.parameter_names, form.parameter_names, free, fix),
        ).rank
        for form, form_problem in ((robot, problem), (general, general_problem))
    ]  # fmt: skip
    return ranks[1] > ranks[0]


XYZRPY_TOOL_NOTE = (
    "tools identified as xyz/rpy frames in frame n: the file's KK tool frame lies on the "
    "last joint's axis, where nothing tilts it about y_n or moves it along y_n, and the pose "
    "data need that"
)
# How much better the xyz/rpy tools must explain pose data to be kept: the F statistic of
# their more directions (F(2, many) exceeds 25 by chance with odds ~1e-11, F(1, many) ~1e-6).
XYZRPY_TOOL_F = 25.0
# A fit this close explains the data exactly (metres or radians: no sensor resolves 1 nm), so
# rounding-level differences between two exact fits decide nothing.
EXACT_FIT_RMS = 1e-9


def singular_pose_tools(robot: Robot, terms, patterns=(), prior=None) -> tuple[int, ...]:
    """The tools `calibrate` also identifies as xyz/rpy frames (`with_xyzrpy_tools`, an
    extension of INTERFACE.md section 7): with pose data among the terms, the KK or general
    tools whose frame is singular with the last joint's theta_n and r_n (`kk_tool_lever`
    below TOOL_LEVER_TOL: a tool whose z lies along joint n's axis), unless a pattern,
    preference or per-parameter prior names one of that tool's parameters or theta_n, r_n."""
    if not any(t.method == POSE for t in terms):
        return ()
    named = set(PriorSpec.from_table(robot.info.prior).per_parameter)
    if isinstance(prior, dict):
        prior = PriorSpec.from_table(prior)
    if prior is not None:
        named |= set(prior.per_parameter)
    structure = robot.structure
    n = structure.n_joints
    out = []
    for k, tool in enumerate(structure.tools):
        if kk_tool_lever(robot, k) >= TOOL_LEVER_TOL:
            continue
        suffix = f".{tool.name}" if tool.name else ""
        own = [f"{kind}{n + 1}{suffix}" for kind in tool.parameter_kinds()]
        own += [f"theta{n}", f"r{n}"]
        if not any(fnmatch.fnmatchcase(x, p) for x in own for p in [*patterns, *named]):
            out.append(k)
    return tuple(out)


# The score statistic below which the file form's pose fit shows no sign of a tool tilted
# about y_n or moved along y_n (chi-square of 2 degrees of freedom exceeds 10 by chance with
# odds 0.7%): the xyz/rpy fit, a second compile of the whole calibration, is then skipped.
TOOL_SCORE_SCREEN = 10.0


def tool_tilt_score(result: CalibrationResult, tools) -> float:
    """How strongly the file form's pose fit asks for the directions its singular tools
    lack: the score (Lagrange multiplier) statistic g^T (J^T J)^-1 g / sigma^2 of the
    columns J that tilt each tool about y_n and move it along y_n (in frame n), with g = J^T
    r the gradient at the fit (r the weighted data rows; r is orthogonal to the fitted
    columns there, so g is the projected gradient; J unprojected makes the statistic a lower
    bound) and sigma^2 the fit's residual variance. Pose rows only, host NumPy."""
    problem, robot = result.problem, result.robot
    rows = np.asarray(_data_rows(problem.with_prior(None), jnp.asarray(result.x)))
    columns = np.zeros((rows.size, 2 * len(tools)))
    cursor = 0
    for term in problem.terms:
        if term.method == POSE:
            weight = np.asarray(term.weight)
            term_tools = np.asarray(term.tools)
            # The model's tool orientations from the fit's own rows, log(R(q) R_measured^T)
            # (`pose_rows`): no program to compile for them.
            residual = rows[cursor : cursor + 6 * term.n_configs].reshape(term.n_configs, 6)
            residual = residual / np.where(weight > 0, weight, 1.0)[:, None]
            measured = exp_so3(np.asarray(term.targets)[:, 3:], xp=np)
            model = exp_so3(residual[:, 3:], xp=np) @ measured
            for slot, k in enumerate(tools):
                mask = term_tools == k
                if not mask.any():
                    continue
                rotation = model[mask]
                tool = tool_transform(robot, k)
                frame_n = rotation @ tool[:3, :3].T  # world <- frame n, per configuration
                y = frame_n[:, :, 1]
                lever = frame_n @ np.cross([0.0, 1.0, 0.0], tool[:3, 3])
                tilt = np.concatenate([lever, y], axis=1)  # position rows, then rotation
                slide = np.concatenate([y, np.zeros_like(y)], axis=1)
                block = columns[cursor : cursor + 6 * term.n_configs].reshape(
                    -1, 6, columns.shape[1]
                )
                block[mask, :, 2 * slot] = weight[mask, None] * tilt
                block[mask, :, 2 * slot + 1] = weight[mask, None] * slide
        cursor += term.n_rows
    dof = rows.size - result.identifiability.rank - problem.n_unknowns
    variance = float(rows @ rows) / max(dof, 1)
    if variance <= 0.0:
        return 0.0
    gradient = columns.T @ rows
    return float(gradient @ np.linalg.pinv(columns.T @ columns) @ gradient) / variance


def _explains_more(regular: CalibrationResult, file: CalibrationResult) -> bool:
    """Whether the xyz/rpy tools' fit explains the data better than the file form's beyond
    chance: it ended converged (or the file form did not), the file form's fit is not exact
    (EXACT_FIT_RMS), and the F statistic of its more directions (the rank difference: 2 per
    tool on the flange axis, 1 with an offset d that lets theta_n move it along y_n)
    exceeds XYZRPY_TOOL_F."""
    extra = max(1, regular.identifiability.rank - file.identifiability.rank)
    if regular.status != "converged":
        return False
    if file.status != "converged":
        return True
    if file.rms_after <= EXACT_FIT_RMS:
        return False
    rows = regular.problem.n_data_rows
    dof = rows - regular.identifiability.rank - regular.problem.n_unknowns
    ssr_regular, ssr_file = rows * regular.rms_after**2, rows * file.rms_after**2
    if dof <= 0 or ssr_file <= ssr_regular:
        return False
    if ssr_regular == 0.0:
        return True
    return (ssr_file - ssr_regular) / extra / (ssr_regular / dof) > XYZRPY_TOOL_F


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
    free=None,
    fix=None,
    prior: PriorSpec | dict | None = None,
    noise: float | None = None,
    plausible: Plausibility | None = None,
    regular_tools: bool = True,
    strategy: str = "robust",
    outliers: str = "reject",
    regular_base: bool = True,
) -> CalibrationResult:
    """Identify the robot's base parameters (and unknown planes, anchors) from data terms.

    Args:
        robot: the nominal robot (the starting point; its file's ``[prior]`` is used unless
            ``prior`` replaces entries of it).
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
            (otherwise a ValueError names them). Not checked with a prior.
        free, fix: patterns of the parameters that may move / stay (see `_priors`).
        prior: a `PriorSpec` (or {name or class: sigma}): the maximum a posteriori estimate.
        noise: standard deviation of one measurement row (m; rad for orientation rows);
            without it, estimated from the residuals.
        plausible: bounds on the parameter changes (default `Plausibility()`; its
            ``enabled=False`` turns the check off).
        regular_tools: when the calibration in the file's tool form does not converge (a
            stall, the iteration limit, an implausible robot) and every term sees only the
            terminal point (position, plane, point, distance data), identify each frame tool
            as its point (x, y, z in frame n) too, the regular form, and keep the better
            outcome (INTERFACE.md section 7: once the rank analysis drops the polar form's d,
            no estimate can bring the point nearer the flange axis than |d|); the calibrated
            robot is written back in the file's form, exactly, and the report's
            ``tool_form`` says "point". Not applied when ``identifiability``, ``free``,
            ``fix`` or ``prefer`` name the file's own tool parameters, nor after a robust
            search that reached a fit at the noise floor (implausible only because the real
            robot is far from nominal: the re-gauge already wrote its tool in the file's form),
            nor after one that ended implausible in the arm's parameters alone (a degenerate
            valley the point form shares: `_valley_of_the_arm`). With pose data, each KK
            tool frame along the last joint's axis (`singular_pose_tools`) is fitted as an
            xyz/rpy frame too when the file form's fit asks for the directions it lacks
            (`tool_tilt_score` above TOOL_SCORE_SCREEN), and kept when it explains the data
            better beyond chance (`_explains_more`); the calibrated robot then has xyz/rpy
            tools and ``tool_form`` says "xyzrpy".
        strategy: ``"robust"`` (default): for planar data with Levenberg-Marquardt and no
            prior, the plain solve first and, when its fit is not plausible (RMS above
            max(1e-4 x the initial RMS, 0.1 mm), or a robot folded onto the plane), the
            wide-basin solve of `_basin` (a gauge-free search on scale-invariant residuals
            with restarts, a change of representative back to the base set, a polish); the
            plain solve elsewhere. ``"plain"``: Levenberg-Marquardt / Gauss-Newton over the
            base set from the nominal robot, nothing else.
        regular_base: with data that see the world frame (position, pose, known planes) and
            a KK base that puts joint 1's axis on z0 (`uses_general_base`; beyond a sensor's
            data alone, only where that sees more, `general_base_sees_more`), identify the
            base as the general frame of the same transform (`with_general_base`:
            ``[base] xyz/rpy``, the regular form of INTERFACE.md section 7, where the KK
            base cannot move joint 1's axis sideways: a tracker frame's registration is
            then not representable). The
            calibrated robot has the general base, joint 1's parameters are regrouped into
            it, and ``base_form`` says "general". Not applied when ``identifiability`` is
            given or ``free``, ``fix``, ``prefer`` or a per-parameter prior names theta0 or r0.
        outliers: ``"reject"`` (default): after the fit, configurations whose deletion
            residual exceeds 8 x the median of their term's (`_outliers`: a mislabeled point,
            a misread touch; Gaussian noise never gets there) are rejected and the fit redone
            from the start, until the set is stable; those beyond 5 x go on trial (rejected
            if, refitted without them, they stand beyond 8 x); point data are screened at the
            start too, about each point's median and for rows nearer another point than
            their own (`filed_under_another_point`). At most 10% of a term's
            configurations, each point / plane keeping 3 of its own (more is a misfit, and
            nothing goes). The result's ``rejected`` lists
            them; every later step (noise estimate, robust loss, covariance, ``rms_after``)
            uses the rest. ``"keep"``: every row counts.
    Raises:
        ValueError: for an unknown solver or loss, bad patterns, too few measurements for the
            unknowns, or weak data.
    """
    require_x64("calibrate")
    if isinstance(terms, Term):
        terms = (terms,)
    terms = tuple(terms)
    patterns = split_patterns(free) + split_patterns(fix) + list(prefer or ())
    general = regular_base and identifiability is None
    if (
        general
        and uses_general_base(robot, terms, patterns, prior)
        and general_base_sees_more(robot, terms, free, fix, seed)
    ):
        result = calibrate(
            with_general_base(robot), terms, solver=solver, options=options, prefer=prefer,
            seed=seed, loss=loss, allow_weak_data=allow_weak_data, free=free, fix=fix,
            prior=prior, noise=noise, plausible=plausible, regular_tools=regular_tools,
            strategy=strategy, outliers=outliers, regular_base=False,
        )  # fmt: skip
        return dataclasses.replace(
            result, base_form="general", message=f"{result.message} ({GENERAL_BASE_NOTE})"
        )
    singular = singular_pose_tools(robot, terms, patterns, prior) if regular_tools else ()
    held_back = ()
    if regular_tools and identifiability is None and not singular:
        held_back = singular_pose_tools(robot, terms)
    # The tool forms' own calibrations (the base already decided, no further tool forms).
    kwargs = dict(
        solver=solver, options=options, prefer=prefer, seed=seed, loss=loss,
        allow_weak_data=allow_weak_data, free=free, fix=fix, prior=prior, noise=noise,
        plausible=plausible, regular_tools=False, strategy=strategy, outliers=outliers,
        regular_base=False,
    )  # fmt: skip
    if held_back:
        # The user's names keep the file's tool form: fit it, and say whether the pose data
        # ask for the tilt it cannot take (`tool_tilt_score`), so the user can drop them.
        result = calibrate(robot, terms, **kwargs)
        if result.rms_after > EXACT_FIT_RMS:
            result = dataclasses.replace(result, held_tool_tilt=tool_tilt_score(result, held_back))
        return result
    if singular and identifiability is None:
        # Pose data see the tool's orientation: fit the file's tool form and the xyz/rpy
        # frames (regular everywhere), and keep the latter only where the data need it.
        file_form = calibrate(robot, terms, **kwargs)
        if file_form.status == "converged" and (
            file_form.rms_after <= EXACT_FIT_RMS
            or tool_tilt_score(file_form, singular) <= TOOL_SCORE_SCREEN
        ):
            return file_form
        frames = calibrate(with_xyzrpy_tools(robot, singular), terms, **kwargs)
        if not _explains_more(frames, file_form):
            return file_form
        return dataclasses.replace(
            frames, tool_form="xyzrpy", message=f"{frames.message} ({XYZRPY_TOOL_NOTE})"
        )
    settings = dict(
        solver=solver, options=options, prefer=prefer, seed=seed, loss=loss,
        allow_weak_data=allow_weak_data, free=free, fix=fix, noise=noise, plausible=plausible,
        strategy=strategy, outliers=outliers,
    )  # fmt: skip
    regular = with_point_tools(robot)
    tool_names = sorted(set(robot.parameter_names) - set(regular.parameter_names))
    names_tool = any(fnmatch.fnmatchcase(n, p) for n in tool_names for p in patterns)
    can_regularise = (
        regular_tools
        and _has_point_form(robot, regular, terms)
        and identifiability is None
        and not names_tool
    )
    problem = Problem(robot.structure, terms)
    fixed = fixed_names(problem.parameter_names, robot.parameter_names, free, fix)
    synthetic = None
    regular_identifiability = None
    if identifiability is None:
        synthetic = synthetic_terms(robot, problem, seed=seed)
        # The point form's analysis uses these configurations too (its terminal points are
        # the file form's) when they are enough for it: drawing them (touches or common
        # points found by Newton steps) compiles per robot structure, ~1.5 s cold.
        if can_regularise and analysis_configs(robot) >= analysis_configs(regular):
            identifiability, regular_identifiability = _analyses_through_points(
                robot, regular, problem, synthetic, prefer, free, fix
            )
        else:
            identifiability = structural_identifiability(
                robot, problem, seed=seed, prefer=prefer, fixed=fixed, synthetic=synthetic
            )
            if analysis_configs(robot) < analysis_configs(regular):
                synthetic = None
    if can_regularise and _polar_tool_floored(robot, identifiability):
        first = None
    else:
        first = _calibrate_robot(
            robot, terms, identifiability=identifiability,
            prior=_file_form_prior(robot, prior, regular), **settings,
        )  # fmt: skip
        if not can_regularise or _reached_far(first):
            return first
        if first.status == "converged" and not _searched_in_vain(first):
            return first
        if _valley_of_the_arm(first, tool_names):
            return first
    # The file's tool form cannot reach every point (see `_polar_tool_floored`), or it did not
    # end well (a stall, the iteration limit, an implausible robot): identify the tools as
    # points, the regular form (and keep the better outcome).
    spec = PriorSpec.from_table(robot.info.prior)
    if isinstance(prior, dict):
        prior = PriorSpec.from_table(prior)
    spec = _tool_prior(robot, spec.merged(prior), regular)
    regular = Robot(regular.structure, regular.params, dataclasses.replace(robot.info, prior={}))
    second = _calibrate_robot(
        regular, terms, identifiability=regular_identifiability, prior=spec,
        synthetic=synthetic, **settings,
    )  # fmt: skip
    why = (
        "cannot bring the point nearer the flange axis than |d|"
        if first is None
        else (f"ended {first.status}")
    )
    second = dataclasses.replace(
        second,
        robot=with_tool_points_of(robot, second.robot),
        nominal=robot,
        tool_form="point",
        message=f"{second.message} (tools identified as points, x y z in frame n: the "
        f"file's polar tool form {why})",
    )
    if first is None:
        return second

    def rank(result):
        return (result.status != "converged", result.status != IMPLAUSIBLE, result.rms_after)

    return min((first, second), key=rank)


def _reached_far(result: CalibrationResult) -> bool:
    """Whether a result is implausible only because the robust search found a real robot far
    from nominal: its fit is at the noise floor and not folded. Identifying the tools as
    points cannot do better there (and would pay a second search)."""
    return bool(
        result.status == IMPLAUSIBLE
        and result.search is not None
        and result.search.get("searched")
        and result.search.get("fit_plausible")
    )


def _searched_in_vain(result: CalibrationResult) -> bool:
    """Whether the robust search ran and still ended with a fit unlike the truth's: then the
    tools are tried as points too, converged or not. (A real robot whose tool point lies
    within millimetres of the last axis is representable in the polar form only blown up
    tens of times, with its noise: the point form holds another length.)"""
    return bool(
        result.search is not None
        and result.search.get("searched")
        and not result.search.get("fit_plausible")
    )


def _valley_of_the_arm(result: CalibrationResult, tool_names) -> bool:
    """Whether a result is implausible along a valley of the arm: the robust search ran and
    reached no fit at the noise floor, and no parameter beyond its bound belongs to a frame
    tool. The tools' point form differs from the file's only in those tools' parameters (and
    the polar form is not floored, or it would not have been tried): its search walks the
    same valley and pays a second search program for it. Measured on the touches of
    `benchmarks/table_touches.py` with the probe as a polar tool 10 mm off the last axis, no
    prior: file form d2 -0.103 m, r2 +0.25 m (and d3, r4), point form d2 -0.107 m, r2 +0.29 m,
    both implausible, the second attempt 7.6 s of a 17.3 s command."""
    return bool(
        result.status == IMPLAUSIBLE
        and _searched_in_vain(result)
        and result.implausible
        and not any(e["name"] in tool_names for e in result.implausible)
    )


def base_prior(identifiability, sigmas: dict[str, float]) -> dict[str, float]:
    """The prior sigma of each identified (base) parameter that has one, with the dropped
    parameters it absorbs: with those held at nominal, a base parameter estimates its own
    value plus sum_d beta_d (x_d - nominal_d) (the regrouping, eq. 5), so its deviation from
    nominal has variance sigma^2 + sum_d beta_d^2 sigma_d^2, to first order. Correlations
    between base parameters sharing a dropped one are left out (diagonal)."""
    out = {}
    for name in identifiability.identifiable:
        if name not in sigmas:
            continue
        absorbed = identifiability.regrouping.get(name, {})
        variance = sigmas[name] ** 2 + sum(
            (coef * sigmas[dropped]) ** 2 for dropped, coef in absorbed.items() if dropped in sigmas
        )
        out[name] = math.sqrt(variance)
    return out


def plausibility_sigmas(identifiability, sigmas: dict[str, float], plausibility) -> dict:
    """The sigmas the plausibility bound is taken of: each base parameter's prior with what
    it absorbs (`base_prior`), so that a real deviation of a dropped parameter is not called
    implausible (a 6 mm d6 of a probe on the last axis reads as a 27 mrad theta5 here, where
    5 x its own 2 mrad is 10 mrad). The first-order relation holds only for small changes:
    the widening stops where the bound would pass the one without a prior (5 cm, 0.1 rad),
    as for a nearly unobservable parameter whose regrouping coefficient is in the thousands.
    The estimate itself keeps each parameter's own sigma (INTERFACE.md section 8): a prior
    widened so far no longer holds such a parameter, and the robot slides down its valley."""
    out = {}
    for name, sigma in base_prior(identifiability, sigmas).items():
        own = sigmas[name]
        ceiling = plausibility.bound(name, None) / plausibility.sigmas
        out[name] = min(sigma, max(own, ceiling))
    return out


def _calibrate_robot(
    robot: Robot, terms, *, solver, options, prefer, identifiability, seed, loss,
    allow_weak_data, free, fix, prior, noise, plausible, strategy="robust", synthetic=None,
    outliers="reject",
) -> CalibrationResult:  # fmt: skip
    """`calibrate` on the robot as given (its own tool forms); ``synthetic``: the structural
    analysis's configurations, when given none (see `structural_identifiability`)."""
    require_x64("calibrate")
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; use 'lm' or 'gn'")
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; use {' or '.join(STRATEGIES)}")
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; use {', '.join(LOSSES)}")
    if outliers not in OUTLIER_POLICIES:
        raise ValueError(f"unknown outliers policy {outliers!r}; use 'reject' or 'keep'")
    if noise is not None and not (math.isfinite(noise) and noise > 0):
        raise ValueError(f"noise {noise} must be a positive number (m)")
    if isinstance(terms, Term):
        terms = (terms,)
    problem = Problem(robot.structure, tuple(terms))
    names = problem.parameter_names
    fixed = fixed_names(names, robot.parameter_names, free, fix)
    if identifiability is None:
        identifiability = structural_identifiability(
            robot, problem, seed=seed, prefer=prefer, fixed=fixed, synthetic=synthetic
        )
    if tuple(identifiability.parameters) != tuple(names):
        raise ValueError("the identifiability analysis is for another problem's parameters")
    kept = tuple(int(i) for i in np.flatnonzero(identifiability.kept_mask))
    if not kept:
        raise ValueError("nothing to identify: every free parameter is fixed or non-identifiable")
    kept_names = [names[i] for i in kept]

    spec = PriorSpec.from_table(robot.info.prior)
    if isinstance(prior, dict):
        prior = PriorSpec.from_table(prior)
    spec = spec.merged(prior)
    sigmas = spec.sigmas(robot.structure)
    prior_kept = {n: sigmas[n] for n in kept_names if n in sigmas}

    m, b = problem.n_data_rows, len(kept)
    dof = m - b - problem.dof_used
    if dof <= 0 and not prior_kept:
        per_config = max(t.rows_per_config for t in problem.terms)
        need = math.ceil((b + problem.dof_used + 1) / per_config)
        raise ValueError(
            f"too few measurements: {m} residual rows for {b} identifiable unknowns"
            f"{f' and {problem.dof_used} point coordinates' if problem.dof_used else ''}; "
            f"give at least {need} configurations (many more for a useful calibration)"
        )
    x0 = problem.initial_vector(robot)
    options = options or SolverOptions()
    base_weights = [np.asarray(t.weight) for t in problem.terms]
    data0 = np.asarray(_data_rows(problem, x0))
    rms_before = float(np.sqrt(np.mean(data0**2)))
    own_weights, m_all, dof_all = base_weights, m, dof
    screened = [np.zeros(t.n_configs, dtype=bool) for t in problem.terms]
    if outliers == "reject":
        # Point data are screened at the start too: a row recorded under another point's id
        # can drag the first fit into a valley where nothing looks like an outlier.
        screened = _screened_points(problem, x0, data0, base_weights)
        base_weights = _without(own_weights, screened)
        m, dof = m_all - _rows_of(screened, problem), dof_all - _rows_of(screened, problem)

    if prior_kept:
        center, inv_sigma, mask = prior_vectors(names, prior_kept, np.asarray(x0))
        prior_rows = Prior(device_array(center), device_array(inv_sigma), mask)
    else:
        prior_rows = None

    # Row scale 1 / noise: with a prior the data rows must be in units of their noise (the
    # MAP objective); with a given noise too, so the covariance is the posterior one.
    noise_source = "given" if noise is not None else ("estimated" if prior_kept else "residuals")
    row_scale = 1.0 / noise if noise is not None else 1.0
    check = not allow_weak_data and not prior_kept
    solved = _scaled(problem, base_weights, row_scale).with_prior(prior_rows)
    solve_jit = _solve_program(solved)
    solution = solve_jit(solved.restrict(kept, x0), options, solver, take_entries(x0, kept))
    # Refuse weak data before anything else is read back. The solve starts at x0 over the
    # same rows, so its first J^T J is the data's (no prior rows when checking).
    fast = _excitation(solved, x0, kept, solution.normal_initial) if check else None
    excitation = _check_excitation(solved, x0, kept, fast) if check else None
    # The reference the base set is embedded in: the nominal robot, or the robust solve's
    # (non-identifiable parameters it had to move; see `_basin`).
    x_ref = x0
    search = None
    robust = strategy == "robust" and applies(solved, solver)
    if robust:
        solution, x_ref, search = robust_host(
            robot, solved, identifiability, x0, solution, options, solver, solve_jit,
            seed=seed, unit=row_scale, noise=noise,
        )  # fmt: skip
    iterations = int(solution.iterations)

    if prior_kept and noise is None:
        # Empirical Bayes: the noise that makes the data rows' mean square, over their
        # effective degrees of freedom, equal 1. Its fixed-point iteration can have two ends:
        # from above (a strong prior first) it may stop at a robot held near nominal when the
        # prior is too tight for the robot; from below (the data first) at a collapsed robot
        # in a degenerate valley. Both are run, and the one the data make more probable (the
        # larger marginal likelihood, Laplace approximation) is kept.
        def fixed_point(estimate, solution):
            rounds = 0
            for _ in range(_NOISE_ROUNDS):
                scale = 1.0 / estimate
                trial = _scaled(problem, base_weights, scale).with_prior(prior_rows)
                solution = solve_jit(trial.restrict(kept, x0), options, solver, solution.x)
                rounds += int(solution.iterations)
                cov_unit, singular, _, rows = jax.device_get(_finish(trial, solution, x0, kept))
                variance = np.diagonal(cov_unit)
                shares = [
                    1.0 - variance[k] / prior_kept[n] ** 2
                    for k, n in enumerate(kept_names)
                    if n in prior_kept
                ]
                effective = m - problem.dof_used - (b - len(prior_kept)) - sum(shares)
                new = float(np.sqrt(np.sum((rows / scale) ** 2) / max(effective, 1.0)))
                done = abs(new / estimate - 1.0) < _NOISE_TOL
                estimate = max(new, 1e-12)
                if done:
                    break
            scale = 1.0 / estimate
            trial = _scaled(problem, base_weights, scale).with_prior(prior_rows)
            solution = solve_jit(trial.restrict(kept, x0), options, solver, solution.x)
            rounds += int(solution.iterations)
            _, singular, _, _ = jax.device_get(_finish(trial, solution, x0, kept))
            log_det = 2.0 * np.sum(np.log(np.maximum(singular, 1e-300))) + 2.0 * np.sum(
                np.log(np.asarray(solution.scale))
            )
            evidence = -float(solution.cost) - 0.5 * log_det - m * np.log(estimate)
            return estimate, solution, rounds, evidence

        def empirical_bayes(first):
            ends = [
                fixed_point(max(rms_before, 1e-12), first),
                fixed_point(max(rms_before * 1e-3, 1e-12), first),
            ]
            ends = [e for e in ends if np.isfinite(e[3])] or ends
            estimate, solution, _, _ = max(ends, key=lambda e: e[3])
            return 1.0 / estimate, solution, sum(e[2] for e in ends)

        row_scale, solution, rounds = empirical_bayes(solution)
        iterations += rounds
        solved = _scaled(problem, base_weights, row_scale).with_prior(prior_rows)

    rejected = []
    if outliers == "reject":
        # Gross outliers go before the robust weights and the covariance read the residuals
        # (and after the noise estimate, which weighs the data against a prior: before it the
        # prior holds the robot at nominal): reject, refit from the start, and repeat until
        # the set is stable (a rejected configuration comes back when a new fit explains it).
        start_scale = 1.0 / noise if noise is not None else 1.0

        def refit(mask):
            """The fit without the masked configurations, from the start, not from the fit:
            the outliers bent it, and the bent robot can be a local minimum of the other
            rows (measured on a Panda with six rows of one socket recorded as the other's:
            from the fit, 3.8 mm RMS; from the start, 0.2 mm); with a prior, the noise
            estimated again without them (their share of it weighs the prior too much)."""
            nonlocal base_weights, m, dof, row_scale, iterations
            base_weights = _without(own_weights, mask)
            m, dof = m_all - _rows_of(mask, problem), dof_all - _rows_of(mask, problem)
            start = _scaled(problem, base_weights, start_scale).with_prior(prior_rows)
            fit = solve_jit(start.restrict(kept, x_ref), options, solver, take_entries(x_ref, kept))
            iterations += int(fit.iterations)
            row_scale = start_scale
            if prior_kept and noise is None:
                row_scale, fit, rounds = empirical_bayes(fit)
                iterations += rounds
            return fit, _scaled(problem, base_weights, row_scale).with_prior(prior_rows)

        def measure(mask, fit, fit_problem):
            """Per term the configurations' sizes at the fit (against the points it used:
            rejected rows do not pull them), and the sizes tested: the deletion residuals
            (`_deletion_factors`), so that an outlier the fit bent towards cannot hide."""
            x_now = with_entries(x_ref, kept, fit.x)
            # Built like the result's problem (its prior too, which sizes do not read): the
            # report's residuals reuse this compiled program.
            fitted = _scaled(problem, _without(own_weights, mask), 1.0).with_prior(prior_rows)
            sizes = _configuration_sizes(fitted, x_now)
            factors = _deletion_factors(fit_problem, fit)
            return sizes, [a * f for a, f in zip(sizes, factors, strict=True)]

        def same(a, b):
            return all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))

        out = screened
        for _ in range(_OUTLIER_ROUNDS):
            _, tested = measure(out, solution, solved)
            new, _ = gross_outliers(problem.terms, tested, [~o for o in out])
            if not same(new, out):
                out = new
                solution, solved = refit(out)
                continue
            # Nothing beyond the bound: the configurations beyond TRIAL_RATIO x the median go
            # on trial, and only if, fitted without them, they stand beyond the bound (a few
            # outliers among few configurations bend the fit enough to hide below it).
            trial_set, _ = gross_outliers(
                problem.terms, tested, [~o for o in out], ratio=TRIAL_RATIO
            )
            trial_set = [c | o for c, o in zip(trial_set, out, strict=True)]
            if same(trial_set, out):
                break
            saved = (solution, solved, base_weights, m, dof, row_scale)
            trial, trial_solved = refit(trial_set)
            _, trial_tested = measure(trial_set, trial, trial_solved)
            confirmed, _ = gross_outliers(problem.terms, trial_tested, [~c for c in trial_set])
            if same(confirmed, trial_set):
                out, solution, solved = trial_set, trial, trial_solved
                continue
            solution, solved, base_weights, m, dof, row_scale = saved
            if not any(np.any(c & ~o) for c, o in zip(confirmed, out, strict=True)):
                break
            out = [c | o for c, o in zip(confirmed, out, strict=True)]
            solution, solved = refit(out)
        sizes, _ = measure(out, solution, solved)
        rejected = _rejected_entries(problem, out, sizes)

    downweighted = []
    robust_weights = None
    if loss != "linear":
        for _ in range(_IRLS_MAX_ROUNDS):
            x_now = with_entries(x_ref, kept, solution.x)
            rows = np.asarray(_data_rows(problem, x_now))
            new = _robust_weights(problem, rows, base_weights, loss)
            if (
                robust_weights is not None
                and max(
                    float(np.max(np.abs(a - c))) for a, c in zip(new, robust_weights, strict=True)
                )
                < 1e-4
            ):
                break
            robust_weights = new
            weights = [
                base * np.sqrt(w) for base, w in zip(base_weights, robust_weights, strict=True)
            ]
            solved = _scaled(problem, weights, row_scale).with_prior(prior_rows)
            solution = solve_jit(solved.restrict(kept, x_ref), options, solver, solution.x)
            iterations += int(solution.iterations)
        for t_index, w in enumerate(robust_weights):
            for row in np.flatnonzero(w < 0.5):
                downweighted.append(
                    {"term": t_index, "configuration": int(row), "weight": float(w[row])}
                )

    cov_unit, singular, x_final, rows = jax.device_get(_finish(solved, solution, x_ref, kept))
    # Unscaled rows, with the points the fit used (rejected outliers do not pull them).
    final = np.asarray(_data_rows(_scaled(problem, base_weights, 1.0), device_array(x_final)))
    # The fit's RMS is over the rows it used (rejected outliers are reported on their own).
    used = np.concatenate([
        np.concatenate([np.repeat(np.asarray(w) > 0, t.rows_per_config),
                        np.ones(t.n_rows - t.n_configs * t.rows_per_config, dtype=bool)])
        for w, t in zip(base_weights, problem.terms, strict=True)
    ])  # fmt: skip
    if noise is not None or prior_kept:
        cov = cov_unit
        sigma = 1.0 / row_scale
        if noise is not None:
            sigma = noise
    else:
        # The rows carry the IRLS weights when a robust loss was used.
        sigma2 = float(np.sum(rows**2) / dof) if dof > 0 else float("nan")
        cov = sigma2 * cov_unit
        sigma = math.sqrt(sigma2) if sigma2 == sigma2 else float("nan")
    std_values = np.sqrt(np.maximum(np.diagonal(cov), 0.0))
    std = {n: float(s) for n, s in zip(kept_names, std_values, strict=True)}
    condition = float(singular[0] / singular[-1]) if singular[-1] > 0 else float("inf")
    robot_params = x_final[problem.n_unknowns :]

    status_code = int(solution.status)
    solver_status = STATUS_NAMES[status_code]
    status, message = solver_status, STATUS_MESSAGES.get(status_code, "")
    plausibility = plausible if plausible is not None else Plausibility()
    kept_set = set(kept)
    # On the host once: indexing a device array element by element costs a dispatch each.
    x_start, x_final = np.asarray(x0), np.asarray(x_final)
    moved = tuple(
        names[i]
        for i in range(problem.n_unknowns, len(names))
        if i not in kept_set and abs(float(x_final[i]) - float(x_start[i])) > 1e-12
    )
    # The plausibility bounds cover every robot parameter the solve moved: the base set and
    # the non-identifiable parameters a robust solve had to move.
    checked = [i for i in kept if i >= problem.n_unknowns] + [names.index(n) for n in moved]
    implausible = plausibility.check(
        [names[i] for i in checked],
        [float(x_start[i]) for i in checked],
        [float(x_final[i]) for i in checked],
        plausibility_sigmas(identifiability, sigmas, plausibility),
    )
    if search is not None:
        # Whether the end point fits like the truth (the robust solve's own test), for
        # `_reached_far` and the messages below.
        search["fit_plausible"] = bool(
            not search["folded"]
            and fit_is_plausible(
                float(solution.cost), float(solution.cost_initial), status_code,
                problem.n_rows, row_scale, noise,
            )
        )  # fmt: skip
    if implausible:
        status = IMPLAUSIBLE
        listed = ", ".join(
            f"{e['name']} by {e['change']:+.3g} (bound {e['bound']:.3g})" for e in implausible[:6]
        )
        more = " ..." if len(implausible) > 6 else ""
        if search is not None and search["fit_plausible"]:
            # The robust solve (its plain pass or its search) reached a fit at the noise floor
            # this far from nominal: the verdict is about the size of the change, which the
            # user must confirm.
            message = (
                f"implausible: the estimate moves {listed}{more} from nominal, with a fit at "
                "the noise floor (the robust solve found it from a start this far off): the "
                "real robot is far from its nominal model, or the data admit "
                "another robot. If the change is real, rerun with --plausible off "
                "(Plausibility(enabled=False)) to accept it; otherwise give a nominal robot "
                "closer to the real one, a prior (--prior), or data of another kind"
            )
        elif _registration_only(implausible, problem, condition):
            # An external sensor pins the robot down, and only the parameters placing it in
            # the sensor's frame moved this far: the file's registration is off, not the arm.
            names_moved = ", ".join(e["name"] for e in implausible)
            message = (
                f"implausible: the estimate moves {listed}{more} from nominal, parameters "
                "that place the robot in the measurement frame (the base frame and joint 1), "
                f"with a well-conditioned fit (condition {condition:.3g}): the robot file's "
                "registration to the sensor frame is likely that far off. Correct its [base] "
                f"(or give those parameters their own prior, --prior {implausible[0]['name']}="
                f"... for {names_moved}), or rerun with --plausible off to accept it"
            )
        elif status_code == CONVERGED and _determined(implausible, std, prior_kept):
            # The data, not a valley, put these parameters there: each sits many of its own
            # standard deviations from nominal. The nominal file (or the prior) is wrong for
            # them, or the fit is a wrong minimum; only the user can tell which.
            wider = spec.merged(PriorSpec(per_parameter={
                e["name"]: _one_digit_up(abs(e["change"])) for e in implausible
            }))  # fmt: skip
            stds = ", ".join(f"{e['name']} +-{std[e['name']]:.2g}" for e in implausible[:6])
            message = (
                f"implausible: the estimate moves {listed}{more} from nominal, and the data "
                f"determine it there ({stds}, a converged fit): the real robot likely differs "
                "from the nominal file in these parameters (another tool, a changed mounting, "
                "a wrong nominal value). If so, correct the robot file, or give them a prior "
                f"that admits the change (--prior {wider.text()}), or rerun with --plausible "
                "off; if not, it is a wrong minimum: start from a nominal robot closer to the "
                "real one or add data of another kind"
            )
        else:
            message = (
                f"implausible: the estimate moves {listed}{more} from nominal: the data do "
                "not pin the robot down (a degenerate valley or a wrong minimum). Give a "
                "prior (--prior length=...,angle=...), fix parameters (--free / --fix), add "
                "data of another kind, or widen --plausible"
            )
    if search is not None and search["folded"]:
        # Folded onto the plane: a wrong robot whatever its parameter changes.
        status, message = DEGENERATE, DEGENERATE_MESSAGE
    return CalibrationResult(
        robot=robot.with_params(robot_params),
        nominal=robot,
        problem=solved,
        x=np.array(x_final),
        x_initial=np.asarray(x0),
        identifiability=identifiability,
        status=status,
        message=message,
        iterations=iterations,
        rms_before=rms_before,
        rms_after=float(np.sqrt(np.mean(final[used] ** 2))),
        std=std,
        sigma=float(sigma),
        solver=solver,
        condition_number=condition,
        loss=loss,
        downweighted=tuple(downweighted),
        outliers=outliers,
        rejected=tuple(rejected),
        excitation=excitation,
        solver_status=solver_status,
        covariance=np.asarray(cov),
        noise=float(1.0 / row_scale) if (noise is not None or prior_kept) else float(sigma),
        noise_source=noise_source,
        prior=prior_kept,
        implausible=tuple(implausible),
        plausibility=plausibility,
        row_scale=row_scale,
        strategy="robust" if robust else "plain",
        search=search,
        moved_non_identifiable=moved,
    )


# Parameters that place the robot in the frame of its measurements (INTERFACE.md section 7's
# base frame, and joint 1's axis relative to it): with an external sensor they are the
# registration of the robot to the sensor, not the arm's geometry.
_PLACEMENT = re.compile(r"^(base\.\w+|(alpha|d|theta|r|beta)[01])$")
# A fit this well conditioned or better is not a degenerate valley (condition numbers of the
# scaled W; the IRB 120 position data: 56).
_WELL_CONDITIONED = 1e4


# A parameter is where the data put it when they taught at least this share of what is known
# about it (the report's data_share, 1 - posterior / prior variance) or, without a prior on
# it, when its change is at least _DETERMINED_RATIO of its standard deviations.
_DETERMINED_SHARE = 0.5
_DETERMINED_RATIO = 10.0


def _determined(implausible, std: dict[str, float], prior: dict[str, float]) -> bool:
    """Whether every parameter beyond its bound is determined there by the data. Along a
    degenerate valley the data teach little (with a prior, the prior holds the valley's
    direction: a small data share) and the deviations are as wide as the slide."""

    def determined(name, change):
        if name not in std:
            return False
        if name in prior:
            return 1.0 - (std[name] / prior[name]) ** 2 >= _DETERMINED_SHARE
        return abs(change) >= _DETERMINED_RATIO * std[name]

    return all(determined(e["name"], e["change"]) for e in implausible)


def _one_digit_up(value: float) -> float:
    """``value`` rounded up to one significant digit (0.0355 -> 0.04)."""
    scale = 10.0 ** math.floor(math.log10(value))
    return math.ceil(value / scale * (1 - 1e-12)) * scale


def _registration_only(implausible, problem: Problem, condition: float) -> bool:
    """Whether an implausible verdict is about the registration alone: every term is an
    external sensor's (position, pose), the fit is well conditioned, and every parameter
    beyond its bound places the robot in the sensor frame."""
    return (
        all(t.method in ("position", "pose") for t in problem.terms)
        and condition <= _WELL_CONDITIONED
        and all(_PLACEMENT.match(e["name"]) for e in implausible)
    )


def is_converged(result: CalibrationResult) -> bool:
    return result.status == STATUS_NAMES[CONVERGED]


def plane_start_from_points(robot: Robot, joints, plane_ids=None) -> dict[int, tuple]:
    """Initial planes for method 2 (eq. 12) as (unit normal, offset) pairs: nearest plane to
    the nominal terminal points of each plane's configurations."""
    return {p: plane.as_pair() for p, plane in plane_starts(robot, joints, plane_ids).items()}
