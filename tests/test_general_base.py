"""The general base frame as the regular form of a singular KK base (INTERFACE.md section 7):
with joint 1's axis on z0, no KK base parameter moves the axis sideways, so position or pose
data in a sensor frame registered a few millimetres off sideways cannot be fitted; `calibrate`
identifies the base as the general frame of the same transform instead. Judged against the
real robot that made the data, on configurations the calibration never saw."""

from __future__ import annotations

import json
import math

import numpy as np
import numpy_oracle as oracle
import pytest
from props_support import cli, with_values

import jaxcal
from jaxcal._calibrate import general_base_sees_more, uses_general_base
from jaxcal._robot import BASE_LEVER_TOL, kk_base_lever, with_general_base
from jaxcal._simulate import ErrorScale, Noise, perturb, simulate_data


def _frame_one(robot) -> np.ndarray:
    """World -> frame 1 at q = 0 from the contract's products (`numpy_oracle.frames`)."""
    types = robot.structure.joint_types
    return oracle.frames(robot.as_dict(), types, np.zeros(robot.n_joints))[1]


def test_the_general_base_is_the_same_transform(rx90, puma):
    for robot in (rx90, with_values(puma, theta0=0.4, r0=0.3)):
        general = with_general_base(robot)
        assert general.structure.base == "frame"
        np.testing.assert_allclose(_frame_one(general), _frame_one(robot), atol=1e-15)
        q = np.random.default_rng(1).uniform(-1.0, 1.0, (6, robot.n_joints))
        np.testing.assert_allclose(
            np.asarray(jaxcal.terminal_point(general, q)),
            np.asarray(jaxcal.terminal_point(robot, q)),
            atol=1e-15,
        )


def test_the_kk_base_lever_in_closed_form(rx90, puma):
    """Joint 1's axis on z0: theta0 and theta1 give the same twist (lever 0). Parallel axes
    delta apart: the twists (z, 0) and (z, -delta e_y) of theta0 and theta1 leave a sixth
    singular value of delta / sqrt(2) for small delta. The PUMA's placed base is regular."""
    assert kk_base_lever(rx90) == pytest.approx(0.0, abs=1e-9)
    for delta in (1e-4, 1e-3):
        lever = kk_base_lever(with_values(rx90, d1=delta))
        assert lever == pytest.approx(delta / math.sqrt(2), 1e-3)
    assert kk_base_lever(puma) > BASE_LEVER_TOL
    assert kk_base_lever(with_general_base(rx90)) == math.inf


@pytest.fixture(scope="module")
def registered_off_sideways(rx90):
    """Position data of an RX-90 whose sensor frame is 2 mm / 3 mm / 3 mrad off the file's
    base (a tracker registration), the arm 0.5 mm / 0.5 mrad off nominal, 1e-5 m noise; and
    40 configurations it was not fitted to, with the real robot's points."""
    rng = np.random.default_rng(3)
    real = perturb(with_general_base(rx90), ErrorScale(5e-4, 5e-4), rng)
    v = real.as_dict()
    real = with_values(
        real,
        **{
            "base.x": v["base.x"] + 0.002,
            "base.y": v["base.y"] + 0.003,
            "base.yaw": v["base.yaw"] + 0.003,
            "base.roll": v["base.roll"] + 0.001,
        },
    )
    low, high = (np.asarray(b) for b in rx90.joint_bounds())
    fit, held = rng.uniform(low, high, (80, 6)), rng.uniform(low, high, (40, 6))
    measured = np.asarray(jaxcal.terminal_point(real, fit)) + rng.normal(0, 1e-5, (80, 3))
    return (
        jaxcal.position_term(rx90, fit, measured),
        held,
        np.asarray(jaxcal.terminal_point(real, held)),
    )


def _held_out_error(robot, held, truth) -> float:
    return float(
        np.max(np.linalg.norm(np.asarray(jaxcal.terminal_point(robot, held)) - truth, axis=1))
    )


def test_a_sideways_registration_is_calibrated_with_the_general_base(rx90, registered_off_sideways):
    term, held, truth = registered_off_sideways
    assert uses_general_base(rx90, (term,))
    result = jaxcal.calibrate(rx90, term)
    assert result.status == "converged" and result.base_form == "general"
    assert result.robot.structure.base == "frame" and "general frame" in result.message
    assert result.report("position")["base_form"] == "general"
    assert _held_out_error(result.robot, held, truth) < 5e-5  # noise 1e-5 m
    # The file's KK form converges too, to a robot millimetres off the real one: the defect.
    kk = jaxcal.calibrate(rx90, term, regular_base=False)
    assert kk.status == "converged" and kk.base_form == "file"
    assert _held_out_error(kk.robot, held, truth) > 1e-3


def test_naming_the_kk_base_keeps_the_file_form(rx90, registered_off_sideways):
    term, _, _ = registered_off_sideways
    assert not uses_general_base(rx90, (term,), patterns=["theta0"])
    assert not uses_general_base(rx90, (term,), prior={"r0": 0.01})
    assert jaxcal.calibrate(rx90, term, free="theta*,r0").base_form == "file"
    # Unknown planes alone keep the file's form and its names (their coefficients take up
    # the base); with a sensor's data, or as known planes (in the world frame), the base
    # may switch, as far as the ranks say (`general_base_sees_more`).
    plane = jaxcal.plane_term(rx90, np.zeros((3, 6)), {0: ((0.0, 0.0, 1.0), 0.5)}, True)
    assert not uses_general_base(rx90, (plane,))
    assert uses_general_base(rx90, (term, plane))
    known = jaxcal.plane_term(rx90, np.zeros((3, 6)), {0: ((0.0, 0.0, 1.0), 0.5)}, False)
    assert uses_general_base(rx90, (known,)) and uses_general_base(rx90, (term, known))


def test_the_command_line_says_so_and_writes_the_general_base(
    tmp_path, rx90, registered_off_sideways
):
    term, held, truth = registered_off_sideways
    data = tmp_path / "pos.csv"
    jaxcal.save_data(data, rx90, "position", np.asarray(term.joints), np.asarray(term.targets))
    robot_path = jaxcal.bundled_robot_path("rx90")
    code, out, _ = cli("identifiable", robot_path, "--method", "position", "--json")
    doc = json.loads(out)
    assert code == 0 and doc["base_form"] == "general"
    assert doc["general_base"]["rank"] == doc["rank"] + 1  # the sideways translation
    code, out, _ = cli("identifiable", robot_path, "--method", "position")
    assert code == 0 and f"General base: rank {doc['general_base']['rank']}," in out
    # Known planes: from four planes on (the scale told from the base's translations).
    for planes, general in (("3", False), ("4", True)):
        code, out, _ = cli("identifiable", robot_path, "--method", "plane-known",
                           "--planes", planes, "--json")  # fmt: skip
        doc = json.loads(out)
        assert code == 0 and ("general_base" in doc) == general, planes
        assert doc.get("general_base", {"rank": doc["rank"] + 1})["rank"] == doc["rank"] + 1
    cal, report = tmp_path / "cal.toml", tmp_path / "cal.json"
    code, _, err = cli("calibrate", robot_path, data, "--method", "position", "--out", cal,
                       "--report", report)  # fmt: skip
    assert code == 0, err
    assert json.loads(report.read_text())["base_form"] == "general"
    assert "[base]" in cal.read_text() and "xyz = [" in cal.read_text()
    assert _held_out_error(jaxcal.load_robot(cal), held, truth) < 5e-5


def test_a_far_registration_is_named_and_its_suggested_prior_converges(rx90):
    """A tracker frame 0.4 m and 1 rad from the file's base (the file not registered at all):
    the registration message names base.* parameters; the --prior it suggests for them
    converges to the real robot (in the KK form the sideways part is not representable)."""
    rng = np.random.default_rng(8)
    general = with_general_base(rx90)
    v = general.as_dict()
    real = with_values(general, **{"base.x": 0.4, "base.y": -0.3, "base.yaw": v["base.yaw"] + 1.0})
    low, high = (np.asarray(b) for b in rx90.joint_bounds())
    fit, held = rng.uniform(low, high, (60, 6)), rng.uniform(low, high, (30, 6))
    measured = np.asarray(jaxcal.terminal_point(real, fit)) + rng.normal(0, 1e-5, (60, 3))
    term = jaxcal.position_term(rx90, fit, measured)
    far = jaxcal.calibrate(rx90, term)
    assert far.status == "implausible" and far.base_form == "general"
    assert "registration" in far.message
    named = {e["name"] for e in far.implausible}
    assert named and all(n.startswith("base.") for n in named), named
    truth = np.asarray(jaxcal.terminal_point(real, held))
    assert _held_out_error(far.robot, held, truth) < 5e-5  # the estimate itself is right
    prior = {name: 2.0 for name in named}
    accepted = jaxcal.calibrate(rx90, term, prior=prior)
    assert accepted.status == "converged" and accepted.base_form == "general"
    assert _held_out_error(accepted.robot, held, truth) < 5e-5


def _unit(v) -> tuple[float, float, float]:
    v = np.asarray(v, dtype=float)
    return tuple(v / np.linalg.norm(v))


# Four known planes in general position, within the RX-90's reach.
KNOWN_PLANES = {
    0: (_unit((0.1, 0.2, 1.0)), 0.3),
    1: (_unit((1.0, 0.3, 0.1)), 0.5),
    2: (_unit((-0.2, 1.0, 0.3)), 0.45),
    3: (_unit((0.7, 0.7, 0.5)), 0.6),
}


@pytest.fixture(scope="module")
def touches_registered_off_sideways(rx90):
    """The sideways-registered RX-90 of `registered_off_sideways` touching the four known
    planes (40 touches each, probe noise 1e-6 m: four planes determine the scale weakly, so
    the estimate's error off the planes is ~20 x the noise), and 40 configurations off the
    planes."""
    rng = np.random.default_rng(3)
    real = perturb(with_general_base(rx90), ErrorScale(5e-4, 5e-4), rng)
    v = real.as_dict()
    real = with_values(real, **{"base.x": v["base.x"] + 0.002, "base.y": v["base.y"] + 0.003,
                          "base.yaw": v["base.yaw"] + 0.003})  # fmt: skip
    data, planes = simulate_data(
        real, rx90, "plane-known", 160, rng, Noise(sensor=1e-6), planes=KNOWN_PLANES
    )
    low, high = (np.asarray(b) for b in rx90.joint_bounds())
    held = rng.uniform(low, high, (40, 6))
    return real, data, planes, held, np.asarray(jaxcal.terminal_point(real, held))


def test_three_known_planes_cannot_tell_the_arms_scale_from_the_base(
    rx90, touches_registered_off_sideways
):
    """Closed form: scaling every length by (1 + s) moves each point p to (1 + s) p, so a
    touch of the plane n . x = d moves by s d along n; a base translation t with n_k . t =
    -s d_k for three planes takes that back exactly. Four planes in general position see
    it. So only from four known planes does the general base identify more than the KK
    base (whose two translations, r0 and d1, leave the scale to stand in for the third)."""
    real, data, planes, _, _ = touches_registered_off_sideways
    s = 0.01
    params = np.where(real.structure.length_mask, 1.0 + s, 1.0) * np.asarray(real.params)
    normals = np.array([planes[k].normal for k in range(3)])
    offsets = np.array([planes[k].offset for k in range(3)])
    shift = np.linalg.solve(normals, -s * offsets)
    for axis, value in zip("xyz", shift, strict=True):
        params[real.structure.index[f"base.{axis}"]] += value
    scaled = real.with_params(params)
    points, moved = (np.asarray(jaxcal.terminal_point(r, data.joints)) for r in (real, scaled))
    for k in range(4):
        rows = data.ids == k
        n = np.asarray(planes[k].normal)
        # The touches are off their planes by the probe noise: that offset scales too.
        change = (moved[rows] - points[rows]) @ n - s * (points[rows] @ n - planes[k].offset)
        if k < 3:
            np.testing.assert_allclose(change, 0.0, atol=1e-12)
        else:
            assert np.min(np.abs(change)) > 1e-4  # s d_4 + n_4 . t, the same at every touch
    # Elsewhere the two robots are s |p| apart: three planes cannot locate the arm.
    assert np.min(np.linalg.norm(moved - points, axis=1)) > 1e-3

    def term_of(ids):
        rows = np.isin(data.ids, ids)
        chosen = {k: planes[k] for k in ids}
        return jaxcal.plane_term(rx90, data.joints[rows], chosen, False, plane_ids=data.ids[rows])

    assert not general_base_sees_more(rx90, (term_of([0, 1, 2]),))
    assert jaxcal.calibrate(rx90, term_of([0, 1, 2])).base_form == "file"
    assert general_base_sees_more(rx90, (term_of([0, 1, 2, 3]),))


def test_four_known_planes_are_calibrated_with_the_general_base(
    rx90, touches_registered_off_sideways
):
    _, data, planes, held, truth = touches_registered_off_sideways
    term = jaxcal.plane_term(rx90, data.joints, planes, False, plane_ids=data.ids)
    result = jaxcal.calibrate(rx90, term)
    assert result.status == "converged" and result.base_form == "general"
    assert result.rms_after < 2e-6  # probe noise 1e-6 m
    assert _held_out_error(result.robot, held, truth) < 1e-4
    # The KK form cannot move joint 1's axis sideways: it cannot fit the touches, and it is
    # millimetres off the real robot.
    kk = jaxcal.calibrate(rx90, term, regular_base=False)
    assert kk.base_form == "file" and kk.rms_after > 1e-5
    assert _held_out_error(kk.robot, held, truth) > 1e-3


def test_tracker_positions_with_plane_touches_use_the_general_base(
    rx90, touches_registered_off_sideways
):
    """The use case of several data sets on one arm (`--add`): a tracker's positions and
    touches of unknown planes. The planes' coefficients take up the base for the
    touches, but the positions see its sideways registration: rank +1 in the general form."""
    real, data, planes, held, truth = touches_registered_off_sideways
    rng = np.random.default_rng(9)
    low, high = (np.asarray(b) for b in rx90.joint_bounds())
    fit = rng.uniform(low, high, (40, 6))
    measured = np.asarray(jaxcal.terminal_point(real, fit)) + rng.normal(0, 1e-6, (40, 3))
    positions = jaxcal.position_term(rx90, fit, measured)
    # The fixture's touches, their planes now unknown (initial coefficients: the true ones).
    touches = jaxcal.plane_term(rx90, data.joints, planes, True, plane_ids=data.ids)
    assert not uses_general_base(rx90, (touches,))
    result = jaxcal.calibrate(rx90, (positions, touches))
    assert result.status == "converged" and result.base_form == "general"
    assert _held_out_error(result.robot, held, truth) < 2e-5  # noise 1e-6 m
    # (The file's KK form converges millimetres off: `benchmarks/general_base.py`.)


def test_a_registration_on_the_files_axis_is_not_flagged_as_poorly_determined(rx90):
    """A KK robot off nominal only in its KK parameters: the general base's base.y (the
    sideways registration; d1's error lies along x) comes out near zero, known to
    micrometres. Relative to its tiny value the standard deviation is large, but it is not
    poorly determined (FLAG_FLOOR_STD)."""
    rng = np.random.default_rng(11)
    real = perturb(rx90, ErrorScale(5e-4, 5e-4), rng)
    low, high = (np.asarray(b) for b in rx90.joint_bounds())
    fit = rng.uniform(low, high, (80, 6))
    measured = np.asarray(jaxcal.terminal_point(real, fit)) + rng.normal(0, 1e-5, (80, 3))
    result = jaxcal.calibrate(rx90, jaxcal.position_term(rx90, fit, measured))
    assert result.base_form == "general"
    estimate = float(result.robot.as_dict()["base.y"])
    assert result.std["base.y"] < 1e-5 and result.std["base.y"] > 0.5 * abs(estimate)
    assert "base.y" not in result.flagged()
