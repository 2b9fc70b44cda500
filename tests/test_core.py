"""The composable core (architecture issue): `Problem.restrict` + `solve_base` under jit and
vmap, a side-effect-free import, float64 checks, no recompilation for display metadata, one
sweep trial against `jaxcal.calibrate`, and the joint-reading check."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal._simulate import ErrorScale, Noise, perturb, simulate_data, simulate_traced

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def puma():
    return jaxcal.load_robot(jaxcal.bundled_robot_path("puma560"))


def _position_problem(robot, seed, n=60):
    rng = np.random.default_rng(seed)
    real = perturb(robot, ErrorScale(2e-3, 2e-3), rng)
    data, _ = simulate_data(real, robot, "position", n, rng, Noise(sensor=1e-5))
    return jaxcal.position_term(robot, data.joints, data.targets)


def test_vmapped_solve_base_matches_calibrate(puma):
    """Three position problems solved as one batch by jit(vmap(solve_base)) give what
    `calibrate` gives for each (same kept set, same start, same solver)."""
    terms = [_position_problem(puma, seed) for seed in (1, 2, 3)]
    results = [jaxcal.calibrate(puma, t) for t in terms]
    kept = tuple(int(i) for i in np.flatnonzero(results[0].identifiability.kept_mask))
    x0 = jaxcal.Problem(puma.structure, (terms[0],)).initial_vector(puma)
    bases = [jaxcal.Problem(puma.structure, (t,)).restrict(kept, x0) for t in terms]
    batch = jax.tree.map(lambda *leaves: jnp.stack(leaves), *bases)
    solutions = jax.jit(jax.vmap(jaxcal.solve_base))(batch)
    for k, result in enumerate(results):
        assert int(solutions.status[k]) == 1  # converged
        # Both stop once a step is below step_tol = 1e-10 relative, in programs that round
        # differently (calibrate's is compiled without LLVM passes): they agree to that
        # tolerance (measured up to 1.2e-10 on lengths of 0.3 m), not to the last digit.
        np.testing.assert_allclose(
            np.asarray(solutions.x[k]), result.x[list(kept)], rtol=0, atol=1e-9
        )


def test_restricted_residual_is_the_full_one_at_the_kept_columns(puma):
    term = _position_problem(puma, 4, n=20)
    problem = jaxcal.Problem(puma.structure, (term,))
    x0 = problem.initial_vector(puma)
    kept = (0, 1, 5, 9)
    base = problem.restrict(kept, x0)
    x_base = base.start() + jnp.array([1e-3, -2e-3, 3e-3, 1e-4])
    full = np.asarray(x0).copy()
    full[list(kept)] = np.asarray(x_base)
    np.testing.assert_array_equal(
        np.asarray(jaxcal.BaseProblem.residual(x_base, base)),
        np.asarray(problem.residuals(jnp.asarray(full))),
    )
    with pytest.raises(ValueError, match="distinct"):
        problem.restrict((0, 0), x0)


def _run_python(code: str, env=None) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "OPENBLAS_NUM_THREADS")}
    clean.update(env or {})
    clean["JAXCAL_CACHE_DIR"] = "off"
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        env=clean,
        cwd=ROOT,
        timeout=300,
    )


def test_import_has_no_side_effects():
    done = _run_python(
        """
        import os, jax
        import jaxcal
        print(jax.config.jax_enable_x64, os.environ.get("XLA_FLAGS"),
              os.environ.get("OPENBLAS_NUM_THREADS"), jax.config.jax_compilation_cache_dir)
        done = jaxcal.configure_runtime(cache_dir=None)
        print(jax.config.jax_enable_x64, os.environ.get("XLA_FLAGS"),
              os.environ.get("OPENBLAS_NUM_THREADS"))
        """
    )
    assert done.returncode == 0, done.stderr
    before, after = done.stdout.splitlines()
    assert before == "False None None None"
    assert after == "True --xla_cpu_use_fusion_emitters=false 1"


def test_float32_gives_a_clear_message():
    """Loading a robot and calibrating each refuse float32 with the fix, instead of rounding
    the robot's values to float32 (which would stay rounded after float64 is turned on)."""
    done = _run_python(
        """
        import jax, numpy as np, jaxcal
        path = jaxcal.bundled_robot_path("puma560")
        try:
            jaxcal.load_robot(path)
        except ValueError as err:
            print("ValueError:", err)
        jax.config.update("jax_enable_x64", True)
        robot = jaxcal.load_robot(path)
        term = jaxcal.position_term(robot, np.zeros((40, 6)), np.zeros((40, 3)))
        jax.config.update("jax_enable_x64", False)
        try:
            jaxcal.calibrate(robot, term)
        except ValueError as err:
            print("ValueError:", err)
        """
    )
    assert done.returncode == 0, done.stderr
    loading, calibrating = done.stdout.splitlines()
    assert loading.startswith("ValueError: loading a robot needs float64")
    assert calibrating.startswith("ValueError: calibrate needs float64")
    assert "configure_runtime" in loading and "configure_runtime" in calibrating


def test_renaming_a_robot_or_its_ranges_does_not_recompile(puma, sample_joints):
    """Display metadata (name, joint ranges) is not part of the compiled program."""
    q = sample_joints(puma, 8, seed=5)

    @jax.jit
    def points(robot, joints):
        return jaxcal.terminal_point(robot, joints)

    points(puma, q)
    renamed = puma.with_info(name="another name")
    narrowed = puma.with_info(joint_ranges=tuple((lo / 2, hi / 2) for lo, hi in puma.joint_ranges))
    for other in (renamed, narrowed):
        np.testing.assert_array_equal(points(other, q), points(puma, q))
    assert points._cache_size() == 1
    # The library's own compiled observation matrix: one compilation for all three.
    term = jaxcal.position_term(puma, q, np.zeros((8, 3)))
    from jaxcal._observation import _jacobian

    jaxcal.observation_matrix(jaxcal.Problem(puma.structure, (term,)), robot=puma)
    size = _jacobian._cache_size()
    for other in (renamed, narrowed):
        jaxcal.observation_matrix(jaxcal.Problem(other.structure, (term,)), robot=other)
    assert _jacobian._cache_size() == size


def test_building_terms_from_host_data_compiles_nothing(puma):
    """Term builders copy host data to the device (`_host`): no XLA program per new shape
    (eager jnp.asarray / zeros / full each compiled one, 10-15 ms apiece on CPU), and the
    same builders still take traced weights inside a jit."""
    from jax._src.dispatch import BACKEND_COMPILE_EVENT

    compiled = []

    def listen(event, seconds, **_):
        if event == BACKEND_COMPILE_EVENT:
            compiled.append(seconds)

    rng = np.random.default_rng(11)
    n = 23  # a shape no other test builds, so nothing is cached from earlier tests
    joints = rng.uniform(-1.0, 1.0, (n, 6))
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        position = jaxcal.position_term(puma, joints, rng.normal(size=(n, 3)), weight=2.0)
        pose = jaxcal.pose_term(puma, joints, rng.normal(size=(n, 6)))
        plane = jaxcal.plane_term(puma, joints, {0: ((0.0, 0.0, 1.0), 0.3)}, unknown=True)
        point = jaxcal.point_term(puma, joints, np.repeat([0, 1], [12, 11]))
        held = position.subset(np.arange(7))
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiled == []
    np.testing.assert_array_equal(np.asarray(position.joints), joints)
    np.testing.assert_array_equal(np.asarray(position.weight), np.full(n, 2.0))
    assert position.joints.dtype == jnp.float64 and position.tools.dtype == jnp.int32
    assert pose.targets.shape == (n, 6) and plane.planes.shape == (1, 10)
    assert point.n_labels == 2 and held.n_configs == 7
    np.testing.assert_array_equal(np.asarray(held.targets), np.asarray(position.targets)[:7])

    @jax.jit
    def total_weight(w):
        return jnp.sum(position.with_weight(w).weight)

    assert float(total_weight(jnp.float64(0.5))) == pytest.approx(0.5 * n)


def test_one_sweep_trial_matches_calibrate_on_the_same_data(puma):
    """The traced trial of `jaxcal sweep` and `jaxcal.calibrate` on its very data agree on
    the held-out position error (the same core, the same numbers)."""
    from jaxcal._study import Cell, load_study
    from jaxcal._sweep import method_setup, run_chunk, trial_keys

    study_path = os.path.join(ROOT, "configs", "sweeps", "noise.toml")
    study = load_study(study_path)
    study = __import__("dataclasses").replace(study, robot=puma, held_out=20)
    cell = Cell(0, "position", "lm", 0.002, 1e-5, 1e-5, 40)
    setup, regroup, planes_rows, ident = method_setup(study, "position", "lm", 40)
    keys = trial_keys(11, 0, 0, 1)
    options = jaxcal.SolverOptions(max_iterations=study.max_iterations)
    out = run_chunk(setup, puma, planes_rows, regroup, keys, cell, options)
    # The same data, regenerated with the trial's key, calibrated on the host.
    nominal = puma.params
    key = keys[0]
    real = nominal + cell.error_level * jax.random.normal(jax.random.split(key, 8)[0], (31,))
    low, high = (jnp.asarray(b) for b in puma.joint_bounds())
    data = simulate_traced(
        "position", puma.structure, nominal, real, key, 40, 20, low, high, jnp.zeros((0, 10)),
        cell.noise, cell.joint_noise, study.group_size,
    )  # fmt: skip
    term = jaxcal.position_term(puma, np.asarray(data["readings"]), np.asarray(data["targets"]))
    result = jaxcal.calibrate(puma, term, identifiability=ident, options=options)
    held = np.asarray(data["held_q"])
    truth = jaxcal.terminal_point(puma.with_params(real), held)
    error = np.linalg.norm(np.asarray(jaxcal.terminal_point(result.robot, held) - truth), axis=1)
    assert result.status == "converged" and int(out["status"][0]) == 1
    assert out["final_rms"][0] == pytest.approx(np.sqrt(np.mean(error**2)), rel=1e-6)


def test_joint_readings_are_checked_against_the_robots_own_ranges(tmp_path, puma):
    """Readings outside the file's qmin/qmax are refused (naming the range and the option
    that turns the check off); without ranges, readings beyond 4 pi are; the check can be
    turned off."""
    doc = {
        "name": "ranged",
        "joint": [{"alpha": 1.5, "d": 0.2, "r": 0.1, "qmin": -1.0, "qmax": 1.0}] * 3
        + [{"alpha": 1.5, "d": 0.2, "r": 0.1}],
        "tool": {"d": 0.1},
    }
    robot = jaxcal.robot_from_dict(doc)
    path = tmp_path / "data.csv"
    rows = ["q1,q2,q3,q4,x,y,z", "0.5,0.2,1.2,20.0,0,0,0", "0.1,0.1,0.1,0.1,0,0,0"]
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"q3 = 1\.2 rad is outside the robot's range"):
        jaxcal.load_data(path, robot, "position")
    rows[1] = "0.5,0.2,0.9,20.0,0,0,0"  # q3 inside now, q4 (no range) beyond 4 pi
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(ValueError, match="q4 reaches 20 rad.*--no-joint-check"):
        jaxcal.load_data(path, robot, "position")
    data = jaxcal.load_data(path, robot, "position", check_joints=False)
    assert data.joints[0, 3] == 20.0
    # A wide range given by the file lets a multi-turn joint read beyond 4 pi.
    doc["joint"][3].update(qmin=-22.0, qmax=22.0)
    assert jaxcal.load_data(path, jaxcal.robot_from_dict(doc), "position").n_configs == 2
