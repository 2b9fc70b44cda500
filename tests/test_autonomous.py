"""Autonomous methods: known plane, unknown plane, several planes, the point method.

Truth is the simulated real robot: held-out touches of the real robot must lie on the known
or identified plane, held-out groups must meet, and the symmetries each method cannot see are
built explicitly (rigid motions and scales of the world) and shown to leave residuals unchanged.
"""

import dataclasses
import math

import numpy as np
import numpy_oracle
import pytest

import jaxcal
from jaxcal._sampling import (
    generic_plane,
    joints_meeting,
    joints_on_planes,
    reachable_points,
    terminal_points,
)
from jaxcal._simulate import ErrorScale, perturb, simulate_data

N = 60

# These simulated robots are 5-50 mm off nominal, and the autonomous methods' base parameters
# regroup the tool length with coefficients up to ~9: changes beyond the default plausibility
# bounds (0.05 m, 0.1 rad) that are right here. Studies of large errors turn the check off.
OFF = jaxcal.Plausibility(enabled=False)


def plane_geometry(term, unknowns):
    """Unit normals (n_planes, 3) and offsets of a term's planes at given unknown values."""
    planes = [plane for _, plane, _ in term.planes_at(unknowns)]
    return np.array([p.normal for p in planes]), np.array([p.offset for p in planes])


@pytest.fixture(scope="module")
def puma():
    return jaxcal.load_robot(jaxcal.bundled_robot_path("puma560"))


@pytest.fixture(scope="module")
def plane(puma):
    return generic_plane(puma, np.random.default_rng(21))


def _held_out_plane_distances(calibrated, real, normal, offset, n, rng):
    joints = joints_on_planes(real, normal[None], np.array([offset]), n, rng)
    return terminal_points(calibrated, joints) @ normal - offset


@pytest.mark.parametrize(("solver", "error"), [("lm", 0.05), ("gn", 0.01)])
def test_known_plane_from_large_errors(puma, plane, solver, error):
    """Method 1 with LM converges from 5 cm / 0.05 rad errors (the paper's 'very big' errors);
    undamped Gauss-Newton can stop in a poor local minimum from there, so it starts nearer."""
    rng = np.random.default_rng(22)
    real = perturb(puma, ErrorScale(error, error), rng)
    data, _ = simulate_data(real, puma, "plane-known", N, rng, planes={0: plane})
    term = jaxcal.plane_term(puma, data.joints, {0: plane}, unknown=False)
    result = jaxcal.calibrate(puma, term, solver=solver, plausible=OFF)
    assert result.status == "converged"
    assert result.rms_before > 0.01
    held = _held_out_plane_distances(result.robot, real, *plane, 100, rng)
    assert np.abs(held).max() < 1e-9


def test_unknown_plane_round_trip_identifies_the_plane(puma, plane):
    rng = np.random.default_rng(23)
    real = perturb(puma, ErrorScale(0.01, 0.01), rng)
    data, _ = simulate_data(real, puma, "plane-unknown", N, rng, planes={0: plane})
    start = jaxcal.plane_start_from_points(puma, data.joints)
    term = jaxcal.plane_term(puma, data.joints, start, unknown=True)
    result = jaxcal.calibrate(puma, term, plausible=OFF)
    assert result.status == "converged"
    assert result.problem.parameter_names[:3] == ("plane0.a", "plane0.b", "plane0.c")
    unknowns, _ = result.problem.split(result.x)
    normals, offsets = plane_geometry(result.problem.terms[0], unknowns[0])
    # Held-out touches of the real robot lie on the identified plane in the calibrated model.
    held = _held_out_plane_distances(result.robot, real, *plane, 100, rng)
    calibrated_points = terminal_points(
        result.robot, joints_on_planes(real, plane[0][None], np.array([plane[1]]), 100, rng)
    )
    assert np.abs(calibrated_points @ normals[0] - offsets[0]).max() < 1e-9
    assert np.abs(held).max() > 1e-6  # the real plane is not the model's: the frame differs
    report_planes = result.planes()
    assert report_planes[0]["a"] is not None and not report_planes[0]["known"]


def test_point_method_groups_meet(puma):
    rng = np.random.default_rng(24)
    real = perturb(puma, ErrorScale(0.01, 0.01), rng)
    data, _ = simulate_data(real, puma, "point", N, rng)
    term = jaxcal.point_term(puma, data.joints, data.ids)
    result = jaxcal.calibrate(puma, term, plausible=OFF)
    assert result.status == "converged"
    targets = reachable_points(puma, 10, rng)
    joints, ids = joints_meeting(real, targets, 4, rng)
    points = terminal_points(result.robot, joints)
    before = terminal_points(puma, joints)
    for group in range(10):
        spread = points[ids == group] - points[ids == group].mean(axis=0)
        assert np.abs(spread).max() < 1e-9
        nominal_spread = before[ids == group] - before[ids == group].mean(axis=0)
        assert np.abs(nominal_spread).max() > 1e-4


def test_plane_through_the_world_origin(puma):
    """a x + b y + c z + 1 = 0 cannot hold this plane; the normal-offset form can."""
    rng = np.random.default_rng(25)
    points = reachable_points(puma, 200, rng)
    normal = np.array([0.0, 1.0, 0.0])
    offset = 0.0
    assert points[:, 1].min() < 0 < points[:, 1].max()  # the plane cuts the workspace
    real = perturb(puma, ErrorScale(0.005, 0.005), rng)
    data, _ = simulate_data(real, puma, "plane-known", N, rng, planes={0: (normal, offset)})
    for unknown in (False, True):
        start = {0: (normal, offset)}
        if unknown:
            start = {0: jaxcal.Plane.fit(terminal_points(puma, data.joints)).as_pair()}
            assert abs(start[0][1]) < 0.05
        term = jaxcal.plane_term(puma, data.joints, start, unknown=unknown)
        if unknown:
            assert term.charts == ("tilt",)
        result = jaxcal.calibrate(puma, term, plausible=OFF)
        assert result.status == "converged"
        unknowns, _ = result.problem.split(result.x)
        normals, offsets = plane_geometry(result.problem.terms[0], unknowns[0])
        joints = joints_on_planes(real, normal[None], np.array([offset]), 80, rng)
        distances = terminal_points(result.robot, joints) @ normals[0] - offsets[0]
        assert np.abs(distances).max() < 1e-9
        entry = result.planes()[0]
        assert entry["a"] is None or abs(entry["offset"]) > 1e-12


def test_eq12_initialisation_recovers_a_closed_form_plane():
    rng = np.random.default_rng(26)
    a, b, c = 0.4, -0.7, 1.3
    # Points on a x + b y + c z + 1 = 0: pick x, y, solve for z.
    xy = rng.uniform(-1, 1, size=(50, 2))
    z = -(1 + a * xy[:, 0] + b * xy[:, 1]) / c
    points = np.column_stack([xy, z])
    np.testing.assert_allclose(jaxcal.fit_plane_eq12(points), (a, b, c), rtol=1e-12)
    normal, offset = jaxcal.Plane.fit(points).as_pair()
    norm = math.sqrt(a * a + b * b + c * c)
    np.testing.assert_allclose(normal * np.sign(normal[2]), np.array([a, b, c]) / norm, atol=1e-12)
    assert abs(abs(offset) - 1 / norm) < 1e-12


def test_three_known_planes_calibrate_the_base(puma):
    """With three planes of independent normals the base is identified: the held-out
    touches on all three planes fit, and theta1, d1, r1 are estimated, not left nominal."""
    rng = np.random.default_rng(27)
    planes = {}
    for p, axis in enumerate(np.eye(3)):
        normal = axis + 0.2 * rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        centre = np.median(reachable_points(puma, 200, rng), axis=0)
        planes[p] = (normal, float(normal @ centre) + 0.05)
    real = perturb(puma, ErrorScale(0.005, 0.005), rng)
    data, _ = simulate_data(real, puma, "plane-known", 3 * N, rng, planes=planes)
    term = jaxcal.plane_term(puma, data.joints, planes, unknown=False, plane_ids=data.ids)
    result = jaxcal.calibrate(puma, term, plausible=OFF)
    assert result.status == "converged"
    assert {"d1", "theta1", "r1"} <= set(result.identifiability.identifiable)
    for normal, offset in planes.values():
        held = _held_out_plane_distances(result.robot, real, normal, offset, 40, rng)
        assert np.abs(held).max() < 1e-9


# ------------------------------------------------------------------- the symmetries, explicitly


def _base_transform(values):
    """World-to-frame-1 transform of the oracle (no beta1 on the PUMA)."""
    r = numpy_oracle.rot
    t = numpy_oracle.trans
    return (
        r("z", values["theta0"])
        @ t("z", values["r0"])
        @ r("x", values["alpha1"])
        @ t("x", values["d1"])
        @ r("z", values["theta1"])
        @ t("z", values["r1"])
    )


def _base_parameters(target):
    """(theta0, r0, alpha1, d1, theta1, r1) with Rz Tz Rx Tx Rz Tz equal to ``target``:
    ZXZ Euler angles for the rotation, then a 3x3 linear solve for the three lengths."""
    rot = target[:3, :3]
    alpha = math.acos(np.clip(rot[2, 2], -1, 1))
    theta0 = math.atan2(rot[0, 2], -rot[1, 2])
    theta1 = math.atan2(rot[2, 0], rot[2, 1])
    c0, s0 = math.cos(theta0), math.sin(theta0)
    local = np.array([[c0, s0, 0], [-s0, c0, 0], [0, 0, 1]]) @ target[:3, 3]
    # local = r0 e_z + d1 e_x + r1 (0, -sin alpha, cos alpha)
    basis = np.array([[0, 1, 0], [0, 0, -math.sin(alpha)], [1, 0, math.cos(alpha)]])
    r0, d1, r1 = np.linalg.solve(basis, local)
    return {"theta0": theta0, "r0": r0, "alpha1": alpha, "d1": d1, "theta1": theta1, "r1": r1}


def _moved_robot(robot, motion, scale=1.0):
    """The robot seen through a rigid world motion (4x4) and a scale about the world origin:
    every length multiplied by ``scale``, the base re-expressed after the motion."""
    values = robot.as_dict()
    for name, is_length in zip(robot.parameter_names, robot.structure.length_mask, strict=True):
        if is_length:
            values[name] *= scale
    values.update(_base_parameters(motion @ _base_transform(values)))
    return robot.with_params([values[n] for n in robot.parameter_names])


def _rotation_about(axis, angle, point):
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = point - rot @ point
    return out


def _translation(vector):
    out = np.eye(4)
    out[:3, 3] = vector
    return out


def test_known_plane_cannot_see_sliding_turning_and_scaling_in_it(puma, plane):
    normal, offset = plane
    rng = np.random.default_rng(28)
    joints = joints_on_planes(puma, normal[None], np.array([offset]), 40, rng)
    term = jaxcal.plane_term(puma, joints, {0: plane}, unknown=False)
    problem = jaxcal.Problem(puma.structure, (term,))
    on_plane = offset * normal
    in_plane = np.cross(normal, [1.0, 0.0, 0.0])
    s = 1.01
    # Scaling lengths scales every point about the world origin; translating back by
    # (1 - s) * on_plane makes it a scale about a point of the plane.
    moves = {
        "slide": _moved_robot(puma, _translation(0.01 * in_plane)),
        "turn": _moved_robot(puma, _rotation_about(normal, 0.02, on_plane)),
        "scale": _moved_robot(puma, _translation((1 - s) * on_plane), scale=s),
    }
    for name, moved in moves.items():
        residual = np.asarray(problem.residuals(problem.initial_vector(moved)))
        assert np.abs(residual).max() < 1e-12, name
        # The move is real: the terminal points did change.
        assert np.abs(terminal_points(moved, joints) - terminal_points(puma, joints)).max() > 1e-4
    lift = _moved_robot(puma, _translation(0.01 * normal))
    residual = np.asarray(problem.residuals(problem.initial_vector(lift)))
    assert np.abs(residual).max() > 1e-3  # leaving the plane is seen
    # 3 motions + 1 scale that the classical method would see: 4 more non-identifiable.
    classical = jaxcal.structural_identifiability(
        puma, jaxcal.Problem(puma.structure, (jaxcal.position_term(puma, joints, joints[:, :3]),))
    )
    planar = jaxcal.structural_identifiability(puma, problem)
    assert len(planar.non_identifiable) == len(classical.non_identifiable) + 4


def test_point_method_cannot_see_rigid_motions_or_scale(puma):
    rng = np.random.default_rng(29)
    targets = reachable_points(puma, 8, rng)
    joints, ids = joints_meeting(puma, targets, 4, rng)
    problem = jaxcal.Problem(puma.structure, (jaxcal.point_term(puma, joints, ids),))
    motion = _rotation_about(rng.normal(size=3), 0.1, rng.normal(size=3)) @ _translation(
        [0.03, -0.02, 0.05]
    )
    moved = _moved_robot(puma, motion, scale=1.02)
    residual = np.asarray(problem.residuals(problem.initial_vector(moved)))
    assert np.abs(residual).max() < 1e-12
    assert np.abs(terminal_points(moved, joints) - terminal_points(puma, joints)).max() > 1e-3
    # 6 rigid motions + 1 scale beyond the classical 4.
    assert len(jaxcal.structural_identifiability(puma, problem).non_identifiable) == 4 + 7


def test_point_residual_of_contiguous_groups_by_reshape_equals_segment_sums(puma):
    """Contiguous equal groups take the reshape path; its residuals and W equal those of the
    general segment-sum path, and the residuals equal the oracle's points minus group means."""
    rng = np.random.default_rng(31)
    n_groups, size = 7, 4
    joints = rng.uniform(-1.5, 1.5, (n_groups * size, 6))
    ids = np.repeat(np.arange(10, 10 + n_groups), size)  # any ids, in contiguous blocks
    fast = jaxcal.point_term(puma, joints, ids)
    assert fast.group_size == size
    general = dataclasses.replace(fast, group_size=0)
    shuffled = jaxcal.point_term(puma, joints, rng.permutation(ids))
    assert shuffled.group_size == 0
    results = []
    for term in (fast, general):
        problem = jaxcal.Problem(puma.structure, (term,))
        x = problem.initial_vector(puma)
        results.append(
            (np.asarray(problem.residuals(x)), np.asarray(jaxcal.observation_matrix(problem, x)))
        )
    (r_fast, w_fast), (r_general, w_general) = results
    np.testing.assert_allclose(r_fast, r_general, rtol=0, atol=1e-15)
    np.testing.assert_allclose(w_fast, w_general, rtol=0, atol=1e-14)
    points = numpy_oracle.dgm(puma.as_dict(), puma.structure.joint_types, joints)[:, :3, 3]
    grouped = points.reshape(n_groups, size, 3)
    expected = (grouped - grouped.mean(axis=1, keepdims=True)).reshape(-1)
    np.testing.assert_allclose(r_fast, expected, rtol=0, atol=1e-13)
