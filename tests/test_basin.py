"""The robust planar solve (issue 12, `jaxcal._basin`): variable projection, the plan, the
shape check, and the robust strategy against the plain one from large initial errors.

Independent truth: the simulated real robot (held-out touches of its plane, its terminal
points at other configurations), never the solver's own output."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from props_support import cli

import jaxcal
import jaxcal._basin as basin
from jaxcal import _basin, _calibrate
from jaxcal._basin import flatness, make_plan, random_readings, scale_is_gauge
from jaxcal._data import save_data
from jaxcal._measurements import _plane_geometry, project_planes
from jaxcal._methods import Context, get_method
from jaxcal._planes import Plane, chart_unknowns
from jaxcal._priors import Plausibility
from jaxcal._problem import Problem
from jaxcal._sampling import joints_on_planes, terminal_points
from jaxcal._simulate import ErrorScale, Noise, perturb, simulate_data
from jaxcal._trial import shape_error

ROBOT = "configs/puma560.toml"
PLANE = {0: Plane.from_abc(0.3, 0.2, -1.5)}
OFF = Plausibility(enabled=False)


def _case(method, level, seed, noise=None):
    """(nominal, real robot, term, dataset): 100 touches of the study's plane by a real robot
    N(0, level^2) off nominal on every length and angle."""
    robot = jaxcal.load_robot(ROBOT)
    rng = np.random.default_rng(seed)
    real = perturb(robot, ErrorScale(level, level, 0.0), rng)
    data, _ = simulate_data(real, robot, method, 100, rng, noise=noise or Noise(), planes=PLANE)
    context = Context(planes=PLANE if method == "plane-known" else {})
    return robot, real, get_method(method).build_term(robot, data, context), data


def _held_out(real, result, n=40, seed=100):
    """RMS distance of the calibrated robot's terminal points to its plane at exact touches of
    the real robot's plane, and those configurations."""
    plane = PLANE[0]
    joints = joints_on_planes(
        real,
        plane.normal_array[None],
        np.array([plane.offset]),
        n,
        np.random.default_rng(seed),
        np.zeros(n, int),
    )
    fitted = result.planes()[0]
    distance = terminal_points(result.robot, joints) @ np.array(fitted["normal"])
    return float(np.sqrt(np.mean((distance - fitted["offset"]) ** 2))), joints


def _shape(result, real, joints):
    return float(
        shape_error(
            jnp.asarray(terminal_points(result.robot, joints)),
            jnp.asarray(terminal_points(real, joints)),
        )
    )


def test_projected_plane_is_the_eliminated_unknown():
    """VarPro: for any robot the projected residuals are the full problem's at its best plane
    (the TLS plane), so the projected cost is the full cost minimised over the plane, with
    the same gradient in the robot parameters (envelope theorem); noise-free touches give the
    true plane, which `chart_unknowns` writes back in the term's chart."""
    robot, _, term, _ = _case("plane-unknown", 0.01, 3, Noise(1e-5, 0.0, 1e-5))
    full = Problem(robot.structure, (term,))
    projected = Problem(robot.structure, (project_planes(term),))
    assert projected.n_unknowns == 0 and projected.dof_used == 3
    params = jnp.asarray(robot.params) + 0.002
    start = full.initial_vector(robot.with_params(params))
    plane_only = jaxcal.levenberg_marquardt(
        lambda u, p: full.residuals(jnp.concatenate([u, p])),
        start[:3],
        params,
        jaxcal.SolverOptions(step_tol=1e-14, cost_tol=0.0),
    )
    x_full = jnp.concatenate([plane_only.x, params])
    np.testing.assert_allclose(
        np.asarray(projected.residuals(params)), np.asarray(full.residuals(x_full)), atol=1e-10
    )

    def cost_full(p):
        return 0.5 * jnp.sum(full.residuals(jnp.concatenate([x_full[:3], p])) ** 2)

    def cost_projected(p):
        return 0.5 * jnp.sum(projected.residuals(p) ** 2)

    np.testing.assert_allclose(  # the LM plane is optimal to ~1e-10; the gradient is O(1)
        np.asarray(jax.grad(cost_projected)(params)),
        np.asarray(jax.grad(cost_full)(params)),
        atol=1e-8,
    )
    assert cost_projected(params) <= 0.5 * float(jnp.sum(full.residuals(start) ** 2))
    _, real, clean, _ = _case("plane-unknown", 0.01, 3)
    points = tuple(jnp.asarray(c) for c in terminal_points(real, clean.joints).T)
    normals, offsets = _plane_geometry(project_planes(clean), jnp.zeros(0), points)
    np.testing.assert_allclose(np.asarray(normals[0]), PLANE[0].normal, atol=1e-10)
    assert float(offsets[0]) == pytest.approx(PLANE[0].offset, abs=1e-10)
    unknowns = chart_unknowns(clean.planes[0], clean.charts[0], normals[0], offsets[0])
    back_n, back_d = _plane_geometry(clean, unknowns)
    np.testing.assert_allclose(np.asarray(back_n[0]), PLANE[0].normal, atol=1e-10)
    assert float(back_d[0]) == pytest.approx(PLANE[0].offset, abs=1e-10)
    tilt = Plane((0.0, 0.6, 0.8), 0.01)  # near the origin: the tilt chart
    row = jnp.asarray(Plane((0.1, 0.6, 0.8), 0.03).row())
    n, d = (jnp.asarray(v) for v in tilt.as_pair())
    back = _plane_geometry(
        dataclasses.replace(clean, planes=row[None], charts=("tilt",)),
        chart_unknowns(row, "tilt", -n, -d),  # either orientation of the same plane
    )
    np.testing.assert_allclose(np.asarray(back[0][0]), np.asarray(n), atol=1e-12)
    assert float(back[1][0]) == pytest.approx(float(d), abs=1e-12)


def test_plan_and_scale_gauge():
    robot, _, term, _ = _case("plane-known", 0.01, 0)
    problem = Problem(robot.structure, (term,))
    ident = jaxcal.structural_identifiability(robot, problem)
    plan = make_plan(robot, problem, ident)
    names = problem.parameter_names
    free = {names[i] for i in plan.free}
    # Base and tool gauges are free in the search; the arm's internal redundancy r3 is not,
    # nor the no-effect theta7; the scale is a gauge of one known plane.
    assert {"d1", "theta1", "r1", "d7", "alpha7", "r7"} <= free
    assert "r3" not in free and "theta7" not in free
    assert any(plan.scale)
    assert {names[i] for i in plan.base_gauges} == {"d1", "theta1", "r1"}
    assert plan.tool == (names.index("theta6"), names.index("r6"))
    # A constraint that removes a direction the data see is no gauge.
    bad = np.zeros(len(names))
    bad[names.index("alpha2")] = 1.0
    assert not scale_is_gauge(robot, problem, plan.free, tuple(bad))
    assert scale_is_gauge(robot, problem, plan.free, plan.scale)
    # Unknown planes absorb any base: no wide polish for method 2.
    _, _, term2, _ = _case("plane-unknown", 0.01, 0)
    problem2 = Problem(robot.structure, (term2,))
    plan2 = make_plan(robot, problem2, jaxcal.structural_identifiability(robot, problem2))
    assert plan2.base_gauges == () and any(plan2.scale)


def test_shape_error_ignores_similarities_and_sees_folding():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3))
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    moved = 2.5 * p @ rotation.T + np.array([1.0, -2.0, 0.5])
    assert float(shape_error(jnp.asarray(moved), jnp.asarray(p))) < 1e-12
    flat = p.copy()
    flat[:, 2] = 0.0
    assert float(shape_error(jnp.asarray(flat), jnp.asarray(p))) > 0.3


def test_a_plain_fit_can_fold_onto_the_plane():
    """Why the flatness test and the shape check exist: from 0.7 m of initial error the plain
    solve of this trial fits every touch exactly with a robot folded flat onto the plane
    (its terminal point stays on the plane at random readings too), not the real robot."""
    robot, real, term, _ = _case("plane-unknown", 0.2, 3)
    plain = jaxcal.calibrate(robot, term, strategy="plain", plausible=OFF)
    distance, joints = _held_out(real, plain)
    assert plain.status == "converged" and distance < 1e-9
    qr = jnp.asarray(random_readings(*robot.joint_bounds()))
    ratio = flatness(plain.problem, jnp.asarray(plain.x), qr) / flatness(
        plain.problem, jnp.asarray(plain.x_initial), qr
    )
    assert float(ratio) < 1e-6
    assert _shape(plain, real, joints) > 1e-2


@pytest.fixture(scope="module")
def far_known():
    """A real robot 0.1 m / 0.1 rad off nominal (0.36 m median initial error), noise-free
    touches of a known plane, where the plain solve stops in a wrong minimum."""
    return _case("plane-known", 0.1, 6)


def test_robust_reaches_the_truth_where_plain_stops(far_known):
    robot, real, term, _ = far_known
    plain = jaxcal.calibrate(robot, term, strategy="plain", plausible=OFF)
    robust = jaxcal.calibrate(robot, term, plausible=OFF)  # the default strategy
    d_plain, _ = _held_out(real, plain)
    d_robust, joints = _held_out(real, robust)
    assert plain.strategy == "plain" and plain.search is None and d_plain > 1e-4
    assert robust.strategy == "robust" and robust.search["searched"]
    assert robust.status == "converged" and d_robust < 1e-9
    assert _shape(robust, real, joints) < 1e-8
    # Only the base's in-plane gauge may leave nominal (this base set cannot hold the real
    # base), and the report says so.
    names = robust.problem.parameter_names
    moved = set(robust.moved_non_identifiable)
    assert moved <= {"d1", "theta1", "r1"}
    report = robust.report("plane-known")
    assert report["moved_non_identifiable"] == list(robust.moved_non_identifiable)
    assert report["strategy"] == "robust" and report["search"]["attempts"] >= 1
    for name in set(robust.identifiability.non_identifiable) - moved:
        i = names.index(name)
        assert robust.x[i] == robust.x_initial[i], name
    qr = jnp.asarray(random_readings(*robot.joint_bounds()))
    ratio = flatness(robust.problem, jnp.asarray(robust.x), qr) / flatness(
        robust.problem, jnp.asarray(robust.x_initial), qr
    )
    assert float(ratio) > 0.25
    # With the plausibility check on (the default) the same robot is written, flagged.
    flagged = jaxcal.calibrate(robot, term)
    assert flagged.status == "implausible" and flagged.solver_status == "converged"
    assert "--plausible off" in flagged.message and flagged.tool_form == "file"
    np.testing.assert_array_equal(flagged.x, robust.x)


def test_robust_keeps_the_plain_answer_near_the_nominal():
    """Small errors: the plain pass is kept as it is (the same compiled solve)."""
    robot, _, term, _ = _case("plane-unknown", 0.002, 1, Noise(1e-5, 0.0, 1e-5))
    plain = jaxcal.calibrate(robot, term, strategy="plain")
    robust = jaxcal.calibrate(robot, term)
    assert robust.strategy == "robust" and not robust.search["searched"]
    np.testing.assert_array_equal(robust.x, plain.x)
    assert robust.iterations == plain.iterations and robust.std == plain.std
    assert robust.status == plain.status == "converged"


def test_far_truth_reached_by_the_plain_pass_is_flagged_as_far_not_as_degenerate():
    """A real robot centimetres off nominal whose plain pass already fits exactly: the
    verdict (implausible, outputs written) names the size of the change and how to accept it,
    not a degenerate valley, because the fit passes the robust solve's own test."""
    robot, real, term, _ = _case("plane-known", 0.03, 3)
    result = jaxcal.calibrate(robot, term)
    held, _ = _held_out(real, result)
    assert result.search is not None and not result.search["searched"]
    assert result.search["fit_plausible"] and held < 1e-9
    assert result.status == "implausible"
    assert "far from its nominal model" in result.message
    assert "--plausible off" in result.message and "degenerate valley" not in result.message


def test_given_noise_keeps_a_noisy_plain_fit_without_a_search():
    """A measured probe's noise above GOOD_RMS (0.3 mm): with the noise given, the plain fit
    at that level is kept (nothing searched, the plain solve's answer); the same fit fails
    the noise-free test, which is why such data without --noise run the search."""
    robot, _, term, _ = _case("plane-unknown", 0.002, 4, Noise(3e-4, 0.0, 1e-5))
    plain = jaxcal.calibrate(robot, term, strategy="plain", noise=3e-4)
    kept = jaxcal.calibrate(robot, term, noise=3e-4)
    assert kept.strategy == "robust" and not kept.search["searched"]
    np.testing.assert_array_equal(kept.x, plain.x)
    assert kept.status == "converged" and kept.search["fit_plausible"]
    rms = plain.rms_after  # metres (the solve saw rows in units of the given noise)
    assert basin.GOOD_RMS < rms < basin.NOISE_FACTOR * 3e-4
    m = plain.problem.n_rows
    cost, cost0 = 0.5 * m * rms**2, 0.5 * m * plain.rms_before**2
    assert not bool(basin.fit_is_plausible(cost, cost0, 1, m))
    assert bool(basin.fit_is_plausible(cost, cost0, 1, m, noise=3e-4))


def test_robust_is_for_planar_data_with_lm_only(far_known):
    robot, _, term, _ = far_known
    q = np.random.default_rng(0).uniform(-1, 1, (40, 6))
    position = jaxcal.position_term(robot, q, jaxcal.terminal_point(robot, q))
    assert jaxcal.calibrate(robot, position).strategy == "plain"
    assert jaxcal.calibrate(robot, term, solver="gn", plausible=OFF).strategy == "plain"
    with pytest.raises(ValueError, match="strategy"):
        jaxcal.calibrate(robot, term, strategy="wide")


def test_cli_strategy_and_degenerate_status(far_known, tmp_path, monkeypatch):
    """`--strategy plain` is the old solve; a robust fit that stays folded onto the plane is
    status `degenerate` (exit 1, outputs written, the message names the fix). Folding is
    forced here by asking for an extent no robot has (and the retry with the tools as points
    is switched off: it would only repeat the verdict, at the cost of a second compile)."""
    robot, _, term, data = far_known
    path = tmp_path / "touches.csv"
    save_data(path, robot, "plane-known", data.joints, ids=data.ids)
    common = [ROBOT, path, "--method", "plane-known", "--plane", "0.3,0.2,-1.5"]
    plain_args = ["--strategy", "plain", "--plausible", "off", "--report", tmp_path / "plain.json"]
    code, _, _ = cli("calibrate", *common, "--out", tmp_path / "plain.toml", *plain_args)
    plain = json.loads((tmp_path / "plain.json").read_text())
    direct = jaxcal.calibrate(robot, term, strategy="plain", plausible=OFF)
    assert plain["strategy"] == "plain" and plain["iterations"] == direct.iterations
    assert code == (0 if direct.status == "converged" else 1)
    monkeypatch.setattr(_basin, "MIN_EXTENT", 1e6)
    monkeypatch.setattr(_calibrate, "with_point_tools", lambda r: r)
    code, _, err = cli("calibrate", *common, "--out", tmp_path / "folded.toml",
                       "--report", tmp_path / "folded.json", "--plausible", "off")  # fmt: skip
    report = json.loads((tmp_path / "folded.json").read_text())
    assert code == 1 and (tmp_path / "folded.toml").exists()
    assert report["status"] == "degenerate" and report["search"]["folded"]
    assert "folded flat onto the plane" in err and "second plane" in err
