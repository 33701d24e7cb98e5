"""Measurements of an arm in a MuJoCo simulation: :class:`impedax.types.Measurement` from MJX or from MuJoCo C.

Both functions have the same semantics:

* ``q``, ``dq``: the arm's entries of ``qpos``/``qvel``;
* ``position``, ``orientation`` (w, x, y, z): the end-effector site's pose in the arm's ROOT frame, i.e.
  the frame of its base body (``Arm.base_body``; displaced/rotated for the second arm of a pair);
* ``jacobian``: the 6 x n geometric Jacobian of the site origin w.r.t. the arm's joints, translation rows
  first, both blocks expressed in the root frame (``R_base^T J_world``);
* ``mass_matrix``: the arm's n x n block of the joint-space inertia (armature included);
* ``bias``: the arm's entries of ``qfrc_bias`` (gravity + Coriolis/centrifugal, no passive damping).

They read the data as it is: call them after ``mj_forward``/``mjx.forward`` (or a step; then the
kinematic fields are those of the state before the step, while ``qpos``/``qvel`` are already the new
ones, MuJoCo's usual one-step lag).

The orientation is composed exactly from the body quaternions (``xquat`` of the site's body times the
site's local quaternion, expressed in the base frame): no rotation-matrix-to-quaternion conversion, so it
is smooth and has finite gradients everywhere. Its sign is whatever that product gives (the controller
treats q and -q alike); :func:`measure_mujoco` uses the same product, so both agree to rounding.
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np

from impedax.linalg import small_sum
from impedax.types import Measurement

_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)


# ------------------------------------------------------------------------------------------- quaternions


from impedax.orientation import conjugate as _quat_conj, multiply as _quat_mul, multiply_np as _np_quat_mul  # noqa: E402,F401,E501  (the one rotation module)


# ---------------------------------------------------------------------------------------- static indices


def _static_joint_info(jnt_type: np.ndarray, dof_jntid: np.ndarray, jnt_bodyid: np.ndarray,
                       body_parentid: np.ndarray, site_body: int, dof_adr: np.ndarray):
    """Joint ids, hinge mask and "moves the site" mask of the arm's dofs (numpy, static)."""
    jid = np.asarray(dof_jntid)[np.asarray(dof_adr)]
    types = np.asarray(jnt_type)[jid]
    if not np.all((types == _HINGE) | (types == _SLIDE)):
        raise ValueError("arm joints must be hinge or slide joints")
    ancestors = set()
    b = int(site_body)
    while True:
        ancestors.add(b)
        if b == 0:
            break
        b = int(np.asarray(body_parentid)[b])
    moves = np.array([int(np.asarray(jnt_bodyid)[j]) in ancestors for j in jid])
    return jid, types == _HINGE, moves


def jacobian_from_axes(axis, anchor, site_pos, hinge, moves):
    """World-frame site Jacobian rows ``(jacp, jacr)``, (..., n, 3) each, from the joint axes and anchors
    (..., n, 3) and the site position (..., 3): ``axis x (p - anchor)`` / ``axis`` for a hinge, ``axis`` / 0
    for a slide, 0 for a joint that does not move the site (``hinge``, ``moves``: (..., n) static masks of
    :func:`_static_joint_info`); the columns of ``mj_jacSite``, transposed."""
    hinge = jnp.asarray(hinge)[..., None]
    moves = jnp.asarray(moves, axis.dtype)[..., None]
    jacp = jnp.where(hinge, jnp.cross(axis, site_pos[..., None, :] - anchor), axis) * moves
    jacr = jnp.where(hinge, axis, jnp.zeros_like(axis)) * moves
    return jacp, jacr


# ------------------------------------------------------------------------------------------------- MJX


def measure_mjx(mx, dx, arm) -> Measurement:
    """The arm's :class:`~impedax.types.Measurement` from MJX data (pure JAX: jit/vmap/grad).

    Args:
      mx: ``mujoco.mjx.Model``.
      dx: ``mujoco.mjx.Data`` after ``mjx.forward`` (or a step): needs ``xpos``, ``xquat``, ``xmat``,
        ``xanchor``, ``xaxis``, ``site_xpos``, the inertia ``qM`` and ``qfrc_bias``.
      arm: an :class:`impedax.robots.Arm` of the model (its numpy indices are static).

    Returns:
      ``Measurement`` with ``mass_matrix`` and ``bias`` filled, in the dtype of ``dx``, root frame.
    """
    from mujoco import mjx

    site_id = int(arm.site_id)
    base = int(arm.base_body_id)
    site_body = int(np.asarray(mx.site_bodyid)[site_id])
    jid, hinge, moves = _static_joint_info(mx.jnt_type, mx.dof_jntid, mx.jnt_bodyid, mx.body_parentid,
                                           site_body, arm.dof_adr)
    qadr = np.asarray(arm.qpos_adr)
    dadr = np.asarray(arm.dof_adr)

    # geometric Jacobian from the joint axes/anchors (world frame), (n, 3) each
    p = dx.site_xpos[site_id]
    jacp, jacr = jacobian_from_axes(dx.xaxis[jid], dx.xanchor[jid], p, hinge, moves)

    # root frame = base body frame
    rot_b = dx.xmat[base]  # columns: base axes in world
    pos_b = dx.xpos[base]
    position = small_sum(rot_b * (p - pos_b)[:, None], 0)  # R^T (p - p_b), elementwise (no dot)
    # (6, n) = [R^T jacp^T; R^T jacr^T], the products elementwise (no dot)
    jacobian = jnp.concatenate([small_sum(j[:, :, None] * rot_b[None], 1) for j in (jacp, jacr)], 1).T
    q_site = _quat_mul(dx.xquat[site_body], jnp.asarray(mx.site_quat[site_id], dtype=p.dtype))
    orientation = _quat_mul(_quat_conj(dx.xquat[base]), q_site)

    mass = mjx.full_m(mx, dx)[np.ix_(dadr, dadr)]
    return Measurement(
        q=dx.qpos[qadr],
        dq=dx.qvel[dadr],
        position=position,
        orientation=orientation,
        jacobian=jacobian,
        mass_matrix=mass,
        bias=dx.qfrc_bias[dadr],
    )


# ----------------------------------------------------------------------------------------------- MuJoCo C


def measure_mujoco(m: mujoco.MjModel, d: mujoco.MjData, arm) -> Measurement:
    """The arm's :class:`~impedax.types.Measurement` from MuJoCo C data (numpy float64; the test oracle).

    Same semantics as :func:`measure_mjx`; uses ``mj_jacSite``, ``mj_fullM`` and ``d.qfrc_bias``. Call
    after ``mj_forward`` (or a step).
    """
    site_id = int(arm.site_id)
    base = int(arm.base_body_id)
    qadr = np.asarray(arm.qpos_adr)
    dadr = np.asarray(arm.dof_adr)

    jacp = np.zeros((3, m.nv))
    jacr = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, site_id)
    rot_b = d.xmat[base].reshape(3, 3)
    position = rot_b.T @ (d.site_xpos[site_id] - d.xpos[base])
    jacobian = np.concatenate([rot_b.T @ jacp[:, dadr], rot_b.T @ jacr[:, dadr]], axis=0)

    q_site = _np_quat_mul(d.xquat[m.site_bodyid[site_id]], m.site_quat[site_id])
    base_conj = np.asarray(d.xquat[base], dtype=float) * np.array([1.0, -1.0, -1.0, -1.0])
    orientation = _np_quat_mul(base_conj, q_site)

    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    return Measurement(
        q=np.array(d.qpos[qadr], dtype=float),
        dq=np.array(d.qvel[dadr], dtype=float),
        position=np.asarray(position, dtype=float),
        orientation=orientation,
        jacobian=jacobian,
        mass_matrix=full[np.ix_(dadr, dadr)],
        bias=np.array(d.qfrc_bias[dadr], dtype=float),
    )
