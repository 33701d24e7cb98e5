"""Rigid-body dynamics of a fixed-base serial chain in pure JAX: RNEA (inverse dynamics, bias, gravity) and
CRBA (joint-space mass matrix).

The functions take a :class:`impedax.kinematics.SerialChain` (built by :func:`impedax.kinematics.from_urdf`
from the URDF's ``<inertial>`` elements) and joint arrays with any leading batch axes; they are pure JAX
(jit, vmap, grad). Use them through the chain's methods (``chain.mass_matrix(q)``, ``chain.bias(q, dq)``,
``chain.gravity(q)``, ``chain.inverse_dynamics(q, dq, ddq)``).

Frames. Body ``i`` is everything rigidly attached after joint ``i`` (its child link, the links fixed to it,
and off-chain subtrees lumped at zero joint positions, see ``from_urdf``); its inertia is stored in the joint
frame ``F_i``: the frame whose z axis is joint i's axis, placed at the child link's origin (``F_i`` = child
link frame rotated by ``chain.link_rot[i]``). The pose of ``F_i`` in ``F_{i-1}`` (``F_{-1}`` the base link) is
``R_i = rot[i] Rz(q_i)``, ``p_i = trans[i]`` (revolute) or ``R_i = rot[i]``, ``p_i = trans[i] + q_i rot[i] e_z``
(prismatic). Gravity ``chain.gravity_vector`` [m/s^2] is expressed in the base frame.

Units: q [rad or m], dq [rad/s or m/s], ddq [rad/s^2 or m/s^2], torques [Nm or N], mass matrix [kg m^2, kg m,
kg]. ``bias(q, dq) = C(q, dq) dq + g(q)`` is MuJoCo's ``qfrc_bias`` (no joint damping or friction: those are
exposed as ``chain.damping`` and ``chain.friction``); ``inverse_dynamics = M ddq + bias``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from impedax._folding import _add, _as_consts, _cross, _dot, _mul, _neg, _sub

Array = Any

__all__ = ["body_parameters", "inverse_dynamics", "bias", "gravity", "mass_matrix", "mass_matrix_and_bias"]


def _is_traced(*xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in xs)


def body_parameters(chain, dtype=None):
    """Per body, in ``F_i``: mass ``m`` (n,) [kg], first moment ``h = m c`` (n, 3) [kg m] and rotational inertia
    about the frame origin ``Ibar = I_c + m (|c|^2 1 - c c^T)`` (n, 3, 3) [kg m^2]."""
    m, c, ic = chain.mass, chain.com, chain.inertia
    xp = jnp if _is_traced(m, c, ic) else np
    m, c, ic = (xp.asarray(x, dtype=dtype or xp.result_type(x)) for x in (m, c, ic))
    h = m[:, None] * c
    cc = (c * c).sum(-1)
    ibar = ic + m[:, None, None] * (cc[:, None, None] * xp.eye(3) - c[:, :, None] * c[:, None, :])
    return m, h, ibar


# ---- 3-vectors and 3x3 matrices as lists of scalars (Python floats fold at trace time, see _folding) --------


def _vadd(a, b):
    return [_add(x, y) for x, y in zip(a, b)]


def _vscale(s, v):
    return [_mul(s, x) for x in v]


def _mv(r, v):
    """``R v`` (R as rows)."""
    return [_dot(r[i], v) for i in range(3)]


def _mtv(r, v):
    """``R^T v``."""
    return [_dot([r[0][j], r[1][j], r[2][j]], v) for j in range(3)]


def _cross_z(v):
    """``v x e_z``."""
    return [v[1], _neg(v[0]), 0.0]


def _z_cross(v):
    """``e_z x v``."""
    return [_neg(v[1]), v[0], 0.0]


def _prepare(chain, *arrays):
    if not chain.has_inertials:
        raise ValueError(f"{chain!r} has no inertials: its URDF has no <inertial> on the links after "
                         f"{chain.base_link!r}, so it gives no dynamics (chain.has_inertials is False)")
    n = chain.n_joints
    arrays = [jnp.asarray(a) for a in arrays]
    for a in arrays:
        if a.ndim == 0 or a.shape[-1] != n:
            raise ValueError(f"joint arrays must have shape (..., {n}) for the {n} joints "
                             f"{list(chain.joint_names)}, got shape {a.shape}")
    dtype = jnp.result_type(*[a.dtype for a in arrays], chain.rot.dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    batch = jnp.broadcast_shapes(*[a.shape[:-1] for a in arrays])
    return dtype, batch, [jnp.broadcast_to(a.astype(dtype), batch + (n,)) for a in arrays]


class _Consts:
    """The chain's constants as nested Python floats (concrete chain) or traced arrays (chain as jit argument)."""

    def __init__(self, chain, dtype):
        traced = _is_traced(chain.rot, chain.trans, chain.mass, chain.com, chain.inertia, chain.gravity_vector)
        cast = (lambda x: jnp.asarray(x, dtype)) if traced else _as_consts  # noqa: E731
        self.rot, self.trans = cast(chain.rot), cast(chain.trans)
        self.m, self.h, self.ib = (cast(x) for x in body_parameters(chain))
        self.g = cast(chain.gravity_vector)
        self.types = chain.joint_types


def _joint_transforms(k: _Consts, q):
    """``[(R_i rows, p_i)]``: the pose of ``F_i`` in ``F_{i-1}``."""
    out = []
    if any(t == "revolute" for t in k.types):
        sq, cq = jnp.sin(q), jnp.cos(q)
    for i, t in enumerate(k.types):
        rk, tk = k.rot[i], k.trans[i]
        if t == "revolute":
            c, s = cq[..., i], sq[..., i]
            r = [[_add(_mul(c, rk[j][0]), _mul(s, rk[j][1])), _sub(_mul(c, rk[j][1]), _mul(s, rk[j][0])), rk[j][2]]
                 for j in range(3)]
            p = [tk[0], tk[1], tk[2]]
        else:
            qi = q[..., i]
            r = [[rk[j][0], rk[j][1], rk[j][2]] for j in range(3)]
            p = [_add(tk[j], _mul(qi, rk[j][2])) for j in range(3)]
        out.append((r, p))
    return out


def _rnea(k: _Consts, xs, dq, ddq, gravity: bool = True):
    """Joint torques (list of n scalars) of the Newton-Euler recursion; ``dq``/``ddq`` None mean zero."""
    zero = [0.0, 0.0, 0.0]
    w, wd = zero, zero
    a = [_neg(k.g[j]) for j in range(3)] if gravity else zero  # the base "accelerates up" against gravity
    moving = dq is not None
    forces = []
    for i, (r, p) in enumerate(xs):
        if moving:
            a = _vadd(a, _vadd(_cross(wd, p), _cross(w, _cross(w, p))))
        elif ddq is not None:
            a = _vadd(a, _cross(wd, p))
        a, w, wd = _mtv(r, a), _mtv(r, w), _mtv(r, wd)
        if k.types[i] == "revolute":
            if moving:
                wd = _vadd(wd, _vscale(dq[..., i], _cross_z(w)))
                w = [w[0], w[1], _add(w[2], dq[..., i])]
            if ddq is not None:
                wd = [wd[0], wd[1], _add(wd[2], ddq[..., i])]
        else:
            if moving:
                a = _vadd(a, _vscale(_mul(2.0, dq[..., i]), _cross_z(w)))
            if ddq is not None:
                a = [a[0], a[1], _add(a[2], ddq[..., i])]
        m, h, ib = k.m[i], [k.h[i][j] for j in range(3)], [[k.ib[i][j][c] for c in range(3)] for j in range(3)]
        f = _vadd(_vscale(m, a), _cross(wd, h))
        nn = _vadd(_mv(ib, wd), _cross(h, a))
        if moving:
            f = _vadd(f, _cross(w, _cross(w, h)))
            nn = _vadd(nn, _cross(w, _mv(ib, w)))
        forces.append((f, nn))
    tau = [None] * len(xs)
    f_next = n_next = None
    for i in reversed(range(len(xs))):
        f, nn = forces[i]
        if f_next is not None:
            r, p = xs[i + 1]
            fc = _mv(r, f_next)
            f = _vadd(f, fc)
            nn = _vadd(_vadd(nn, _mv(r, n_next)), _cross(p, fc))
        tau[i] = nn[2] if k.types[i] == "revolute" else f[2]
        f_next, n_next = f, nn
    return tau


def _crba(k: _Consts, xs):
    """Joint-space mass matrix (n x n nested scalars) by composite rigid bodies (inertias summed tip to base)."""
    n = len(xs)
    comp = [None] * n
    for i in reversed(range(n)):
        mi, hi = k.m[i], [k.h[i][j] for j in range(3)]
        ii = [[k.ib[i][j][c] for c in range(3)] for j in range(3)]
        if i + 1 < n:
            mc, hc, ic = comp[i + 1]
            r, p = xs[i + 1]
            u = _mv(r, hc)  # the child's first moment about its origin, in parent coordinates
            ri = [[_dot(r[j], [ic[0][c], ic[1][c], ic[2][c]]) for c in range(3)] for j in range(3)]  # R Ic
            pp, pu = _dot(p, p), _dot(p, u)
            new = [[None] * 3 for _ in range(3)]
            for j in range(3):
                for c in range(j, 3):
                    x = _add(ii[j][c], _dot(ri[j], r[c]))  # + (R Ic R^T)[j, c]
                    x = _sub(x, _mul(mc, _mul(p[j], p[c])))
                    x = _sub(x, _add(_mul(p[j], u[c]), _mul(u[j], p[c])))
                    if j == c:
                        x = _add(x, _add(_mul(mc, pp), _mul(2.0, pu)))
                    new[j][c] = new[c][j] = x
            ii = new
            hi = _vadd(_vadd(hi, u), _vscale(mc, p))
            mi = _add(mi, mc)
        comp[i] = (mi, hi, ii)
    ent = [[None] * n for _ in range(n)]
    for i in range(n):
        mi, hi, ii = comp[i]
        if k.types[i] == "revolute":  # unit rotation about z: momentum (z x h, Ibar z)
            f, nn = _z_cross(hi), [ii[0][2], ii[1][2], ii[2][2]]
        else:  # unit translation along z: (m z, h x z)
            f, nn = [0.0, 0.0, mi], _cross_z(hi)
        for j in range(i, -1, -1):
            if j < i:
                r, p = xs[j + 1]
                f = _mv(r, f)
                nn = _vadd(_mv(r, nn), _cross(p, f))
            ent[j][i] = ent[i][j] = nn[2] if k.types[j] == "revolute" else f[2]
    return ent


def _stack(entries, batch, dtype, depth):
    """Nested lists of scalars (floats or batch arrays) -> one array (batch + shape)."""
    if depth == 0:
        return jnp.full(batch, entries, dtype) if isinstance(entries, float) else \
            jnp.broadcast_to(jnp.asarray(entries, dtype), batch)
    if not entries:
        return jnp.zeros(batch + (0,) * depth, dtype)
    return jnp.stack([_stack(e, batch, dtype, depth - 1) for e in entries], axis=-1 if depth == 1 else -2)


def _run(chain, arrays, fn):
    dtype, batch, arrays = _prepare(chain, *arrays)
    k = _Consts(chain, dtype)
    return fn(k, _joint_transforms(k, arrays[0]), arrays, dtype, batch)


def inverse_dynamics(chain, q, dq, ddq):
    """``tau = M(q) ddq + C(q, dq) dq + g(q)`` (..., n) [Nm or N] by RNEA."""
    return _run(chain, (q, dq, ddq), lambda k, xs, a, dt, b: _stack(_rnea(k, xs, a[1], a[2]), b, dt, 1))


def bias(chain, q, dq):
    """Gravity + Coriolis/centrifugal torques ``C(q, dq) dq + g(q)`` (..., n) [Nm or N] (MuJoCo's ``qfrc_bias``)."""
    return _run(chain, (q, dq), lambda k, xs, a, dt, b: _stack(_rnea(k, xs, a[1], None), b, dt, 1))


def gravity(chain, q):
    """Gravity torques ``g(q)`` (..., n) [Nm or N]: the torque that holds the chain still at ``q``."""
    return _run(chain, (q,), lambda k, xs, a, dt, b: _stack(_rnea(k, xs, None, None), b, dt, 1))


def mass_matrix(chain, q):
    """Joint-space inertia ``M(q)`` (..., n, n), symmetric positive definite when every joint moves mass."""
    return _run(chain, (q,), lambda k, xs, a, dt, b: _stack(_crba(k, xs), b, dt, 2))


def mass_matrix_and_bias(chain, q, dq):
    """``(M(q), bias(q, dq))`` sharing the joint transforms (the measurement's dynamics in one pass)."""
    return _run(chain, (q, dq), lambda k, xs, a, dt, b: (_stack(_crba(k, xs), b, dt, 2),
                                                         _stack(_rnea(k, xs, a[1], None), b, dt, 1)))
