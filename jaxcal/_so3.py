"""Rotation vector maps with derivatives that stay finite at the identity (double-`where`)."""

from __future__ import annotations

import jax.numpy as jnp


def exp_so3(rotvec, xp=jnp):
    """Rotation matrix (..., 3, 3) of rotation vectors (..., 3) (Rodrigues). ``xp=numpy``
    computes it on the host (no device programs)."""
    theta2 = xp.sum(rotvec**2, axis=-1)[..., None, None]
    small = theta2 < 1e-12
    safe2 = xp.where(small, 1.0, theta2)
    theta = xp.sqrt(safe2)
    a = xp.where(small, 1.0 - theta2 / 6.0, xp.sin(theta) / theta)
    b = xp.where(small, 0.5 - theta2 / 24.0, (1.0 - xp.cos(theta)) / safe2)
    x, y, z = rotvec[..., 0], rotvec[..., 1], rotvec[..., 2]
    zero = xp.zeros_like(x)
    k = xp.stack(
        [
            xp.stack([zero, -z, y], axis=-1),
            xp.stack([z, zero, -x], axis=-1),
            xp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )
    eye = xp.eye(3, dtype=rotvec.dtype)
    return eye + a * k + b * (k @ k)


def exp_entries(rotvec_components):
    """Rotation matrix entries [[R00, R01, R02], ...] of rotation vectors given as three
    batch arrays (wx, wy, wz): R = cos t I + (sin t / t) [w]x + ((1 - cos t) / t^2) w w^T."""
    wx, wy, wz = rotvec_components
    theta2 = wx * wx + wy * wy + wz * wz
    small = theta2 < 1e-12
    safe2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe2)
    cos = jnp.where(small, 1.0 - theta2 / 2.0, jnp.cos(theta))
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe2)
    w = (wx, wy, wz)
    skew = ((0.0, -wz, wy), (wz, 0.0, -wx), (-wy, wx, 0.0))
    return [
        [(cos if i == j else 0.0) + a * skew[i][j] + b * w[i] * w[j] for j in range(3)]
        for i in range(3)
    ]


def log_entries(r):
    """Rotation vector (three batch arrays) of a rotation given by its entries r[i][j]; the
    elementwise form of `log_so3` (no per-configuration 3x3 products, which XLA runs slowly
    on CPU under jacfwd)."""
    vx = 0.5 * (r[2][1] - r[1][2])
    vy = 0.5 * (r[0][2] - r[2][0])
    vz = 0.5 * (r[1][0] - r[0][1])
    cos = 0.5 * (r[0][0] + r[1][1] + r[2][2] - 1.0)
    sin2 = vx * vx + vy * vy + vz * vz
    small = sin2 < 1e-16
    safe_sin = jnp.sqrt(jnp.where(small, 1.0, sin2))
    theta = jnp.arctan2(safe_sin, cos)
    factor = jnp.where(small, 1.0 + sin2 / 6.0, theta / safe_sin)
    near_identity = (factor * vx, factor * vy, factor * vz)
    # cos < -0.999 (theta within 2.6 degrees of pi): the axis form below is accurate there.
    use_axis = cos < -0.999
    # Double-where: elsewhere the axis form runs on a harmless half turn about x, so its
    # derivatives stay finite where it is not used.
    half_x = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
    r = [[jnp.where(use_axis, r[i][k], half_x[i][k]) for k in range(3)] for i in range(3)]
    cos = jnp.where(use_axis, cos, -1.0)
    vx, vy, vz = (jnp.where(use_axis, v, 0.0) for v in (vx, vy, vz))
    sin2 = vx * vx + vy * vy + vz * vz
    # Near a half turn sin(theta) -> 0 loses the axis; there R + I = 2 u u^T (1 - cos) +
    # 2 cos I ~ 2 u u^T gives it from the largest diagonal entry, signed by v = sin(theta) u.
    diag = [r[0][0], r[1][1], r[2][2]]
    sym = [[0.5 * (r[i][k] + r[k][i]) for k in range(3)] for i in range(3)]
    one_minus = jnp.maximum(1.0 - cos, 1e-300)
    pick = jnp.argmax(jnp.stack(diag), axis=0)
    axis_candidates = []
    for i in range(3):
        uu_ii = jnp.maximum((diag[i] - cos) / one_minus, 1e-300)
        u_i = jnp.sqrt(uu_ii)
        column = [sym[i][k] / one_minus / u_i if k != i else u_i for k in range(3)]
        axis_candidates.append(column)
    axis = [
        jnp.choose(pick, [axis_candidates[i][k] for i in range(3)], mode="clip") for k in range(3)
    ]
    sign = jnp.where(axis[0] * vx + axis[1] * vy + axis[2] * vz < 0, -1.0, 1.0)
    # The angle from the true sine here (its square is 0 at exactly pi; the tiny floor keeps
    # the derivative finite).
    theta_half = jnp.arctan2(jnp.sqrt(sin2 + 1e-300), cos)
    half_turn = tuple(sign * theta_half * a for a in axis)
    return tuple(jnp.where(use_axis, h, n) for h, n in zip(half_turn, near_identity, strict=True))


def log_so3(rotation):
    """Rotation vector (..., 3) of rotation matrices (..., 3, 3), at any angle up to pi.

    The gradient at the identity is the identity map (double-`where`, so a calibration
    converging to zero orientation error keeps finite derivatives); near a half turn the axis
    comes from the symmetric part of R.
    """
    r = [[rotation[..., i, k] for k in range(3)] for i in range(3)]
    return jnp.stack(log_entries(r), axis=-1)


def left_jacobian_inverse_entries(w):
    """Entries [[J00, J01, J02], ...] of the inverse left Jacobian of SO(3) at rotation vectors
    given as three batch arrays: log(exp(d) exp(w)) = w + J_l^-1(w) d + O(d^2), with

        J_l^-1(w) = I - [w]x / 2 + c(t) [w]x^2,  c(t) = (1 - (t / 2) cot(t / 2)) / t^2,

    t = |w| <= pi (c -> 1/12 at 0, series there; 1 / pi^2 at a half turn, where cot -> 0). It
    is how a world-frame rotation of R moves the residual log(R M^T): the pose residual's
    orientation rows differentiate through it instead of through the matrix log.
    """
    wx, wy, wz = w
    theta2 = wx * wx + wy * wy + wz * wz
    small = theta2 < 1e-4
    safe2 = jnp.where(small, 1.0, theta2)
    half = 0.5 * jnp.sqrt(safe2)
    closed = (1.0 - half * jnp.cos(half) / jnp.sin(half)) / safe2
    series = 1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0
    c = jnp.where(small, series, closed)
    v = (wx, wy, wz)
    skew = ((0.0, -wz, wy), (wz, 0.0, -wx), (-wy, wx, 0.0))
    # [w]x^2 = w w^T - t^2 I
    return [
        [
            (1.0 if i == j else 0.0)
            - 0.5 * skew[i][j]
            + c * (v[i] * v[j] - (theta2 if i == j else 0.0))
            for j in range(3)
        ]
        for i in range(3)
    ]
