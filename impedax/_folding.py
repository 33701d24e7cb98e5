"""Scalar expression helpers for trace-time constant folding, and rotation matrix -> quaternion (Shepperd).

A value is a Python float (a known constant, folded at trace time) or a JAX array; products with 0 and +-1
and sums with 0 are removed while the expression is built, so unrolled straight-line code over a chain's
concrete constants contains only the arithmetic that the numbers need.
"""

from __future__ import annotations

import jax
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


from impedax.orientation import from_matrix as _matrix_to_quat, from_rows as _quat_from_rows  # noqa: E402,F401  (the one rotation module)
