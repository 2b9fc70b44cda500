"""What real-robot calibration needs beyond the paper (INTERFACE.md sections 7-10), each on
simulated data against an independent truth: several tools and point tools, a general base
frame, free / fixed parameters, priors (the MAP estimate of a linear case against its closed
form, posterior standard deviations against a Monte Carlo spread), plausibility, length
standards, held-out validation, and one-line errors for every new option."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import numpy_oracle as oracle
import pytest
from props_support import THREE_TOOL_ARM, cli, mukca_terms

import jaxcal
from jaxcal._calibrate import base_prior, plausibility_sigmas
from jaxcal._identifiability import Identifiability
from jaxcal._simulate import ErrorScale, Noise, perturb, simulate_data

# --- an independent FK of the new forms ------------------------------------------------------


def oracle_points(robot: jaxcal.Robot, q, tool: str) -> np.ndarray:
    """Terminal points of a robot whose tools are points, from the contract's products."""
    v = robot.as_dict()
    t_index = robot.n_joints + 1
    suffix = f".{tool}" if tool else ""
    out = []
    for row in np.atleast_2d(q):
        t = oracle.base_frame(v)
        for j, jtype in enumerate(robot.structure.joint_types, start=1):
            theta, r = v[f"theta{j}"], v[f"r{j}"]
            if jtype == "revolute":
                theta += row[j - 1]
            else:
                r += row[j - 1]
            t = (
                t
                @ oracle.rot("y", v.get(f"beta{j}", 0.0))
                @ oracle.rot("x", v[f"alpha{j}"])
                @ oracle.trans("x", v[f"d{j}"])
                @ oracle.rot("z", theta)
                @ oracle.trans("z", r)
            )
        local = [v[f"{a}{t_index}{suffix}"] for a in "xyz"] + [1.0]
        out.append((t @ np.array(local))[:3])
    return np.array(out)


@pytest.fixture(scope="module")
def arm():
    return jaxcal.robot_from_dict(THREE_TOOL_ARM)


def test_point_tools_and_general_base_match_the_contracts_product(arm, perturb):
    assert arm.parameter_names[:6] == (
        "base.x", "base.y", "base.z", "base.roll", "base.pitch", "base.yaw",
    )  # fmt: skip
    assert arm.parameter_names[-9:] == tuple(
        f"{a}7.{t}" for t in ("p1", "p2", "probe") for a in "xyz"
    )
    moved = perturb(arm, seed=4)
    q = np.random.default_rng(3).uniform(-1.5, 1.5, (12, 6))
    for tool in ("p1", "p2", "probe"):
        np.testing.assert_allclose(
            np.asarray(jaxcal.terminal_point(moved, q, tool=tool)),
            oracle_points(moved, q, tool),
            atol=1e-12,
        )


def test_several_tools_round_trip_through_a_file(arm, tmp_path, perturb):
    moved = perturb(arm, seed=5)
    path = tmp_path / "arm.toml"
    jaxcal.save_robot(moved, path)
    again = jaxcal.load_robot(path)
    assert again.structure == moved.structure
    np.testing.assert_allclose(np.asarray(again.params), np.asarray(moved.params), atol=1e-14)
    text = path.read_text()
    assert text.count("[[tool]]") == 3 and 'name = "probe"' in text and "xyz = [" in text


def test_three_tools_sharing_an_arm_are_calibrated_back_to_the_truth(arm):
    """Noise-free rows of three tools at the same configurations: one calibration from all
    of them reproduces the real robot's points for every tool on held-out configurations."""
    rng = np.random.default_rng(11)
    real = perturb(arm, ErrorScale(2e-3, 2e-3), rng)
    data, _ = simulate_data(real, arm, "position", 40, rng, tools=[0, 1, 2])
    assert data.n_configs == 120 and set(data.tools) == {0, 1, 2}
    term = jaxcal.position_term(arm, data.joints, data.targets, tools=data.tools)
    result = jaxcal.calibrate(arm, term)
    assert result.status == "converged"
    assert result.rms_after < 1e-10
    q = np.random.default_rng(12).uniform(-1.2, 1.2, (30, 6))
    for tool in ("p1", "p2", "probe"):
        error = jaxcal.terminal_point(result.robot, q, tool=tool) - jaxcal.terminal_point(
            real, q, tool=tool
        )
        assert np.max(np.abs(np.asarray(error))) < 1e-9


# --- free / fixed parameters -------------------------------------------------------------------


@pytest.fixture(scope="module")
def puma():
    return jaxcal.load_robot(jaxcal.bundled_robot_path("puma560"))


def _position(robot, seed, n=60, noise=1e-5, scale=1e-3):
    rng = np.random.default_rng(seed)
    real = perturb(robot, ErrorScale(scale, scale), rng)
    data, _ = simulate_data(real, robot, "position", n, rng, Noise(sensor=noise))
    return real, jaxcal.position_term(robot, data.joints, data.targets)


def test_free_and_fix_patterns(puma):
    _, term = _position(puma, 1)
    offsets = jaxcal.calibrate(puma, term, free="theta*")
    moved = {
        n for n, a, b in zip(puma.parameter_names, puma.params, offsets.robot.params, strict=True)
        if a != b
    }  # fmt: skip
    assert moved and all(n.startswith("theta") for n in moved)
    assert set(offsets.identifiability.identifiable) <= {n for n in puma.parameter_names}
    assert all(n.startswith("theta") for n in offsets.identifiability.identifiable)
    fixed = jaxcal.calibrate(puma, term, fix="d*,alpha2")
    for name in puma.parameter_names:
        if name.startswith("d") or name == "alpha2":
            assert fixed.robot.param(name) == puma.param(name)
            assert name in fixed.identifiability.fixed
    with pytest.raises(ValueError, match="--free pattern 'zeta\\*' matches no parameter"):
        jaxcal.calibrate(puma, term, free="zeta*")


# --- priors: a linear case in closed form, and honest posterior standard deviations -----------

# A Cartesian robot whose angles are held fixed: its terminal point is linear in the free
# lengths (every d and r), so the maximum a posteriori estimate has a closed form.
CARTESIAN = {
    "name": "cartesian",
    "joint": [
        {"type": "prismatic", "alpha": 0.0, "d": 0.1, "r": 0.2, "qmin": 0.0, "qmax": 0.5},
        {"type": "prismatic", "alpha": -1.5707963267948966, "d": 0.05, "r": 0.1, "qmin": 0.0,
         "qmax": 0.5},
        {"type": "prismatic", "alpha": 1.5707963267948966, "d": 0.02, "theta": 1.5707963267948966,
         "r": 0.1, "qmin": 0.0, "qmax": 0.5},
    ],
    "tool": {"d": 0.03, "r": 0.05},
}  # fmt: skip
LENGTHS = "d*,r*"


@pytest.fixture(scope="module")
def cartesian():
    return jaxcal.robot_from_dict(CARTESIAN)


def _linear_data(robot, seed, n=25, noise=2e-4):
    rng = np.random.default_rng(seed)
    truth = robot.with_params(np.asarray(robot.params) + 1e-3 * robot.structure.length_mask)
    q = rng.uniform(0.0, 0.5, (n, 3))
    clean = np.asarray(jaxcal.terminal_point(truth, q))
    return q, clean, rng


def _design_matrix(robot, q, names):
    """d P / d length by central differences on the NumPy oracle (exact: P is linear)."""
    values = robot.as_dict()
    columns = []
    for name in names:
        plus, minus = dict(values), dict(values)
        plus[name] += 1e-3
        minus[name] -= 1e-3
        p = oracle.dgm(plus, robot.structure.joint_types, q)[..., :3, 3]
        m = oracle.dgm(minus, robot.structure.joint_types, q)[..., :3, 3]
        columns.append(((p - m) / 2e-3).reshape(-1))
    base = oracle.dgm(values, robot.structure.joint_types, q)[..., :3, 3].reshape(-1)
    return np.stack(columns, axis=1), base


def test_map_estimate_of_a_linear_case_equals_its_closed_form(cartesian):
    q, clean, rng = _linear_data(cartesian, 2)
    noise, sigma = 2e-4, 1e-3
    measured = clean + noise * rng.normal(size=clean.shape)
    term = jaxcal.position_term(cartesian, q, measured)
    result = jaxcal.calibrate(
        cartesian, term, free=LENGTHS, prior=jaxcal.PriorSpec(length=sigma), noise=noise
    )
    assert result.status == "converged"
    names = list(result.identifiability.identifiable)
    a, base = _design_matrix(cartesian, q, names)
    x0 = np.array([cartesian.param(n) for n in names])
    # min |A (x - x0) + base - y|^2 / noise^2 + |x - x0|^2 / sigma^2, in closed form.
    lhs = a.T @ a / noise**2 + np.eye(len(names)) / sigma**2
    rhs = a.T @ (measured.reshape(-1) - base) / noise**2
    expected = x0 + np.linalg.solve(lhs, rhs)
    estimate = np.array([result.robot.param(n) for n in names])
    np.testing.assert_allclose(estimate, expected, rtol=0, atol=1e-10)
    posterior = np.sqrt(np.diagonal(np.linalg.inv(lhs)))
    np.testing.assert_allclose([result.std[n] for n in names], posterior, rtol=1e-8)
    report = result.report("position")
    for n, s in zip(names, posterior, strict=True):
        entry = report["identified"][n]
        assert entry["prior_std"] == sigma
        assert entry["data_share"] == pytest.approx(1 - (s / sigma) ** 2, rel=1e-8)


def test_posterior_std_matches_the_monte_carlo_spread(cartesian):
    """The spread of MAP estimates over noise draws, the truth drawn from the prior too, is
    the reported posterior standard deviation. The truth deviates in the identifiable
    (base) lengths only, so the prior on each base parameter is the one the truth follows."""
    sigma, noise, draws = 1e-3, 5e-4, 150
    rng = np.random.default_rng(7)
    q = rng.uniform(0.0, 0.5, (6, 3))  # few rows: the prior matters
    measured = np.asarray(jaxcal.terminal_point(cartesian, q))
    probe = jaxcal.calibrate(
        cartesian, jaxcal.position_term(cartesian, q, measured), free=LENGTHS, noise=noise,
        prior=jaxcal.PriorSpec(length=sigma),
    )  # fmt: skip
    names = list(probe.identifiability.identifiable)
    index = [cartesian.parameter_names.index(n) for n in names]
    errors, stds = [], None
    for _ in range(draws):
        values = np.asarray(cartesian.params).copy()
        values[index] += sigma * rng.normal(size=len(index))
        truth = cartesian.with_params(values)
        measured = np.asarray(jaxcal.terminal_point(truth, q)) + noise * rng.normal(size=(6, 3))
        result = jaxcal.calibrate(
            cartesian,
            jaxcal.position_term(cartesian, q, measured),
            free=LENGTHS,
            prior=jaxcal.PriorSpec(length=sigma),
            noise=noise,
            identifiability=probe.identifiability,
            plausible=jaxcal.Plausibility(enabled=False),
        )
        errors.append([result.robot.param(n) - truth.param(n) for n in names])
        stds = np.array([result.std[n] for n in names])
    spread = np.std(np.array(errors), axis=0)
    # With 150 draws the sample std is within ~12% of the truth (2 sigma of its own spread).
    ratio = spread / stds
    assert np.all((ratio > 0.75) & (ratio < 1.3)), ratio
    # The prior mattered: the posterior is well inside it.
    assert np.all(stds < 0.9 * sigma)


# --- plausibility ----------------------------------------------------------------------------


def test_a_real_deviation_of_a_dropped_parameter_is_not_implausible(cartesian):
    """r2 stands for r2 + d4 (beta = 1): a real robot 3 mm off in each moves the base r2 by
    6 mm, beyond 5 x its own 1 mm sigma but within 5 x sqrt(1^2 + 1^2) mm, its prior with
    what it absorbs; 5 mm in each (10 mm) is beyond that too, and named with that bound."""
    rng = np.random.default_rng(1)
    q = rng.uniform(0.0, 0.5, (25, 3))
    prior = jaxcal.PriorSpec(length=1e-3)
    for offset, expected in ((3e-3, "converged"), (5e-3, "implausible")):
        values = np.asarray(cartesian.params).copy()
        for name in ("r2", "d4"):
            values[cartesian.parameter_names.index(name)] += offset
        measured = np.asarray(jaxcal.terminal_point(cartesian.with_params(values), q))
        term = jaxcal.position_term(cartesian, q, measured)
        result = jaxcal.calibrate(cartesian, term, free=LENGTHS, prior=prior, noise=1e-5)
        assert result.identifiability.regrouping["r2"] == {"d4": pytest.approx(1.0)}
        assert result.status == expected, result.message
        moved = result.robot.param("r2") - cartesian.param("r2")
        assert moved == pytest.approx(2 * offset, abs=1e-5)
    assert [e["name"] for e in result.implausible] == ["r2"]
    assert result.implausible[0]["bound"] == pytest.approx(5 * np.sqrt(2) * 1e-3)


def _regrouped(regrouping: dict[str, dict[str, float]]) -> Identifiability:
    """A hand-written analysis: the kept names are regrouping's keys, the dropped ones the
    names they absorb."""
    kept = tuple(regrouping)
    dropped = tuple(sorted({d for absorbed in regrouping.values() for d in absorbed}))
    return Identifiability(
        parameters=kept + dropped, identifiable=kept, non_identifiable=dropped, no_effect=(),
        rank=len(kept), regrouping=regrouping, condition_number=1.0, sines={},
        rank_tol=1e-8, null_tol=1e-10, order=kept + dropped,
    )  # fmt: skip


def test_base_prior_adds_the_dropped_parameters_it_absorbs():
    """sigma_b^2 + sum beta^2 sigma_d^2 (eq. 5), written out by hand for two base
    parameters; a base parameter without a prior of its own stays without one."""
    ident = _regrouped({"a": {"d": 0.5}, "b": {}, "c": {"d": 2.0}})
    out = base_prior(ident, {"a": 0.002, "b": 0.003, "d": 0.004})
    assert out == pytest.approx({"a": np.hypot(0.002, 0.5 * 0.004), "b": 0.003})


def test_plausibility_widening_stops_at_the_bounds_without_a_prior():
    """A nearly unobservable kept parameter whose regrouping coefficient is in the thousands
    would get a bound of metres: the widening stops at 5 cm / 0.1 rad (their sigmas at 5
    sigmas), and never narrows a bound below the parameter's own."""
    ident = _regrouped({"theta7": {"d8": 1.0e4}, "r5": {"d8": 0.5}})
    sigmas = {"theta7": 0.005, "r5": 0.002, "d8": 0.002}
    out = plausibility_sigmas(ident, sigmas, jaxcal.Plausibility())
    assert out["theta7"] == pytest.approx(0.1 / 5)
    assert out["r5"] == pytest.approx(np.hypot(0.002, 0.5 * 0.002))
    wide_own = plausibility_sigmas(ident, {**sigmas, "theta7": 0.5}, jaxcal.Plausibility())
    assert wide_own["theta7"] == 0.5


def test_a_robot_moved_beyond_the_bounds_is_implausible(puma):
    """Errors of 6 cm / 0.12 rad identified exactly are, by the default bounds, not a robot
    anyone built; --plausible off (studies) accepts them."""
    real, term = _position(puma, 3, noise=0.0, scale=0.06)
    result = jaxcal.calibrate(puma, term)
    assert result.status == "implausible" and result.solver_status == "converged"
    assert result.implausible and all(abs(e["change"]) > e["bound"] for e in result.implausible)
    off = jaxcal.calibrate(puma, term, plausible=jaxcal.Plausibility(enabled=False))
    assert off.status == "converged"
    wide = jaxcal.calibrate(puma, term, plausible=jaxcal.Plausibility.parse("length=1,angle=1"))
    assert wide.status == "converged"


# --- length standards -------------------------------------------------------------------------


def test_known_distances_restore_the_scale_point_data_lose(puma):
    """A real robot 2% larger in every length: point data alone cannot see the scale (the
    distance between two fitted points comes out at the nominal scale); one known distance
    makes it identifiable and the calibrated robot measures it right."""
    rng = np.random.default_rng(8)
    values = np.asarray(puma.params) * np.where(puma.structure.length_mask, 1.02, 1.0)
    real = puma.with_params(values)
    data, _ = simulate_data(real, puma, "point", 60, rng, group_size=6)
    truth_points = np.array(
        [np.asarray(jaxcal.terminal_point(real, data.joints[data.ids == k])).mean(axis=0)
         for k in (0, 1)]
    )  # fmt: skip
    length = float(np.linalg.norm(truth_points[0] - truth_points[1]))
    plain = jaxcal.point_term(puma, data.joints, data.ids)
    standard = jaxcal.point_term(puma, data.joints, data.ids, distances={(0, 1): length})
    off = jaxcal.Plausibility(enabled=False)
    without = jaxcal.calibrate(puma, plain, plausible=off)
    with_length = jaxcal.calibrate(puma, standard, plausible=off)
    assert "d7" in without.identifiability.non_identifiable
    assert "d7" in with_length.identifiability.identifiable
    measured_without = jaxcal.validate(without.robot, standard)["point_distances"][0]["distance"]
    measured_with = jaxcal.validate(with_length.robot, standard)["point_distances"][0]["distance"]
    assert abs(measured_without - length) > 0.01 * length  # the scale was lost
    assert abs(measured_with - length) < 1e-8


# --- validation -------------------------------------------------------------------------------


def test_validate_figures_equal_a_numpy_computation(puma, tmp_path):
    rng = np.random.default_rng(9)
    real = perturb(puma, ErrorScale(1e-3, 1e-3), rng)
    data, _ = simulate_data(real, puma, "position", 50, rng, Noise(sensor=1e-4))
    term = jaxcal.position_term(puma, data.joints, data.targets)
    doc = jaxcal.validate(puma, term)
    values = puma.as_dict()
    predicted = oracle.dgm(values, puma.structure.joint_types, data.joints)[:, :3, 3]
    sizes = np.linalg.norm(predicted - data.targets, axis=1)
    assert doc["n_configs"] == 50
    assert doc["mean"] == pytest.approx(np.mean(sizes), rel=1e-12)
    assert doc["rms"] == pytest.approx(np.sqrt(np.mean(sizes**2)), rel=1e-12)
    assert doc["median"] == pytest.approx(np.median(sizes), rel=1e-12)
    assert doc["p95"] == pytest.approx(np.percentile(sizes, 95), rel=1e-12)
    assert doc["max"] == pytest.approx(np.max(sizes), rel=1e-12)
    # The command line prints the same object.
    path = tmp_path / "pos.csv"
    jaxcal.save_data(path, puma, "position", data.joints, data.targets)
    code, out, _ = cli("validate", jaxcal.bundled_robot_path("puma560"), path, "--method",
                        "position", "--json")  # fmt: skip
    assert code == 0
    printed = json.loads(out)
    for key in ("method", "n_configs", "mean", "rms", "median", "p95", "max"):
        assert printed[key] == (doc[key] if key != "method" else "position")


def test_validate_fits_only_the_unknown_plane(puma):
    """On touches of one plane, validate fits the plane and nothing of the robot: the real
    robot explains its own touches exactly, the nominal one does not."""
    rng = np.random.default_rng(10)
    real = perturb(puma, ErrorScale(2e-3, 2e-3), rng)
    plane = jaxcal.Plane.from_abc(0.3, 0.2, -1.5)
    data, _ = simulate_data(real, puma, "plane-unknown", 40, rng, planes={0: plane})
    start = {0: jaxcal.Plane.from_abc(0.31, 0.19, -1.52)}
    term = jaxcal.plane_term(puma, data.joints, start, unknown=True)
    assert jaxcal.validate(real, term)["max"] < 1e-9
    assert jaxcal.validate(puma, term)["rms"] > 1e-4


@pytest.mark.parametrize("chart", ["abc", "tilt"])
def test_validate_plane_fit_in_closed_form_equals_the_solve_and_numpy(puma, chart):
    """With the robot fixed, validate's planes (each plane's TLS plane, in closed form) are
    the least-squares planes: the LM fit reaches the same, and so does NumPy's SVD of each
    plane's centred terminal points (noisy touches of two planes)."""
    from jaxcal._validate import _closed_form_applies, _fit_unknowns, _planes_by_tls

    rng = np.random.default_rng(11)
    real = perturb(puma, ErrorScale(2e-3, 2e-3), rng)
    planes = {1: jaxcal.Plane.from_abc(0.3, 0.2, -1.5), 2: jaxcal.Plane.from_abc(0.5, -1.2, -0.8)}
    data, _ = simulate_data(real, puma, "plane-unknown", 60, rng, Noise(sensor=3e-4), planes=planes)
    start = {k: jaxcal.Plane.from_abc(*(np.asarray(p.abc()) * 1.02)) for k, p in planes.items()}
    term = jaxcal.plane_term(puma, data.joints, start, unknown=True, plane_ids=data.ids)
    term = dataclasses.replace(term, charts=(chart,) * term.n_labels)
    problem = jaxcal.Problem(puma.structure, (term,))
    x0 = problem.initial_vector(puma)
    assert _closed_form_applies(problem)
    closed = np.asarray(_planes_by_tls(problem, x0))
    solved = _fit_unknowns(problem, x0)
    assert int(solved.status) == 1
    np.testing.assert_allclose(closed, np.asarray(solved.x), rtol=1e-7, atol=1e-9)
    points = np.asarray(jaxcal.terminal_point(puma, data.joints))
    fitted = term.planes_at(closed)
    for p, (_, plane, _) in enumerate(fitted):
        on = points[np.asarray(term.labels) == p]
        centred = on - on.mean(axis=0)
        normal = np.linalg.svd(centred)[2][-1]
        normal *= np.sign(normal @ np.asarray(plane.normal))
        np.testing.assert_allclose(plane.normal, normal, atol=1e-9)
        assert plane.offset == pytest.approx(normal @ on.mean(axis=0), abs=1e-9)
    report = jaxcal.validate(puma, term)
    assert report["fit_status"] == "converged" and report["rms"] > 1e-4


def test_holdout_keeps_configurations_out_and_scores_them(puma, tmp_path):
    rng = np.random.default_rng(13)
    real = perturb(puma, ErrorScale(1e-3, 1e-3), rng)
    data, _ = simulate_data(real, puma, "position", 80, rng, Noise(sensor=1e-5))
    path = tmp_path / "pos.csv"
    jaxcal.save_data(path, puma, "position", data.joints, data.targets)
    report = tmp_path / "report.json"
    code, _, err = cli(
        "calibrate", jaxcal.bundled_robot_path("puma560"), path, "--method", "position",
        "--out", tmp_path / "cal.toml", "--report", report, "--holdout", "0.25",
    )  # fmt: skip
    assert code == 0, err
    doc = json.loads(report.read_text())
    assert doc["n_configs"] == 60 and doc["holdout"]["n_configs"] == 20
    assert doc["holdout"]["mean"] < 1e-4 < doc["holdout"]["nominal_mean"]


# --- the command line's new options -----------------------------------------------------------


@pytest.fixture(scope="module")
def position_file(tmp_path_factory, puma):
    tmp = tmp_path_factory.mktemp("options")
    rng = np.random.default_rng(14)
    real = perturb(puma, ErrorScale(1e-3, 1e-3), rng)
    data, _ = simulate_data(real, puma, "position", 40, rng, Noise(sensor=1e-5))
    path = tmp / "pos.csv"
    jaxcal.save_data(path, puma, "position", data.joints, data.targets)
    return tmp, path


@pytest.mark.parametrize(
    ("option", "fragment"),
    [
        (["--prior", "length"], "not KEY=SIGMA"),
        (["--prior", "length=-1"], "positive"),
        (["--prior", ""], "--prior is empty"),
        (["--plausible", ""], "--plausible is empty"),
        (["--prefer", " , "], "--prefer ' , ' names nothing"),
        (["--prior", "lenght=0.001"], "prior names unknown parameter 'lenght'"),
        (["--noise", "-1"], "--noise"),
        (["--plausible", "often"], "--plausible"),
        (["--free", "zeta*"], "matches no parameter"),
        (["--fix", "q*"], "matches no parameter"),
        (["--holdout", "1.5"], "--holdout"),
        (["--distance", "1,1,0.05"], "two different points"),
        (["--anchor", "1,2"], "--anchor"),
    ],
)
def test_bad_new_options_are_one_line_errors(position_file, option, fragment):
    tmp, path = position_file
    code, _, err = cli(
        "calibrate", jaxcal.bundled_robot_path("puma560"), path, "--method", "position",
        "--out", tmp / "cal.toml", "--force", *option,
    )  # fmt: skip
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxcal: error: ") and "Traceback" not in err
    assert fragment in lines[0], lines[0]


def test_unknown_tool_in_a_data_file_is_a_one_line_error(tmp_path, arm):
    robot_path = tmp_path / "arm.toml"
    jaxcal.save_robot(arm, robot_path)
    data = tmp_path / "data.csv"
    data.write_text("q1,q2,q3,q4,q5,q6,x,y,z,tool\n0,0,0,0,0,0,0.5,0,0.5,smr9\n")
    code, _, err = cli("calibrate", robot_path, data, "--method", "position", "--out",
                        tmp_path / "cal.toml")  # fmt: skip
    assert code == 2 and "no tool 'smr9'" in err and len(err.splitlines()) == 1


def test_prior_table_in_the_robot_file(tmp_path, puma):
    """A [prior] table (angles in the file's unit) is the prior calibrate uses; --prior
    entries take precedence."""
    text = jaxcal.robot_to_toml(puma) + "\n[prior]\nlength = 0.002\nangle = 0.1\ntheta2 = 0.05\n"
    path = tmp_path / "prior.toml"
    path.write_text(text)
    robot = jaxcal.load_robot(path)
    assert robot.info.prior["length"] == 0.002
    assert robot.info.prior["angle"] == pytest.approx(math.radians(0.1))
    assert robot.info.prior["theta2"] == pytest.approx(math.radians(0.05))
    _, term = _position(puma, 15)
    result = jaxcal.calibrate(robot, term, noise=1e-5)
    assert result.prior["theta2"] == pytest.approx(math.radians(0.05))
    assert result.prior["d3"] == 0.002
    assert (
        jaxcal.load_robot(path).info.prior
        == jaxcal.robot_from_dict(
            __import__("tomllib").loads(jaxcal.robot_to_toml(robot))
        ).info.prior
    )
    override = jaxcal.calibrate(robot, term, noise=1e-5, prior=jaxcal.PriorSpec(length=0.01))
    assert override.prior["d3"] == 0.01


POLAR_TOOLS = dict(
    THREE_TOOL_ARM,
    tool=[
        {"name": "probe", "gamma": 25.0, "b": 0.02, "alpha": 12.0, "d": 0.013, "theta": 30.0,
         "r": 0.09},
        {"name": "ball", "alpha": -8.0, "d": 0.004, "theta": 0.0, "r": 0.11},
        {"name": "smr", "point": [0.01, -0.02, 0.07]},
    ],
)  # fmt: skip


@pytest.mark.parametrize("method", ["position", "plane-unknown"])
def test_file_form_analysis_w_is_the_point_forms_times_the_tool_jacobian(method, perturb):
    """The file form's structural W, derived from the point form's by the chain rule
    (`point_form_jacobian`: general, polar and point tools), equals the file form's own
    jacfwd at the same configurations."""
    from jaxcal._calibrate import analysis_matrix, synthetic_terms
    from jaxcal._robot import point_form_jacobian, with_point_tools

    robot = perturb(jaxcal.robot_from_dict(POLAR_TOOLS), seed=8, scale=0.5)
    rng = np.random.default_rng(2)
    q = rng.uniform(-1.2, 1.2, (30, 6))
    tools = np.arange(30) % 3
    if method == "position":
        term = jaxcal.position_term(robot, q, rng.normal(size=(30, 3)), tools=tools)
    else:
        normal = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])
        term = jaxcal.plane_term(robot, q, {0: (normal, 0.3)}, unknown=True, tools=tools)
    problem = jaxcal.Problem(robot.structure, (term,))
    synthetic = synthetic_terms(robot, problem)
    own, names = analysis_matrix(robot, problem, synthetic=synthetic)
    regular = with_point_tools(robot)
    points, _ = analysis_matrix(
        regular, jaxcal.Problem(regular.structure, (term,)), synthetic=synthetic
    )
    k = problem.n_unknowns
    derived = np.concatenate([points[:, :k], points[:, k:] @ point_form_jacobian(robot)], 1)
    assert names == problem.parameter_names and derived.shape == own.shape
    np.testing.assert_allclose(derived, own, rtol=0, atol=1e-12 * np.max(np.abs(own)))
    # theta of a frame tool turns it about its own origin: no column at all.
    theta = names.index("theta7.ball")
    assert np.max(np.abs(derived[:, theta])) == 0.0


def test_a_floored_polar_tool_is_calibrated_as_its_point(puma):
    """A nominal polar tool with alpha != 0 loses d in the rank analysis; held at a nominal
    13 mm it cannot bring the point nearer axis 6 than 13 mm, where the real one is ~5 mm
    off. calibrate identifies the tool as a point instead and writes it back in the file's
    form: the real robot's points, to the noise-free data's precision."""
    nominal = puma.with_params(_set(puma, {"alpha7": 0.1, "d7": 0.013, "r7": 0.12}))
    real = nominal.with_params(_set(nominal, {"alpha7": 0.02, "d7": 0.005, "theta2": 0.003}))
    rng = np.random.default_rng(11)
    q = rng.uniform(*nominal.joint_bounds(), size=(80, 6))
    targets = np.asarray(jaxcal.terminal_point(real, q))
    ident = jaxcal.structural_identifiability(
        nominal, jaxcal.Problem(nominal.structure, (jaxcal.position_term(nominal, q, targets),))
    )
    assert "d7" in ident.non_identifiable and "alpha7" in ident.identifiable
    train = jaxcal.position_term(nominal, q[:60], targets[:60])
    result = jaxcal.calibrate(nominal, train)
    assert result.status == "converged" and result.tool_form == "point"
    assert result.robot.structure == nominal.structure
    held = np.linalg.norm(
        np.asarray(jaxcal.terminal_point(result.robot, q[60:])) - targets[60:], axis=1
    )
    assert np.max(held) < 1e-9
    nominal_error = np.linalg.norm(
        np.asarray(jaxcal.terminal_point(nominal, q[60:])) - targets[60:], axis=1
    )
    assert np.min(nominal_error) > 1e-3


def _set(robot, values):
    """The robot's parameter vector with the named entries replaced (radians, metres)."""
    params = np.asarray(robot.params).copy()
    for name, value in values.items():
        params[robot.parameter_names.index(name)] = value
    return params


def test_identifiable_says_when_calibrate_takes_the_tool_as_its_point(puma, tmp_path):
    """`jaxcal identifiable` on a floored polar tool (d dropped) names the point form that
    calibrate will use, with its analysis; a regular polar tool gets no such note."""
    floored = puma.with_params(_set(puma, {"alpha7": 0.1, "d7": 0.013, "r7": 0.12}))
    path = tmp_path / "floored.toml"
    jaxcal.save_robot(floored, path)
    code, out, _ = cli("identifiable", path, "--method", "position")
    assert code == 0 and "d7" in out.split("non-identifiable")[1].splitlines()[0]
    assert "calibrate identifies the tool as its point" in out
    code, out, _ = cli("identifiable", path, "--method", "position", "--json")
    doc = json.loads(out)
    assert doc["tool_form"] == "point"
    assert not {"x7", "y7", "z7"} & set(doc["point_form"]["non_identifiable"])
    assert {"x7", "y7", "z7"} <= set(doc["point_form"]["identifiable"])
    code, out, _ = cli("identifiable", jaxcal.bundled_robot_path("puma560"), "--method",
                       "position", "--json")  # fmt: skip
    assert code == 0 and "tool_form" not in json.loads(out)


def test_measured_panda_without_the_known_distance_keeps_its_scale():
    """Point data alone cannot see the scale, and a nearly unobservable theta7 regroups the
    tool's d8 at ~1e4 rad/m: a prior widened by that regrouping no longer holds the arm,
    which then shrinks (git 67a4163 widened the estimate's prior so and wrote this robot
    converged at a 5.3 mm socket distance). The vendored MUKCa Panda, trained on one tool
    position without --distance, must keep the 50 mm (caliper) between the sockets of the
    other position to 2 mm."""
    from jaxcal._bundled import bundled_path

    robot = jaxcal.load_robot(jaxcal.bundled_robot_path("panda_mukca"))
    method = jaxcal.get_method("point")

    def term(name, context):
        data = jaxcal.load_data(bundled_path("data", "mukca", name), robot, "point")
        return method.build_term(robot, data, context)

    train = term("front.csv", jaxcal.Context())
    result = jaxcal.calibrate(robot, train, prior=jaxcal.PriorSpec(length=2e-3, angle=5e-3))
    assert result.status == "converged", result.message
    sockets = jaxcal.Context(distances={(0, 1): 0.05})
    held = jaxcal.validate(result.robot, term("right.csv", sockets))
    assert abs(held["point_distances"][0]["distance"] - 0.05) < 2e-3
    assert held["mean"] < 1.5e-3


def test_an_off_registration_is_named_as_such_and_a_prior_on_it_accepts_it(puma):
    """An external sensor measures the arm well, but the robot file places it 8 cm / 0.15 rad
    away from where it stands in the sensor frame: the calibration is right and ends
    implausible (the contract's bounds hold for every parameter), with a message that names
    the registration, not a degenerate valley; a prior on those parameters accepts it."""
    rng = np.random.default_rng(21)
    index = puma.structure.index
    values = np.asarray(perturb(puma, ErrorScale(5e-4, 5e-4), rng).params).copy()
    values[index["d1"]] += 0.08
    values[index["theta0"]] += 0.15
    real = puma.with_params(values)
    data, _ = simulate_data(real, puma, "position", 60, rng, Noise(sensor=1e-5))
    term = jaxcal.position_term(puma, data.joints, data.targets)
    result = jaxcal.calibrate(puma, term)
    assert result.status == "implausible"
    assert {e["name"] for e in result.implausible} == {"d1", "theta0"}
    assert "registration" in result.message and "degenerate valley" not in result.message
    accepted = jaxcal.calibrate(puma, term, prior={"d1": 0.1, "theta0": 0.3})
    assert accepted.status == "converged", accepted.message
    q = rng.uniform(-1.0, 1.0, (50, 6))
    error = np.linalg.norm(
        np.asarray(jaxcal.terminal_point(accepted.robot, q))
        - np.asarray(jaxcal.terminal_point(real, q)), axis=1,
    )  # fmt: skip
    assert error.max() < 1e-4


def test_a_tool_determined_far_from_nominal_is_named_and_the_suggested_prior_accepts_it(puma):
    """A sensor between flange and ball makes the real tool 4 cm longer than the file's: the
    point data (with a known distance) determine it to a fraction of a millimetre, so the
    implausible verdict names a nominal that is wrong there, not a degenerate valley, and the
    prior it suggests gives a converged calibration that predicts held-out points of the
    real robot."""
    rng = np.random.default_rng(23)
    values = np.asarray(perturb(puma, ErrorScale(3e-4, 3e-4), rng).params).copy()
    values[puma.structure.index["r7"]] += 0.04
    real = puma.with_params(values)

    def term_of(data):
        points = [np.asarray(jaxcal.terminal_point(real, data.joints[data.ids == k])).mean(0)
                  for k in (0, 1)]  # fmt: skip
        length = float(np.linalg.norm(points[0] - points[1]))
        return jaxcal.point_term(puma, data.joints, data.ids, distances={(0, 1): length})

    train, _ = simulate_data(real, puma, "point", 60, rng, Noise(sensor=2e-5), group_size=30)
    held, _ = simulate_data(real, puma, "point", 60, rng, Noise(sensor=2e-5), group_size=30)
    prior = jaxcal.PriorSpec(length=1e-3, angle=1e-3)
    result = jaxcal.calibrate(puma, term_of(train), prior=prior)
    assert result.status == "implausible"
    assert "determine it there" in result.message and "degenerate valley" not in result.message
    moved = {e["name"] for e in result.implausible}
    assert moved and all(name.endswith("7") for name in moved), moved
    suggested = jaxcal.PriorSpec.parse(re.search(r"--prior (\S+)\)", result.message).group(1))
    assert suggested.length == 1e-3 and suggested.angle == 1e-3
    accepted = jaxcal.calibrate(puma, term_of(train), prior=suggested)
    assert accepted.status == "converged", accepted.message
    assert jaxcal.validate(puma, term_of(held))["mean"] > 0.01
    assert jaxcal.validate(accepted.robot, term_of(held))["mean"] < 1e-4


def test_a_measured_sensor_under_the_ball_is_named_and_the_suggested_prior_predicts_it():
    """Measured: MUKCa's panda_1 with a sensor between flange and ball
    (tests/data/mukca_panda1_sensor/README.md), 20-22 mm off on held-out positions with the
    bundled nominal. The documented settings end implausible on a change the data determine
    (the ball's z, about +35 mm); the prior the message prints converges, and the calibrated
    robot predicts the other position to the source's accuracy (<= 0.30 mm, sockets 50 mm
    apart to 0.2 mm)."""
    robot, term = mukca_terms("mukca_panda1_sensor")

    result = jaxcal.calibrate(robot, term("front.csv"), prior=jaxcal.PriorSpec(0.002, 0.005))
    assert result.status == "implausible"
    assert "determine it there" in result.message, result.message
    moved = {e["name"]: e["change"] for e in result.implausible}
    assert set(moved) == {"z8"} and 0.03 < moved["z8"] < 0.04, moved
    suggested = jaxcal.PriorSpec.parse(re.search(r"--prior (\S+)\)", result.message).group(1))
    accepted = jaxcal.calibrate(robot, term("front.csv"), prior=suggested)
    assert accepted.status == "converged", accepted.message
    assert jaxcal.validate(robot, term("left.csv"))["mean"] > 0.015
    held = jaxcal.validate(accepted.robot, term("left.csv"))
    assert held["mean"] < 0.30e-3
    assert abs(held["point_distances"][0]["distance"] - 0.05) < 0.2e-3
