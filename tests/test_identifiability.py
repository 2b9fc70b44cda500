"""Identifiable parameters: checked against an independent finite-difference computation on
the NumPy oracle, against the meaning of the regrouping relations, and for independence from
the random draw of configurations."""

import numpy as np
import numpy_oracle
import pytest

import jaxcal
from jaxcal._sampling import random_joints

METHODS = ("position", "pose", "point", "plane-known", "plane-unknown")


@pytest.fixture(scope="module")
def puma():
    return jaxcal.load_robot(jaxcal.bundled_robot_path("puma560"))


def _analysis(robot, method, seed=0, prefer=None, n_planes=1):
    rng = np.random.default_rng(seed)
    context = jaxcal.Context(n_generic_planes=n_planes)
    term = jaxcal.get_method(method).template_term(robot, context, rng)
    problem = jaxcal.Problem(robot.structure, (term,))
    return jaxcal.structural_identifiability(robot, problem, seed=seed, prefer=prefer)


@pytest.mark.parametrize("method", METHODS)
def test_sets_do_not_depend_on_the_random_draw(puma, method):
    results = [_analysis(puma, method, seed) for seed in (0, 1, 2)]
    assert results[0].non_identifiable == results[1].non_identifiable
    assert results[0].non_identifiable == results[2].non_identifiable
    smallest_kept, largest_dropped = results[0].margin
    # A wide gap between kept and dropped columns: the tolerance decides nothing marginal.
    assert smallest_kept > 1e-4 and largest_dropped < 1e-12


def _fd_observation_matrix(robot, joints, pose: bool):
    """Central differences of the oracle's DGM over every parameter (position, + orientation)."""
    values = robot.as_dict()
    types = robot.structure.joint_types
    names = robot.parameter_names
    h = 1e-6

    def measure(vals):
        rows = []
        for q in joints:
            t = numpy_oracle.dgm_one(vals, types, q)
            rows.append(t[:3, 3])
        return np.concatenate(rows)

    def orientation(vals, base):
        rows = []
        for q, t0 in zip(joints, base, strict=True):
            t = numpy_oracle.dgm_one(vals, types, q)
            rows.append(numpy_oracle.rotation_vector(t[:3, :3] @ t0[:3, :3].T))
        return np.concatenate(rows)

    base = [numpy_oracle.dgm_one(values, types, q) for q in joints]
    columns = []
    for name in names:
        up, down = dict(values), dict(values)
        up[name] += h
        down[name] -= h
        col = (measure(up) - measure(down)) / (2 * h)
        if pose:
            col_rot = (orientation(up, base) - orientation(down, base)) / (2 * h)
            col = np.concatenate([col, col_rot])
        columns.append(col)
    return np.stack(columns, axis=1)


def _greedy_dropped(w, names, tol):
    """Independent choice: walk the columns in order, keep one if it raises the rank."""
    norms = np.linalg.norm(w, axis=0)
    kept, dropped = [], []
    for i, name in enumerate(names):
        if norms[i] < 1e-9 * norms.max():
            dropped.append(name)
            continue
        trial = w[:, kept + [i]] / norms[kept + [i]]
        singular = np.linalg.svd(trial, compute_uv=False)
        if singular[-1] > tol:
            kept.append(i)
        else:
            dropped.append(name)
    return tuple(dropped), kept


@pytest.mark.parametrize("method", ["position", "pose"])
def test_classical_sets_match_independent_finite_differences(puma, method):
    result = _analysis(puma, method)
    joints = random_joints(puma, 40, np.random.default_rng(5))
    w = _fd_observation_matrix(puma, joints, pose=method == "pose")
    dropped, kept = _greedy_dropped(w, puma.parameter_names, tol=1e-5)
    assert result.non_identifiable == dropped
    # The kept set is a basis: full column rank, and it spans the whole W.
    scaled = w / np.maximum(np.linalg.norm(w, axis=0), 1e-300)
    assert np.linalg.matrix_rank(scaled[:, result.kept_mask], tol=1e-5) == result.rank
    assert np.linalg.matrix_rank(scaled, tol=1e-5) == result.rank


def test_regrouping_relations_leave_the_measurements_unchanged(puma):
    """Moving a dropped parameter by eps and its regrouped partners by -coefficient * eps
    keeps every terminal point to second order; the move alone does not."""
    result = _analysis(puma, "position")
    joints = random_joints(puma, 20, np.random.default_rng(6))
    values = puma.as_dict()
    types = puma.structure.joint_types
    eps = 1e-6

    def points(vals):
        return np.array([numpy_oracle.dgm_one(vals, types, q)[:3, 3] for q in joints])

    reference = points(values)
    checked = 0
    for dropped in result.non_identifiable:
        if dropped in result.no_effect:
            continue
        moved = dict(values)
        moved[dropped] += eps
        alone = np.abs(points(moved) - reference).max()
        for kept, relation in result.regrouping.items():
            if dropped in relation:
                moved[kept] -= relation[dropped] * eps
        compensated = np.abs(points(moved) - reference).max()
        assert alone > 1e-8, dropped
        assert compensated < 1e-11, dropped
        checked += 1
    assert checked >= 3


def test_no_effect_columns_are_recognised(puma):
    result = _analysis(puma, "position")
    # The terminal point is the origin of frame 7: its last rotation theta7 moves nothing.
    assert result.no_effect == ("theta7",)
    assert result.sines["theta7"] == 0.0


def test_user_preference_changes_the_kept_parameter(puma):
    default = _analysis(puma, "position")
    assert "r2" in default.identifiable and "r3" in default.non_identifiable
    preferred = _analysis(puma, "position", prefer=["r3"])
    assert "r3" in preferred.identifiable and "r2" in preferred.non_identifiable
    assert preferred.rank == default.rank
    with pytest.raises(ValueError, match="unknown parameter"):
        _analysis(puma, "position", prefer=["r33"])


def test_unknown_plane_coefficients_are_identifiable(puma):
    result = _analysis(puma, "plane-unknown")
    assert result.parameters[:3] == ("plane0.a", "plane0.b", "plane0.c")
    assert {"plane0.a", "plane0.b", "plane0.c"} <= set(result.identifiable)


def test_three_known_planes_recover_what_one_cannot(puma):
    one = _analysis(puma, "plane-known", n_planes=1)
    three = _analysis(puma, "plane-known", n_planes=3)
    # One plane cannot see the base sliding or turning in it (3 motions); three planes with
    # independent normals pin the base down.
    assert {"d1", "theta1", "r1"} <= set(one.non_identifiable)
    assert not {"d1", "theta1", "r1"} & set(three.non_identifiable)
    assert len(three.non_identifiable) == len(one.non_identifiable) - 3


def test_methods_see_less_than_the_classical_method(puma):
    counts = {m: len(_analysis(puma, m).non_identifiable) for m in METHODS}
    classical = set(_analysis(puma, "position").non_identifiable)
    for method in ("point", "plane-known", "plane-unknown"):
        assert classical <= set(_analysis(puma, method).non_identifiable)
    assert counts["pose"] <= counts["position"] <= counts["plane-known"] <= counts["point"]
