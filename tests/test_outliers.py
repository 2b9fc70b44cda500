"""Gross outliers (a mislabeled point, a misread touch): rejected after the fit and reported.

Truth here is the data without the bad rows: a calibration that rejects them must equal the
calibration of the clean rows alone, and the closed-form point of a group must be the
weighted mean a NumPy computation gives.
"""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from props_support import cli, mukca_terms

import jaxcal
from jaxcal._measurements import term_residual
from jaxcal._sampling import _project_to_planes, generic_plane, joints_on_planes, terminal_points
from jaxcal._simulate import ErrorScale, Noise, perturb, simulate_data


@pytest.fixture(scope="module")
def puma():
    return jaxcal.load_robot(jaxcal.bundled_robot_path("puma560"))


@pytest.fixture(scope="module")
def points(puma):
    """Point data of a real robot 1 mm / 1 mrad off nominal: 10 points, 6 configurations
    each, encoders 1e-5 rad; and the distance between points 0 and 1 (a length standard:
    without one, point data admit a robot shrunk to a point)."""
    rng = np.random.default_rng(31)
    real = perturb(puma, ErrorScale(1e-3, 1e-3), rng)
    data, _ = simulate_data(real, puma, "point", 60, rng, Noise(joints=1e-5), group_size=6)
    ids = np.asarray(data.ids)
    ends = [np.asarray(jaxcal.terminal_point(real, data.joints[ids == k])).mean(0) for k in (0, 1)]
    return data.joints, ids, {(0, 1): float(np.linalg.norm(ends[0] - ends[1]))}


def _mislabel(ids, rows, into):
    dirty = ids.copy()
    dirty[rows] = into
    return dirty


def test_weighted_group_mean_equals_numpy(puma, points):
    """The point method's closed-form point is the w^2-weighted mean of its group (the
    least-squares point of the weighted rows); a weight-0 row does not move it."""
    joints, ids, _ = points
    weights = np.random.default_rng(2).uniform(0.5, 2.0, len(ids))
    weights[3] = 0.0
    term = jaxcal.point_term(puma, joints, ids, weight=weights)
    residual = np.asarray(term_residual(puma.structure, puma.params, None, term))
    p = np.asarray(jaxcal.terminal_point(puma, joints))
    expected = np.empty_like(p)
    for k in np.unique(ids):
        own = ids == k
        w2 = weights[own] ** 2
        expected[own] = p[own] - (w2[:, None] * p[own]).sum(axis=0) / w2.sum()
    np.testing.assert_allclose(residual, expected, rtol=0, atol=1e-13)


def test_mislabeled_point_rows_are_rejected_and_the_fit_is_the_clean_ones(puma, points):
    joints, ids, distances = points
    bad = np.array([0, 1])  # two configurations of point 0 recorded as point 5
    dirty = _mislabel(ids, bad, ids[30])
    result = jaxcal.calibrate(puma, jaxcal.point_term(puma, joints, dirty, distances=distances))
    assert result.status == "converged"
    assert [r["configuration"] for r in result.rejected] == bad.tolist()
    assert all(r["label"] == ids[30] for r in result.rejected)
    # The fit without them is the fit of the clean rows alone (same analysis, same start).
    keep = np.setdiff1d(np.arange(len(ids)), bad)
    alone = jaxcal.calibrate(
        puma, jaxcal.point_term(puma, joints[keep], dirty[keep], distances=distances),
        identifiability=result.identifiability,
    )  # fmt: skip
    np.testing.assert_allclose(result.robot.params, alone.robot.params, rtol=0, atol=1e-9)
    assert result.rms_after == pytest.approx(alone.rms_after, rel=1e-6)
    # Kept, they spoil the fit (the test can fail for a reason).
    kept = jaxcal.calibrate(
        puma, jaxcal.point_term(puma, joints, dirty, distances=distances), outliers="keep"
    )
    assert kept.rejected == ()
    clean = jaxcal.point_term(puma, joints, ids, distances=distances)
    error = jaxcal.validate(result.robot, clean)["mean"]
    assert error < 1e-4
    assert jaxcal.validate(kept.robot, clean)["mean"] > 10 * error
    report = result.report("point")
    assert report["outliers"] == "reject"
    assert [r["configuration"] for r in report["rejected"]] == bad.tolist()


def test_a_model_misfit_is_not_called_outliers(puma, points):
    """More than 10% of the configurations far off: nothing is rejected (the model or the
    data are wrong, not a few rows)."""
    joints, ids, distances = points
    bad = np.concatenate([np.flatnonzero(ids == k)[:2] for k in np.unique(ids)[:4]])  # 8 rows
    dirty = _mislabel(ids, bad, ids[-1])
    result = jaxcal.calibrate(puma, jaxcal.point_term(puma, joints, dirty, distances=distances))
    assert len(bad) > 0.1 * len(ids)
    assert result.rejected == ()


def test_gaussian_noise_rejects_nothing(puma):
    rng = np.random.default_rng(5)
    real = perturb(puma, ErrorScale(1e-3, 1e-3), rng)
    data, _ = simulate_data(real, puma, "position", 300, rng, Noise(sensor=1e-4, joints=1e-5))
    result = jaxcal.calibrate(puma, jaxcal.position_term(puma, data.joints, data.targets))
    assert result.status == "converged" and result.rejected == ()


def test_misread_touches_are_rejected(puma):
    """Three touches 5 mm off their plane among 150 (probe noise 10 um): rejected, and the
    calibration scores on held-out touches like the one of the clean touches."""
    rng = np.random.default_rng(41)
    plane = generic_plane(puma, rng)
    real = perturb(puma, ErrorScale(2e-3, 2e-3), rng)
    data, _ = simulate_data(
        real, puma, "plane-known", 150, rng, Noise(sensor=1e-5, joints=1e-5), planes={0: plane}
    )
    bad = np.sort(rng.choice(150, size=3, replace=False))
    normal, offset = plane
    moved, _ = _project_to_planes(
        real.structure, real.params, jnp.asarray(data.joints[bad]),
        jnp.asarray(np.tile(normal, (3, 1))), jnp.full(3, offset + 5e-3),
        jnp.asarray(real.joint_bounds()[0]),
    )  # fmt: skip
    dirty = data.joints.copy()
    dirty[bad] = np.asarray(moved)
    held = joints_on_planes(real, normal[None], np.array([offset]), 200, rng)

    def held_out(robot):
        return float(np.sqrt(np.mean((terminal_points(robot, held) @ normal - offset) ** 2)))

    clean = jaxcal.calibrate(puma, jaxcal.plane_term(puma, data.joints, {0: plane}, unknown=False))
    result = jaxcal.calibrate(puma, jaxcal.plane_term(puma, dirty, {0: plane}, unknown=False))
    assert sorted(r["configuration"] for r in result.rejected) == bad.tolist()
    assert all(r["size"] > 4e-3 for r in result.rejected)
    assert held_out(result.robot) <= 1.5 * held_out(clean.robot)


def test_cli_reports_rejected_rows_and_keeps_them_on_request(puma, points, tmp_path):
    joints, ids, distances = points
    dirty = _mislabel(ids, np.array([6, 7]), ids[30])
    known = f"0,1,{distances[0, 1]!r}"
    path = tmp_path / "points.csv"
    jaxcal.save_data(path, puma, "point", joints, ids=dirty)
    robot = jaxcal.bundled_robot_path("puma560")
    code, out, err = cli(
        "calibrate", robot, path, "--method", "point", "--distance", known,
        "--out", tmp_path / "cal.toml", "--report", tmp_path / "cal.json",
        "--html", tmp_path / "cal.html",
    )  # fmt: skip
    assert code == 0, err
    assert "2 configuration(s) rejected as gross outliers" in (tmp_path / "cal.html").read_text()
    line = next(x for x in out.splitlines() if "gross outlier" in x)
    assert f"{path} data rows 6 (id " in line and "--outliers keep" in line
    report = json.loads((tmp_path / "cal.json").read_text())
    assert [r["row"] for r in report["rejected"]] == [6, 7]
    assert all(r["file"] == str(path) for r in report["rejected"])
    # With a hold-out the fitted rows are a subset: the report still names the file's rows.
    code, out, err = cli(
        "calibrate", robot, path, "--method", "point", "--distance", known,
        "--out", tmp_path / "held.toml", "--report", tmp_path / "held.json", "--holdout", "0.2",
    )  # fmt: skip
    assert code == 0, err
    held = json.loads((tmp_path / "held.json").read_text())["rejected"]
    assert held and {r["row"] for r in held} <= {6, 7}
    code, out, err = cli(
        "calibrate", robot, path, "--method", "point", "--distance", known,
        "--out", tmp_path / "keep.toml", "--report", tmp_path / "keep.json", "--outliers", "keep",
    )  # fmt: skip
    assert code == 1 and "implausible" in err, err  # kept, they bend the robot out of bounds
    assert "gross outlier" not in out
    kept = json.loads((tmp_path / "keep.json").read_text())
    assert kept["outliers"] == "keep" and kept["rejected"] == []
    assert kept["rms_after"] > 10 * report["rms_after"]
    code, _, err = cli(
        "calibrate", robot, path, "--method", "point", "--out", tmp_path / "x.toml",
        "--outliers", "sometimes",
    )  # fmt: skip
    assert code == 2 and len(err.splitlines()) == 1 and "--outliers" in err, err


def test_a_measured_mislabeled_stretch_is_rejected():
    """Measured: MUKCa's panda_7 `left` recording files six configurations seated in socket 1
    under socket 0 (tests/data/mukca_panda7/README.md). The documented Panda settings (prior,
    the 50 mm distance) must reject exactly those six and calibrate as on clean data: the
    other position's sockets 50 mm apart to 0.2 mm, its held-out error sub-millimetre (kept,
    the six bend the arm: 4-5 mm there)."""
    robot, term = mukca_terms("mukca_panda7")

    prior = jaxcal.PriorSpec(length=2e-3, angle=5e-3)
    result = jaxcal.calibrate(robot, term("left.csv"), prior=prior)
    assert result.status == "converged", result.message
    assert [r["configuration"] for r in result.rejected] == list(range(30, 36))
    assert all(abs(r["size"] - 0.05) < 2e-3 for r in result.rejected)  # the other socket
    held = jaxcal.validate(result.robot, term("right.csv"))
    assert abs(held["point_distances"][0]["distance"] - 0.05) < 2e-4
    assert held["mean"] < 0.5e-3 and held["outliers"] == []
    # validate names the six in the file it is given (about each socket's median), and its
    # figures still count them: the socket mean they drag sits 8 mm off.
    own = jaxcal.validate(result.robot, term("left.csv"))
    assert [o["configuration"] for o in own["outliers"]] == list(range(30, 36))
    assert all(abs(o["size"] - 0.05) < 2e-3 for o in own["outliers"])
    assert own["point_distances"][0]["distance"] < 0.045
    kept = jaxcal.calibrate(robot, term("left.csv"), prior=prior, outliers="keep")
    assert jaxcal.validate(kept.robot, term("right.csv"))["mean"] > 3e-3


def test_the_measured_mislabeled_stretch_is_screened_at_the_start_with_any_prior():
    """The same panda_7 `left` recording without a prior, and with a looser one (5 mm /
    10 mrad): at the nominal robot the six rows sit only 5.8-6.6 x the 9 mm median from
    socket 0 (below the 8 x bound), and the first fit bent to them (no prior: implausible at
    5.6 mm RMS, nothing rejected; 5 mm / 10 mrad: converged 10 mm off on `right`). They lie
    3-7 mm from socket 1's median, so the start screens them as filed under the wrong id:
    rejected, and the other position is predicted as with the documented prior."""
    robot, term = mukca_terms("mukca_panda7")
    for prior in (None, jaxcal.PriorSpec(length=5e-3, angle=1e-2)):
        result = jaxcal.calibrate(robot, term("left.csv"), prior=prior)
        assert result.status == "converged", result.message
        assert [r["configuration"] for r in result.rejected] == list(range(30, 36))
        held = jaxcal.validate(result.robot, term("right.csv"))
        assert held["mean"] < 0.5e-3 and abs(held["point_distances"][0]["distance"] - 0.05) < 2e-4
    # validate names them at the nominal robot too (its figures still count them).
    nominal = jaxcal.validate(robot, term("left.csv"))
    assert [o["configuration"] for o in nominal["outliers"]] == list(range(30, 36))


def test_rows_filed_under_another_point_are_named_and_right_ones_are_not(puma):
    """`filed_under_another_point` on constructed clouds (independent truth: which rows were
    moved): two points 50 mm apart, each cloud spread ~9 mm (a nominal robot's errors); rows
    of point 1 filed under point 0 are named, rows of point 0 far out in its own cloud (3.5 x
    its median, but nearer their own point) are not, nor is anything of a single point."""
    from jaxcal._outliers import filed_under_another_point

    rng = np.random.default_rng(5)
    centres = np.array([[0.4, 0.1, 0.2], [0.45, 0.1, 0.2]])
    ids = np.repeat([0, 1], 30)
    spread = 9e-3 / 1.54  # a 3-D Gaussian's median distance is 1.54 sigma
    points = centres[ids] + spread * rng.normal(size=(60, 3))
    points[5] = centres[0] + [0.0, 0.035, 0.0]  # far out in its own cloud, away from point 1
    moved = np.array([30, 31, 32, 33])
    filed = ids.copy()
    filed[moved] = 0
    joints = np.zeros((60, 6))
    term = jaxcal.point_term(puma, joints, filed)
    named = np.flatnonzero(filed_under_another_point(term, points))
    assert named.tolist() == moved.tolist()
    single = jaxcal.point_term(puma, joints, np.zeros(60, dtype=int))
    assert not filed_under_another_point(single, points).any()


def test_outliers_a_bent_fit_hides_are_found_on_trial(puma):
    """Two of 36 position measurements 20 mm off (a reflector seen through a reflection):
    with 27 parameters the least-squares fit bends towards them until they sit only ~7 x the
    median (measured on the IRB 120 data so corrupted), below the bound; on trial (refitted
    without them) they stand at 20 mm over a 10 um median and go. The fit then equals the fit
    of the clean rows alone."""
    rng = np.random.default_rng(12)
    real = perturb(puma, ErrorScale(1e-3, 1e-3), rng)
    data, _ = simulate_data(real, puma, "position", 36, rng, Noise(sensor=1e-5))
    targets = data.targets.copy()
    bad = np.array([3, 20])
    targets[bad, 0] += 0.02
    term = jaxcal.position_term(puma, data.joints, targets)
    result = jaxcal.calibrate(puma, term)
    assert [r["configuration"] for r in result.rejected] == bad.tolist()
    assert all(abs(r["size"] - 0.02) < 1e-3 for r in result.rejected)
    keep = np.setdiff1d(np.arange(36), bad)
    alone = jaxcal.calibrate(
        puma, jaxcal.position_term(puma, data.joints[keep], targets[keep]),
        identifiability=result.identifiability,
    )  # fmt: skip
    np.testing.assert_allclose(result.robot.params, alone.robot.params, rtol=0, atol=1e-9)
    kept = jaxcal.calibrate(puma, term, outliers="keep")
    rows = kept.report("position")["residuals"]["after"]
    others = np.delete(np.asarray(rows), bad)
    # Kept, they are hidden below the bound by the fit they bend (the case the trial is for).
    assert max(rows[i] for i in bad) < 8 * np.median(others)


def test_configuration_sizes_of_a_point_term_with_rejected_rows_equal_numpy(puma, points):
    """The sizes the report and the outlier rounds read (`_sizes_at`): each configuration's
    distance to the mean of its point's *kept* configurations, rejected ones (weight 0)
    included in the sizes but not in the means; a NumPy FK of the contract's products."""
    import numpy_oracle as oracle

    from jaxcal._calibrate import _sizes_at

    joints, ids, _ = points
    weight = np.full(len(ids), 2.0)
    weight[[1, 7, 20]] = 0.0
    term = jaxcal.point_term(puma, joints, ids).with_weight(weight)
    problem = jaxcal.Problem(puma.structure, (term,))
    x = problem.initial_vector(puma)
    ((sizes, orientation),) = _sizes_at(problem, x)
    tips = oracle.dgm(puma.as_dict(), puma.structure.joint_types, joints)[:, :3, 3]
    expected = np.empty(len(ids))
    for k in np.unique(ids):
        on_k = ids == k
        centre = tips[on_k & (weight > 0)].mean(axis=0)
        expected[on_k] = np.linalg.norm(tips[on_k] - centre, axis=1)
    assert orientation is None
    np.testing.assert_allclose(sizes, expected, rtol=1e-9, atol=1e-13)
