"""One Monte Carlo trial, written once as a pure function of a PRNG key and traced settings.

1. draw a real robot: nominal + N(0, level^2) on every parameter (level in m and rad);
2. take its data with the real robot's own DGM (`_simulate.simulate_traced`, the simulator of
   `jaxcal simulate`): random configurations (classical), touches pulled onto the plane(s) in
   joint space (methods 1 and 2), or groups pulled onto common points (point method); probe
   or sensor noise, then encoder noise;
3. calibrate over the method's structural identifiable set (`Problem.restrict`, `solve_base`:
   the same core as `jaxcal calibrate`), for planar data with LM by the robust solve of
   `_basin` (the study's ``strategy``, as `jaxcal calibrate --strategy`);
4. score on held-out data of the same real robot: plane distance, position error or group
   spread; the shape of the calibrated robot against the truth's (held-out terminal points
   after the best similarity: plane data are fitted exactly by robots folded onto the plane
   too); the initial error (median position error of the data configurations); the error of
   the identified base parameters against the truth's base parameters (regrouping relations);
   and, with noise, the estimate minus the noise-free estimate of the same trial in units of the
   predicted standard deviation (the basis of ``std_ratio``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ._basin import DEGENERATE, RobustPlan, fit_is_plausible, random_readings, robust_solve
from ._measurements import PLANE, POINT, POSE, POSITION, Term, _plane_geometry
from ._methods import get_method
from ._planes import traced_fit
from ._problem import Problem, solve_base
from ._robot import RobotStructure
from ._sampling import _points
from ._simulate import simulate_traced
from ._solvers import CONVERGED, MAX_ITERATIONS, parameter_covariance


@dataclasses.dataclass(frozen=True)
class PointForm:
    """The robot with its frame tools written as points (`_robot.with_point_tools`) and its
    own structural base set and robust plan: the second try of a trial, as `calibrate`
    identifies the tools as points when the file's form does not end well."""

    structure: RobotStructure
    nominal: tuple[float, ...]
    kept: tuple[int, ...]
    plan: RobustPlan


@dataclasses.dataclass(frozen=True)
class Setup:
    """What a compiled trial depends on statically (hashable)."""

    method: str  # position, pose, point, plane-known, plane-unknown
    solver: str
    n_configs: int
    held_out: int
    group_size: int
    kept: tuple[int, ...]
    charts: tuple[str, ...]
    plane_ids: tuple[int, ...]
    regroup_dropped: tuple[int, ...]
    plan: RobustPlan | None = None  # the robust solve's plan (None: the plain solve)
    point_form: PointForm | None = None  # the second try (robust solves of frame tools only)


def _initial_planes(points, labels, n_planes, charts):
    """Per plane: reference row and starting unknowns from the nominal terminal points."""
    rows, unknowns = [], []
    for p in range(n_planes):
        row, start = traced_fit(points, (labels == p).astype(points.dtype), charts[p])
        rows.append(row)
        unknowns.append(start)
    return jnp.stack(rows), jnp.concatenate(unknowns)


def _problem_for(setup: Setup, structure, nominal, planes_true, joints, targets, labels):
    """The trial's calibration problem for data (joints, targets) and its start vector."""
    kind = get_method(setup.method).kind
    n = joints.shape[0]
    charts: tuple[str, ...] = ()
    unknowns0 = jnp.zeros(0)
    planes_rows = jnp.zeros((0, 10))
    n_labels = 1
    if kind == PLANE:
        n_labels, charts = len(setup.plane_ids), setup.charts
        if setup.method == "plane-known":
            planes_rows = planes_true
        else:
            nominal_points = _points(structure, nominal, joints)
            planes_rows, unknowns0 = _initial_planes(nominal_points, labels, n_labels, charts)
    elif kind == POINT:
        n_labels = n // setup.group_size
    term = Term(
        kind,
        joints,
        targets,
        labels,
        planes_rows,
        jnp.ones(n),
        n_labels=n_labels,
        label_ids=tuple(setup.plane_ids) if kind == PLANE else tuple(range(n_labels)),
        charts=charts,
        # point groups are drawn contiguous and equal (see `_simulate.meet_points`)
        group_size=setup.group_size if kind == POINT else 0,
    )
    return Problem(structure, (term,)), jnp.concatenate([unknowns0, nominal])


def trial(
    setup: Setup,
    structure,
    nominal,
    planes_true,
    regroup,
    key,
    level,
    sensor,
    joint_noise,
    low,
    high,
    options,
    sequential: bool = False,
):
    """One Monte Carlo trial (pure; batched over keys). Returns a dict of scalars.
    ``sequential``: solve the noisy/clean pair one after the other (see `_sweep.batching`)."""
    kind = get_method(setup.method).kind
    # The data's keys are split from the same key (entries 1-5; see `simulate_traced`).
    real = nominal + level * jax.random.normal(jax.random.split(key, 8)[0], nominal.shape)
    data = simulate_traced(
        kind, structure, nominal, real, key, setup.n_configs, setup.held_out, low, high,
        planes_true, sensor, joint_noise, setup.group_size,
    )  # fmt: skip
    # Materialise the simulated data here: without the barrier XLA folds their generation
    # (the real robot's DGM and the noise) into the solver loop and recomputes it at every
    # evaluation (measured: 25x slower for position data).
    data, real = jax.lax.optimization_barrier((data, real))
    labels = data["labels"]

    def problem_for(joints, targets):
        return _problem_for(setup, structure, nominal, planes_true, joints, targets, labels)

    kept = jnp.asarray(setup.kept)
    qr = random_readings(low, high)
    restarts = jax.random.fold_in(key, 7)

    def solve(problem, x_full):
        """(Solution over the base set, the whole final vector, folded, retry): retry when a
        robust search ended with a fit unlike the truth's (`calibrate`'s test)."""
        if setup.plan is not None:
            solution, x, info = robust_solve(
                setup.plan, problem, x_full, qr, options, restarts, setup.solver
            )
            good = fit_is_plausible(
                solution.cost, solution.cost_initial, solution.status, problem.n_rows
            )
            retry = info["searched"] & ~(good & ~info["folded"])
            return solution, x, info["folded"], retry
        solution = solve_base(problem.restrict(setup.kept, x_full), options, setup.solver)
        return solution, x_full.at[kept].set(solution.x), jnp.asarray(False), jnp.asarray(False)

    form = setup.point_form

    def solve_points(joints, targets, retry):
        """The point form's robust solve of the same data when ``retry``: (status, iterations,
        cost, whole final vector of the point form)."""
        nominal_p = jnp.asarray(form.nominal)
        problem_p, x_p = _problem_for(
            setup, form.structure, nominal_p, planes_true, joints, targets, labels
        )

        def run():
            solution, x, info = robust_solve(
                form.plan, problem_p, x_p, qr, options, restarts, setup.solver
            )
            status = jnp.where(info["folded"], DEGENERATE, solution.status)
            return status, solution.iterations, solution.cost, x

        def skip():
            return jnp.asarray(MAX_ITERATIONS), jnp.asarray(0), jnp.asarray(jnp.inf), x_p

        return jax.lax.cond(retry, run, skip)

    # The noisy data and their noise-free twin (the same real robot and configurations), solved
    # side by side as a batch of two: the clean estimate is what the noisy one scatters around.
    problem, x_full0 = problem_for(data["readings"], data["targets"])
    pair = jax.tree.map(
        lambda a, b: jnp.stack([a, b]),
        (problem, x_full0),
        problem_for(data["clean_q"], data["clean_targets"]),
    )
    both, x_both, folded, retry = (
        jax.lax.map(lambda a: solve(*a), pair) if sequential else jax.vmap(solve)(*pair)
    )
    status = jnp.where(folded, DEGENERATE, both.status)
    iterations = both.iterations
    # With the point form's answer kept (as `calibrate` keeps the better of the two forms:
    # converged first, then the lower cost), the file form's base parameters and z say
    # nothing: NaN.
    use_points = jnp.zeros(2, bool)
    if form is not None:
        inputs = (
            jnp.stack([data["readings"], data["clean_q"]]),
            jnp.stack([data["targets"], data["clean_targets"]]),
            retry,
        )
        p_status, p_iterations, p_cost, p_x = (
            jax.lax.map(lambda a: solve_points(*a), inputs)
            if sequential
            else jax.vmap(solve_points)(*inputs)
        )
        converged_f, converged_p = status == CONVERGED, p_status == CONVERGED
        use_points = retry & (
            (converged_p & ~converged_f) | ((converged_p == converged_f) & (p_cost < both.cost))
        )
        status = jnp.where(use_points, p_status, status)
        iterations = iterations + jnp.where(retry, p_iterations, 0)
    solution = jax.tree.map(lambda a: a[0], both)
    reference = both.x[1]
    x_est = x_both[0]
    cov, _ = parameter_covariance(solution, problem.dof_used)
    std = jnp.sqrt(jnp.maximum(jnp.diagonal(cov), 0.0))
    noisy = (sensor > 0) | (joint_noise > 0)
    # Angles that differ by whole turns are the same robot (big Gauss-Newton steps can jump one).
    n_unknowns = x_full0.shape[0] - nominal.shape[0]
    angle = jnp.asarray(
        [k >= n_unknowns and bool(structure.angle_mask[k - n_unknowns]) for k in setup.kept]
    )
    diff = solution.x - reference
    diff = jnp.where(angle, jnp.mod(diff + jnp.pi, 2.0 * jnp.pi) - jnp.pi, diff)
    z = jnp.where(noisy, diff / jnp.where(std > 0, std, jnp.inf), 0.0)
    # The reference must fit its noise-free data exactly (RMS below 1e-8): one that stopped in
    # another local minimum says nothing about the noise.
    clean_rms = jnp.sqrt(2.0 * both.cost[1] / both.residuals.shape[-1])
    z_rms = jnp.where((clean_rms < 1e-8) & ~jnp.any(use_points), jnp.sqrt(jnp.mean(z**2)), jnp.nan)

    est_params = x_est[n_unknowns:]
    true_q, held_q, held_labels = data["true_q"], data["held_q"], data["held_labels"]
    initial_error = jnp.median(
        jnp.linalg.norm(
            _points(structure, nominal, true_q) - _points(structure, real, true_q), axis=1
        )
    )
    held_est = _points(structure, est_params, held_q)
    est_unknowns = x_est[:n_unknowns]
    if form is not None:
        held_points = _points(form.structure, p_x[0][n_unknowns:], held_q)
        held_est = jnp.where(use_points[0], held_points, held_est)
        est_unknowns = jnp.where(use_points[0], p_x[0][:n_unknowns], est_unknowns)
    if kind in (POSITION, POSE):
        final = jnp.sqrt(
            jnp.mean(jnp.sum((held_est - _points(structure, real, held_q)) ** 2, axis=1))
        )
    elif kind == PLANE:
        # The point form's term has the same planes and charts (its nominal points are the
        # file form's), so its unknowns read the same way.
        est_normals, est_offsets = _plane_geometry(problem.terms[0], est_unknowns)
        distance = jnp.sum(est_normals[held_labels] * held_est, axis=1) - est_offsets[held_labels]
        final = jnp.sqrt(jnp.mean(distance**2))
    else:
        groups = held_q.shape[0] // setup.group_size
        sums = jax.ops.segment_sum(held_est, held_labels, num_segments=groups)
        means = sums / setup.group_size
        final = jnp.sqrt(jnp.mean(jnp.sum((held_est - means[held_labels]) ** 2, axis=1)))
    # Every equivalent robot (another representative of the truth) scores ~0 here; a robot
    # folded onto the plane or shrunk to a point scores its whole extent.
    shape = shape_error(held_est, _points(structure, real, held_q))
    # Base parameters of the truth (regrouping relations, robot parameters only): dropped
    # parameters stay at nominal in the model, so the base parameters it estimates are the
    # truth's kept values plus the regrouped deviations of its dropped ones.
    robot_kept = [i for i, k in enumerate(setup.kept) if k >= n_unknowns]
    true_full = jnp.concatenate([jnp.zeros(n_unknowns), real])
    dropped = jnp.asarray(setup.regroup_dropped, dtype=jnp.int32)  # robot parameter indices
    true_base = true_full[kept] + regroup @ (real[dropped] - nominal[dropped])
    idx = jnp.asarray(robot_kept)
    base_error = jnp.max(jnp.abs(solution.x[idx] - true_base[idx]))
    base_error = jnp.where(use_points[0], jnp.nan, base_error)
    return dict(
        data_ok=data["enough"],
        status=status[0],
        iterations=iterations[0],
        initial_error=initial_error,
        final_rms=final,
        base_error=base_error,
        z_rms=z_rms,
        shape_error=shape,
    )


def shape_error(estimated, true):
    """RMS of true - (s R estimated + t) over points (N, 3) for the best similarity (s, R, t):
    the orthogonal Procrustes problem with scaling (Umeyama 1991, without the reflection
    correction: R orthogonal, so a mirror image counts as the same shape). With centred
    point sets A, B and the SVD A^T B = U S V^T, R = U V^T and s = trace(S) / |A|^2."""
    a = estimated - jnp.mean(estimated, axis=0)
    b = true - jnp.mean(true, axis=0)
    u, singular, vt = jnp.linalg.svd(a.T @ b)
    scale = jnp.sum(singular) / jnp.maximum(jnp.sum(a**2), 1e-300)
    return jnp.sqrt(jnp.mean(jnp.sum((scale * a @ u @ vt - b) ** 2, axis=1)))


def regroup_matrix(names, ident, kept, n_unknowns) -> tuple[np.ndarray, tuple[int, ...]]:
    """The matrix mapping the truth's dropped robot parameters onto its base parameters, and
    the dropped robot parameter indices."""
    index = {name: i for i, name in enumerate(names)}
    dropped = tuple(index[n] - n_unknowns for n in ident.non_identifiable if index[n] >= n_unknowns)
    regroup = np.zeros((len(kept), len(dropped)))
    dropped_names = [names[d + n_unknowns] for d in dropped]
    for row, k in enumerate(kept):
        for col, name in enumerate(dropped_names):
            regroup[row, col] = ident.regrouping.get(names[k], {}).get(name, 0.0)
    return regroup, dropped
