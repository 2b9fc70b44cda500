"""The robust planar solve (issue 12): a wide basin of convergence for methods 1 and 2.

Why the plain solve fails far from the nominal robot (measured in docs/basin-findings.md): the
base parameter set is a chart chosen at the nominal robot, and far from it the chart is poor.
Plane data cannot see the robot's size (scaling the robot about a point of its plane keeps
every touch on the plane), and the base set fixes the size by holding a short length at its
nominal value (the PUMA's tool offset d7, 5 cm). A real robot whose offset differs by a few
centimetres is then represented by a copy of itself scaled by d7_nominal / d7_real (anything
from 0.1 to 25 at the study's largest errors), and one whose offset has the other sign by that
copy turned half a turn about the last axis (d7 -> -d7 is theta_n + pi). The start is then far
from the representative, and LM ends in a wrong local minimum. Holding the base's in-plane
parameters (method 1: d1, theta1, r1) can also leave the base set unable to represent the real
base exactly. Freeing those parameters alone does not work: plane distances vanish for a robot
shrunk to a point of the plane or folded flat onto it too, so a free scale collapses.

`robust_solve`, in four stages:

0. Plain. LM over the base set from the nominal robot (`solve_base`). Kept when its fit is
   plausible (RMS <= max(PLAIN_REL x the initial RMS, GOOD_RMS), converged) and it is not
   folded (`flatness` above MIN_EXTENT x the nominal robot's). Near the nominal robot this is
   the whole solve, the plain strategy's answer to the last bit.
1. Search (`search`). LM over every parameter with an effect except redundancies inside the
   arm: the base set, the unknown planes, and the base's and the tool's non-identifiable
   parameters, with residuals divided by rho(x), the RMS plane distance of the model's terminal
   point at fixed random readings (its extent across the plane). Folding or shrinking the robot
   no longer lowers the cost (rho falls with the distances), and the scale, now an exact gauge
   direction of the normalised residuals, is held by one linear constraint (the projection of
   the link lengths on their nominal values), checked to be a pure gauge from the structural W
   (`scale_is_gauge`). The other gauge directions (the base's in-plane motion, with unknown
   planes the whole rigid motion) get bounded steps from a floor on the LM damping.
   Restarts while the normalised RMS stays far above the noise floor: theta_n + pi, then random
   perturbations, each with a shorter iteration limit, unless two attempts agree on a
   plausible minimum; attempts that fold the robot lose to any that does not.
2. Re-gauge (`regauge`). Every length is scaled so that the tool point's distance to the last
   joint axis is the nominal one, its angle about that axis and height along it move into
   theta_n and r_n, the non-identifiable parameters return to nominal and unknown planes are
   refitted to the scaled points (TLS, `_planes.tls_plane`). For plane data this is an exact
   change of representative up to the base's in-plane gauge and the arm's redundancies.
3. Polish. The plain solve over the base set from there (a few iterations). If the base set
   cannot represent the robot (polished RMS above twice the search's, scaled), a second polish
   also frees the base's in-plane gauge parameters from the search's values (their final
   values are reported as ``moved_non_identifiable``). A final fit folded onto the plane is
   reported as ``degenerate``.

Stage 0 and 3 are `solve_base` over the reported set, so the reported covariance and report
are those of the plain solve at the final point. `robust_solve` is the whole solve, traced
(the Monte Carlo trial); `jaxcal calibrate` runs the same stages from the host
(`_calibrate._robust_host`) so that a calibration whose plain pass is kept compiles nothing of
stages 1-2.
"""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np

from ._host import device_array, take_entries, with_entries
from ._kinematics import _tool_point, terminal_xyz
from ._measurements import PLANE, _plane_geometry, plane_rows, terminal_points
from ._methods import analysis_configs, synthetic_term
from ._observation import analysis_jacobian
from ._planes import chart_unknowns, tls_plane
from ._problem import Problem, solve_base
from ._robot import REVOLUTE
from ._runtime import QUICK_COMPILE
from ._solvers import CONVERGED, MAX_ITERATIONS, STATUS_NAMES, Solution, levenberg_marquardt

STRATEGIES = ("robust", "plain")
# A verdict on a solve's end point, not a solver status: numbered after the solver's codes.
DEGENERATE = max(STATUS_NAMES) + 1
STATUS_NAMES_ALL = {**STATUS_NAMES, DEGENERATE: "degenerate"}
DEGENERATE_MESSAGE = (
    "degenerate: the fit is a robot folded flat onto the plane (its terminal point hardly "
    "leaves the plane anywhere in the joint ranges), not the real robot: plane distances "
    "vanish for such robots too. Start from a nominal robot closer to the real one, touch a "
    "second plane (another plane id), or add data of another kind (--add position:FILE)"
)

N_RANDOM = 64  # random readings of the extent rho and the flatness
RANDOM_SEED = 12  # their key (fixed: every solve of a problem sees the same readings)
RESTART_REL = 1e-3  # restart while the normalised RMS > RESTART_REL x its initial value
GOOD_RMS = 1e-4  # ... and above this (m): wrong minima sit at >= 1e-2 m, probes at ~1e-5 m
PLAIN_REL = 1e-4  # the plain pass is kept when its RMS is below this x the initial (or GOOD_RMS)
NOISE_FACTOR = 3.0  # ... or, with the noise given, below this x the noise (a measured probe's
#                     noise can exceed GOOD_RMS; without it such data always run the search)
AGREE_REL = 1e-2  # restarts stop when one ends within 1% of the best cost (the same minimum)
AGREE_MAX = 0.05  # ... and that best is within this x the initial normalised RMS
AGREE_ABS = 1e-3  # ... or below this (m): 10 x GOOD_RMS and a tenth of the wrong minima's
#                   1e-2 m; a real probe's floor (noise and unmodelled errors, 0.1-1 mm) can
#                   sit above AGREE_MAX x a real robot's initial RMS of a few mm
EXACT_RMS = 1e-9  # m: the wide polish runs when the polish's RMS > 2 s x the search's + this
MAX_SCALE = 10.0  # an attempt whose tool point's distance to the last axis fell below
#                   1 / MAX_SCALE x the nominal one counts as folded (the base set would need
#                   the robot blown up past MAX_SCALE)
MIN_EXTENT = 0.25  # folded: flatness below MIN_EXTENT x the nominal robot's
RESTART_ITERATIONS = 50  # iteration limit of each restart
# The search's LM runs in chunks of DAMPING_CHUNK iterations, each starting from the initial
# damping (1e-3): Nielsen's update divides lambda by at most 3 an iteration, so lambda stays
# above 1e-3 / 3^12 ~ 2e-9 (relative to the unit-scaled columns), which keeps the steps along
# the exact gauge directions of the search bounded (a QR step with lambda ~ 1e-30 turns the
# rounding of a zero right-hand side into a huge step there).
DAMPING_CHUNK = 12


@dataclasses.dataclass(frozen=True)
class RobustPlan:
    """What the robust solve needs to know about a problem (static, hashable).

    Index tuples are into the problem's whole unknown vector (`Problem.parameter_names`)."""

    kept: tuple[int, ...]  # the reported base set
    free: tuple[int, ...]  # the search's columns
    scale: tuple[float, ...]  # the search's scale constraint (all zero: none)
    lengths: tuple[bool, ...]  # robot lengths (scaled by the re-gauge)
    angles: tuple[bool, ...]  # robot angles (restart perturbations)
    tool: tuple[int, int] | None  # (theta_n, r_n), when both are kept and joint n revolute
    base_gauges: tuple[int, ...]  # dropped parameters of frames 0-1 (the wide polish)
    restarts: int
    length_scale: float  # RMS nominal length outside the base, m
    perturb: float = 0.3  # restart perturbation: rad for angles, x length_scale for lengths


def applies(problem: Problem, solver: str) -> bool:
    """Whether the robust solve is for this problem: planar data only (methods 1 and 2),
    Levenberg-Marquardt, no prior rows (a prior says the robot is near nominal; its MAP
    estimate is the plain solve's)."""
    return (
        solver == "lm"
        and bool(problem.terms)
        and all(t.method == PLANE for t in problem.terms)
        and (problem.prior is None or problem.prior.n_rows == 0)
    )


def _frame_of(name: str) -> int:
    match = re.match(r"^[a-z]+(\d+)", name)
    return int(match.group(1)) if match else 0


def constraint_basis(columns, a, size: int) -> np.ndarray:
    """Orthonormal columns (size, k) spanning the coordinate directions ``columns`` less the
    direction ``a`` (restricted to them): a Householder reflection that swaps the last
    coordinate and a / |a| leaves k - 1 orthonormal columns orthogonal to a (``a`` zero: no
    constraint, k = len(columns))."""
    columns = list(columns)
    basis = np.eye(size)[:, columns]
    a = np.asarray(a, dtype=np.float64)[columns]
    if not np.any(a):
        return basis
    c = a / np.linalg.norm(a)
    u = c.copy()
    u[-1] -= 1.0
    norm2 = float(u @ u)
    house = np.eye(len(c)) - (2.0 * np.outer(u, u) / norm2 if norm2 > 0 else 0.0)
    return basis @ house[:, :-1]


def scale_is_gauge(robot, problem: Problem, free, scale, seed: int = 0) -> bool:
    """Whether holding the constraint ``scale`` (a direction over the unknown vector) removes
    only a direction the data cannot see: the structural W (random configurations satisfying
    the constraints for the nominal robot, `_methods.synthetic_term`) over ``free`` keeps its
    rank when restricted to the constraint. False for prismatic joints, whose readings are
    lengths the scaling does not touch."""
    rng = np.random.default_rng(seed + 1)
    n_configs = analysis_configs(robot)
    synthetic = Problem(
        robot.structure, tuple(synthetic_term(robot, t, n_configs, rng) for t in problem.terms)
    )
    w = np.asarray(analysis_jacobian(synthetic, synthetic.initial_vector(robot)))

    def rank(a):
        norms = np.linalg.norm(a, axis=0)
        a = a / np.where(norms > 0, norms, 1.0)
        singular = np.linalg.svd(a, compute_uv=False)
        return int(np.sum(singular > 1e-8 * singular[0]))

    size = w.shape[1]
    full = np.eye(size)[:, list(free)]
    return rank(w @ full) == rank(w @ constraint_basis(free, scale, size))


def make_plan(robot, problem: Problem, identifiability, seed: int = 0) -> RobustPlan:
    """The static plan of a planar problem from its structural identifiability (host)."""
    names = problem.parameter_names
    nu = problem.n_unknowns
    structure = problem.structure
    kept = tuple(int(i) for i in np.flatnonzero(identifiability.kept_mask))
    held = set(identifiability.no_effect) | set(identifiability.fixed)
    # The search frees the base set, the unknown planes and the non-identifiable parameters of
    # the base (frames 0-1) and of the tool (the scale anchor and its polar partners), but not
    # redundancies inside the arm (r3 of the PUMA's parallel axes): those would drift along
    # their null direction and the re-gauge could not reset them exactly.
    tool_frame = structure.n_joints + 1
    free = tuple(
        i
        for i, n in enumerate(names)
        if n not in held and (i in kept or i < nu or _frame_of(n) in (0, 1, tool_frame))
    )
    lengths = tuple(bool(i >= nu and structure.length_mask[i - nu]) for i in range(len(names)))
    angles = tuple(bool(i >= nu and structure.angle_mask[i - nu]) for i in range(len(names)))
    x0 = np.asarray(problem.initial_vector(robot))
    outer = np.array([ln and _frame_of(n) >= 2 for ln, n in zip(lengths, names, strict=True)])
    scale = np.where(outer & np.isin(np.arange(len(names)), free), x0, 0.0)
    if np.any(scale) and not scale_is_gauge(robot, problem, free, scale, seed):
        scale = np.zeros_like(scale)
    length_scale = float(np.sqrt(np.mean(x0[outer] ** 2))) if outer.any() else 0.3
    n = structure.n_joints
    tool = None
    if structure.joint_types[-1] == REVOLUTE and f"theta{n}" in names and f"r{n}" in names:
        it, ir = names.index(f"theta{n}"), names.index(f"r{n}")
        if it in kept and ir in kept:
            tool = (it, ir)
    # Unknown planes absorb any rigid motion of the robot, so with every plane unknown the base
    # set represents every base and the wide polish is never needed.
    all_unknown = all(c != "known" for t in problem.terms for c in t.charts)
    base_gauges = ()
    if not all_unknown:
        base_gauges = tuple(
            i
            for i in range(nu, len(names))
            if i not in kept and names[i] not in held and _frame_of(names[i]) <= 1
        )
    return RobustPlan(
        kept=kept,
        free=free,
        scale=tuple(float(v) for v in scale),
        lengths=lengths,
        angles=angles,
        tool=tool,
        base_gauges=base_gauges,
        restarts=8,
        length_scale=max(length_scale, 1e-3),
    )


def random_readings(low, high, n: int = N_RANDOM):
    """Fixed random readings uniform over the joint ranges ``low``..``high`` (NumPy or traced;
    the same for every solve of a robot): where the extent rho and the flatness are measured.
    The uniform draws are a NumPy constant, so nothing is compiled for them."""
    unit = np.random.default_rng(RANDOM_SEED).random((n, low.shape[0]))
    return low + unit * (high - low)


def extent(problem: Problem, x, qr):
    """RMS distance to each term's planes (at x) of the terminal point at readings qr (first
    tool): the model's extent across its planes."""
    unknowns, params = problem.split(x)
    readings = terminal_xyz(problem.structure, params, qr.T)
    planes = []
    for term, u in zip(problem.terms, unknowns, strict=True):
        points = terminal_points(problem.structure, params, term) if term.dof_used else None
        planes.append((*_plane_geometry(term, u, points), term.n_labels))
    return _rms_distance(planes, readings)


def _rms_distance(planes, points):
    """RMS distance of the points (three arrays) to every plane of every term (``planes``:
    per term, `_plane_geometry`'s normals and offsets and its number of planes)."""
    px, py, pz = points
    total, count = 0.0, 0
    for normals, offsets, n_planes in planes:
        for p in range(n_planes):
            d = normals[p, 0] * px + normals[p, 1] * py + normals[p, 2] * pz - offsets[p]
            total = total + jnp.sum(d**2)
            count += d.shape[0]
    return jnp.sqrt(total / count)


def residuals_with_extent(problem: Problem, x, qr):
    """(`Problem.residuals`, `extent`) at x, from one batched DGM over every term's
    configurations and the readings qr (the same expressions). Why: the search
    differentiates both, and one DGM under jacfwd instead of two took its compile from 5.1 to
    3.9 s (QUICK_COMPILE, 276 touches of three planes, medians of 3 alternated runs; the whole
    calibration 12.8 -> 11.4 s cold). Plane terms without prior rows (`applies`)."""
    unknowns, params = problem.split(x)
    structure = problem.structure
    joints = jnp.concatenate([t.joints for t in problem.terms] + [qr])
    tools = None
    if structure.n_tools > 1:  # the readings qr carry the first tool, as in `extent`
        tools = jnp.concatenate(
            [t.tools for t in problem.terms]
            + [jnp.zeros(qr.shape[0], problem.terms[0].tools.dtype)]
        )
    px, py, pz = terminal_xyz(structure, params, joints.T, tools)
    m = joints.shape[0] - qr.shape[0]
    rows, planes, start = [], [], 0
    for term, u in zip(problem.terms, unknowns, strict=True):
        stop = start + term.n_configs
        points = (px[start:stop], py[start:stop], pz[start:stop])
        start = stop
        normals, offsets = _plane_geometry(term, u, points)
        planes.append((normals, offsets, term.n_labels))
        rows.append((term.weight[:, None] * plane_rows(term, normals, offsets, points)).reshape(-1))
    return jnp.concatenate(rows), _rms_distance(planes, (px[m:], py[m:], pz[m:]))


def flatness(problem: Problem, x, qr):
    """The extent across the planes over the 3-D extent of the terminal point at readings qr:
    scale-free, about 0.5 for a real arm, near 0 for a robot folded flat onto its plane."""
    _, params = problem.split(x)
    p = jnp.stack(terminal_xyz(problem.structure, params, qr.T), axis=-1)
    spread = jnp.sqrt(jnp.mean(jnp.sum((p - jnp.mean(p, axis=0)) ** 2, axis=1)))
    return extent(problem, x, qr) / jnp.maximum(spread, 1e-300)


def fit_is_plausible(cost, cost_initial, status, m: int, unit=1.0, noise=None):
    """Whether a solve's fit looks like the truth's (host floats or traced): RMS (m, rows
    divided by ``unit``, the row scale) at most max(PLAIN_REL x the initial RMS, GOOD_RMS, and
    NOISE_FACTOR x ``noise`` when the measurement noise is given) and converged. Wrong minima
    of the studies sit at >= 1e-2 m. Why not a noise-free test of the residual's structure: a
    real robot the base set cannot hold exactly (a tool point millimetres from the last axis)
    ends at a true minimum of 0.1-1 mm RMS, which only the noise level tells from probe noise
    (measured: one method-1 trial of the paper-practical study at 0.11 m). In NumPy for host
    values: no eager device operation (`_host`)."""
    traced = any(isinstance(v, jax.Array) for v in (cost, cost_initial, status, unit))
    xp = jnp if traced else np
    rms = xp.sqrt(2.0 * cost / m) / unit
    rms0 = xp.sqrt(2.0 * cost_initial / m) / unit
    limit = xp.maximum(PLAIN_REL * rms0, GOOD_RMS)
    if noise is not None:
        limit = xp.maximum(limit, NOISE_FACTOR * noise)
    return (rms <= limit) & (status == CONVERGED)


def is_folded(problem: Problem, x, x0, qr):
    """Whether x is a robot folded (nearly) flat onto its planes (traced; a non-finite
    flatness counts as folded)."""
    return ~(flatness(problem, x, qr) >= MIN_EXTENT * flatness(problem, x0, qr))


def _tool_polar(structure, params):
    """The first tool's point in frame n, about the joint-n axis: its distance to the axis,
    angle from x_n and height along z_n."""
    px, py, pz = _tool_point(structure, params, 0)
    return jnp.hypot(px, py), jnp.arctan2(py, px), pz


def refit_planes(problem: Problem, x):
    """x with each unknown plane replaced by the TLS plane of its terminal points at x's robot
    (`tls_plane`), written in its own chart (`chart_unknowns`)."""
    _, params = problem.split(x)
    heads = []
    for term in problem.terms:
        if term.n_unknowns == 0:
            continue
        points = jnp.stack(terminal_points(problem.structure, params, term), axis=-1)
        for p, chart in enumerate(term.charts):
            if chart in ("known", "projected"):
                continue
            weight = jnp.where(term.labels == p, term.weight, 0.0)
            normal, offset = tls_plane(points, weight, term.planes[p, :3])
            heads.append(chart_unknowns(term.planes[p], chart, normal, offset))
    if not heads:
        return x
    return jnp.concatenate(heads + [params])


def _floored_lm(fn, y0, args, options, limit):
    """Levenberg-Marquardt from y0 for at most ``limit`` iterations, in chunks of
    DAMPING_CHUNK that each restart the damping (see DAMPING_CHUNK). One compiled copy of the
    solver loop. Returns (x, cost, iterations)."""

    def cond(c):
        return (c[3] == MAX_ITERATIONS) & (c[2] < limit)

    def body(c):
        y, _, used, _ = c
        chunk = dataclasses.replace(
            options, max_iterations=jnp.minimum(DAMPING_CHUNK, limit - used)
        )
        sol = levenberg_marquardt(fn, y, args, chunk)
        return sol.x, sol.cost, used + sol.iterations, sol.status

    init = (y0, jnp.asarray(jnp.inf, y0.dtype), jnp.asarray(0), jnp.asarray(MAX_ITERATIONS))
    y, cost, used, _ = jax.lax.while_loop(cond, body, init)
    return y, cost, used


def search(plan: RobustPlan, problem: Problem, x0, qr, options, key, unit=1.0):
    """Stage 1: gauge-free LM on scale-invariant residuals, with restarts. Returns the best end
    point (whole unknown vector) and diagnostics (traced)."""
    size = x0.shape[0]
    nu = problem.n_unknowns
    basis = jnp.asarray(constraint_basis(plan.free, plan.scale, size))
    k = basis.shape[1]
    rho0 = extent(problem, x0, qr)

    def normalised(y, args):
        prob, start = args
        rows, rho = residuals_with_extent(prob, start + basis @ y, qr)
        return rows * (rho0 / rho)

    r_init = normalised(jnp.zeros(k), (problem, x0))
    m = r_init.shape[0]
    nrms0 = jnp.sqrt(jnp.mean(r_init**2))
    cost_init = 0.5 * jnp.sum(r_init**2)
    free = np.isin(np.arange(size), plan.free)
    sigma = np.where(
        np.asarray(plan.angles),
        plan.perturb,
        np.where(np.asarray(plan.lengths), plan.perturb * plan.length_scale, 0.0),
    )
    sigma = jnp.asarray(np.where(free, sigma, 0.0))
    flat0 = flatness(problem, x0, qr)
    rad0 = _tool_polar(problem.structure, x0[nu:])[0]

    def start_of(i, key):
        flipped = x0 if plan.tool is None else x0.at[plan.tool[0]].add(jnp.pi)
        noise = sigma * jax.random.normal(key, x0.shape, x0.dtype)
        return jnp.where(i == 0, x0, jnp.where(i == 1, flipped, x0 + noise))

    def attempt(i, key):
        start = start_of(i, key)
        # Restarts get a shorter leash: one that lands in the right basin converges in 10-30
        # iterations, one that does not would spend the whole limit.
        limit = jnp.where(i == 0, options.max_iterations, RESTART_ITERATIONS)
        limit = jnp.minimum(limit, options.max_iterations)
        y, cost, used = _floored_lm(normalised, jnp.zeros(k), (problem, start), options, limit)
        x = start + basis @ y
        # A model folded (nearly) flat onto the plane keeps a small extent across it, where
        # the normalised cost can still fall: such an end point only wins when no attempt
        # found a robot of about the nominal extent. So does one whose tool point fell
        # (nearly) onto the last axis: the base set would need it blown up past MAX_SCALE.
        flat = flatness(problem, x, qr) / flat0
        radius = _tool_polar(problem.structure, x[nu:])[0] / rad0
        folded = (flat < MIN_EXTENT) | (radius < 1.0 / MAX_SCALE) | ~jnp.isfinite(flat)
        return x, jnp.where(folded, cost + 1e3 * cost_init, cost), used, folded

    def cond(c):
        i, _, best, _, agreed, _ = c
        best_rms = jnp.sqrt(2.0 * best / m)
        good = (best_rms <= RESTART_REL * nrms0) | (best_rms <= GOOD_RMS * unit)
        return (i == 0) | ((i <= plan.restarts) & ~good & ~agreed)

    def body(c):
        i, best_x, best, used, _, key = c
        key, sub = jax.random.split(key)
        x, cost, it, folded = attempt(i, sub)
        # Two attempts ending in the same minimum stop the restarts when that minimum is not
        # far above the noise floor (wrong minima of the studies sit at >= 0.15 x the initial
        # normalised RMS and >= 1e-2 m, real data with unmodelled errors at a few % or
        # 0.1-1 mm: 276 simulated touches with 0.3 mm noise end at 0.15 x, where the seven
        # further restarts found nothing better and took ~1.4 s of its 1.7).
        best_rms = jnp.sqrt(2.0 * best / m)
        plausible = (best_rms <= AGREE_MAX * nrms0) | (best_rms <= AGREE_ABS * unit)
        agreed = (
            ~folded & plausible & jnp.isfinite(best) & (jnp.abs(cost - best) <= AGREE_REL * best)
        )
        better = cost < best
        return (
            i + 1,
            jnp.where(better, x, best_x),
            jnp.where(better, cost, best),
            used + it,
            agreed,
            key,
        )

    init = (jnp.asarray(0), x0, jnp.asarray(jnp.inf), jnp.asarray(0), jnp.asarray(False), key)
    attempts, x_a, best, used, _, _ = jax.lax.while_loop(cond, body, init)
    return x_a, dict(
        attempts=attempts,
        search_iterations=used,
        search_normalised_rms=jnp.sqrt(2.0 * best / m) / nrms0,
    )


def regauge(plan: RobustPlan, problem: Problem, x0, x_a):
    """Stage 2: the search's robot written over the base set. Returns (x_b: non-identifiable
    parameters at nominal; x_w: the base gauges at the search's values, for the wide polish;
    s: the scale applied). Traced."""
    nu = problem.n_unknowns
    structure = problem.structure
    s = jnp.ones((), x0.dtype)
    if any(plan.scale):
        rad_0 = _tool_polar(structure, x0[nu:])[0]
        rad_a = _tool_polar(structure, x_a[nu:])[0]
        s = jnp.clip(jnp.where(rad_a > 1e-12, rad_0 / jnp.maximum(rad_a, 1e-300), 1.0), 1e-3, 1e3)
    scaled = jnp.where(jnp.asarray(plan.lengths), x_a * s, x_a)
    kept = np.isin(np.arange(x0.shape[0]), plan.kept)
    x_b = jnp.where(jnp.asarray(kept), scaled, x0)
    if plan.tool is not None:
        # The tool back at its nominal parameters: turning its point about z_n and moving it
        # along z_n is the same as changing theta_n and r_n, so the scaled search robot's
        # point is restored through them.
        _, ang_a, h_a = _tool_polar(structure, scaled[nu:])
        _, ang_b, h_b = _tool_polar(structure, x_b[nu:])
        it, ir = plan.tool
        x_b = x_b.at[it].add(ang_a - ang_b).at[ir].add(h_a - h_b)
    x_w = x_b
    if plan.base_gauges:
        gauges = jnp.asarray(plan.base_gauges)
        x_w = refit_planes(problem, x_b.at[gauges].set(scaled[gauges]))
    return refit_planes(problem, x_b), x_w, s


def search_and_regauge(plan: RobustPlan, problem: Problem, x0, qr, options, key, unit=1.0):
    """Stages 1-2 (one compiled program on the host path): (x_b, x_w, s, search RMS, info)."""
    x_a, info = search(plan, problem, x0, qr, options, key, unit)
    x_b, x_w, s = regauge(plan, problem, x0, x_a)
    rms_a = jnp.sqrt(jnp.mean(problem.residuals(x_a) ** 2))
    return x_b, x_w, s, rms_a, info


def needs_wide(plan: RobustPlan, cost_polish, m: int, s, rms_a):
    """Whether the polish over the base set could not fit the search's robot (its RMS above
    twice the search's, scaled): then the base gauges are freed too."""
    return bool(plan.base_gauges) & (jnp.sqrt(2.0 * cost_polish / m) > 2.0 * s * rms_a + EXACT_RMS)


def replaces(stage: int, score, best_score):
    """Whether a later stage's end point replaces the best so far (scores: the cost, inf when
    folded): the polish when better, the wide polish when 4x better (it moves
    non-identifiable parameters, which the report then lists)."""
    factor = 1.0 if stage == 1 else 0.25
    return score < factor * best_score


def wide_columns(plan: RobustPlan) -> tuple[tuple[int, ...], np.ndarray]:
    """The wide polish's columns (sorted) and the positions of the base set among them."""
    wide = tuple(sorted(set(plan.kept) | set(plan.base_gauges)))
    return wide, np.array([wide.index(i) for i in plan.kept])


def as_kept(solution: Solution, positions) -> Solution:
    """A solve over more columns seen over the base set only (its Jacobian's and scale's
    columns at ``positions``): the covariance of the base set, the others held."""
    positions = jnp.asarray(positions)
    return dataclasses.replace(
        solution,
        x=solution.x[positions],
        jacobian=solution.jacobian[:, positions],
        normal=solution.normal[positions][:, positions],
        normal_initial=solution.normal_initial[positions][:, positions],
        scale=solution.scale[positions],
    )


def robust_solve(
    plan: RobustPlan, problem: Problem, x0, qr, options, key, solver: str = "lm", unit=1.0
):
    """The whole robust solve, traced (the Monte Carlo trial). Returns (Solution over
    plan.kept, the whole final unknown vector, info); info["folded"]: the final fit is
    degenerate."""
    kept = plan.kept
    m = problem.n_rows

    def base_solve(ref):
        return solve_base(problem.restrict(kept, ref), options, solver)

    def no_search():
        zero = jnp.zeros((), x0.dtype)
        info = dict(
            attempts=jnp.asarray(0), search_iterations=jnp.asarray(0), search_normalised_rms=zero
        )
        return x0, x0, jnp.ones((), x0.dtype), zero, info

    # Stages 0 and 3 share one compiled copy of the base-set solve: a loop of two passes, the
    # search between them when the first one's fit is not plausible.
    def body(c):
        p, best, searched, _, used, last_cost = c
        ref = jnp.where(p == 0, x0, searched[0])
        sol = base_solve(ref)
        x = ref.at[jnp.asarray(kept)].set(sol.x)
        folded = is_folded(problem, x, x0, qr)
        score = jnp.where(folded, jnp.inf, sol.cost)
        take = (p == 0) | replaces(1, score, best[2])
        best = jax.tree.map(
            lambda new, old: jnp.where(take, new, old), (sol, x, score, folded), best
        )
        plausible = fit_is_plausible(sol.cost, sol.cost_initial, sol.status, m, unit)
        run = (p == 0) & ~(plausible & ~folded)
        searched = jax.lax.cond(
            run,
            lambda: search_and_regauge(plan, problem, x0, qr, options, key, unit),
            lambda: searched,
        )
        return p + 1, best, searched, run, used + sol.iterations, sol.cost

    shapes = jax.eval_shape(base_solve, x0)
    empty = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    best0 = (empty, x0, jnp.asarray(jnp.inf), jnp.asarray(False))
    zero = jnp.zeros((), x0.dtype)
    init = (jnp.asarray(0), best0, no_search(), jnp.asarray(True), jnp.asarray(0), zero)
    passes, best, searched, _, used, last_cost = jax.lax.while_loop(lambda c: c[3], body, init)
    sol, x, score, folded = best
    _, x_w, s, rms_a, info = searched
    searched_any = passes > 1
    if plan.base_gauges:
        wide, positions = wide_columns(plan)
        need = searched_any & needs_wide(plan, last_cost, m, s, rms_a)

        def wide_solve():
            w = solve_base(problem.restrict(wide, x_w), options, solver)
            xw = x_w.at[jnp.asarray(wide)].set(w.x)
            fw = is_folded(problem, xw, x0, qr)
            return as_kept(w, positions), xw, jnp.where(fw, jnp.inf, w.cost), fw, w.iterations

        def no_wide():
            return sol, x, jnp.asarray(jnp.inf), folded, jnp.asarray(0)

        w_sol, w_x, w_score, w_folded, w_used = jax.lax.cond(need, wide_solve, no_wide)
        take = need & replaces(2, w_score, score)
        sol, x, folded = jax.tree.map(
            lambda new, old: jnp.where(take, new, old), (w_sol, w_x, w_folded), (sol, x, folded)
        )
        used = used + w_used
    # The start is the nominal robot whichever pass won.
    cost_initial = 0.5 * jnp.sum(problem.residuals(x0) ** 2)
    solution = dataclasses.replace(
        sol, iterations=used + info["search_iterations"], cost_initial=cost_initial
    )
    return solution, x, dict(folded=folded, searched=searched_any, scale=s, **info)


# Both run once or twice per planar calibration without a prior (the Monte Carlo trial traces
# them inside its own program instead): compiled quick, the search 5.5 -> 3.8 s cold on 276
# touches of three planes, for ~0.5 s more of searching (docs/performance.md).
_flatness_jit = jax.jit(flatness, compiler_options=QUICK_COMPILE)
_search_jit = jax.jit(search_and_regauge, static_argnames=("plan",), compiler_options=QUICK_COMPILE)


def robust_host(
    robot, problem: Problem, identifiability, x0, plain: Solution, options, solver, solve,
    seed: int = 0, unit: float = 1.0, noise: float | None = None,
):  # fmt: skip
    """`robust_solve` from the host, given the plain pass's ``plain`` (stage 0, over the base
    set from x0): the search program is compiled and run only when that pass is not kept, and
    the polishes reuse ``solve`` (the caller's compiled `solve_base`, the program of the plain
    pass). Returns (Solution over the base set, the whole vector the base set is embedded in,
    info: plain Python values)."""
    kept = tuple(int(i) for i in np.flatnonzero(identifiability.kept_mask))
    m = problem.n_rows
    qr = device_array(random_readings(*robot.joint_bounds()))
    flat0 = float(_flatness_jit(problem, x0, qr))

    def folded(x):
        return not float(_flatness_jit(problem, x, qr)) >= MIN_EXTENT * flat0

    cost_initial = float(plain.cost_initial)
    x_plain = with_entries(x0, kept, plain.x)
    plain_folded = folded(x_plain)
    info = dict(searched=False, folded=plain_folded, attempts=0, scale=1.0, passes=1)
    plausible = bool(
        fit_is_plausible(float(plain.cost), cost_initial, int(plain.status), m, unit, noise)
    )
    if plausible and not plain_folded:
        return plain, x0, info
    plan = make_plan(robot, problem, identifiability, seed)
    x_b, x_w, s, rms_a, found = jax.device_get(
        _search_jit(plan, problem, x0, qr, options, jax.random.key(seed), unit)
    )
    x_b, x_w = device_array(x_b), device_array(x_w)
    iterations = int(plain.iterations) + int(found["search_iterations"])
    info.update(
        searched=True,
        attempts=int(found["attempts"]),
        scale=float(s),
        search_normalised_rms=float(found["search_normalised_rms"]),
    )
    best = (plain, x0, np.inf if plain_folded else float(plain.cost), plain_folded)
    polish = solve(problem.restrict(kept, x_b), options, solver, take_entries(x_b, kept))
    iterations += int(polish.iterations)
    polish_folded = folded(with_entries(x_b, kept, polish.x))
    score = np.inf if polish_folded else float(polish.cost)
    info["passes"] = 2
    if replaces(1, score, best[2]):
        best = (polish, x_b, score, polish_folded)
    if bool(needs_wide(plan, float(polish.cost), m, float(s), float(rms_a))):
        wide, positions = wide_columns(plan)
        w = solve(problem.restrict(wide, x_w), options, solver, take_entries(x_w, wide))
        iterations += int(w.iterations)
        x_wide = with_entries(x_w, wide, w.x)
        w_folded = folded(x_wide)
        info["passes"] = 3
        if replaces(2, np.inf if w_folded else float(w.cost), best[2]):
            best = (as_kept(w, positions), x_wide, float(w.cost), w_folded)
    solution, x_ref, _, info["folded"] = best
    solution = dataclasses.replace(
        solution,
        iterations=device_array(iterations),
        cost_initial=device_array(cost_initial),
    )
    return solution, x_ref, info
