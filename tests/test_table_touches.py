"""Plane touches taken as a probe takes them (`jaxcal.patch_touches`), and the planar
calibration of such touches with and without a prior (issue 10's plane-touch experiment).

Independent truth: a plain NumPy DGM for where the touches are, and the real robot that made
the touches for what a calibration found."""

from pathlib import Path

import numpy as np
import numpy_oracle
import pytest
from props_support import cli

import jaxcal
from jaxcal import _basin as basin

MOTOMAN = Path(__file__).resolve().parents[1] / "benchmarks" / "motoman_like.toml"


def test_patch_touches_lie_in_their_patch_with_the_tool_along_the_normal():
    """The real robot's touches (NumPy DGM) lie on the plane (exactly without noise, at the
    probe's noise with it), within the patch radius, the tool axis within the tilt bound."""
    puma = jaxcal.load_robot(jaxcal.bundled_robot_path("puma560"))
    plane = jaxcal.Plane((0.0, 0.0, 1.0), -0.2)
    centre, radius, tilt = np.array([0.45, 0.1, -0.2]), 0.15, np.radians(30.0)
    rng = np.random.default_rng(3)
    joints = jaxcal.patch_touches(puma, plane, centre, radius, 40, rng, max_tilt=tilt)
    frames = numpy_oracle.dgm(puma.as_dict(), puma.structure.joint_types, joints)
    points, axes = frames[:, :3, 3], frames[:, :3, 2]
    np.testing.assert_allclose(points[:, 2], -0.2, atol=1e-9)
    assert np.all(np.linalg.norm(points - centre, axis=1) < radius)
    assert np.all(np.abs(axes[:, 2]) > np.cos(tilt))
    low, high = puma.joint_bounds()
    assert np.all((joints >= low) & (joints <= high))
    noisy = jaxcal.patch_touches(
        puma, plane, centre, radius, 400, rng, jaxcal.Noise(sensor=1e-3), max_tilt=tilt
    )
    heights = numpy_oracle.dgm(puma.as_dict(), puma.structure.joint_types, noisy)[:, 2, 3]
    # 400 draws: the sample std of N(0, 1 mm) is within 10% of it with ~95% probability.
    assert abs(np.std(heights + 0.2) / 1e-3 - 1.0) < 0.1
    with pytest.raises(ValueError, match="no touch of the plane"):
        jaxcal.patch_touches(puma, plane, np.array([5.0, 0.0, -0.2]), 0.1, 10, rng)
    for bad, match in (
        (dict(n=0), "at least one"),
        (dict(radius=-0.1), "radius"),
        (dict(max_tilt=2.0), "max_tilt"),
        (dict(centre=(0.4, 0.1)), "centre"),
    ):
        args = dict(centre=centre, radius=radius, n=10, max_tilt=tilt) | bad
        with pytest.raises(ValueError, match=match):
            jaxcal.patch_touches(puma, plane, rng=rng, **args)


def test_simulate_patch_writes_touches_of_the_patch(tmp_path):
    """`jaxcal simulate --patch`: every touch of the real robot it writes (NumPy DGM of the
    truth file) lies on its plane, in its patch, the tool within the tilt of the normal."""
    out, truth = tmp_path / "touches.csv", tmp_path / "truth.toml"
    code, _, err = cli(
        "simulate", jaxcal.bundled_robot_path("puma560"), "--method", "plane-unknown",
        "--configs", 30, "--out", out, "--truth", truth, "--seed", 5,
        "--plane=1:0,0,1,-0.2", "--plane=2:1,0,0,0.5",
        "--patch=1:0.45,0.1,-0.2,0.15", "--patch=2:0.5,0.0,0.1,0.2,40",
    )  # fmt: skip
    assert code == 0, err
    real = jaxcal.load_robot(truth)
    data = jaxcal.load_data(out, real, "plane-unknown")
    frames = numpy_oracle.dgm(real.as_dict(), real.structure.joint_types, data.joints)
    points, axes = frames[:, :3, 3], frames[:, :3, 2]
    first, second = data.ids == 1, data.ids == 2
    assert first.sum() == second.sum() == 15
    np.testing.assert_allclose(points[first, 2], -0.2, atol=1e-9)
    np.testing.assert_allclose(points[second, 0], 0.5, atol=1e-9)
    assert np.all(np.linalg.norm(points[first] - [0.45, 0.1, -0.2], axis=1) < 0.15)
    assert np.all(np.linalg.norm(points[second] - [0.5, 0.0, 0.1], axis=1) < 0.2)
    assert np.all(np.abs(axes[first, 2]) > np.cos(np.radians(35.0)))
    assert np.all(np.abs(axes[second, 0]) > np.cos(np.radians(40.0)))


@pytest.fixture(scope="module")
def table_touches():
    """A Motoman-like arm's real robot (2 mm / 2 mrad off nominal) touching three tables at
    different heights, 60 touches each in a patch of radius 0.28 m, the probe within 35 deg
    of vertical, 0.3 mm off the table and 2e-5 rad encoder noise."""
    nominal = jaxcal.load_robot(MOTOMAN)
    rng = np.random.default_rng(11)
    real = jaxcal.perturb(nominal, jaxcal.ErrorScale(2e-3, 2e-3, 0.0), rng)
    noise = jaxcal.Noise(sensor=3e-4, joints=2e-5)
    centres = ((0.95, 0.0, 0.30), (0.0, 0.85, 0.50), (0.10, -0.85, 0.10))
    joints, ids = [], []
    for k, centre in enumerate(centres, start=1):
        table = jaxcal.Plane((0.0, 0.0, 1.0), centre[2])
        joints.append(jaxcal.patch_touches(real, table, centre, 0.28, 60, rng, noise))
        ids.append(np.full(60, k))
    data = jaxcal.Dataset(
        "plane-unknown", np.concatenate(joints), np.zeros((180, 0)), np.concatenate(ids)
    )
    method = jaxcal.get_method("plane-unknown")
    return nominal, real, method.build_term(nominal, data, jaxcal.Context())


@pytest.fixture(scope="module")
def without_prior(table_touches):
    """The touches calibrated without a prior (the robust solve runs its search)."""
    nominal, _, term = table_touches
    return jaxcal.calibrate(nominal, term)


def _lengths(robot):
    return {n: float(robot.param(n)) for n in robot.parameter_names if n[0] in "drxyz"}


def test_table_touches_with_a_prior_find_the_real_lengths_and_without_one_are_flagged(
    table_touches, without_prior
):
    """With a prior the calibration converges and every identified length lands within
    2.5 mm of the real robot's (the real robot is up to 3 mm off nominal here; nominal is
    the start), no length collapses; without a prior these touches admit a collapsed robot,
    which must not end `converged` with it."""
    nominal, real, term = table_touches
    prior = jaxcal.PriorSpec(length=2e-3, angle=2e-3)
    result = jaxcal.calibrate(nominal, term, prior=prior)
    assert result.status == "converged", result.message
    after, truth = _lengths(result.robot), _lengths(real)
    identified = set(result.identifiability.identifiable)
    for name in after:
        assert abs(after[name] - truth[name]) < (2.5e-3 if name in identified else 0.01), name
    free = without_prior
    if free.status == "converged":
        after = _lengths(free.robot)
        assert all(abs(after[n] - truth[n]) < 0.01 for n in after), free.message
    else:
        assert free.status == "implausible", free.message
        # A collapse along the valley is named as such, not as a robot the data determine.
        assert "degenerate valley" in free.message and "determine it" not in free.message


def test_restarts_stop_when_two_attempts_agree_at_a_probe_floor(
    table_touches, without_prior, monkeypatch
):
    """The probe's floor (0.3 mm here) sits at ~0.2 x the initial normalised RMS, above
    AGREE_MAX, so only the absolute bound AGREE_ABS lets two agreeing attempts stop the
    restarts. Independent truth: the search with every restart run (AGREE_ABS = 0) ends in
    the same calibration."""
    nominal, _, term = table_touches
    found = without_prior.search
    assert found["searched"] and found["attempts"] == 2
    assert found["search_normalised_rms"] > basin.AGREE_MAX
    assert without_prior.rms_after < basin.AGREE_ABS
    # The search program reads the constant when traced: retrace it with the bound off (and
    # after the test, with the bound back on).
    monkeypatch.setattr(basin, "AGREE_ABS", 0.0)
    basin._search_jit.clear_cache()
    try:
        every = jaxcal.calibrate(nominal, term)
    finally:
        basin._search_jit.clear_cache()
    assert every.search["attempts"] > found["attempts"]  # the restarts ran
    assert every.status == without_prior.status
    np.testing.assert_allclose(np.asarray(every.x), np.asarray(without_prior.x), atol=1e-12)


def test_a_valley_of_the_arm_is_not_searched_again_with_the_tool_as_a_point(tmp_path, monkeypatch):
    """The Motoman-like arm with its probe described as a polar tool (10 mm off the last
    axis, so its d is kept), touching the three tables: without a prior the robot slides
    along a valley of the arm and ends `implausible` naming only arm lengths, each far from
    the real robot's; the tools' point form (which differs only in the tool's parameters) is
    not searched as well."""
    import jaxcal._calibrate as calibrate_module

    text = MOTOMAN.read_text().replace(
        "point = [0.0, 0.0, 0.25]", "alpha = 0.0\nd = 0.01\ntheta = 0.0\nr = 0.25"
    )
    assert "d = 0.01" in text
    (tmp_path / "polar.toml").write_text(text)
    nominal = jaxcal.load_robot(tmp_path / "polar.toml")
    rng = np.random.default_rng(12)
    real = jaxcal.perturb(nominal, jaxcal.ErrorScale(2e-3, 2e-3, 0.0), rng)
    noise = jaxcal.Noise(sensor=3e-4, joints=2e-5)
    tables = ((0.95, 0.0, 0.30), (0.0, 0.85, 0.50), (0.10, -0.85, 0.10))
    joints = [
        jaxcal.patch_touches(real, jaxcal.Plane((0.0, 0.0, 1.0), c[2]), c, 0.28, 60, rng, noise)
        for c in tables
    ]
    data = jaxcal.Dataset(
        "plane-unknown", np.concatenate(joints), np.zeros((180, 0)), np.repeat([1, 2, 3], 60)
    )
    term = jaxcal.get_method("plane-unknown").build_term(nominal, data, jaxcal.Context())
    attempts = []
    original = calibrate_module._calibrate_robot

    def counted(robot, terms, **settings):
        attempts.append(robot.parameter_names)
        return original(robot, terms, **settings)

    monkeypatch.setattr(calibrate_module, "_calibrate_robot", counted)
    result = jaxcal.calibrate(nominal, term)
    assert result.status == "implausible", result.message
    assert result.tool_form == "file" and len(attempts) == 1
    named = [e["name"] for e in result.implausible]
    assert named and not any(n.endswith("7") for n in named)
    for name in named:
        assert name[0] in "dr" and abs(result.robot.param(name) - real.param(name)) > 0.05
