"""MuJoCo's soft-constraint forces as a differentiable function of the state, on the solver's active set.

``dynamics_grad="tree_constraints"`` (:mod:`impedax.sim.tree_grad`) keeps MJX's values and takes the
derivatives of the constraint forces (contacts, joint limits, joint frictionloss) from this linear model
instead of holding them. MuJoCo's constraint solver minimises a convex cost whose every row is quadratic in
the row's acceleration ``jar = J qacc - aref`` inside a zone and linear (force constant) outside it
(docs, *Computation*: soft constraints). On the rows that MJX's solution puts in the quadratic zone ``Q``
(contacts and limits with a positive force, frictionloss rows below their saturation; pyramidal cones) the
solution is the linear system

    (J_Q M^-1 J_Q^T + R_Q) f_Q = aref_Q - J_Q M^-1 (qfrc_smooth + J_S^T f_S),

the other rows' forces ``f_S`` held. Its derivatives with respect to the state and the applied forces are
those of MuJoCo's converged solve wherever a small change keeps the active set. The rows' quantities are
MuJoCo's (from MJX's ``efc_*`` arrays at the period's start, and the model's ``solref``/``solimp``):

- reference acceleration ``aref = -B J qvel - K imp(r) r``, ``r = pos - margin`` (``K, B`` from ``solref``
  with ``dmax = solimp[1]``, the time constant floored at twice the timestep as MuJoCo's ``refsafe`` does);
- regulariser ``R = (1 - imp) / imp * diagApprox`` (``diagApprox`` held at MJX's ``R``);
- the distance ``r`` linearised in the joint positions along the row's distance Jacobian (a contact's normal
  row; a limit's own row; none for frictionloss), ``imp`` MuJoCo's impedance curve at ``r``.

- a contact row's Jacobian at the current configuration: its direction (the pyramid edge ``n +- mu_k t_k`` in
  the contact frame) times the difference of the two bodies' Jacobians at the contact point (frictionloss and
  limit rows: constant unit rows). The contact point moves as MuJoCo's does for a sphere or a vertex on a fixed
  surface: with the moving geom's anchor (a sphere's centre, translated; otherwise the material point), less
  half its normal displacement (MuJoCo puts the point midway between the surfaces); between two moving
  bodies, with the mean of their anchors.

Held (no derivative): the contact frames (a plane's is constant; a curved surface's turns, second order here),
the distance's Jacobian in the linearised distance (second order) and the active set. Refused (:func:`check_model`): elliptic cones,
noslip iterations, and joints whose ``qpos`` is not their ``qvel``'s integral (free/ball).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from impedax.linalg import cholesky_solve
from impedax.sim.backend import table_contact_arms

_FRICTION = (int(mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF), int(mujoco.mjtConstraint.mjCNSTR_FRICTION_TENDON))
_CONTACT = (int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS), int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL))
_PYRAMIDAL = int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL)
_MINIMP, _MAXIMP = 1e-4, 0.9999  # MuJoCo's mjMINIMP, mjMAXIMP


def check_model(m: mujoco.MjModel) -> list:
    """What this module's linear model of the constraint solve does not cover in ``m`` (a list of reasons)."""
    bad = []
    if int(m.opt.cone) == int(mujoco.mjtCone.mjCONE_ELLIPTIC):
        bad.append("elliptic friction cones (pyramidal only)")
    if int(m.opt.noslip_iterations):
        bad.append("noslip iterations")
    if m.nq != m.nv or np.any(np.isin(m.jnt_type, (int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)))):
        bad.append("free or ball joints (hinge and slide joints only)")
    return bad


class Rows(NamedTuple):
    """MJX's constraint rows of one env at a period's start (held: no derivative flows into them).

    nefc rows, nv dofs: ``J`` (nefc, nv) row Jacobians; ``J_dist`` (nefc, nv) Jacobian of each row's distance
    ``r`` in ``qvel`` space (zero for frictionloss rows); ``r0`` (nefc,) ``pos - margin`` [m or rad];
    ``k``, ``b`` (nefc,) ``solref``'s stiffness and damping [1/s^2, 1/s] (``aref = -b J qvel - k imp r``);
    ``solimp`` (nefc, 5); ``reg0`` (nefc,) MJX's regulariser ``R = 1/efc_D`` and ``ratio0`` its
    ``(1 - imp) / imp`` at ``r0``; ``active`` (nefc,) rows in the quadratic zone; ``force`` (nefc,) MJX's
    solution [N, Nm]; ``qpos0`` (nq,) where ``r0`` was taken; ``contact`` (nefc,) contact rows (touching), with
    ``direction`` (nefc, 6) their world direction (translation, rotation), ``bodies`` (nefc, 2) the contact's
    two bodies, ``anchor`` (nefc, 2, 3) each side's anchor in its body's frame and ``anchor0`` in the world at
    ``qpos0``, ``point0`` (nefc, 3) the contact point and ``normal`` (nefc, 3) the contact normal [m]."""

    J: jax.Array
    J_dist: jax.Array
    r0: jax.Array
    k: jax.Array
    b: jax.Array
    solimp: jax.Array
    reg0: jax.Array
    ratio0: jax.Array
    active: jax.Array
    force: jax.Array
    qpos0: jax.Array
    contact: jax.Array
    direction: jax.Array
    bodies: jax.Array
    anchor: jax.Array
    anchor0: jax.Array
    point0: jax.Array
    normal: jax.Array


def impedance(r, solimp):
    """MuJoCo's constraint impedance ``d(r)`` (``solimp = (dmin, dmax, width, midpoint, power)``), elementwise."""
    dmin, dmax, width, mid, power = (jnp.clip(solimp[..., 0], _MINIMP, _MAXIMP), jnp.clip(solimp[..., 1], _MINIMP, _MAXIMP),
                                     solimp[..., 2], jnp.clip(solimp[..., 3], _MINIMP, _MAXIMP),
                                     jnp.maximum(solimp[..., 4], 1.0))
    x = jnp.clip(jnp.abs(r) / jnp.where(width > 0, width, 1.0), 0.0, 1.0)
    lo = x ** power / mid ** (power - 1)
    hi = 1.0 - (1.0 - x) ** power / (1.0 - mid) ** (power - 1)
    y = jnp.where(x <= mid, lo, hi)
    y = jnp.where(width > 0, y, 1.0)  # no width: dmax everywhere
    return dmin + y * (dmax - dmin)


def _ratio(imp):
    return (1.0 - imp) / imp


def _contact_members(con, nefc):
    """(nefc, ncon) bool: row r is one of contact c's rows (a pyramid's 2 (dim - 1) edges, or its one row)."""
    dim, addr = jnp.asarray(con.dim), jnp.asarray(con.efc_address)
    n_rows = jnp.where(dim == 1, 1, 2 * (dim - 1))
    rows = jnp.arange(nefc)[:, None]
    return (rows >= addr[None]) & (rows < (addr + n_rows)[None])


def rows_of_mjx(m: mujoco.MjModel, dx, efc_force) -> Rows:
    """:class:`Rows` of one env from its ``mjx.Data`` ``dx`` after ``fwd_position``/``fwd_velocity`` (the rows
    at the period's start) and the solver's ``efc_force`` of that period (nefc,). Rows are matched to their
    parameters at run time (a contact row by its contact's ``efc_address``, a frictionloss or limit row by the
    dof its Jacobian selects), not by MJX's row order."""
    impl = dx._impl
    J, typ = impl.efc_J, impl.efc_type
    nefc = J.shape[0]
    dtype = J.dtype
    sg = jax.lax.stop_gradient
    c = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    dof = jnp.argmax(jnp.abs(J), axis=1)
    rows = jnp.arange(nefc)
    is_fric = jnp.isin(typ, jnp.asarray(_FRICTION))
    is_contact = jnp.isin(typ, jnp.asarray(_CONTACT))
    solref = jnp.where(is_fric[:, None], c(m.dof_solref)[dof], c(m.jnt_solref)[jnp.asarray(m.dof_jntid)[dof]])
    solimp = jnp.where(is_fric[:, None], c(m.dof_solimp)[dof], c(m.jnt_solimp)[jnp.asarray(m.dof_jntid)[dof]])
    J_dist = jnp.where(is_fric[:, None], 0.0, J)
    con = impl.contact
    direction = jnp.zeros((nefc, 6), dtype)
    bodies = jnp.zeros((nefc, 2), jnp.int32)
    anchor = anchor0 = jnp.zeros((nefc, 2, 3), dtype)
    point0 = normal_dir = jnp.zeros((nefc, 3), dtype)
    if np.size(con.dim):
        dim, addr = jnp.asarray(con.dim), jnp.asarray(con.efc_address)
        ci = jnp.argmax(_contact_members(con, nefc), axis=1)
        solref = jnp.where(is_contact[:, None], con.solref[ci].astype(dtype), solref)
        solimp = jnp.where(is_contact[:, None], con.solimp[ci].astype(dtype), solimp)
        first = jnp.clip(addr[ci], 0, nefc - 1)
        second = jnp.clip(first + 1, 0, nefc - 1)
        normal = jnp.where(((typ == _PYRAMIDAL) & (dim[ci] > 1))[:, None], 0.5 * (J[first] + J[second]), J)
        J_dist = jnp.where(is_contact[:, None], normal, J_dist)
        # the row's direction in the contact's 6-d frame: (n, t1, t2) translations, then rotations about them;
        # a pyramid's rows come in pairs n + mu_k e_k, n - mu_k e_k for the friction dimensions k = 1 .. dim - 1
        frame = con.frame[ci].astype(dtype)  # (nefc, 3, 3), rows n, t1, t2
        zero = jnp.zeros_like(frame)
        E = jnp.concatenate([jnp.concatenate([frame, zero], -1), jnp.concatenate([zero, frame], -1)], 1)  # (nefc, 6, 6)
        j = rows - addr[ci]
        kdim = jnp.clip(j // 2 + 1, 1, 5)
        sign = jnp.where(j % 2 == 0, 1.0, -1.0).astype(dtype)
        mu = jnp.take_along_axis(con.friction[ci].astype(dtype), (kdim - 1)[:, None], 1)[:, 0]
        edge = E[:, 0] + (sign * mu)[:, None] * jnp.take_along_axis(E, kdim[:, None, None], 1)[:, 0]
        direction = jnp.where((dim[ci] > 1)[:, None], edge, E[:, 0])
        geoms = jnp.asarray(con.geom)[ci]  # (nefc, 2)
        bodies = jnp.asarray(m.geom_bodyid)[geoms]
        point0, normal_dir = con.pos[ci].astype(dtype), frame[:, 0]
        material = jnp.einsum("rsji,rsj->rsi", dx.xmat[bodies], point0[:, None] - dx.xpos[bodies])
        sphere = (jnp.asarray(m.geom_type)[geoms] == int(mujoco.mjtGeom.mjGEOM_SPHERE))[..., None]
        anchor = jnp.where(sphere, c(m.geom_pos)[geoms], material)  # a sphere's centre / the material point
        anchor0 = dx.xpos[bodies] + jnp.einsum("rsij,rsj->rsi", dx.xmat[bodies], anchor)
    dmax = jnp.clip(solimp[:, 1], _MINIMP, _MAXIMP)
    tc = solref[:, 0]
    if not m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_REFSAFE):
        tc = jnp.where(tc > 0, jnp.maximum(tc, 2.0 * float(m.opt.timestep)), tc)
    k = jnp.where(tc > 0, 1.0 / (dmax * tc * solref[:, 1]) ** 2, -solref[:, 0] / dmax ** 2)
    b = jnp.where(tc > 0, 2.0 / (dmax * tc), -solref[:, 1] / dmax)
    r0 = jnp.where(is_fric, 0.0, impl.efc_pos - impl.efc_margin)
    D = impl.efc_D
    force = efc_force
    floss = impl.efc_frictionloss
    active = jnp.where(is_fric, (jnp.abs(force) < floss * (1 - 1e-5)) & (floss > 0), force > 0) & (D > 0)
    reg0 = 1.0 / jnp.where(D > 0, D, 1.0)
    return sg(Rows(J, J_dist, r0, k, b, solimp, reg0, _ratio(impedance(r0, solimp)), active, force, dx.qpos,
                   is_contact & jnp.any(J != 0, axis=1), direction, bodies, anchor, anchor0, point0,
                   normal_dir))  # MJX zeroes the rows of a contact that does not touch


class Kinematics:
    """What :func:`row_jacobian` needs of a model (static): every dof's joint, hinge flag, and which dofs move
    each body."""

    def __init__(self, m: mujoco.MjModel):
        self.dof_jnt = np.asarray(m.dof_jntid)
        self.hinge = np.asarray(m.jnt_type)[self.dof_jnt] == int(mujoco.mjtJoint.mjJNT_HINGE)
        moves = np.zeros((m.nbody, m.nv), bool)
        for b in range(m.nbody):
            a = b
            while a > 0:
                moves[b] |= np.asarray(m.dof_bodyid) == a
                a = int(m.body_parentid[a])
        self.moves = moves


def row_jacobian(rows: Rows, kin: Kinematics, xpos, xmat, xaxis, xanchor):
    """(nefc, nv) row Jacobians of one env at the configuration whose frames are ``xpos`` (nbody, 3), ``xmat``
    (nbody, 3, 3), ``xaxis``/``xanchor`` (njnt, 3): contact rows recomputed at the moved contact point (module
    docstring), the others ``rows.J``."""
    from impedax.measure import jacobian_from_axes

    moves = jnp.asarray(kin.moves)
    fixed = ~jnp.any(moves[rows.bodies], -1)  # (nefc, 2): a side no dof moves (the world, a static body)
    moved = xpos[rows.bodies] + jnp.einsum("rsij,rsj->rsi", xmat[rows.bodies], rows.anchor) - rows.anchor0
    n = rows.normal

    def off_surface(d):  # a displacement less half its normal part
        return d - 0.5 * n * jnp.sum(n * d, -1, keepdims=True)

    d1, d2 = moved[:, 0], moved[:, 1]
    shift = jnp.where(fixed[:, :1], off_surface(d2), jnp.where(fixed[:, 1:], off_surface(d1), 0.5 * (d1 + d2)))
    p = rows.point0 + shift  # (nefc, 3)
    axis, anchor = xaxis[kin.dof_jnt], xanchor[kin.dof_jnt]  # (nv, 3)
    J = 0.0
    for s, sign in ((1, 1.0), (0, -1.0)):  # body 2 minus body 1, both at the contact point
        jacp, jacr = jacobian_from_axes(axis, anchor, p, kin.hinge, moves[rows.bodies[:, s]])  # (nefc, nv, 3)
        J = J + sign * (jnp.einsum("rvi,ri->rv", jacp, rows.direction[:, :3])
                        + jnp.einsum("rvi,ri->rv", jacr, rows.direction[:, 3:]))
    return jnp.where(rows.contact[:, None], J, rows.J)


def efc_force(rows: Rows, qpos, qvel, mass, qfrc_smooth, J=None):
    """(nefc,) constraint forces of one env [N, Nm] from the linear model of the solve on ``rows.active``:
    ``qpos`` (nq,), ``qvel`` (nv,), ``mass`` (nv, nv) joint-space inertia, ``qfrc_smooth`` (nv,) every
    unconstrained generalized force (actuators, passive, applied, minus bias) [Nm]; ``J`` (nefc, nv) the row
    Jacobians at ``qpos`` (:func:`row_jacobian`; default ``rows.J``, held). Inactive rows keep ``rows.force``.
    Differentiable in every argument but ``rows``."""
    J = rows.J if J is None else J
    act = rows.active
    r = rows.r0 + rows.J_dist @ (qpos - rows.qpos0)
    imp = impedance(r, rows.solimp)
    aref = -rows.b * (J @ qvel) - rows.k * imp * r
    reg = rows.reg0 * _ratio(imp) / rows.ratio0
    held = jnp.where(act, 0.0, rows.force)
    sol = cholesky_solve(mass, jnp.concatenate([(qfrc_smooth + J.T @ held)[:, None], J.T], axis=1))
    qacc_free, minv_jt = sol[:, 0], sol[:, 1:]
    mask = act[:, None] & act[None, :]
    G = jnp.where(mask, J @ minv_jt, 0.0) + jnp.diag(jnp.where(act, reg, 1.0))
    f = jnp.linalg.solve(G, jnp.where(act, aref - J @ qacc_free, 0.0))
    return jnp.where(act, f, rows.force)


def contact_weights(layout, dx) -> jax.Array:
    """(nefc, A) 0/1: which of one env's rows make up each arm's normal force on the table (a pyramidal
    contact's normal force is the sum of its edge forces), as :meth:`MJXBackend.contact_force` reads it."""
    impl = dx._impl
    nefc, A = impl.efc_J.shape[0], layout.n_arms
    con = impl.contact
    if not layout.contacts or layout.table_geoms.size == 0 or np.size(con.dim) == 0:
        return jnp.zeros((nefc, A), dx.qpos.dtype)
    dtype = dx.qpos.dtype
    arms = table_contact_arms(jnp, layout, jnp.asarray(con.geom))  # (ncon, A)
    return jax.lax.stop_gradient(_contact_members(con, nefc).astype(dtype) @ arms.astype(dtype))
