"""Classical calibration: identification back to the truth that generated the data.

Independent truth here is the simulated real robot: held-out positions predicted by the
calibrated model are compared with the real robot's, never with the code's own output.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal._sampling import random_joints, terminal_points
from jaxcal._simulate import ErrorScale, Noise, perturb, simulate_data
from jaxcal._so3 import log_so3

N = 60


@pytest.fixture(scope="module")
def puma():
    return jaxcal.load_robot(jaxcal.bundled_robot_path("puma560"))


def _position_data(nominal, real, n, rng, noise=0.0):
    data, _ = simulate_data(real, nominal, "position", n, rng, Noise(sensor=noise))
    return jaxcal.position_term(nominal, data.joints, data.targets)


@pytest.mark.parametrize("solver", ["lm", "gn"])
def test_noise_free_position_round_trip(puma, solver):
    rng = np.random.default_rng(11)
    real = perturb(puma, ErrorScale(5e-3, 5e-3), rng)
    result = jaxcal.calibrate(puma, _position_data(puma, real, N, rng), solver=solver)
    assert result.status == "converged"
    held = random_joints(puma, 300, rng)
    error = np.abs(terminal_points(result.robot, held) - terminal_points(real, held)).max()
    assert error < 1e-9
    assert result.rms_before > 1e-3 and result.rms_after < 1e-12


def test_identified_values_are_the_truths_base_parameters(puma):
    """Noise-free data: each identified value is the truth's kept value plus the regrouped
    deviations of the dropped ones (eq. 5), up to second-order terms of the 1 mm errors."""
    rng = np.random.default_rng(16)
    real = perturb(puma, ErrorScale(1e-3, 1e-3), rng)
    result = jaxcal.calibrate(puma, _position_data(puma, real, N, rng))
    expected = jaxcal.base_values(result.identifiability, real.as_dict(), puma.as_dict())
    naive_error = 0.0
    for name, value in expected.items():
        assert result.robot.param(name) == pytest.approx(value, abs=2e-5), name
        naive_error = max(naive_error, abs(result.robot.param(name) - real.param(name)))
    assert naive_error > 1e-4  # the regrouping matters: the raw truth is not what is seen


def test_noisy_position_accuracy_and_std(puma):
    rng = np.random.default_rng(12)
    real = perturb(puma, ErrorScale(2e-3, 2e-3), rng)
    noise = 5e-5
    result = jaxcal.calibrate(puma, _position_data(puma, real, 200, rng, noise))
    assert result.status == "converged"
    held = random_joints(puma, 500, rng)
    diff = terminal_points(result.robot, held) - terminal_points(real, held)
    held_rms = np.sqrt(np.mean(np.sum(diff**2, axis=1)))
    assert held_rms < noise
    # sigma estimates the per-axis measurement noise (m - b degrees of freedom).
    assert 0.8 * noise < result.sigma < 1.2 * noise
    report = result.report("position")
    assert set(report["identified"]) == set(result.identifiability.identifiable)
    for entry in report["identified"].values():
        assert np.isfinite(entry["std"]) and entry["std"] > 0


def test_predicted_std_matches_monte_carlo_spread(puma):
    """The covariance sigma^2 (W^T W)^-1 predicts the spread of estimates over noise draws."""
    rng = np.random.default_rng(13)
    real = perturb(puma, ErrorScale(1e-3, 1e-3), rng)
    joints = random_joints(puma, N, rng)
    exact = terminal_points(real, joints)
    noise = 1e-4
    ident = None
    estimates, stds = [], []
    for _ in range(30):
        term = jaxcal.position_term(puma, joints, exact + noise * rng.normal(size=exact.shape))
        result = jaxcal.calibrate(puma, term, identifiability=ident)
        ident = result.identifiability
        estimates.append(result.x[ident.kept_mask])
        stds.append([result.std[n] for n in ident.identifiable])
    spread = np.std(np.array(estimates), axis=0, ddof=1)
    predicted = np.median(np.array(stds), axis=0)
    ratio = np.median(spread / predicted)
    assert 0.7 < ratio < 1.4


def test_pose_calibration_reduces_error(puma):
    rng = np.random.default_rng(14)
    real = perturb(puma, ErrorScale(1e-4, 1e-4), rng)
    data, _ = simulate_data(real, puma, "pose", N, rng)
    result = jaxcal.calibrate(puma, jaxcal.pose_term(puma, data.joints, data.targets))
    assert result.status == "converged"
    held = random_joints(puma, 200, rng)
    rot_c, pos_c = jaxcal.tool_frame(result.robot, held)
    rot_r, pos_r = jaxcal.tool_frame(real, held)
    # r2/r3 are exchangeable only to first order once beta3 is nonzero: a second-order
    # remainder of (1e-4)^2 scale is all that may be left.
    assert np.abs(np.asarray(pos_c - pos_r)).max() < 1e-7
    orientation = np.asarray(log_so3(jnp.swapaxes(rot_r, -1, -2) @ rot_c))
    assert np.abs(orientation).max() < 1e-7
    assert result.rms_before > 1e-4


def test_too_few_measurements_is_a_clear_error(puma):
    rng = np.random.default_rng(15)
    term = _position_data(puma, puma, 5, rng)
    with pytest.raises(ValueError, match="too few measurements"):
        jaxcal.calibrate(puma, term)


def test_unknown_solver(puma):
    term = _position_data(puma, puma, N, np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown solver"):
        jaxcal.calibrate(puma, term, solver="newton")


# --------------------------------------------------------------------------- the solver itself


def _rosenbrock(x, args):
    return jnp.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


@pytest.mark.parametrize("solve", [jaxcal.levenberg_marquardt, jaxcal.gauss_newton])
def test_solver_closed_form_minimum(solve):
    solution = jax.jit(solve, static_argnums=0)(_rosenbrock, jnp.array([-1.2, 1.0]))
    assert int(solution.status) == 1  # converged
    np.testing.assert_allclose(np.asarray(solution.x), [1.0, 1.0], atol=1e-10)


def test_solver_vmaps_over_problems():
    """A batch of solves under vmap equals the solves one by one."""

    def fn(x, target):
        return jnp.array([x[0] ** 3 - target, x[1] - 2.0 * x[0]])

    targets = jnp.array([1.0, 8.0, 27.0, 0.5])
    starts = jnp.ones((4, 2))
    batched = jax.jit(jax.vmap(lambda x, t: jaxcal.levenberg_marquardt(fn, x, t)))(starts, targets)
    for i in range(4):
        single = jaxcal.levenberg_marquardt(fn, starts[i], targets[i])
        np.testing.assert_allclose(np.asarray(batched.x[i]), np.asarray(single.x), atol=1e-12)
        assert int(batched.status[i]) == int(single.status)
    np.testing.assert_allclose(np.asarray(batched.x[:, 0]) ** 3, np.asarray(targets), rtol=1e-10)


def test_solver_reports_iteration_limit_and_divergence():
    limited = jaxcal.levenberg_marquardt(
        _rosenbrock, jnp.array([-1.2, 1.0]), options=jaxcal.SolverOptions(max_iterations=2)
    )
    assert int(limited.status) == 4 and int(limited.iterations) == 2

    def blows_up(x, args):
        return jnp.array([jnp.exp(x[0] ** 2) - 1e300 * x[0]])

    diverged = jaxcal.gauss_newton(blows_up, jnp.array([30.0]))
    assert int(diverged.status) in (2, 3)  # stalled or diverged, never a silent "converged"
    assert np.all(np.isfinite(np.asarray(diverged.x)))


def test_solver_options_do_not_recompile():
    traces = []

    def fn(x, args):
        traces.append(1)
        return x - 3.0

    run = jax.jit(jaxcal.levenberg_marquardt, static_argnums=0)
    run(fn, jnp.zeros(2), None, jaxcal.SolverOptions(step_tol=1e-8))
    count = len(traces)
    run(fn, jnp.zeros(2), None, jaxcal.SolverOptions(step_tol=1e-9, max_iterations=7))
    assert len(traces) == count
