"""Quaternion math, (w, x, y, z) order, with finite derivatives everywhere the controller needs them.

All functions act on the last axis and broadcast over leading axes. This is the one rotation module of
impedax: the controller, the measurements (MJX and MuJoCo C), the URDF kinematics and the simulation use
these functions (the ``*_np`` twins for host-side NumPy float64 code).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from impedax.linalg import small_sum

_SMALL = 1e-12


def normalize(q):
    """Unit quaternion of ``q`` (w, x, y, z); the zero quaternion maps to identity instead of NaN."""
    n2 = small_sum(q * q, -1, keepdims=True)
    ok = n2 > _SMALL
    safe = jnp.where(ok, n2, 1.0)
    ident = jnp.zeros_like(q).at[..., 0].set(1.0)
    return jnp.where(ok, q / jnp.sqrt(safe), ident)


def conjugate(q):
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def _multiply(a, b, xp, axis: int = -1):
    """Hamilton product in the array module ``xp`` (``jnp`` or ``np``: the same operations, no tracing for NumPy);
    ``axis``: the components' axis (``impedax.tree`` keeps them before a trailing batch axis)."""
    aw, ax, ay, az = xp.moveaxis(a, axis, 0)
    bw, bx, by, bz = xp.moveaxis(b, axis, 0)
    return xp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=axis)


def _unit_to_matrix(q, xp, axis: int = -1):
    """Rotation matrix (..., 3, 3) of unit quaternions in the array module ``xp`` (``jnp`` or ``np``); with the
    components on ``axis`` < -1, the matrix's two axes take the place of that one (``(..., 4, N) -> (..., 3, 3, N)``)."""
    w, x, y, z = xp.moveaxis(q, axis, 0)
    return xp.stack([
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis),
        xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis),
        xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis),
    ], axis - 1)


def multiply(a, b):
    """Hamilton product ``a * b`` (rotation b first, then a)."""
    return _multiply(a, b, jnp)


def to_matrix(q):
    """Rotation matrix (..., 3, 3) of a quaternion of any non-zero scale."""
    return _unit_to_matrix(normalize(q), jnp)


def rotate(q, v):
    """Rotate 3-vectors ``v`` by quaternion ``q``."""
    return jnp.einsum("...ij,...j->...i", to_matrix(q), v)


def log(q):
    """Rotation vector (angle in [0, pi] times axis) of a quaternion of any scale or sign.

    Smooth with finite derivatives at the identity (series expansion of ``2 atan2(|v|, w) / |v|``).
    """
    q = normalize(q)
    q = jnp.where(q[..., :1] < 0, -q, q)  # shortest rotation: w >= 0
    w, v = q[..., 0], q[..., 1:]
    n2 = small_sum(v * v, -1)
    small = n2 < 1e-10
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    scale_big = 2.0 * jnp.arctan2(n, w) / n
    w_safe = jnp.where(small, w, 1.0)
    scale_small = 2.0 / w_safe * (1.0 - n2 / (3.0 * w_safe * w_safe))
    return jnp.where(small, scale_small, scale_big)[..., None] * v


def orientation_error(q, q_d):
    """Rotation vector of ``R R_d^T`` (current relative to reference, root frame) [rad].

    Independent of the sign and scale of either quaternion, as the reference library's
    ``calculateOrientationError`` (which flips ``q`` to the hemisphere of ``q_d`` first).
    """
    return log(multiply(q, conjugate(q_d)))


def slerp(q0, q1, t):
    """Shortest-path spherical interpolation from unit ``q0`` (t = 0) to unit ``q1`` (t = 1).

    Eigen's ``Quaternion::slerp`` semantics (the reference library's pose filter): flips ``q1``'s
    sign to the hemisphere of ``q0`` and falls back to linear weights when the two are within 1e-6.
    The result is renormalised.
    """
    t = jnp.asarray(t, q0.dtype)[..., None]
    d = small_sum(q0 * q1, -1, keepdims=True)
    absd = jnp.abs(d)
    near = absd >= 1.0 - 1e-6
    theta = jnp.arccos(jnp.where(near, 0.5, absd))
    sin_theta = jnp.sin(theta)
    s0 = jnp.where(near, 1.0 - t, jnp.sin((1.0 - t) * theta) / sin_theta)
    s1 = jnp.where(near, t, jnp.sin(t * theta) / sin_theta)
    s1 = jnp.where(d < 0, -s1, s1)
    return normalize(s0 * q0 + s1 * q1)


def from_rows(r):
    """Unit quaternion (w, x, y, z), ``w >= 0``, of a rotation matrix given as 3x3 nested rows of arrays
    (any batch; Python floats fold into constants), e.g. the unrolled forward kinematics' rows.

    Shepperd's method: the branch of the largest of ``4w^2, 4x^2, 4y^2, 4z^2`` (always >= 1), selected with
    ``jnp.where`` on safe operands, so both the value and the gradient are finite for every rotation
    (identity, 180 degree turns, ...).
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r
    t0 = 1.0 + r00 + r11 + r22
    t1 = 1.0 + r00 - r11 - r22
    t2 = 1.0 - r00 + r11 - r22
    t3 = 1.0 - r00 - r11 + r22
    b0 = (t0, r21 - r12, r02 - r20, r10 - r01)
    b1 = (r21 - r12, t1, r01 + r10, r02 + r20)
    b2 = (r02 - r20, r01 + r10, t2, r12 + r21)
    b3 = (r10 - r01, r02 + r20, r12 + r21, t3)
    c0 = (t0 >= t1) & (t0 >= t2) & (t0 >= t3)
    c1 = (t1 >= t2) & (t1 >= t3)
    c2 = t2 >= t3

    def sel(x0, x1, x2, x3):
        return jnp.where(c0, x0, jnp.where(c1, x1, jnp.where(c2, x2, x3)))

    t = sel(t0, t1, t2, t3)  # >= 1 wherever it is selected: rsqrt is safe
    v = [sel(*xs) for xs in zip(b0, b1, b2, b3)]
    scale = 0.5 * jax.lax.rsqrt(t)
    scale = jnp.where(v[0] < 0.0, -scale, scale)  # w >= 0
    return jnp.stack([x * scale for x in v], axis=-1)


def from_matrix(r):
    """Quaternion (w, x, y, z), w >= 0, of rotation matrices (..., 3, 3); branch-safe for gradients."""
    r = jnp.asarray(r)
    return from_rows([[r[..., i, j] for j in range(3)] for i in range(3)])


# ------------------------------------------------------------------ NumPy float64 twins (host-side code)


def multiply_np(a, b):
    """Hamilton product ``a * b`` of (w, x, y, z) quaternions, NumPy float64 (MuJoCo's ``mju_mulQuat``)."""
    return _multiply(np.asarray(a, np.float64), np.asarray(b, np.float64), np)


def conjugate_np(q):
    return np.asarray(q, np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def to_matrix_np(q):
    """Rotation matrix (..., 3, 3) of quaternions of any non-zero scale, NumPy float64 (zero: ValueError)."""
    q = np.asarray(q, np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0) or not np.all(np.isfinite(norm)):
        raise ValueError("to_matrix_np: zero or non-finite quaternion")
    return _unit_to_matrix(q / norm, np)


def from_matrix_np(r):
    """Quaternion (w, x, y, z), ``w >= 0``, of rotation matrices (..., 3, 3), NumPy float64 (Shepperd, as
    :func:`from_rows`)."""
    r = np.asarray(r, np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    t = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    cands = np.stack([
        np.stack([t[..., 0], r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
        np.stack([r[..., 2, 1] - r[..., 1, 2], t[..., 1], r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
        np.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0], t[..., 2], r[..., 1, 2] + r[..., 2, 1]], -1),
        np.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], t[..., 3]], -1),
    ], -2)  # row k = 4 q_k q
    k = np.argmax(t, axis=-1)
    row = np.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    q = row * (0.5 / np.sqrt(np.take_along_axis(t, k[..., None], axis=-1)))
    return np.where(q[..., :1] < 0, -q, q)
