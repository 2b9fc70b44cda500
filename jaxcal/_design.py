"""Measurement configurations: which configurations to measure (optimal experiment design).

The precision of a calibration is set by the configurations as much as by the solver: with
data rows of noise sigma, the covariance of the identified (base) parameters is
sigma^2 (W^T W)^-1 (eq. 3-5 of the planar paper, W over the identifiable columns). Scaling
the columns by the expected size of each parameter's error, W_s = W diag(s) (a reference of
1 mm / 1 mrad, or the prior's sigmas), makes parameters of different units comparable; the
observability literature scores a configuration set by the singular values
sigma_1 >= ... >= sigma_b of W_s (Borm & Menq 1991; Driels & Pathre 1990; Sun & Hollerbach
2008, who name the indices O1..O5 and compare them):

* D: log det(W_s^T W_s) = 2 sum_i log sigma_i, maximised: the volume of the confidence
  ellipsoid shrinks (Borm & Menq's index, O1 in Sun & Hollerbach, is the geometric mean of
  the sigma_i: the same ranking). Invariant to the column scaling (it adds a constant).
* A: trace((W_s^T W_s)^-1) = sum_i sigma_i^-2, minimised: the sum of the scaled parameter
  variances per unit noise, the expected squared parameter error (Sun & Hollerbach's O5,
  1 / sum_i sigma_i^-1, is its cousin). The default: it is the precision a calibration
  delivers, and the measure a design is judged by.
* E (O3): sigma_b, maximised: the worst direction of the confidence ellipsoid.
* O4: sigma_b^2 / sigma_1, maximised: the noise amplification index of Nahvi & Hollerbach
  (1996), sensitive both to the worst direction and to the conditioning.

Where optimisation needs a loss it minimises the log forms (`criterion_loss`): -D / b,
log A, -log E, -log O4: the criteria span decades, and a log turns their products and
ratios into sums, so gradient steps are scale-free.

`design` chooses K configurations in two stages:

1. *Selection* from a pool of random candidates that satisfy the method's constraint for the
   nominal robot (the classical baseline of experiment design and of FIGAROH): a greedy
   pick, then exchange sweeps that swap a chosen configuration for the candidate improving
   the criterion most (Fedorov's exchange). Each candidate's rows G_i enter the information
   matrix M as a low-rank update, so all candidates are scored at once from
   det(I + G_i M^-1 G_i^T) (D) or the Sherman-Morrison-Woodbury trace (A). E and O4 have no
   such update and are not smooth; they use the D pick as the start.
2. *Refinement*: the joint readings themselves move along the constraint by gradient
   (optax's Adam), the gradient of the loss taken through `jax.jacfwd` of the residuals (the
   exact observation matrix is differentiable in the readings). Limits are kept by clipping
   (a revolute joint with a full turn of range and no gain error turns instead); on the
   plane methods each gradient is first projected on the plane's tangent space (Adam's
   per-joint scaling of a gradient leaving the plane need not descend once pulled back),
   and each step is followed by a few minimum-norm Newton steps back onto the plane for the
   nominal robot that hold the joints already at a limit. A step is kept per configuration
   only when it lands on the constraint within the limits, and the best feasible set seen
   is returned, so the refinement never ends worse than the selection.

What to expect (docs/design.md): on the PUMA 560, an A-optimal set of 40 is as precise as
~2.2 x 40 random plane touches or ~1.6 x 40 random configurations of the classical method,
within 1% of the optimum of the convex relaxation over 20,000 random candidates.
"""

from __future__ import annotations

import dataclasses
import math
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._host import device_array
from ._measurements import PLANE, Term
from ._methods import Context, get_method
from ._planes import Plane
from ._priors import PriorSpec, parameter_class
from ._problem import Problem
from ._robot import Robot
from ._runtime import require_x64
from ._sampling import _point_jacobian

# Criteria of one scaled observation matrix (`criterion_value`), and those `design` takes:
# V is A in prediction coordinates (see `prediction_transform`).
CRITERIA = ("D", "A", "E", "O4")
DESIGN_CRITERIA = CRITERIA + ("V",)
SENSE = {"D": "maximise", "A": "minimise", "E": "maximise", "O4": "maximise", "V": "minimise"}
DESCRIPTION = {
    "D": "log det(W_s^T W_s)",
    "A": "trace((W_s^T W_s)^-1)",
    "E": "smallest singular value of W_s",
    "O4": "noise amplification index sigma_min^2 / sigma_max",
    "V": "trace((W^T W)^-1 M_r), M_r the mean information of a random configuration",
}
# Methods whose rows are independent per configuration (a configuration's rows do not depend
# on the others' readings), which the selection's low-rank updates need; the point method's
# rows are centred on their group's mean.
DESIGN_METHODS = ("position", "pose", "plane-known", "plane-unknown")
# Reference sizes of parameter errors for the column scaling: a calibration's usual
# tolerances (1 mm, 1 mrad; 1e-3 on a gain). Lengths and angles share the number, so without a
# prior the scaled W is W itself up to one factor, and the criteria rank designs as W does.
REFERENCE_SCALE = {"length": 1e-3, "angle": 1e-3, "gain": 1e-3}
# Random draws whose median is the random baseline (and the K, 2K, 3K comparison).
RANDOM_DRAWS = 9
# A configuration is on its plane below this gap (m); the contract asks for 1e-9.
PLANE_TOL = 1e-10
_STEP_NEWTON = 4  # Newton steps back onto the plane after each gradient step
_FINAL_NEWTON = 30  # and at the end (quadratic convergence: far more than enough)
_CHUNK = 25  # gradient steps per compiled call (the progress bar moves between calls)
# The A finish of D, E and O4 designs keeps this share of the criterion reached (D: of the
# geometric mean eigenvalue of W_s^T W_s), and at least the selection's value, as the
# penalty's bound on its log-form loss.
FINISH_EFFICIENCY = 0.9
_PENALTY = 1e4


# ----------------------------------------------------------------------------- criteria


def _triangular(w_scaled: jax.Array) -> jax.Array:
    """R of W_s = Q R: R^T R = W_s^T W_s without forming the product (which would square the
    condition number)."""
    return jnp.linalg.qr(w_scaled, mode="r")


def criterion_value(w_scaled: jax.Array, criterion: str = "D") -> jax.Array:
    """A design criterion of a scaled observation matrix W_s (rows x identifiable columns).

    D = log det(W_s^T W_s) (maximise), A = trace((W_s^T W_s)^-1) (minimise), E = sigma_min
    (maximise), O4 = sigma_min^2 / sigma_max (Nahvi & Hollerbach 1996; maximise). Pure and
    differentiable (jit / grad / vmap); a rank-deficient W_s gives -inf, inf, 0, 0.
    """
    _check_criterion(criterion)
    r = _triangular(w_scaled)
    if criterion == "D":
        return 2.0 * jnp.sum(jnp.log(jnp.abs(jnp.diagonal(r))))
    if criterion == "A":
        eye = jnp.eye(r.shape[0], dtype=r.dtype)
        r_inv = jax.scipy.linalg.solve_triangular(r, eye, lower=False)
        return jnp.sum(r_inv**2)  # trace(R^-1 R^-T) = |R^-1|_F^2
    singular = jnp.linalg.svd(r, compute_uv=False)
    if criterion == "E":
        return singular[-1]
    return singular[-1] ** 2 / singular[0]


def criterion_loss(w_scaled: jax.Array, criterion: str = "D") -> jax.Array:
    """The criterion as a loss to minimise, in log form: -D / b, log A, -log E, -log O4
    (b: the number of columns, so D's loss is the mean log eigenvalue of W_s^T W_s)."""
    _check_criterion(criterion)
    r = _triangular(w_scaled)
    log_diag = jnp.log(jnp.abs(jnp.diagonal(r)))
    if criterion == "D":
        return -2.0 * jnp.mean(log_diag)
    if criterion == "A":
        eye = jnp.eye(r.shape[0], dtype=r.dtype)
        r_inv = jax.scipy.linalg.solve_triangular(r, eye, lower=False)
        return jnp.log(jnp.sum(r_inv**2))
    singular = jnp.linalg.svd(r, compute_uv=False)
    if criterion == "E":
        return -jnp.log(singular[-1])
    return -(2.0 * jnp.log(singular[-1]) - jnp.log(singular[0]))


def better(a: float, b: float, criterion: str) -> bool:
    """Whether criterion value ``a`` is better than ``b``."""
    return a < b if SENSE[criterion] == "minimise" else a > b


def _check_criterion(criterion: str) -> None:
    if criterion not in CRITERIA:
        raise ValueError(
            f"unknown design criterion {criterion!r}; use one of {', '.join(CRITERIA)}"
        )


def with_joints(problem: Problem, joints) -> Problem:
    """The problem with its terms' joint readings replaced: one (n_configs, n_joints) array
    for a single term, or one array per term. Traceable, so a function of the readings can
    be differentiated through the problem."""
    if len(problem.terms) == 1 and not isinstance(joints, list | tuple):
        joints = (joints,)
    if len(joints) != len(problem.terms):
        raise ValueError(f"give one joint array per term ({len(problem.terms)})")
    terms = []
    for term, q in zip(problem.terms, joints, strict=True):
        if q.shape != term.joints.shape:
            raise ValueError(f"joint readings of shape {q.shape}; the term has {term.joints.shape}")
        terms.append(dataclasses.replace(term, joints=q))
    return problem.with_terms(terms)


def scaled_observation_matrix(problem: Problem, x: jax.Array, kept, scale) -> jax.Array:
    """W_s: the data rows' observation matrix over the columns ``kept`` (indices into
    ``problem.parameter_names``), each column multiplied by its expected error ``scale``
    (one per kept column), or times a (b, b) matrix ``scale`` (`prediction_transform`).
    Prior rows are left out: the design scores what the data teach."""
    kept = tuple(int(i) for i in kept)
    base = problem.restrict(kept, x)

    def rows(x_base):
        return problem.data_residuals(base.full(x_base))

    w = jax.jacfwd(rows)(base.start())
    scale = jnp.asarray(scale)
    return w @ scale if scale.ndim == 2 else w * scale


def prediction_transform(information) -> np.ndarray:
    """T with trace((W^T W)^-1 M) = trace(((W T)^T (W T))^-1), for M = C C^T (Cholesky):
    T = C^-T. With M the mean information (G^T G) of one random configuration satisfying
    the constraint, that trace is the V (I-) optimality criterion: the mean variance of the
    predicted measurement at a random configuration, per unit noise, i.e. the expected
    squared held-out residual of the calibrated robot. Invariant to the column scaling."""
    c = np.linalg.cholesky(np.asarray(information, dtype=np.float64))
    return np.linalg.inv(c).T


@partial(jax.jit, static_argnames=("kept", "criterion"))
def design_criterion(problem: Problem, x, kept, scale, criterion: str = "D") -> jax.Array:
    """The design criterion (`criterion_value`) of the problem's configurations: a pure,
    jitted function of the problem (its joint readings included), so
    ``jax.grad(lambda q: design_criterion(with_joints(problem, q), x, kept, scale, "D"))``
    is the criterion's gradient in the readings.

    Args:
        problem: terms at the configurations to score (their measurements do not matter).
        x: the stacked unknowns at which W is taken (method unknowns, robot parameters).
        kept: the identifiable columns (static tuple of indices).
        scale: the expected error of each kept parameter (`parameter_scale`), or a (b, b)
            matrix (`prediction_transform`: then "A" is the V criterion).
        criterion: "D", "A", "E" or "O4".
    """
    return criterion_value(scaled_observation_matrix(problem, x, kept, scale), criterion)


@partial(jax.jit, static_argnames=("kept", "criterion"))
def design_loss(problem: Problem, x, kept, scale, criterion: str = "D") -> jax.Array:
    """`criterion_loss` of the problem's configurations (minimise it), jitted like
    `design_criterion`."""
    return criterion_loss(scaled_observation_matrix(problem, x, kept, scale), criterion)


def parameter_scale(problem: Problem, kept=None, prior: PriorSpec | None = None, robot=None):
    """The expected error of each parameter (NumPy, one per ``kept`` index; all by default).

    Robot parameters: the prior's sigma where ``prior`` (merged over ``robot``'s file
    ``[prior]`` when a robot is given) has one, else `REFERENCE_SCALE` by kind. A plane's
    unknowns: 1 mrad of tilt (its (a, b, c) coefficients: 1e-3 / |d| each) and 1 mm of
    offset; an anchor's: 1 mm.
    """
    names = problem.parameter_names
    spec = PriorSpec() if robot is None else PriorSpec.from_table(robot.info.prior)
    spec = spec.merged(prior)
    sigmas = spec.sigmas(problem.structure)
    values = [_unknown_scale(term) for term in problem.terms]
    head = np.concatenate(values) if values else np.zeros(0)
    robot_names = problem.structure.parameter_names
    tail = np.array(
        [sigmas.get(n, REFERENCE_SCALE[parameter_class(n)]) for n in robot_names], dtype=float
    )
    scale = np.concatenate([head, tail])
    assert scale.shape == (len(names),)
    if kept is None:
        return scale
    return scale[np.asarray(kept, dtype=int)]


def _unknown_scale(term: Term) -> np.ndarray:
    names = term.unknown_names()
    if term.method != PLANE:
        return np.full(len(names), REFERENCE_SCALE["length"])
    out = []
    planes = np.asarray(term.planes)
    for p, chart in enumerate(term.charts):
        if chart == "abc":
            out += [REFERENCE_SCALE["angle"] / abs(planes[p, 3])] * 3
        elif chart == "tilt":
            out += [REFERENCE_SCALE["angle"]] * 2 + [REFERENCE_SCALE["length"]]
    return np.asarray(out, dtype=float)


# ----------------------------------------------------------------------------- selection


def _gains(m: jax.Array, g: jax.Array, criterion: str) -> jax.Array:
    """For every candidate's rows G_i (n, r, b), how much adding them to the information
    matrix ``m`` improves the criterion (larger is better), by low-rank updates:
    D: log det(I + G_i M^-1 G_i^T); A: trace(M^-1) - trace((M + G_i^T G_i)^-1)
    = trace((I + G_i M^-1 G_i^T)^-1 G_i M^-2 G_i^T) (Sherman-Morrison-Woodbury)."""
    chol = jax.scipy.linalg.cho_factor(m, lower=True)
    b = m.shape[0]
    # N_i = G_i M^-1, shape (n, r, b): one solve for all candidates' rows.
    n_mat = jax.scipy.linalg.cho_solve(chol, g.reshape(-1, b).T).T.reshape(g.shape)
    h = jnp.einsum("nrb,nsb->nrs", n_mat, g)
    eye = jnp.eye(g.shape[1], dtype=g.dtype)
    if criterion == "D":
        return jnp.linalg.slogdet(eye + h)[1]
    q = jnp.einsum("nrb,nsb->nrs", n_mat, n_mat)
    return jnp.trace(jnp.linalg.solve(eye + h, q), axis1=1, axis2=2)


@partial(jax.jit, static_argnames=("k", "criterion", "sweeps"))
def _select(g, labels, quota, k: int, criterion: str, sweeps: int, ridge):
    """Greedy selection of ``k`` of the candidates (rows ``g``: (n, r, b)), ``quota[p]`` of
    them with label p, then ``sweeps`` exchange sweeps over the chosen ones (a chosen
    configuration is swapped for the best candidate of its label when that improves the
    criterion). ``ridge`` I regularises the information matrix while it is singular (the
    first b / r picks). Returns the chosen indices (k,) and the number of swaps made."""
    n, _, b = g.shape
    base = ridge * jnp.eye(b, dtype=g.dtype)

    def info(rows):  # G^T G of one candidate's rows (r, b), or of several (k, r, b)
        return jnp.einsum("...rb,...rc->bc", rows, rows)

    def greedy(i, carry):
        chosen, taken, counts, m = carry
        allowed = (~taken) & (counts[labels] < quota[labels])
        score = jnp.where(allowed, _gains(m, g, criterion), -jnp.inf)
        pick = jnp.argmax(score).astype(jnp.int32)
        return (
            chosen.at[i].set(pick),
            taken.at[pick].set(True),
            counts.at[labels[pick]].add(jnp.int32(1)),
            m + info(g[pick]),
        )

    chosen = jnp.zeros(k, dtype=jnp.int32)
    taken = jnp.zeros(n, dtype=bool)
    counts = jnp.zeros(quota.shape[0], dtype=jnp.int32)
    chosen, taken, _, m = jax.lax.fori_loop(0, k, greedy, (chosen, taken, counts, base))

    def exchange(step, carry):
        chosen, taken, m, swaps = carry
        slot = step % k
        current = chosen[slot]
        # Recomputed from the chosen set rather than downdated: no drift over many swaps.
        without = base + info(g[chosen]) - info(g[current])
        allowed = ((~taken) | (jnp.arange(n) == current)) & (labels == labels[current])
        score = jnp.where(allowed, _gains(without, g, criterion), -jnp.inf)
        pick = jnp.argmax(score).astype(jnp.int32)
        gain_now = score[current]
        swap = score[pick] > gain_now + 1e-12 * jnp.abs(gain_now)
        pick = jnp.where(swap, pick, current)
        taken = taken.at[current].set(False).at[pick].set(True)
        return (
            chosen.at[slot].set(pick),
            taken,
            without + info(g[pick]),
            swaps + swap.astype(jnp.int32),
        )

    chosen, _, _, swaps = jax.lax.fori_loop(
        0, sweeps * k, exchange, (chosen, taken, m, jnp.zeros((), jnp.int32))
    )
    return chosen, swaps


# ----------------------------------------------------------------------------- refinement


def _plane_gap(structure, params, q, normals, offsets, tools):
    """Per configuration the gap c = n . P(q) - d to its plane and its gradient dc/dq
    (N, n_joints), for the robot ``params``; elementwise over the batch."""
    n = normals.T
    p, columns = _point_jacobian(structure, params, q, tools)
    c = n[0] * p[0] + n[1] * p[1] + n[2] * p[2] - offsets
    g = jnp.stack([n[0] * col[0] + n[1] * col[1] + n[2] * col[2] for col in columns], -1)
    return c, g


def _tangent(v, a):
    """Rows of ``v`` without their component along the rows of ``a`` (the constraint's
    normal in joint space): moves that keep each touch on its plane to first order."""
    a2 = jnp.sum(a * a, axis=-1, keepdims=True)
    return v - jnp.sum(v * a, axis=-1, keepdims=True) / jnp.where(a2 > 1e-24, a2, 1.0) * a


def _into_range(q, low, high, periodic):
    """Readings moved into the limits: clipped, except ``periodic`` joints (revolute, a range
    of a full turn or more, no gain), which turn by whole turns into [low, low + 2 pi)."""
    wrapped = low + jnp.mod(q - low, 2.0 * jnp.pi)
    return jnp.where(periodic, wrapped, jnp.clip(q, low, high))


def _periodic(robot: Robot) -> np.ndarray:
    """Joints whose readings may turn freely: a reading and the same plus 2 pi are the same
    pose within the range (revolute, range >= 2 pi, no gain error making q itself count)."""
    low, high = robot.joint_bounds()
    full = high - low >= 2.0 * np.pi - 1e-12
    return (
        np.asarray(robot.structure.revolute_mask, dtype=bool) & full & (not robot.structure.gains)
    )


def _onto_planes(structure, params, q, normals, offsets, bounds, tools, steps: int):
    """Newton steps q <- q - c(q) g / |g|^2 (c = n . P(q) - d, g = dc/dq) onto each
    configuration's plane for the robot ``params``, within the limits ``bounds`` = (low,
    high, periodic): a joint at a limit whose step would cross it is held there (its entry
    of g zeroed), and every step is brought back into range (`_into_range`). Returns the
    readings and the remaining gaps (m)."""
    low, high, periodic = bounds

    def step(q, _):
        c, g = _plane_gap(structure, params, q, normals, offsets, tools)
        push = -c[:, None] * g
        blocked = ~periodic & (((q <= low) & (push < 0)) | ((q >= high) & (push > 0)))
        g = jnp.where(blocked, 0.0, g)
        g2 = jnp.sum(g * g, axis=-1)
        move = (c / jnp.where(g2 > 1e-24, g2, 1.0))[:, None] * g
        return _into_range(q - jnp.where(g2[:, None] > 1e-24, move, 0.0), low, high, periodic), None

    q, _ = jax.lax.scan(step, q, None, length=steps)
    return q, _plane_gap(structure, params, q, normals, offsets, tools)[0]


@dataclasses.dataclass(frozen=True)
class _Setting:
    """What a refinement step needs besides the readings (a pytree: arrays are traced)."""

    problem: Problem
    x: jax.Array
    scale: jax.Array
    low: jax.Array
    high: jax.Array
    periodic: jax.Array  # per joint (see `_periodic`)
    step_size: jax.Array  # per joint: a fraction of its range
    normals: jax.Array  # per configuration, its plane (planar methods), else (k, 0)
    offsets: jax.Array
    tools: jax.Array
    bound: float = 0.0  # the A finish: the requested criterion's loss may not pass this


jax.tree_util.register_dataclass(
    _Setting,
    data_fields=[f.name for f in dataclasses.fields(_Setting)],
    meta_fields=[],
)


def _w_of(setting: _Setting, q, kept):
    return scaled_observation_matrix(
        with_joints(setting.problem, q), setting.x, kept, setting.scale
    )


def _stage_loss(w, criterion, bound):
    """The loss a refinement minimises: a criterion's (`criterion_loss`), or for the A
    finish, ``("A", c)``, log A plus a stiff penalty once c's loss passes ``bound``."""
    if isinstance(criterion, str):
        return criterion_loss(w, criterion)
    return criterion_loss(w, "A") + _PENALTY * _excess(w, criterion, bound) ** 2


def _excess(w, criterion, bound):
    """How far the A finish's kept criterion is past its bound (0: within; plain: 0)."""
    if isinstance(criterion, str):
        return jnp.zeros((), w.dtype)
    return jnp.maximum(criterion_loss(w, criterion[1]) - bound, 0.0)


def _loss_of(setting: _Setting, q, kept, criterion):
    return _stage_loss(_w_of(setting, q, kept), criterion, setting.bound)


def _loss_and_gradient(setting: _Setting, q, kept, criterion):
    """The loss and its gradient in the readings, forward over forward: configuration i's
    rows depend on its own readings only, so one tangent per joint (that joint moved in every
    configuration at once) gives every dW_i / dq_ij, and the chain rule closes with dL / dW
    from the small reverse pass through the QR. Measured on the PUMA 560 (40 plane touches):
    the gradient of reverse-over-forward `jax.grad` to 1e-16, at half its compile time."""
    n_configs, n_joints = q.shape
    w = _w_of(setting, q, kept)
    loss, pullback = jax.vjp(lambda w: _stage_loss(w, criterion, setting.bound), w)
    (dl_dw,) = pullback(jnp.ones_like(loss))
    # Only readings within the finish's bound count as the best seen (not a penalised
    # point just past it).
    loss = jnp.where(_excess(w, criterion, setting.bound) > 0, jnp.inf, loss)
    directions = jnp.broadcast_to(
        jnp.eye(n_joints, dtype=q.dtype)[:, None, :], (n_joints,) + q.shape
    )
    dw = jax.vmap(lambda e: jax.jvp(lambda v: _w_of(setting, v, kept), (q,), (e,))[1])(directions)
    grad = jnp.sum((dl_dw[None] * dw).reshape(n_joints, n_configs, -1), axis=-1)
    return loss, grad.T


@partial(jax.jit, static_argnames=("kept", "criterion", "planar", "n_steps"))
def _refine_chunk(setting: _Setting, carry, total, kept, criterion, planar, n_steps):
    """``n_steps`` Adam steps on the readings (a `lax.scan`); ``carry`` = (readings, Adam
    state, step counter, best readings, best loss). The step size decays along a cosine over
    ``total`` steps (large moves first, fine ones last)."""
    optimiser = optax.scale_by_adam()
    structure = setting.problem.structure
    params = setting.x[setting.problem.n_unknowns :]

    def body(carry, _):
        q, state, t, best_q, best_loss = carry
        loss, grad = _loss_and_gradient(setting, q, kept, criterion)
        improved = jnp.isfinite(loss) & (loss < best_loss)
        best_q = jnp.where(improved, q, best_q)
        best_loss = jnp.where(improved, loss, best_loss)
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
        if planar:
            # Adam's per-joint scaling of a gradient that leaves the plane need not descend
            # once projected back; along the tangent space it does (to first order).
            _, normal = _plane_gap(
                structure, params, q, setting.normals, setting.offsets, setting.tools
            )
            grad = _tangent(grad, normal)
        updates, state = optimiser.update(grad, state)
        if planar:
            updates = _tangent(updates, normal)
        fraction = jnp.minimum(t / total, 1.0)
        size = 0.05 + 0.95 * 0.5 * (1.0 + jnp.cos(jnp.pi * fraction))
        active = t < total
        moved = _into_range(
            q - size * setting.step_size * updates, setting.low, setting.high, setting.periodic
        )
        if planar:
            moved, gap = _onto_planes(
                structure, params, moved, setting.normals, setting.offsets,
                (setting.low, setting.high, setting.periodic), setting.tools, _STEP_NEWTON,
            )  # fmt: skip
            ok = jnp.abs(gap) <= PLANE_TOL
        else:
            ok = jnp.ones(q.shape[0], dtype=bool)
        ok = ok & jnp.all(jnp.isfinite(moved), axis=-1) & active
        q = jnp.where(ok[:, None], moved, q)
        return (q, state, t + 1, best_q, best_loss), (loss, jnp.mean(ok))

    carry, (losses, accepted) = jax.lax.scan(body, carry, None, length=n_steps)
    return carry, losses, accepted


@partial(jax.jit, static_argnums=0, static_argnames="steps")
def _projection(structure, params, q, normals, offsets, bounds, tools, steps):
    """`_onto_planes` as one compiled call (candidate touches, and the final pull)."""
    return _onto_planes(structure, params, q, normals, offsets, bounds, tools, steps)


# ----------------------------------------------------------------------------- design


DEFAULT_CRITERION = "A"
DEFAULT_STEPS = 300
# Candidates per designed configuration by default, and the least pool.
CANDIDATES_PER_CONFIG = 25
MIN_CANDIDATES = 500
_MAX_ROUNDS = 20  # rounds of random starts before a plane is declared out of reach


@dataclasses.dataclass(frozen=True)
class Design:
    """A designed set of measurement configurations and how it scores.

    Attributes:
        method: the method name; criterion: the criterion optimised ("D", "A", "E", "O4").
        joints: the designed readings (K, n_joints), radians / metres.
        plane_ids: per configuration its plane id (planar methods), else None.
        planes: id -> `Plane` (planar methods).
        value: the criterion of the design; pool_value: after the selection stage;
            random_value: the median over `RANDOM_DRAWS` draws of K random configurations
            satisfying the same constraint.
        scores: per criterion name, its {"design", "selection", "random"} values.
        trace_covariance: A (the trace of the scaled covariance per unit noise) of the design
            and the medians for K, 2K and 3K random configurations ("design", "random_1x",
            "random_2x", "random_3x"), and "equivalent_random": the multiple of K random
            configurations with the design's A (interpolated in log-log between 1x and 3x,
            extrapolated beyond).
        identifiable: the identifiable parameters the criterion is taken over; scale: their
            expected errors (the column scaling).
        n_candidates, swaps (exchange swaps), n_iterations (gradient steps), max_gap (the
            largest distance of a touch to its plane for the nominal robot, m; None off the
            plane methods), seconds: {"candidates", "selection", "refinement", "total"}.
        a_finish: for D, E and O4 designs, the A finish: {"efficiency", "accepted",
            "value_before", "trace_covariance_before"} (None when it did not run).
    """

    method: str
    criterion: str
    joints: np.ndarray
    plane_ids: np.ndarray | None
    planes: dict
    value: float
    pool_value: float
    random_value: float
    scores: dict
    trace_covariance: dict
    identifiable: tuple[str, ...]
    scale: dict
    n_candidates: int
    swaps: int
    n_iterations: int
    max_gap: float | None
    seconds: dict
    a_finish: dict | None = None

    @property
    def n_configs(self) -> int:
        return self.joints.shape[0]

    def to_json(self) -> dict:
        return {
            "method": self.method,
            "criterion": self.criterion,
            "sense": SENSE[self.criterion],
            "definition": DESCRIPTION[self.criterion],
            "value": self.value,
            "pool_value": self.pool_value,
            "random_value": self.random_value,
            "n_configs": self.n_configs,
            "n_candidates": self.n_candidates,
            "exchange_swaps": self.swaps,
            "n_iterations": self.n_iterations,
            "scores": self.scores,
            "trace_covariance": self.trace_covariance,
            "random_draws": RANDOM_DRAWS,
            "identifiable": list(self.identifiable),
            "scale": self.scale,
            "max_plane_gap": self.max_gap,
            "planes": [p.to_json(i, True) for i, p in sorted(self.planes.items())],
            "seconds": self.seconds,
            "a_finish": self.a_finish,
        }


def host_value(w_scaled, criterion: str) -> float:
    """`criterion_value` in NumPy from the singular values (host-side scores of many
    matrices of different shapes, which in JAX would compile once per shape)."""
    singular = np.linalg.svd(np.asarray(w_scaled, dtype=np.float64), compute_uv=False)
    if singular.size == 0 or singular[-1] <= 0:
        return {"D": -math.inf, "A": math.inf, "E": 0.0, "O4": 0.0}[criterion]
    if criterion == "D":
        return float(2.0 * np.sum(np.log(singular)))
    if criterion == "A":
        return float(np.sum(singular**-2.0))
    if criterion == "E":
        return float(singular[-1])
    return float(singular[-1] ** 2 / singular[0])


def _batch_size(n: int) -> int:
    """Random starts per round: a power of two (one compiled shape for similar requests)
    with room for the ~20-40% of starts that leave the limits before touching."""
    return max(1024, 1 << int(math.ceil(math.log2(1.6 * n))))


def _touches(robot: Robot, planes: np.ndarray, n: int, rng, batch: int):
    """``n`` random configurations touching the planes in turn (plane index ``i % P`` for
    configuration i), for the nominal robot, within the limits: uniform random starts
    pulled onto their plane by `_onto_planes` (one compiled shape, ``batch`` starts a
    round). Raises ValueError when the plane is out of reach."""
    low, high = robot.joint_bounds()
    n_planes = planes.shape[0]
    wanted = np.arange(n) % n_planes
    need = np.bincount(wanted, minlength=n_planes)
    found = [[] for _ in range(n_planes)]
    labels = np.arange(batch) % n_planes
    normals, offsets = jnp.asarray(planes[labels, :3]), jnp.asarray(planes[labels, 3])
    bounds = (jnp.asarray(low), jnp.asarray(high), jnp.asarray(_periodic(robot)))
    tools = jnp.zeros(batch, dtype=jnp.int32)
    span = high - low
    for _ in range(_MAX_ROUNDS):
        start = rng.uniform(low + 0.02 * span, high - 0.02 * span, size=(batch, robot.n_joints))
        q, gap = _projection(
            robot.structure,
            robot.params,
            jnp.asarray(start),
            normals,
            offsets,
            bounds,
            tools,
            steps=_FINAL_NEWTON,
        )
        q, gap = np.asarray(q), np.abs(np.asarray(gap))
        good = (gap <= 1e-12) & np.all(np.isfinite(q), axis=1)
        for p in range(n_planes):
            if len(found[p]) < need[p]:
                found[p].extend(q[good & (labels == p)][: need[p] - len(found[p])])
        if all(len(found[p]) >= need[p] for p in range(n_planes)):
            break
    else:
        short = [p for p in range(n_planes) if len(found[p]) < need[p]]
        raise ValueError(
            f"plane out of reach: only {len(found[short[0]])} of {need[short[0]]} random "
            "starts put the terminal point on the plane within the joint ranges; give a "
            "plane the robot reaches"
        )
    out = np.empty((n, robot.n_joints))
    for p in range(n_planes):
        out[wanted == p] = np.asarray(found[p][: need[p]])
    return out, wanted


def _random_multiple(a_design: float, a_random: dict) -> float:
    """The multiple m of K random configurations whose A equals the design's, by log-log
    interpolation through the medians at 1x, 2x and 3x (A ~ c m^-p)."""
    ms = np.array([1.0, 2.0, 3.0])
    values = np.array([a_random[f"random_{int(m)}x"] for m in ms])
    if not (np.all(np.isfinite(values)) and np.all(values > 0) and a_design > 0):
        return float("nan")
    slope, intercept = np.polyfit(np.log(ms), np.log(values), 1)
    return float(np.exp((math.log(a_design) - intercept) / slope))


def _term_at(template: Term, joints, labels) -> Term:
    """The method's template term at the configurations ``joints`` (plane / point labels
    ``labels``), unit weights, the first tool: the pool's and the design's terms."""
    n = len(joints)
    return dataclasses.replace(
        template,
        joints=device_array(joints),
        targets=device_array(np.zeros((n, template.targets.shape[1]))),
        labels=device_array(labels, dtype=np.int32),
        weight=device_array(np.ones(n)),
        tools=device_array(np.zeros(n, dtype=np.int32)),
    )


def design(
    robot: Robot,
    method: str,
    n_configs: int,
    context: Context | None = None,
    criterion: str = DEFAULT_CRITERION,
    n_candidates: int | None = None,
    seed: int = 0,
    steps: int = DEFAULT_STEPS,
    sweeps: int = 4,
    prior: PriorSpec | None = None,
    step_size: float = 0.02,
    a_finish: bool = True,
    quiet: bool = True,
) -> Design:
    """Design ``n_configs`` measurement configurations for ``method`` on the nominal
    ``robot`` (the stages are in the module docstring).

    Args:
        robot: the nominal robot; its joint ranges (``qmin``/``qmax``, or the defaults) are
            the limits.
        method: "position", "pose", "plane-known" or "plane-unknown".
        n_configs: K, the configurations to design.
        context: the planes (plane methods: required, the approximate plane for
            plane-unknown; several planes share the K touches evenly).
        criterion: "A" (default: the trace of the covariance, what a calibration's
            precision is), "D", "E", "O4", or "V" (the mean prediction variance at random
            configurations satisfying the constraint: the expected held-out error).
        n_candidates: the random pool (default max(500, 25 K)).
        seed: seeds the pool and the random baseline.
        steps: gradient steps (0: selection only).
        sweeps: exchange sweeps after the greedy pick.
        prior: expected parameter errors for the column scaling (merged over the robot
            file's ``[prior]``); default `REFERENCE_SCALE`.
        step_size: the largest gradient move per step, as a fraction of each joint's range.
        a_finish: for D, E and O4, finish by lowering the trace of the covariance (A) while
            keeping `FINISH_EFFICIENCY` of the criterion reached and at least the selection
            stage's value (False: the criterion alone).
        quiet: no progress bar (it shows only on a terminal anyway).
    Raises:
        ValueError: an unsupported method, a missing or unreachable plane, too few
            configurations for the identifiable parameters, or a bad setting.
    """
    from ._identifiability import identify_base_parameters
    from ._observation import observation_matrix

    require_x64("design")
    if criterion not in DESIGN_CRITERIA:
        raise ValueError(
            f"unknown design criterion {criterion!r}; use one of {', '.join(DESIGN_CRITERIA)}"
        )
    spec = get_method(method)
    if spec.name not in DESIGN_METHODS:
        raise ValueError(
            f"design supports the methods {', '.join(DESIGN_METHODS)}, not {method!r} (its "
            "rows are not independent per configuration)"
        )
    context = context or Context()
    if spec.planar and not context.planes:
        raise ValueError(
            f"{method} needs the plane the robot will touch: give --plane a,b,c "
            "(the approximate plane for plane-unknown)"
        )
    if isinstance(n_configs, bool) or not isinstance(n_configs, int | np.integer):
        raise ValueError(f"the number of configurations must be an integer, not {n_configs!r}")
    if n_configs < 1:
        raise ValueError(f"the number of configurations must be positive, not {n_configs}")
    if steps < 0 or sweeps < 0:
        raise ValueError("steps and sweeps must not be negative")
    if not (math.isfinite(step_size) and 0 < step_size <= 0.5):
        raise ValueError(f"step_size {step_size} must be in (0, 0.5] (a fraction of a range)")
    k = int(n_configs)
    n_pool = max(MIN_CANDIDATES, CANDIDATES_PER_CONFIG * k)
    if n_candidates is not None:
        n_pool = int(n_candidates)
    if n_pool <= k:
        raise ValueError(f"the candidate pool ({n_pool}) must be larger than the design ({k})")
    started = time.perf_counter()
    rng = np.random.default_rng(seed)
    template = spec.template_term(robot, context, rng)
    rows = template.rows_per_config
    planar = spec.planar
    plane_rows = np.asarray(template.planes)

    # One draw for the pool and the random baseline (RANDOM_DRAWS sets each of K, 2K and 3K
    # configurations), one W for all of them; the rank analysis (eq. 5) runs on the pool's
    # rows, which satisfy the constraint: the structural set of `jaxcal identifiable`.
    n_random = RANDOM_DRAWS * 6 * k
    n_all = n_pool + n_random
    batch = _batch_size(n_all)
    if planar:
        joints, labels_all = _touches(robot, plane_rows, n_all, rng, batch)
    else:
        from ._sampling import random_joints

        joints, labels_all = random_joints(robot, n_all, rng), np.zeros(n_all, dtype=int)
    everything = _term_at(template, joints, labels_all)
    problem_all = Problem(robot.structure, (everything,))
    x0 = problem_all.initial_vector(robot)
    w_all = np.asarray(observation_matrix(problem_all, x0))
    names = problem_all.parameter_names
    identifiability = identify_base_parameters(w_all[: n_pool * rows], names)
    kept = tuple(int(i) for i in np.flatnonzero(identifiability.kept_mask))
    b = len(kept)
    if k * rows < b:
        raise ValueError(
            f"too few configurations: {method} identifies {b} parameters from {rows} row(s) "
            f"per configuration; design at least {math.ceil(b / rows)} configurations"
        )
    scale = parameter_scale(problem_all, kept, prior, robot)
    g_all = (w_all[:, list(kept)] * scale).reshape(n_all, rows, b)
    g, labels = g_all[:n_pool], labels_all[:n_pool]
    # V: A in prediction coordinates, M_r from the pool (random, constraint-satisfying).
    transform = prediction_transform(np.einsum("nrb,nrc->bc", g, g) / n_pool)
    inner = "A" if criterion == "V" else criterion
    g_opt = g @ transform if criterion == "V" else g
    t_pool = time.perf_counter()

    n_labels = template.n_labels
    quota = np.array([k // n_labels + (p < k % n_labels) for p in range(n_labels)], np.int32)
    pick_criterion = "A" if inner == "A" else "D"
    ridge = 1e-6 * float(np.einsum("nrb,nrb->", g_opt, g_opt)) / (n_pool * b)
    chosen, swaps = _select(
        device_array(g_opt), device_array(labels, dtype=np.int32), device_array(quota), k,
        pick_criterion, sweeps, ridge,
    )  # fmt: skip
    chosen = np.asarray(chosen)
    chosen = chosen[np.lexsort((chosen, labels[chosen]))]  # by plane, then pool order
    t_select = time.perf_counter()

    q0 = joints[chosen]
    design_labels = labels[chosen]
    low, high = robot.joint_bounds()
    term0 = _term_at(template, q0, design_labels)
    setting = _Setting(
        problem=Problem(robot.structure, (term0,)),
        x=device_array(x0),
        scale=device_array(np.diag(scale) @ transform if criterion == "V" else scale),
        low=device_array(low),
        high=device_array(high),
        periodic=device_array(_periodic(robot)),
        step_size=device_array(step_size * (high - low)),
        normals=device_array(plane_rows[design_labels, :3] if planar else np.zeros((k, 3))),
        offsets=device_array(plane_rows[design_labels, 3] if planar else np.zeros(k)),
        tools=device_array(np.zeros(k, dtype=np.int32)),
    )
    label = f"design {method} ({criterion})"
    refined = _refine(setting, q0, steps, kept, inner, planar, label, quiet)
    if planar:
        refined = _pull_onto_planes(robot, refined, q0, setting, batch)

    # Scores on the host, W from the pool's compiled program (the design in its first rows).
    def rows_at(q):
        return _design_rows(problem_all, everything, q, design_labels, x0, kept, rows) * scale

    def score(w, name):
        return host_value(w @ transform, "A") if name == "V" else host_value(w, name)

    w_design, w_pool = rows_at(refined), g[chosen].reshape(-1, b)
    loss_refined, selected = score(w_design, criterion), score(w_pool, criterion)
    if not better(loss_refined, selected, criterion) and loss_refined != selected:
        refined, w_design = q0, w_pool  # never worse than the selection
    finish = None
    if a_finish and criterion in ("D", "E", "O4") and steps:
        # The A finish: a D-, E- or O4-optimal set can leave a few parameters poorly
        # determined (it trades them for the volume or the worst direction); lower the trace
        # of the covariance while keeping FINISH_EFFICIENCY of the criterion reached.
        # ... and never below the selection stage's value (the classical baseline).
        reached = float(criterion_loss(jnp.asarray(w_design), criterion))
        selection = float(criterion_loss(jnp.asarray(w_pool), criterion))
        bound = min(reached - math.log(FINISH_EFFICIENCY), max(selection, reached))
        polish = dataclasses.replace(setting, bound=bound)
        label = f"design {method} (A finish)"
        q_finish = _refine(polish, refined, steps, kept, ("A", criterion), planar, label, quiet)
        if planar:
            q_finish = _pull_onto_planes(robot, q_finish, refined, setting, batch)
        w_finish = rows_at(q_finish)
        kept_loss = float(criterion_loss(jnp.asarray(w_finish), criterion))
        accepted = kept_loss <= bound + 1e-9 and host_value(w_finish, "A") < host_value(
            w_design, "A"
        )
        finish = {
            "efficiency": FINISH_EFFICIENCY,
            "accepted": bool(accepted),
            "value_before": score(w_design, criterion),
            "trace_covariance_before": host_value(w_design, "A"),
        }
        if accepted:
            refined, w_design = q_finish, w_finish
    max_gap = _max_gap(robot, setting, refined) if planar else None
    t_refine = time.perf_counter()

    random_sets = {m: [] for m in (1, 2, 3)}
    offset = n_pool
    for _ in range(RANDOM_DRAWS):
        for m in (1, 2, 3):
            random_sets[m].append(g_all[offset : offset + m * k].reshape(-1, b))
            offset += m * k
    scores = {
        name: {
            "design": score(w_design, name),
            "selection": score(w_pool, name),
            "random": float(np.median([score(w, name) for w in random_sets[1]])),
        }
        for name in DESIGN_CRITERIA
    }
    trace = {"design": scores["A"]["design"]}
    for m in (1, 2, 3):
        trace[f"random_{m}x"] = float(np.median([host_value(w, "A") for w in random_sets[m]]))
    trace["equivalent_random"] = _random_multiple(trace["design"], trace)
    ids = np.asarray(template.label_ids)[design_labels] if planar else None
    planes = {int(i): Plane.coerce(p) for i, p in context.planes.items()} if planar else {}
    return Design(
        method=spec.name,
        criterion=criterion,
        joints=np.asarray(refined),
        plane_ids=ids,
        planes=planes,
        value=scores[criterion]["design"],
        pool_value=scores[criterion]["selection"],
        random_value=scores[criterion]["random"],
        scores=scores,
        trace_covariance=trace,
        identifiable=tuple(names[i] for i in kept),
        scale={names[i]: float(s) for i, s in zip(kept, scale, strict=True)},
        n_candidates=n_pool,
        swaps=int(swaps),
        n_iterations=steps,
        max_gap=max_gap,
        a_finish=finish,
        seconds={
            "candidates": t_pool - started,
            "selection": t_select - t_pool,
            "refinement": t_refine - t_select,
            "total": time.perf_counter() - started,
        },
    )


def _refine(setting: _Setting, q0, steps: int, kept, criterion, planar: bool, label, quiet):
    """``steps`` gradient steps from ``q0`` (`_refine_chunk` in chunks, a progress bar
    between them); the best feasible readings seen, within the limits."""
    from ._progress import progress

    q = jnp.asarray(q0)
    carry = (
        q,
        optax.scale_by_adam().init(q),
        jnp.zeros((), jnp.float64),
        q,
        jnp.full((), jnp.inf, jnp.float64),
    )
    done = 0
    with progress(steps, label, quiet, unit="steps") as bar:
        while done < steps:
            # Always _CHUNK steps (one compiled program); steps past ``steps`` do not move.
            carry, _, _ = _refine_chunk(
                setting, carry, float(steps), kept, criterion, planar, _CHUNK
            )
            n = min(_CHUNK, steps - done)
            done += n
            bar.update(n)
    best = np.asarray(carry[3]) if steps else np.asarray(q0)
    return np.clip(best, np.asarray(setting.low), np.asarray(setting.high))


def _design_rows(problem_all, everything, q, design_labels, x0, kept, rows):
    """W over the kept columns at the designed readings ``q`` (K rows first), from the
    compiled W of the candidate set: the design replaces the first K candidates."""
    from ._observation import observation_matrix

    k = q.shape[0]
    joints = np.asarray(everything.joints).copy()
    labels = np.asarray(everything.labels).copy()
    joints[:k], labels[:k] = q, design_labels
    term = dataclasses.replace(
        everything, joints=jnp.asarray(joints), labels=jnp.asarray(labels, dtype=jnp.int32)
    )
    w = np.asarray(observation_matrix(problem_all.with_terms((term,)), x0))
    return w[: k * rows][:, list(kept)]


def _max_gap(robot: Robot, setting: _Setting, q) -> float:
    """The largest distance of the nominal terminal points at ``q`` to their planes (m)."""
    from ._sampling import terminal_points

    p = terminal_points(robot, q)
    gap = np.sum(np.asarray(setting.normals) * p, axis=1) - np.asarray(setting.offsets)
    return float(np.max(np.abs(gap)))


def _pull_onto_planes(robot: Robot, q, fallback, setting: _Setting, batch: int):
    """The refined readings pulled exactly onto their planes (the candidates' compiled
    projection: the K rows padded to its batch); a configuration that does not land on its
    plane within the limits goes back to its selected start, which does."""
    k = q.shape[0]
    pad = np.resize(np.arange(k), batch)
    q_new, gap = _projection(
        robot.structure, robot.params, jnp.asarray(q[pad]),
        jnp.asarray(np.asarray(setting.normals)[pad]),
        jnp.asarray(np.asarray(setting.offsets)[pad]),
        (setting.low, setting.high, setting.periodic), jnp.zeros(batch, dtype=jnp.int32),
        steps=_FINAL_NEWTON,
    )  # fmt: skip
    q_new, gap = np.array(q_new)[:k], np.abs(np.asarray(gap))[:k]
    low, high = np.asarray(setting.low), np.asarray(setting.high)
    bad = ~((gap <= PLANE_TOL) & np.all((q_new >= low) & (q_new <= high), axis=1))
    q_new[bad] = np.asarray(fallback)[bad]
    return q_new
