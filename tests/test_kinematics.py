"""The direct geometric model against an independent NumPy oracle (INTERFACE.md section 1)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import numpy_oracle as oracle
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import jaxcal

N_CONFIGS = 16  # one batch shape for most tests, so each robot compiles once


@jax.jit
def forward(robot, q):
    """All three public outputs in one compiled program (one compile per robot and shape)."""
    return jaxcal.dgm(robot, q), jaxcal.terminal_point(robot, q), jaxcal.tool_frame(robot, q)


def dgm_jit(robot, q):
    return forward(robot, q)[0]


def oracle_dgm(robot, q):
    return oracle.dgm(robot.as_dict(), robot.structure.joint_types, q)


def wide_joints(robot, n_configs, seed):
    """Configurations beyond the joint ranges too: the model must hold everywhere."""
    rng = np.random.default_rng(seed)
    lo = np.where(np.array(robot.structure.joint_types) == "revolute", -2 * np.pi, -0.5)
    return rng.uniform(lo, -lo, size=(n_configs, robot.n_joints))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dgm_matches_oracle(zoo, seed, perturb, sample_joints):
    robots = [zoo, perturb(zoo, seed), perturb(zoo, 100 + seed, scale=10.0)]
    for robot in robots:
        for q in (sample_joints(robot, N_CONFIGS, seed), wide_joints(robot, N_CONFIGS, seed)):
            check_outputs(robot, q)


def test_hand_worked_poses(rx90, stanford, puma):
    """Truth worked out by hand from the link tables, independent of both implementations."""
    # RX-90 at q = 0: z2 = y0 (alpha2 = -90), the arm D3 = 0.45 along x, z4 = z0 (alpha4 = 90),
    # forearm RL4 = 0.45 and tool 0.10 up z; the wrist alphas cancel, so R = I.
    expected = np.eye(4)
    expected[:3, 3] = [0.45, 0.0, 0.55]
    np.testing.assert_allclose(dgm_jit(rx90, np.zeros(6)), expected, atol=1e-15)
    np.testing.assert_allclose(oracle_dgm(rx90, np.zeros(6)), expected, atol=1e-15)
    # Stanford with the prismatic joint out by q3: shoulder height 0.412, offset RL2 = 0.154
    # along y0, then q3 and the 0.15 tool straight up.
    q = np.array([0.0, 0.0, 0.7, 0.0, 0.0, 0.0])
    expected[:3, 3] = [0.0, 0.154, 0.412 + 0.7 + 0.15]
    np.testing.assert_allclose(dgm_jit(stanford, q), expected, atol=1e-15)
    np.testing.assert_allclose(oracle_dgm(stanford, q), expected, atol=1e-15)
    # PUMA frame 1 origin: O0 + d1 x0 + r1 z1, x0 = (c10, s10, 0), z1 = Rot(z,10) Rot(x,5) e_z.
    f = oracle.frames(puma.as_dict(), puma.structure.joint_types, np.zeros(6))
    c5, s5 = np.cos(np.radians(5)), np.sin(np.radians(5))
    c10, s10 = np.cos(np.radians(10)), np.sin(np.radians(10))
    z1 = np.array([s10 * s5, -c10 * s5, c5])
    np.testing.assert_allclose(f[0][:3, 3], [0, 0, 0.30], atol=1e-15)
    np.testing.assert_allclose(f[1][:3, 3], np.array([0.1 * c10, 0.1 * s10, 0.30]) + 0.2 * z1)
    np.testing.assert_allclose(f[1][:3, 2], z1, atol=1e-15)


@pytest.mark.parametrize("jtype", ["revolute", "prismatic"])
def test_hand_worked_gain_and_general_tool(jtype):
    """One joint with a gain error and a general tool frame (gamma, b), by hand."""
    k, q = 0.05, 0.4
    doc = {
        "gains": True,
        "joint": [{"type": jtype, "k": k}],
        "tool": {"gamma": np.pi / 2, "b": 0.1, "d": 0.2},
    }
    robot = jaxcal.robot_from_dict(doc)
    if jtype == "revolute":
        angle = (1 + k) * q + np.pi / 2
        p = [0.2 * np.cos(angle), 0.2 * np.sin(angle), 0.1]
    else:
        p = [0.0, 0.2, (1 + k) * q + 0.1]
    np.testing.assert_allclose(jaxcal.terminal_point(robot, np.array([q])), p, atol=1e-15)
    np.testing.assert_allclose(oracle_dgm(robot, np.array([q]))[:3, 3], p, atol=1e-15)


@given(data=st.data())
def test_dgm_matches_oracle_hypothesis(zoo, data):
    n = zoo.n_joints
    q = data.draw(
        arrays(np.float64, (N_CONFIGS, n), elements=st.floats(-7.0, 7.0, allow_subnormal=False)),
        label="q",
    )
    delta = data.draw(
        arrays(np.float64, zoo.structure.n_params, elements=st.floats(-0.1, 0.1)),
        label="delta",
    )
    check_outputs(zoo.with_params(np.asarray(zoo.params) + delta), q)


def check_outputs(robot, q, atol=1e-12):
    """dgm, terminal_point and tool_frame against the oracle; R orthonormal, det +1."""
    truth = oracle_dgm(robot, q)
    t, point, rotation, position = (np.asarray(a) for a in jax.tree.leaves(forward(robot, q)))
    np.testing.assert_allclose(t, truth, rtol=0, atol=atol)
    np.testing.assert_allclose(point, truth[..., :3, 3], rtol=0, atol=atol)
    np.testing.assert_allclose(rotation, truth[..., :3, :3], rtol=0, atol=atol)
    np.testing.assert_allclose(position, truth[..., :3, 3], rtol=0, atol=atol)
    # Consistency between the three (different compiled code paths: allow an ulp).
    np.testing.assert_allclose(t[..., :3, 3], point, rtol=1e-15, atol=1e-15)
    np.testing.assert_array_equal(t[..., 3, :], np.broadcast_to([0.0, 0.0, 0.0, 1.0], t.shape[:-1]))
    eye = np.broadcast_to(np.eye(3), rotation.shape)
    np.testing.assert_allclose(rotation @ np.swapaxes(rotation, -1, -2), eye, rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.linalg.det(rotation), 1.0, rtol=0, atol=1e-13)


@pytest.mark.parametrize("batch", [(), (1,), (2, 3), (2, 1, 2), (0,)])
def test_batch_shapes(stanford, batch):
    robot = stanford
    n = robot.n_joints
    q = wide_joints(robot, int(np.prod(batch, dtype=int)), 11).reshape(batch + (n,))
    t, point, (rotation, position) = forward(robot, q)
    assert t.shape == batch + (4, 4) and t.dtype == jnp.float64
    assert point.shape == batch + (3,)
    assert rotation.shape == batch + (3, 3) and position.shape == batch + (3,)
    if q.size:
        check_outputs(robot, q)


def test_integer_and_float32_joints(puma):
    q_int = np.array([0, 1, -1, 2, 0, 1])
    t = jaxcal.dgm(puma, q_int)
    assert t.dtype == jnp.float64
    np.testing.assert_allclose(t, oracle_dgm(puma, q_int.astype(float)), atol=1e-12)
    q32 = np.array([0.1, -0.4, 0.3, 1.2, -0.7, 2.0], dtype=np.float32)
    t32 = jaxcal.dgm(puma, q32)
    np.testing.assert_allclose(t32, oracle_dgm(puma, q32.astype(np.float64)), atol=1e-6)


@pytest.mark.parametrize("name", ["stanford", "synthetic_gains"])
def test_jit_vmap_agree(name, get_robot, perturb, sample_joints):
    zoo = get_robot(name)
    robot = perturb(zoo, 5)
    q = sample_joints(robot, N_CONFIGS, 5)
    truth = oracle_dgm(robot, q)

    def one(robot, q):
        assert q.shape == (robot.n_joints,)
        return jaxcal.dgm(robot, q)

    vmapped = jax.vmap(one, in_axes=(None, 0))
    np.testing.assert_allclose(jax.jit(one)(robot, q[0]), truth[0], atol=1e-12)
    np.testing.assert_allclose(vmapped(robot, q), truth, atol=1e-12)
    np.testing.assert_allclose(jax.jit(vmapped)(robot, q), truth, atol=1e-12)
    np.testing.assert_allclose(jaxcal.dgm(robot, q), truth, atol=1e-12)

    # vmap over the parameters (Monte Carlo robots) at one configuration.
    robots = [perturb(zoo, s) for s in range(4)]
    stacked = jnp.stack([r.params for r in robots])
    by_params = jax.jit(jax.vmap(lambda p: jaxcal.dgm(zoo.with_params(p), q[0])))(stacked)
    for r, t in zip(robots, by_params, strict=True):
        np.testing.assert_allclose(t, oracle_dgm(r, q[0]), atol=1e-12)


def test_no_recompile_on_new_values(puma, perturb, sample_joints):
    traces = []

    @jax.jit
    def f(robot, q):
        traces.append(q.shape)
        return jaxcal.dgm(robot, q)

    for seed in range(3):
        robot = perturb(puma, seed)
        q = sample_joints(robot, 4, seed)
        np.testing.assert_allclose(f(robot, q), oracle_dgm(robot, q), atol=1e-12)
    assert traces == [(4, 6)]
    f(puma, sample_joints(puma, 5, 0))  # a new shape does retrace: the counter counts
    assert traces == [(4, 6), (5, 6)]


@pytest.mark.parametrize("shape", [(5,), (7,), (3, 5), (2, 7), ()])
def test_wrong_joint_count(puma, shape):
    with pytest.raises(ValueError, match=r"6 joints.*\(\.\.\., 6\)"):
        jaxcal.dgm(puma, np.zeros(shape))
    with pytest.raises(ValueError, match="6 joints"):
        jaxcal.terminal_point(puma, np.zeros(shape))
    with pytest.raises(ValueError, match="6 joints"):
        jax.jit(jaxcal.tool_frame)(puma, np.zeros(shape))


@pytest.mark.parametrize("name", ["puma560", "stanford", "synthetic_gains"])
def test_joint_gradient_matches_finite_differences(name, get_robot, perturb, sample_joints):
    robot = perturb(get_robot(name), 9)
    values, types = robot.as_dict(), robot.structure.joint_types
    qs = sample_joints(robot, 3, 9)
    jac = jax.jit(jax.vmap(jax.jacfwd(jaxcal.dgm, argnums=1), in_axes=(None, 0)))(robot, qs)
    h = 1e-6
    for q, j in zip(qs, np.asarray(jac), strict=True):
        for i in range(robot.n_joints):
            step = np.zeros_like(q)
            step[i] = h
            fd = (
                oracle.dgm_one(values, types, q + step) - oracle.dgm_one(values, types, q - step)
            ) / (2 * h)
            np.testing.assert_allclose(j[..., i], fd, atol=1e-8)
        # The terminal point's joint columns are the joints' screws (z_j x (P - O_j), z_j).
        cols = oracle.position_columns(values, types, q)
        for i in range(robot.n_joints):
            np.testing.assert_allclose(j[:3, 3, i], cols[f"q{i + 1}"][:3], atol=1e-12)


@pytest.mark.parametrize("change", ["short", "long"])
def test_wrong_parameter_count(puma, change):
    params = np.asarray(puma.params)
    params = params[:-1] if change == "short" else np.concatenate([params, [0.1]])
    with pytest.raises(ValueError, match="31"):
        jaxcal.terminal_point(puma.with_params(params), np.zeros(6))


def test_link_frames_match_the_oracle_frames(zoo, perturb, sample_joints):
    """Every frame 0..n+1 of `link_frames` against the NumPy oracle's frame products, and
    the last one against `dgm` (so the frame boundaries are the contract's)."""
    robot = perturb(zoo, seed=3)
    q = sample_joints(robot, 4, seed=11)
    frames = np.asarray(jaxcal.link_frames(robot, q))
    assert frames.shape == (4, robot.n_joints + 2, 4, 4)
    for c in range(4):
        expected = oracle.frames(robot.as_dict(), robot.structure.joint_types, q[c])
        for j in range(robot.n_joints + 2):
            np.testing.assert_allclose(frames[c, j], expected[j], atol=1e-12)
    np.testing.assert_allclose(frames[:, -1], np.asarray(jaxcal.dgm(robot, q)), atol=1e-12)
