"""Scalar expression helpers for trace-time constant folding, and rotation matrix -> quaternion (Shepperd).

A value is a Python float (a known constant, folded at trace time) or a JAX array; products with 0 and +-1
and sums with 0 are removed while the expression is built, so unrolled straight-line code over a chain's
concrete constants contains only the arithmetic that the numbers need.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np



def _mul(a, b):
    if isinstance(a, float):
        if isinstance(b, float):
            return a * b
        if a == 0.0:
            return 0.0
        if a == 1.0:
            return b
        if a == -1.0:
            return -b
        return a * b
    if isinstance(b, float):
        return _mul(b, a)
    return a * b


def _add(a, b):
    if isinstance(a, float):
        if isinstance(b, float):
            return a + b
        if a == 0.0:
            return b
    elif isinstance(b, float) and b == 0.0:
        return a
    return a + b


def _neg(a):
    return -a


def _sub(a, b):
    return _add(a, _neg(b))


def _dot(us, vs):
    out = 0.0
    for u, v in zip(us, vs):
        out = _add(out, _mul(u, v))
    return out


def _cross(a, b):
    return [
        _sub(_mul(a[1], b[2]), _mul(a[2], b[1])),
        _sub(_mul(a[2], b[0]), _mul(a[0], b[2])),
        _sub(_mul(a[0], b[1]), _mul(a[1], b[0])),
    ]


def _as_consts(x):
    """Nested Python floats for a concrete leaf (enables constant folding), the traced array itself otherwise."""
    if isinstance(x, jax.core.Tracer):
        return x
    return np.asarray(x, dtype=np.float64).tolist()


def _quat_from_rows(r):
    """Unit quaternion (w, x, y, z), ``w >= 0``, of a rotation matrix given as 3x3 nested arrays (any batch).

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


def _matrix_to_quat(m):
    """Quaternion (..., 4) of rotation matrices (..., 3, 3) (see :func:`_quat_from_rows`)."""
    m = jnp.asarray(m)
    return _quat_from_rows([[m[..., i, j] for j in range(3)] for i in range(3)])
