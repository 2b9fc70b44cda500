"""Held-out validation (INTERFACE.md section 10): how well a given robot explains data it was
not fitted to.

Residuals on the training data reward a collapsed robot (a plane fit or a point fit can shrink
the whole arm and still pass through the touches), so every calibration is judged here on
something else: configurations kept out of the fit (`split_holdout`), another position of a
calibration artefact, another kind of measurement, a known length.

`validate` fits nothing of the robot: position rows are compared with the measured points,
known planes with their touches; the method's own unknowns (a plane not given, the points of
the point method, a distance anchor) are the only things fitted, with the robot held fixed.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ._host import device_array, with_entries
from ._measurements import (
    PLANE,
    POINT,
    Term,
    configuration_sizes,
    points_and_means,
    terminal_points,
)
from ._outliers import (
    configuration_size,
    filed_under_another_point,
    outliers_among_all,
    sizes_about_medians,
)
from ._planes import chart_unknown_names, chart_unknowns, tls_plane
from ._problem import Problem, solve_base
from ._robot import Robot
from ._runtime import QUICK_COMPILE, require_x64
from ._solvers import STATUS_NAMES, SolverOptions


@partial(jax.jit, compiler_options=QUICK_COMPILE)
def _fit_unknowns(problem: Problem, x0):
    kept = tuple(range(problem.n_unknowns))
    return solve_base(problem.restrict(kept, x0), SolverOptions(max_iterations=100), "lm")


@partial(jax.jit, compiler_options=QUICK_COMPILE)
def _planes_by_tls(problem: Problem, x0):
    """The unknown planes that best fit the terminal points with the robot held fixed, in
    closed form: for distance rows n . P - d the least-squares plane is each plane's weighted
    total-least-squares plane (`tls_plane`), written in its chart (`chart_unknowns`). What
    `_fit_unknowns` converges to, without compiling a solve (~1.5 s of a cold
    ``--holdout``)."""
    unknowns, params = problem.split(x0)
    values = []
    for term, u in zip(problem.terms, unknowns, strict=True):
        if term.method != PLANE:
            values.append(u)
            continue
        points = jnp.stack(terminal_points(problem.structure, params, term), axis=-1)
        for p, chart in enumerate(term.charts):
            if not chart_unknown_names(0, chart):
                continue
            on_p = jnp.where(term.labels == p, term.weight, 0.0)
            normal, offset = tls_plane(points, on_p, term.planes[p, :3])
            values.append(chart_unknowns(term.planes[p], chart, normal, offset))
    return jnp.concatenate(values)


def _closed_form_applies(problem: Problem) -> bool:
    """Whether every unknown is a plane with at least three touches (`_planes_by_tls`)."""
    for term in problem.terms:
        if term.n_unknowns and term.method != PLANE:
            return False
        if term.method == PLANE:
            counts = np.bincount(np.asarray(term.labels), minlength=term.n_labels)
            if np.any(counts < 3):
                return False
    return True


@partial(jax.jit, compiler_options=QUICK_COMPILE)
def _sizes(problem: Problem, x):
    unknowns, params = problem.split(x)
    return [
        configuration_sizes(problem.structure, params, u, term)
        for term, u in zip(problem.terms, unknowns, strict=True)
    ]


def summary(sizes: np.ndarray) -> dict:
    """mean, rms, median, p95, max of per-configuration residual sizes."""
    sizes = np.asarray(sizes, dtype=np.float64)
    if sizes.size == 0:
        return {"mean": None, "rms": None, "median": None, "p95": None, "max": None}
    return {
        "mean": float(np.mean(sizes)),
        "rms": float(np.sqrt(np.mean(sizes**2))),
        "median": float(np.median(sizes)),
        "p95": float(np.percentile(sizes, 95)),
        "max": float(np.max(sizes)),
    }


def validate(robot: Robot, terms, unknowns=None, method: str | None = None) -> dict:
    """Per-configuration residual sizes of ``robot`` on ``terms`` and their summary.

    Args:
        robot: the robot to judge (nothing of it is fitted).
        terms: data terms (`position_term`, `plane_term`, ...).
        unknowns: per term the values of its unknowns (planes, anchor), e.g. those a
            calibration identified; default: fitted here with the robot held fixed.
    Returns:
        ``method``, ``n_configs``, ``mean``, ``rms``, ``median``, ``p95``, ``max`` (metres;
        for pose the position part, with ``orientation_rms`` etc. in radians), ``sizes`` (per
        configuration), ``by_tool`` with several tools, ``point_distances`` (distance between
        the fitted points of each known pair), ``planes`` (the planes used), ``outliers``
        (the configurations beyond the gross-outlier bound at this robot, about each point's
        median for point data: named, still counted in the figures), and ``fit_status`` when
        unknowns were fitted.
    """
    require_x64("validate")
    if isinstance(terms, Term):
        terms = (terms,)
    problem = Problem(robot.structure, tuple(terms))
    x0 = problem.initial_vector(robot)
    fit_status = None
    if unknowns is not None:
        given = [np.asarray(u, dtype=np.float64) for u in unknowns]
        head = np.concatenate(given) if given else np.zeros(0)
        x0 = device_array(np.concatenate([head, np.asarray(robot.params)]))
    elif problem.n_unknowns and _closed_form_applies(problem):
        x0 = with_entries(x0, np.arange(problem.n_unknowns), _planes_by_tls(problem, x0))
        fit_status = "converged"  # the exact minimiser, in closed form
    elif problem.n_unknowns:
        solution = _fit_unknowns(problem, x0)
        x0 = with_entries(x0, np.arange(problem.n_unknowns), solution.x)
        fit_status = STATUS_NAMES[int(solution.status)]
    sizes = jax.device_get(_sizes(problem, x0))
    position = np.concatenate([np.asarray(s) for s, _ in sizes])
    doc = {"method": method, "n_configs": int(position.size), **summary(position)}
    rotations = [np.asarray(r) for _, r in sizes if r is not None]
    if rotations:
        rot = summary(np.concatenate(rotations))
        doc.update({f"orientation_{k}": v for k, v in rot.items()})
    names = robot.structure.tool_names
    tools = np.concatenate([np.asarray(t.tools) for t in problem.terms])
    if len(names) > 1:
        doc["by_tool"] = {
            names[k]: {"n_configs": int(np.sum(tools == k)), **summary(position[tools == k])}
            for k in range(len(names))
            if np.any(tools == k)
        }
    doc["sizes"] = [float(v) for v in position]
    unknown_parts, params = problem.split(np.asarray(x0))
    doc["planes"] = [
        plane.to_json(plane_id, known)
        for term, u in zip(problem.terms, unknown_parts, strict=True)
        if term.method == PLANE
        for plane_id, plane, known in term.planes_at(u)
    ]
    doc["point_distances"] = point_distances(robot, problem.terms)
    doc["outliers"] = suspect_rows(robot, problem.terms, sizes)
    if fit_status is not None:
        doc["fit_status"] = fit_status
    return doc


def point_screen(structure, params, term: Term) -> tuple[np.ndarray, np.ndarray]:
    """A point term's configurations at these parameters as the gross-outlier rules see them:
    their sizes about their group's median (`sizes_about_medians`) and the mask of those
    recorded under another point's id (`filed_under_another_point`)."""
    points = np.asarray(points_and_means(structure, params, term)[0])
    return sizes_about_medians(term, points), filed_under_another_point(term, points)


def suspect_rows(robot: Robot, terms, sizes) -> list[dict]:
    """The configurations beyond the gross-outlier bound at this robot (`_outliers`), named,
    not left out: the figures above count every row. Point data are measured about each group's
    median (a mislabeled row drags the mean the figures use), and a row nearer another point
    than its own is named too; other data by their sizes."""
    measured, also = [], []
    for term, parts in zip(terms, sizes, strict=True):
        if term.method == POINT:
            size, filed = point_screen(robot.structure, robot.params, term)
        else:
            size, filed = configuration_size(*parts), None
        measured.append(size)
        also.append(filed)
    masks, medians = outliers_among_all(terms, measured, also)
    return [
        {"term": t, "configuration": int(i), "size": float(measured[t][i]), "median": medians[t]}
        for t, mask in enumerate(masks)
        for i in np.flatnonzero(mask)
    ]


def point_distances(robot: Robot, terms) -> list[dict]:
    """For point terms with known distances: the distance between the two fitted points
    (group means of the terminal points) of each pair, against the known length."""
    out = []
    for term in terms:
        if term.method != POINT or not term.pairs:
            continue
        means = np.asarray(points_and_means(robot.structure, robot.params, term)[1])
        for (a, b), length in zip(term.pairs, np.asarray(term.lengths), strict=True):
            gap = float(np.linalg.norm(means[a] - means[b]))
            out.append(
                {
                    "a": term.label_ids[a],
                    "b": term.label_ids[b],
                    "distance": gap,
                    "known": float(length),
                    "error": gap - float(length),
                }
            )
    return out


def holdout_units(term: Term) -> np.ndarray:
    """Per configuration the unit a hold-out keeps together: its point group for the point
    method (a held-out point is scored on its own configurations), otherwise its joint
    readings (rows measured at one configuration with several tools go together)."""
    if term.method == POINT:
        return np.asarray(term.labels)
    _, units = np.unique(np.asarray(term.joints), axis=0, return_inverse=True)
    return units.reshape(-1)


def _shared_units(terms) -> list[np.ndarray]:
    """`holdout_units` numbered across the terms: configurations of other methods with the
    same joint readings share one unit (one file per tool, measured at the same readings),
    each term's point groups are units of their own."""
    readings = [np.asarray(t.joints) for t in terms if t.method != POINT]
    shared = iter(())
    next_unit = 0
    if readings:
        _, inverse = np.unique(np.concatenate(readings), axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        shared = iter(np.split(inverse, np.cumsum([r.shape[0] for r in readings])[:-1]))
        next_unit = int(inverse.max()) + 1
    out = []
    for term in terms:
        if term.method != POINT:
            out.append(next(shared))
            continue
        _, local = np.unique(holdout_units(term), return_inverse=True)
        local = local.reshape(-1)
        out.append(next_unit + local)
        next_unit += int(local.max()) + 1
    return out


def holdout_rows(terms, fraction: float, rng: np.random.Generator):
    """Per term, (training rows, held-out rows): indices of its configurations, a random
    ``fraction`` of its units (configurations, or point groups) held out. A configuration
    with rows in several terms (the same joint readings: one file per tool) is held out of
    all of them or of none: term by term, a term's share is drawn among its configurations
    not already held out through an earlier one."""
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"--holdout {fraction}: give a fraction between 0 and 1 (e.g. 0.2)")
    held: set[int] = set()
    per_term = _shared_units(terms)
    for term, units in zip(terms, per_term, strict=True):
        unique = np.unique(units)
        n_held = int(round(fraction * unique.size))
        minimum_train = 2 if term.method == POINT else 1
        if n_held < 1 or unique.size - n_held < minimum_train:
            raise ValueError(
                f"--holdout {fraction}: {unique.size} configurations"
                f"{' (point groups)' if term.method == POINT else ''} cannot be split; give "
                "more data or another fraction"
            )
        already = np.isin(unique, list(held))
        more = n_held - int(already.sum())
        if more > 0:
            held.update(int(u) for u in rng.choice(unique[~already], size=more, replace=False))
    out = []
    for units in per_term:
        mask = np.isin(units, list(held))
        out.append((np.flatnonzero(~mask), np.flatnonzero(mask)))
    return out


def split_holdout(terms, fraction: float, rng: np.random.Generator):
    """Split each term into (training, held-out) parts (`holdout_rows`). Returns (train
    terms, held terms)."""
    rows = holdout_rows(terms, fraction, rng)
    train = [term.subset(kept) for term, (kept, _) in zip(terms, rows, strict=True)]
    held = [term.subset(out) for term, (_, out) in zip(terms, rows, strict=True)]
    return train, held
