"""Outliers and weak data: robust losses against probe misfires, weak excitation refused."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal._sampling import _project_to_planes, generic_plane, joints_on_planes, terminal_points
from jaxcal._simulate import ErrorScale, Noise, perturb, simulate_data


@pytest.fixture(scope="module")
def puma():
    return jaxcal.load_robot(jaxcal.bundled_robot_path("puma560"))


@pytest.fixture(scope="module")
def touches(puma):
    """Method-1 data with realistic noise, a 2% share of 5 mm probe misfires, and held-out
    touches of the same real robot."""
    rng = np.random.default_rng(41)
    plane = generic_plane(puma, rng)
    real = perturb(puma, ErrorScale(2e-3, 2e-3), rng)
    noise = Noise(sensor=1e-5, joints=1e-5)
    data, _ = simulate_data(real, puma, "plane-known", 150, rng, noise, planes={0: plane})
    bad = rng.choice(150, size=3, replace=False)  # 2%
    normal, offset = plane
    moved, _ = _project_to_planes(
        real.structure,
        real.params,
        jnp.asarray(data.joints[bad]),
        jnp.asarray(np.tile(normal, (3, 1))),
        jnp.full(3, offset + 5e-3),
        jnp.asarray(real.joint_bounds()[0]),
    )
    dirty = data.joints.copy()
    dirty[bad] = np.asarray(moved)
    held = joints_on_planes(real, normal[None], np.array([offset]), 200, rng)
    return plane, data.joints, dirty, np.sort(bad), held


def _held_out_error(robot, plane, held):
    normal, offset = plane
    return float(np.sqrt(np.mean((terminal_points(robot, held) @ normal - offset) ** 2)))


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_outliers_do_not_spoil_the_calibration(puma, touches, loss):
    """The robust losses alone (outliers="keep": the default would reject these misfires
    before any loss sees them, `tests/test_outliers.py`)."""
    plane, clean, dirty, bad, held = touches
    reference = jaxcal.calibrate(puma, jaxcal.plane_term(puma, clean, {0: plane}, unknown=False))
    ident = reference.identifiability
    plain = jaxcal.calibrate(
        puma, jaxcal.plane_term(puma, dirty, {0: plane}, unknown=False), identifiability=ident,
        outliers="keep",
    )  # fmt: skip
    robust = jaxcal.calibrate(
        puma,
        jaxcal.plane_term(puma, dirty, {0: plane}, unknown=False),
        identifiability=ident,
        loss=loss,
        outliers="keep",
    )
    clean_error = _held_out_error(reference.robot, plane, held)
    assert robust.status == "converged"
    assert _held_out_error(robust.robot, plane, held) <= 1.5 * clean_error
    # Without the robust loss the misfires do spoil it (the test can fail for a reason).
    assert _held_out_error(plain.robot, plane, held) > 1.5 * clean_error
    weights = {d["configuration"]: d["weight"] for d in robust.downweighted}
    assert set(bad.tolist()) <= set(weights)
    # The misfires (5 mm, hundreds of noise sigmas) get almost no weight; the few inliers
    # also listed (weight < 0.5: beyond ~2.4 robust sigmas for Cauchy, ~2.7 for Huber, a
    # few percent of Gaussian noise) keep a borderline weight, never an outlier's.
    assert all(weights[int(b)] < 0.05 for b in bad)
    inliers = [w for c, w in weights.items() if c not in set(bad.tolist())]
    assert len(inliers) <= 10 and all(w > 0.3 for w in inliers), inliers
    report = robust.report("plane-known")
    assert report["loss"] == loss and report["downweighted"]


def test_robust_loss_on_clean_data_changes_little(puma, touches):
    plane, clean, _, _, held = touches
    term = jaxcal.plane_term(puma, clean, {0: plane}, unknown=False)
    linear = jaxcal.calibrate(puma, term)
    huber = jaxcal.calibrate(puma, term, identifiability=linear.identifiability, loss="huber")
    assert _held_out_error(huber.robot, plane, held) <= 1.2 * _held_out_error(
        linear.robot, plane, held
    )


def test_weak_data_is_refused_with_the_parameters_named(puma):
    rng = np.random.default_rng(42)
    centre = rng.uniform(-1, 1, size=6)
    joints = centre + 1e-3 * rng.normal(size=(80, 6))  # all configurations nearly the same
    real = perturb(puma, ErrorScale(1e-3, 1e-3), rng)
    term = jaxcal.position_term(puma, joints, terminal_points(real, joints))
    with pytest.raises(ValueError, match="weak data") as info:
        jaxcal.calibrate(puma, term)
    message = str(info.value)
    assert "condition number" in message and "allow-weak-data" in message
    assert any(name in message for name in puma.parameter_names)
    # Asked to go on, it does, and says how poorly the estimates are determined.
    result = jaxcal.calibrate(puma, term, allow_weak_data=True)
    assert result.condition_number > 1e6
    assert result.flagged()


def test_well_spread_data_pass_the_excitation_check(puma):
    rng = np.random.default_rng(43)
    real = perturb(puma, ErrorScale(1e-3, 1e-3), rng)
    data, _ = simulate_data(real, puma, "position", 60, rng)
    result = jaxcal.calibrate(puma, jaxcal.position_term(puma, data.joints, data.targets))
    assert result.excitation["condition_number"] < 1e3
    assert result.excitation["smallest_sine"] > 1e-3
