"""Measurement design (`jaxcal design`, `jaxcal._design`): the criteria against NumPy, their
gradients in the joint readings against finite differences, designed configurations on the
constraint and within the limits, better than random on their own criterion, and the command
line end to end with its one-line errors.

One small 4-axis arm is used throughout, with and without joint limits: the limits are data
(`RobotInfo`), so both share every compiled program and the whole file stays fast.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal import _design
from jaxcal._methods import Context, get_method, synthetic_term
from jaxcal._planes import Plane
from jaxcal._problem import Problem
from jaxcal._sampling import generic_plane
from jaxcal.cli import main

ARM = {
    "name": "design test arm",
    "angle_unit": "rad",
    "base": {"theta": 0.1, "r": 0.2},
    "joint": [
        {"type": "revolute", "alpha": 0.1, "d": 0.05, "theta": 0.0, "r": 0.3},
        {"type": "revolute", "alpha": -1.4, "d": 0.02, "theta": 0.2, "r": 0.05},
        {"type": "revolute", "alpha": 0.0, "d": 0.35, "theta": 0.0, "r": 0.02},
        {"type": "revolute", "alpha": 1.5, "d": 0.03, "theta": -0.1, "r": 0.25},
    ],
    "tool": {"alpha": 0.0, "d": 0.05, "theta": 0.0, "r": 0.1},
}
LIMITS = [(-2.5, 2.5), (-2.0, 1.0), (-2.4, 2.4), (-2.8, 2.8)]
K = 24
FAST = {"n_candidates": 200, "steps": 50}


def _arm(limits: bool) -> jaxcal.Robot:
    doc = json.loads(json.dumps(ARM))
    if limits:
        for joint, (low, high) in zip(doc["joint"], LIMITS, strict=True):
            joint["qmin"], joint["qmax"] = low, high
    return jaxcal.robot_from_dict(doc, source="test arm")


@pytest.fixture(scope="module", params=[True, False], ids=["limits", "no-limits"])
def arm(request):
    return _arm(request.param)


@pytest.fixture(scope="module")
def planes():
    robot = _arm(True)
    return {
        p: Plane.coerce(generic_plane(robot, np.random.default_rng(seed)))
        for p, seed in ((0, 3), (1, 8))
    }


def _numpy_criteria(w):
    """D, A, E, O4 written out from W^T W and its eigenvalues (an independent route)."""
    m = w.T @ w
    eig = np.linalg.eigvalsh(m)
    sign, logdet = np.linalg.slogdet(m)
    assert sign > 0
    s_min, s_max = np.sqrt(eig[0]), np.sqrt(eig[-1])
    return {"D": logdet, "A": np.trace(np.linalg.inv(m)), "E": s_min, "O4": s_min**2 / s_max}


def test_criteria_match_numpy():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(30, 7)) @ np.diag([1.0, 2.0, 0.5, 3.0, 1.5, 0.2, 1.0])
    expected = _numpy_criteria(w)
    for name, value in expected.items():
        got = float(_design.criterion_value(jnp.asarray(w), name))
        assert np.isclose(got, value, rtol=1e-10), name
        assert np.isclose(_design.host_value(w, name), value, rtol=1e-10), name
    loss = {n: float(_design.criterion_loss(jnp.asarray(w), n)) for n in expected}
    assert np.isclose(loss["D"], -expected["D"] / 7, rtol=1e-12)
    assert np.isclose(loss["A"], np.log(expected["A"]), rtol=1e-12)
    assert np.isclose(loss["E"], -np.log(expected["E"]), rtol=1e-12)
    assert np.isclose(loss["O4"], -np.log(expected["O4"]), rtol=1e-12)
    with pytest.raises(ValueError, match="unknown design criterion"):
        _design.criterion_value(jnp.asarray(w), "G")


def test_prediction_transform_turns_a_into_v():
    """trace((W^T W)^-1 M) is the A criterion of W T, T = prediction_transform(M)."""
    rng = np.random.default_rng(4)
    w = rng.normal(size=(40, 6))
    g = rng.normal(size=(500, 3, 6)) * np.array([1.0, 0.3, 2.0, 1.0, 0.5, 1.2])
    m_r = np.einsum("nrb,nrc->bc", g, g) / 500
    expected = np.trace(np.linalg.solve(w.T @ w, m_r))
    t = _design.prediction_transform(m_r)
    assert np.isclose(float(_design.criterion_value(jnp.asarray(w @ t), "A")), expected)
    # Invariant to the column scaling (a diagonal change of units).
    s = np.diag([1e-3, 2.0, 0.5, 1.0, 3.0, 1e-2])
    ts = _design.prediction_transform(s @ m_r @ s)
    assert np.isclose(_design.host_value(w @ s @ ts, "A"), expected)


def _position_problem(robot, n=10, seed=1):
    rng = np.random.default_rng(seed)
    template = get_method("position").template_term(robot, Context(), rng)
    problem = Problem(robot.structure, (synthetic_term(robot, template, n, rng),))
    ident = jaxcal.structural_identifiability(robot, Problem(robot.structure, (template,)))
    kept = tuple(int(i) for i in np.flatnonzero(ident.kept_mask))
    x = problem.initial_vector(robot)
    return problem, x, kept, _design.parameter_scale(problem, kept)


def test_criterion_gradients_in_the_readings_match_finite_differences():
    """Each public criterion differentiated in the joint readings (forward mode here: one
    compile for all four) against central differences."""
    robot = _arm(True)
    problem, x, kept, scale = _position_problem(robot)
    q = problem.terms[0].joints

    def values(q):
        p = _design.with_joints(problem, q)
        return jnp.stack([_design.design_criterion(p, x, kept, scale, c) for c in _design.CRITERIA])

    jacobian = np.asarray(jax.jit(jax.jacfwd(values))(q))  # (4, n_configs, n_joints)
    values_jit = jax.jit(values)
    h = 1e-6
    rng = np.random.default_rng(2)
    for i, j in zip(rng.integers(0, q.shape[0], 6), rng.integers(0, q.shape[1], 6), strict=True):
        fd = np.asarray(values_jit(q.at[i, j].add(h))) - np.asarray(values_jit(q.at[i, j].add(-h)))
        fd = fd / (2 * h)
        for c, name in enumerate(_design.CRITERIA):
            scale_c = np.max(np.abs(jacobian[c]))
            assert np.isclose(jacobian[c, i, j], fd[c], rtol=1e-5, atol=1e-7 * scale_c), name


def test_refinement_gradient_is_the_reverse_mode_gradient():
    """The refinement's forward-over-forward gradient equals `jax.grad` of the public loss
    (reverse over forward), which a user's own optimiser would take."""
    robot = _arm(True)
    problem, x, kept, scale = _position_problem(robot)
    q = problem.terms[0].joints
    low, high = (jnp.asarray(v) for v in robot.joint_bounds())
    setting = _design._Setting(
        problem, x, jnp.asarray(scale), low, high, jnp.zeros(4, dtype=bool), high - low,
        jnp.zeros((q.shape[0], 3)), jnp.zeros(q.shape[0]), jnp.zeros(q.shape[0], jnp.int32),
    )  # fmt: skip
    loss, grad = jax.jit(_design._loss_and_gradient, static_argnums=(2, 3))(setting, q, kept, "D")
    public = jax.jit(
        jax.value_and_grad(
            lambda v: jaxcal.design_loss(_design.with_joints(problem, v), x, kept, scale, "D")
        )
    )
    loss_r, reverse = public(q)
    assert np.isclose(float(loss), float(loss_r), rtol=1e-13)
    assert np.allclose(grad, reverse, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(reverse))))


def _gap(robot, result):
    points = np.asarray(jaxcal.terminal_point(robot, result.joints))
    normals = np.array([result.planes[p].normal for p in result.plane_ids])
    offsets = np.array([result.planes[p].offset for p in result.plane_ids])
    return np.abs(np.sum(normals * points, axis=1) - offsets)


def _within(robot, joints):
    low, high = robot.joint_bounds()
    return np.all((joints >= low) & (joints <= high))


def test_plane_design_on_the_planes_within_limits_and_better_than_random(arm, planes):
    result = jaxcal.design(arm, "plane-known", K, Context(planes=planes), criterion="A", **FAST)
    assert result.joints.shape == (K, 4)
    assert np.max(_gap(arm, result)) <= 1e-9
    assert result.max_gap <= 1e-9
    assert _within(arm, result.joints)
    assert np.bincount(result.plane_ids).tolist() == [K // 2, K // 2]  # spread over both
    assert result.value < result.random_value  # A: smaller is better
    assert result.value <= result.pool_value
    # The reported value is the criterion of the written configurations, recomputed here.
    problem = Problem(
        arm.structure,
        (jaxcal.plane_term(arm, result.joints, planes, False, result.plane_ids),),
    )
    names = problem.parameter_names
    kept = tuple(names.index(n) for n in result.identifiable)
    w = np.asarray(jaxcal.observation_matrix(problem, problem.initial_vector(arm)))[:, kept]
    assert np.isclose(_numpy_criteria(w * 1e-3)["A"], result.value, rtol=1e-8)


def test_position_design_within_limits_and_better_than_random(arm):
    for criterion, finish in (("D", True), ("O4", False), ("V", False)):
        result = jaxcal.design(arm, "position", K, criterion=criterion, a_finish=finish, **FAST)
        assert _within(arm, result.joints)
        assert _design.better(result.value, result.random_value, criterion)
        if finish:  # the A finish kept 90% of D per parameter and did not raise A
            before = result.a_finish
            b = len(result.identifiable)
            assert result.value >= before["value_before"] + b * np.log(0.9) - 1e-9
            assert result.trace_covariance["design"] <= before["trace_covariance_before"]
        else:
            assert result.a_finish is None
        assert result.plane_ids is None and result.max_gap is None
        doc = result.to_json()
        for key in ("criterion", "value", "random_value", "pool_value", "n_iterations"):
            assert key in doc


def test_design_refuses_bad_requests(planes):
    robot = _arm(True)
    with pytest.raises(ValueError, match="needs the plane"):
        jaxcal.design(robot, "plane-known", K)
    with pytest.raises(ValueError, match="design supports"):
        jaxcal.design(robot, "point", K)
    with pytest.raises(ValueError, match="too few configurations"):
        jaxcal.design(robot, "position", 2, **FAST)
    far = {0: Plane((0.0, 0.0, 1.0), 25.0)}
    with pytest.raises(ValueError, match="out of reach"):
        jaxcal.design(robot, "plane-known", K, Context(planes=far), **FAST)


def _plane_option(plane: Plane) -> str:
    n = plane.normal
    return f"--plane={n[0]!r},{n[1]!r},{n[2]!r},{plane.offset!r}"


def _write_arm(tmp_path, limits=True):
    path = tmp_path / "arm.toml"
    jaxcal.save_robot(_arm(limits), path)
    return path


def test_cli_design_end_to_end(tmp_path, capsys, planes):
    robot_path = _write_arm(tmp_path)
    out = tmp_path / "design.csv"
    argv = ["design", robot_path, "--method", "plane-known", "--configs", K, "--out", out]
    argv += [_plane_option(planes[0]), _plane_option(planes[1])]
    argv += ["--candidates", 200, "--steps", 50, "--json"]
    assert main([str(a) for a in argv]) == 0
    doc = json.loads(capsys.readouterr().out)
    for key in ("criterion", "value", "random_value", "pool_value", "trace_covariance"):
        assert key in doc
    assert doc["criterion"] == "A" and doc["value"] < doc["random_value"]
    text = out.read_text()
    assert "design" in text.splitlines()[0] and text.startswith("#")
    robot = jaxcal.load_robot(robot_path)
    data = jaxcal.load_data(out, robot, "plane-known")
    assert data.joints.shape == (K, 4) and sorted(set(data.ids.tolist())) == [0, 1]
    assert _within(robot, data.joints)
    points = np.asarray(jaxcal.terminal_point(robot, data.joints))
    gaps = [
        abs(float(planes[p].distance(x[None])[0])) for p, x in zip(data.ids, points, strict=True)
    ]
    assert max(gaps) <= 1e-9

    # The same output again needs --force; the position design writes joints only.
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2 and "--force" in err
    out2 = tmp_path / "position.csv"
    argv = ["design", robot_path, "--method", "position", "--configs", K, "--out", out2]
    assert main([str(a) for a in argv + ["--candidates", 200, "--steps", 50]]) == 0
    header = [line for line in out2.read_text().splitlines() if not line.startswith("#")][0]
    assert header == "q1,q2,q3,q4"
    assert "as precise" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, fragment",
    [
        (["--method", "plane-known", "--configs", "24"], "needs the plane"),
        (["--method", "position", "--configs", "0"], "--configs 0"),
        (["--method", "point", "--configs", "24"], "invalid choice"),
        (["--method", "position", "--configs", "24", "--criterion", "G"], "invalid choice"),
        (["--method", "position", "--configs", "24", "--plane=1,2,3"], "plane methods"),
        (["--method", "position", "--configs", "24", "--candidates", "10"], "--candidates"),
        (["--method", "plane-known", "--configs", "24", "--plane=0,0,0"], "degenerate"),
        (["--method", "position", "--configs", "2"], "too few configurations"),
        (["--method", "position", "--configs", "24", "--prior", "length"], "--prior"),
    ],
)
def test_cli_design_user_errors(tmp_path, capsys, extra, fragment):
    robot_path = _write_arm(tmp_path)
    code = main(["design", str(robot_path), "--out", str(tmp_path / "d.csv")] + extra)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith("jaxcal: error: ") and fragment in lines[0], lines[0]
    assert not (tmp_path / "d.csv").exists()


def test_cli_design_never_overwrites_its_input(tmp_path, capsys):
    robot_path = _write_arm(tmp_path)
    before = robot_path.read_text()
    argv = ["design", robot_path, "--method", "position", "--configs", K, "--out", robot_path]
    code = main([str(a) for a in argv + ["--force"]])
    assert code == 2 and "also an input" in capsys.readouterr().err
    assert robot_path.read_text() == before
    missing = tmp_path / "missing.toml"
    argv = ["design", missing, "--method", "position", "--configs", K, "--out", tmp_path / "x"]
    assert main([str(a) for a in argv]) == 2
    assert "not found" in capsys.readouterr().err


def test_design_criterion_composes_with_jit_and_vmap():
    """The public criterion scores a batch of candidate sets in one compiled call."""
    robot = _arm(True)
    problem, x, kept, scale = _position_problem(robot, n=10)
    q = problem.terms[0].joints
    batch = jnp.stack([q, q + 0.01, q - 0.02])

    def crit(q):
        return jaxcal.design_criterion(jaxcal.with_joints(problem, q), x, kept, scale, "D")

    values = jax.jit(jax.vmap(crit))(batch)
    assert values.shape == (3,)
    assert np.isclose(float(values[0]), float(crit(q)), rtol=1e-12)
