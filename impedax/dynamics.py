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


# ---- small batched 3-vector helpers (leading axes broadcast) ------------------------------------------------


def _mv(r, v):
    """``R v`` for R (..., 3, 3), v (..., 3)."""
    return (r * v[..., None, :]).sum(-1)


def _mtv(r, v):
    """``R^T v``."""
    return (r * v[..., :, None]).sum(-2)


def _cross(a, b):
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _cross_z(v):
    """``v x e_z``."""
    return jnp.stack([v[..., 1], -v[..., 0], jnp.zeros_like(v[..., 0])], axis=-1)


def _z_cross(v):
    """``e_z x v``."""
    return jnp.stack([-v[..., 1], v[..., 0], jnp.zeros_like(v[..., 0])], axis=-1)


def _prepare(chain, *arrays):
    if not chain.has_inertials:
        raise ValueError(f"{chain!r} has no inertials: its URDF has no <inertial> on the links after "
                         f"{chain.base_link!r}, so it gives no dynamics (chain.has_inertials is False)")
    n = chain.n_joints
    arrays = [None if a is None else jnp.asarray(a) for a in arrays]
    q = arrays[0]
    if q.ndim == 0 or q.shape[-1] != n:
        raise ValueError(f"q must have shape (..., {n}) for the {n} joints {list(chain.joint_names)}, "
                         f"got shape {q.shape}")
    dtype = jnp.result_type(*[a.dtype for a in arrays if a is not None], chain.rot.dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    batch = jnp.broadcast_shapes(*[a.shape[:-1] for a in arrays if a is not None])
    out = []
    for a in arrays:
        if a is not None and a.shape[-1] != n:
            raise ValueError(f"joint arrays must have shape (..., {n}), got {a.shape}")
        out.append(None if a is None else jnp.broadcast_to(a.astype(dtype), batch + (n,)))
    return dtype, batch, out


def _joint_transforms(chain, q, dtype):
    """``[(R_i (..., 3, 3), p_i (..., 3))]``: the pose of ``F_i`` in ``F_{i-1}``."""
    rot, trans = jnp.asarray(chain.rot, dtype), jnp.asarray(chain.trans, dtype)
    out = []
    for i, t in enumerate(chain.joint_types):
        qi = q[..., i, None]
        if t == "revolute":
            c, s = jnp.cos(qi), jnp.sin(qi)
            x, y, z = rot[i, :, 0], rot[i, :, 1], rot[i, :, 2]
            r = jnp.stack([c * x + s * y, c * y - s * x, jnp.broadcast_to(z, (c * x).shape)], axis=-1)
            p = jnp.broadcast_to(trans[i], r.shape[:-1])
        else:
            r = jnp.broadcast_to(rot[i], q.shape[:-1] + (3, 3))
            p = trans[i] + qi * rot[i, :, 2]
        out.append((r, p))
    return out


def _rnea(chain, xs, q, dq, ddq, g, dtype):
    """Joint torques (..., n) of the Newton-Euler recursion; ``dq``/``ddq`` None mean zero, ``g`` None no gravity."""
    m, h, ib = (jnp.asarray(x, dtype) for x in body_parameters(chain))
    batch = q.shape[:-1]
    zero = jnp.zeros(batch + (3,), dtype)
    w, wd = zero, zero
    a = zero if g is None else jnp.broadcast_to(-jnp.asarray(g, dtype), batch + (3,))  # base "accelerates up"
    forces = []
    moving = dq is not None
    for i, (t, (r, p)) in enumerate(zip(chain.joint_types, xs)):
        if moving:
            a = a + _cross(wd, p) + _cross(w, _cross(w, p))
        elif ddq is not None:
            a = a + _cross(wd, p)
        a = _mtv(r, a)
        w, wd = _mtv(r, w), _mtv(r, wd)
        ez = jnp.zeros(batch + (3,), dtype).at[..., 2].set(1.0)
        if t == "revolute":
            if moving:
                wd = wd + dq[..., i, None] * _cross_z(w)
                w = w + dq[..., i, None] * ez
            if ddq is not None:
                wd = wd + ddq[..., i, None] * ez
        else:
            if moving:
                a = a + 2.0 * dq[..., i, None] * _cross_z(w)
            if ddq is not None:
                a = a + ddq[..., i, None] * ez
        f = m[i] * a + _cross(wd, h[i])
        nn = _mv(ib[i], wd) + _cross(h[i], a)
        if moving:
            f = f + _cross(w, _cross(w, h[i]))
            nn = nn + _cross(w, _mv(ib[i], w))
        forces.append((f, nn))
    tau = [None] * len(xs)
    f_next = n_next = None
    for i in reversed(range(len(xs))):
        f, nn = forces[i]
        if f_next is not None:
            r, p = xs[i + 1]
            fc = _mv(r, f_next)
            f = f + fc
            nn = nn + _mv(r, n_next) + _cross(p, fc)
        tau[i] = nn[..., 2] if chain.joint_types[i] == "revolute" else f[..., 2]
        f_next, n_next = f, nn
    return jnp.stack(tau, axis=-1) if tau else jnp.zeros(batch + (0,), dtype)


def _crba(chain, xs, dtype, batch):
    """Joint-space mass matrix (..., n, n) by composite rigid bodies (inertias summed tip to base)."""
    n = chain.n_joints
    m, h, ib = (jnp.asarray(x, dtype) for x in body_parameters(chain))
    eye = jnp.eye(3, dtype=dtype)
    comp = [None] * n
    for i in reversed(range(n)):
        mi, hi, ii = m[i], jnp.broadcast_to(h[i], batch + (3,)), jnp.broadcast_to(ib[i], batch + (3, 3))
        if i + 1 < n:
            mc, hc, ic = comp[i + 1]
            r, p = xs[i + 1]
            u = _mv(r, hc)  # child's first moment about its origin, parent coordinates
            rir = jnp.matmul(jnp.matmul(r, ic), jnp.swapaxes(r, -1, -2))
            pp, pu = (p * p).sum(-1), (p * u).sum(-1)
            outer = lambda a, b: a[..., :, None] * b[..., None, :]  # noqa: E731
            ii = ii + rir + mc * (pp[..., None, None] * eye - outer(p, p)) \
                - (outer(p, u) + outer(u, p) - 2.0 * pu[..., None, None] * eye)
            hi = hi + u + mc * p
            mi = mi + mc
        comp[i] = (mi, hi, ii)
    ent = [[None] * n for _ in range(n)]
    for i in range(n):
        mi, hi, ii = comp[i]
        if chain.joint_types[i] == "revolute":  # unit rotation about z: momentum (z x h, Ibar z)
            f, nn = _z_cross(hi), ii[..., :, 2]
        else:  # unit translation along z: (m z, h x z)
            f = jnp.zeros(batch + (3,), dtype).at[..., 2].set(mi)
            nn = _cross_z(hi)
        for j in range(i, -1, -1):
            if j < i:
                r, p = xs[j + 1]
                f = _mv(r, f)
                nn = _mv(r, nn) + _cross(p, f)
            ent[j][i] = ent[i][j] = nn[..., 2] if chain.joint_types[j] == "revolute" else f[..., 2]
    if not n:
        return jnp.zeros(batch + (0, 0), dtype)
    return jnp.stack([jnp.stack(row, axis=-1) for row in ent], axis=-2)


def inverse_dynamics(chain, q, dq, ddq):
    """``tau = M(q) ddq + C(q, dq) dq + g(q)`` (..., n) [Nm or N] by RNEA."""
    dtype, batch, (q, dq, ddq) = _prepare(chain, q, dq, ddq)
    return _rnea(chain, _joint_transforms(chain, q, dtype), q, dq, ddq, chain.gravity_vector, dtype)


def bias(chain, q, dq):
    """Gravity + Coriolis/centrifugal torques ``C(q, dq) dq + g(q)`` (..., n) [Nm or N] (MuJoCo's ``qfrc_bias``)."""
    dtype, batch, (q, dq) = _prepare(chain, q, dq)
    return _rnea(chain, _joint_transforms(chain, q, dtype), q, dq, None, chain.gravity_vector, dtype)


def gravity(chain, q):
    """Gravity torques ``g(q)`` (..., n) [Nm or N]: the torque that holds the chain still at ``q``."""
    dtype, batch, (q,) = _prepare(chain, q)
    return _rnea(chain, _joint_transforms(chain, q, dtype), q, None, None, chain.gravity_vector, dtype)


def mass_matrix(chain, q):
    """Joint-space inertia ``M(q)`` (..., n, n), symmetric positive definite when every joint moves mass."""
    dtype, batch, (q,) = _prepare(chain, q)
    return _crba(chain, _joint_transforms(chain, q, dtype), dtype, batch)


def mass_matrix_and_bias(chain, q, dq):
    """``(M(q), bias(q, dq))`` sharing the joint transforms (the measurement's dynamics in one pass)."""
    dtype, batch, (q, dq) = _prepare(chain, q, dq)
    xs = _joint_transforms(chain, q, dtype)
    return _crba(chain, xs, dtype, batch), _rnea(chain, xs, q, dq, None, chain.gravity_vector, dtype)
