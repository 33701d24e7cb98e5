"""A MuJoCo model's kinematic tree in pure JAX: MuJoCo's frames, bias forces and joint-space inertia from
``qpos``/``qvel`` alone.

:func:`from_mjmodel` reads the constant geometry and inertia of an ``MjModel`` once; :func:`fields` then
computes, for any leading batch axes and inside ``jit``/``vmap``/``grad``, the quantities MuJoCo's
``mj_kinematics`` (``xpos``, ``xquat``, ``xmat``, ``xanchor``, ``xaxis``, ``site_xpos``), ``mj_rne``
(``qfrc_bias``: gravity + Coriolis/centrifugal, RNEA at zero acceleration) and ``mj_fullM`` (the joint-space
inertia, armature included; CRBA) put into ``MjData``. Everything in MuJoCo's world frame, quaternions
(w, x, y, z) as MuJoCo stores them.

Supported: trees whose moving joints are hinges and slides (every arm and gripper of impedax's robots);
free and ball joints and mocap bodies raise ``ValueError`` (their callers fall back to MuJoCo's own
functions). The per-env inertial fields that randomization draws (``body_mass``, ``body_ipos``,
``body_inertia``) may be passed as (traced) arrays; otherwise the model's own are used.

How it is computed: only the body orientations are a chain of products (quaternions, unrolled over the
bodies at trace time); everything else is arithmetic over all bodies or joints at once (rotations,
inertias, motion subspaces) and sums along the tree (positions, velocities, accelerations, forces,
composite inertias), with no dot products and no reductions (on the CPU each would be a library call:
:func:`impedax.linalg.small_sum`). That keeps the program small (a few hundred XLA ops for an arm: it
compiles in about a second) and elementwise (XLA fuses it). Dynamics use spatial vectors in the world
frame about the world origin (angular part first): no per-body coordinate transforms.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from impedax import orientation as ori
from impedax.linalg import materialize, small_sum

_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)
_SAME_BODY = int(mujoco.mjtSameFrame.mjSAMEFRAME_BODY)
_SAME_BODYROT = int(mujoco.mjtSameFrame.mjSAMEFRAME_BODYROT)

#: the fields :func:`fields` returns (besides ``qfrc_bias`` and ``mass``), MjData's names
KINEMATIC_FIELDS = ("xpos", "xquat", "xmat", "xanchor", "xaxis", "site_xpos", "xipos")


@dataclasses.dataclass(frozen=True, eq=False)
class Tree:
    """Constant geometry and inertia of an ``MjModel`` (float64 numpy; build it with :func:`from_mjmodel`).

    Units and frames are MuJoCo's: lengths [m], angles [rad], masses [kg], inertias [kg m^2] about the body's
    centre of mass in its inertial frame (``body_iquat``), gravity [m/s^2] in the world frame.
    """

    parent: tuple  # (nbody,) parent body of each body (body 0: the world)
    body_joints: tuple  # (nbody,) tuple of the joint ids of each body, in MuJoCo's order
    body_pos: np.ndarray  # (nbody, 3) in the parent's frame
    body_quat: np.ndarray  # (nbody, 4)
    body_mass: np.ndarray  # (nbody,)
    body_ipos: np.ndarray  # (nbody, 3)
    body_iquat: np.ndarray  # (nbody, 4)
    body_inertia: np.ndarray  # (nbody, 3) principal inertias
    jnt_type: tuple  # (njnt,) _HINGE or _SLIDE
    jnt_qposadr: tuple
    jnt_dofadr: tuple
    jnt_pos: np.ndarray  # (njnt, 3) anchor in the body frame
    jnt_axis: np.ndarray  # (njnt, 3) unit axis in the body frame
    qpos0: np.ndarray  # (nq,) reference configuration (zero joint displacement)
    dof_parent: tuple  # (nv,) parent dof (-1: none)
    dof_armature: np.ndarray  # (nv,)
    site_body: tuple  # (nsite,)
    site_pos: np.ndarray  # (nsite, 3) in the site's body frame
    gravity: np.ndarray  # (3,) world frame (zeros where the model disables gravity)
    moving: tuple  # (nbody,) whether a joint lies on the body's path to the world
    body_sameframe: tuple  # (nbody,) MuJoCo's mjtSameFrame: 1 (inertial frame = body frame: body_ipos unread)

    @property
    def nbody(self) -> int:
        return len(self.parent)

    @property
    def nv(self) -> int:
        return len(self.dof_parent)


def from_mjmodel(m: mujoco.MjModel) -> Tree:
    """The :class:`Tree` of ``m``. Raises ``ValueError`` for joints other than hinges and slides and for mocap
    bodies (MuJoCo sets their poses from ``mocap_pos``/``mocap_quat``, which are not part of ``qpos``)."""
    bad = [i for i in range(m.njnt) if int(m.jnt_type[i]) not in (_HINGE, _SLIDE)]
    if bad:
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i) or f"#{i}" for i in bad]
        raise ValueError(f"impedax.tree supports hinge and slide joints only; joints {names} are of other types")
    mocap = [i for i in range(m.nbody) if int(m.body_mocapid[i]) >= 0]
    if mocap:
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) or f"#{i}" for i in mocap]
        raise ValueError(f"impedax.tree does not model mocap bodies ({names})")
    if not (np.array_equal(m.jnt_qposadr, np.arange(m.njnt)) and np.array_equal(m.jnt_dofadr, np.arange(m.njnt))):
        raise ValueError("impedax.tree: qpos and dofs must follow the joints one to one")  # pragma: no cover
    joints = [[] for _ in range(m.nbody)]
    for j in range(m.njnt):
        joints[int(m.jnt_bodyid[j])].append(j)
    parent = tuple(int(p) for p in m.body_parentid)
    moving = [False] * m.nbody
    for i in range(1, m.nbody):
        moving[i] = moving[parent[i]] or bool(joints[i])
    no_gravity = bool(m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY))
    f64 = lambda x: np.array(x, np.float64)  # noqa: E731
    return Tree(parent=parent, body_joints=tuple(tuple(js) for js in joints), body_pos=f64(m.body_pos),
                body_quat=f64(m.body_quat), body_mass=f64(m.body_mass), body_ipos=f64(m.body_ipos),
                body_iquat=f64(m.body_iquat), body_inertia=f64(m.body_inertia),
                jnt_type=tuple(int(t) for t in m.jnt_type), jnt_qposadr=tuple(int(a) for a in m.jnt_qposadr),
                jnt_dofadr=tuple(int(a) for a in m.jnt_dofadr), jnt_pos=f64(m.jnt_pos), jnt_axis=f64(m.jnt_axis),
                qpos0=f64(m.qpos0), dof_parent=tuple(int(p) for p in m.dof_parentid),
                dof_armature=f64(m.dof_armature), site_body=tuple(int(b) for b in m.site_bodyid),
                site_pos=f64(m.site_pos), gravity=np.zeros(3) if no_gravity else f64(m.opt.gravity),
                moving=tuple(moving), body_sameframe=tuple(int(x) for x in m.body_sameframe))


# ------------------------------------------------------------------------------------------- small algebra
# Inside :func:`fields` the batch is the LAST axis (N envs) and components come before it: 3-vectors (..., 3, N),
# quaternions (..., 4, N), 3x3 matrices (..., 3, 3, N), stacks over bodies or joints leading. Every slice and
# stack is then a contiguous block (with the batch first, XLA's CPU backend spends ~100 us per stack of
# (N, 3) rows at N = 1024). Model constants are NumPy with a trailing axis of 1.


def _cross(a, b):
    a0, a1, a2 = (a[..., k, :] for k in range(3))
    b0, b1, b2 = (b[..., k, :] for k in range(3))
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-2)


def _matvec(r, v):
    return small_sum(r * v[..., None, :, :], -2)


def _dot(a, b):
    return small_sum(a * b, -2)


#: materialise values (:func:`impedax.linalg.materialize`): XLA would otherwise fuse their whole computation into
#: every consumer, recomputing the tree's chains many times over
_keep = materialize


def _right_matrix(c) -> np.ndarray:
    """The 4x4 matrix of ``q -> q * c`` (Hamilton product by the constant quaternion ``c``)."""
    w, x, y, z = np.asarray(c, np.float64)
    return np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def _times_const(q, c):
    """``q * c`` for a constant quaternion ``c`` (``q`` constant too: NumPy (4, 1); identity ``c``: ``q``); written
    out per component with the zero and unit coefficients dropped (no (4, 4, N) temporary)."""
    c = np.asarray(c, np.float64)
    if np.array_equal(c, [1.0, 0.0, 0.0, 0.0]):
        return q
    if isinstance(q, np.ndarray):
        return ori.multiply_np(q[:, 0], c)[:, None]
    rows = []
    for coeffs in _right_matrix(c):
        acc = None
        for k, a in enumerate(coeffs.tolist()):
            if a == 0.0:
                continue
            term = q[k] if a == 1.0 else (-q[k] if a == -1.0 else a * q[k])
            acc = term if acc is None else acc + term
        rows.append(jnp.zeros_like(q[0]) if acc is None else acc)
    return jnp.stack(rows, axis=0)


def _qmul(a, b):
    """Hamilton product of (..., 4, N) quaternions."""
    return ori._multiply(a, b, jnp, axis=-2)


def _to_matrix(q):
    """(..., 3, 3, N) rotation matrices of unit (..., 4, N) quaternions."""
    return ori._unit_to_matrix(q, jnp, axis=-2)


# ------------------------------------------------------------------------------------------- computation


def fields(tree: Tree, qpos, qvel=None, inertial=None, *, bias: bool = True, mass: bool = False) -> dict:
    """MuJoCo's quantities at ``qpos`` (..., nq) [and ``qvel`` (..., nv)] as arrays with the batch axes leading:

    ``xpos`` (..., nbody, 3), ``xquat`` (..., nbody, 4), ``xmat`` (..., nbody, 9), ``xanchor``/``xaxis``
    (..., njnt, 3), ``site_xpos`` (..., nsite, 3), ``xipos`` (..., nbody, 3) (centres of mass); with ``bias``
    ``qfrc_bias`` (..., nv) [N or Nm] (needs ``qvel``); with ``mass`` ``mass`` (..., nv, nv), armature included.

    ``inertial``: ``(body_mass (..., nbody), body_ipos (..., nbody, 3), body_inertia (..., nbody, 3))`` per env
    (e.g. randomized), or None for the model's own.
    """
    qpos = jnp.asarray(qpos)
    dtype = qpos.dtype if jnp.issubdtype(qpos.dtype, jnp.floating) else jnp.result_type(float)
    batch = qpos.shape[:-1]
    N = int(np.prod(batch, dtype=int))
    nb, nj = tree.nbody, len(tree.jnt_type)

    def env_last(x, tail):  # (..., *tail) per env -> (*tail, N)
        x = jnp.asarray(x, dtype).reshape((N,) + tail)
        return jnp.moveaxis(x, 0, -1)

    def env_first(x):  # (*tail, N) -> (..., *tail)
        return jnp.moveaxis(x, -1, 0).reshape(batch + x.shape[:-1])

    def stack(items, tail):  # per-item (*tail, N) arrays or NumPy (*tail, 1) constants -> (n, *tail, N)
        if not items:
            return jnp.zeros((0,) + tail + (N,), dtype)
        return jnp.stack([jnp.broadcast_to(jnp.asarray(x, dtype), tail + (N,)) for x in items], axis=0)

    hinge = np.array([t == _HINGE for t in tree.jnt_type], bool)
    disp = env_last(qpos, (tree.qpos0.size,)) - tree.qpos0[:, None]  # (njnt, N): hinges and slides only

    # orientations: a chain of quaternion products per body (the only recursion that is not a sum)
    half = 0.5 * disp
    ch, sh = _keep(jnp.cos(half), jnp.sin(half))
    quat, pre, after = [np.array([[1.0], [0.0], [0.0], [0.0]])], [None] * nj, [None] * nj
    for i in range(1, nb):
        q = _times_const(quat[tree.parent[i]], tree.body_quat[i])
        for j in tree.body_joints[i]:
            pre[j] = q
            if hinge[j]:
                q = ch[j] * q + sh[j] * _times_const(q, np.r_[0.0, tree.jnt_axis[j]])
                q = q * jax.lax.rsqrt(small_sum(q * q, -2, keepdims=True))
                q = _keep(q)
            after[j] = q
        quat.append(q)
    xquat = stack(quat, (4,))
    rot = _keep(_to_matrix(xquat))  # (nbody, 3, 3, N)

    # positions: sums of per-body and per-joint offsets along the tree
    parents = np.array(tree.parent[1:], int)
    off_body = _keep(_matvec(jnp.take(rot, parents, axis=0), tree.body_pos[1:, :, None]))  # (nbody-1, 3, N)
    if nj:
        rot_pre, rot_after = _to_matrix(stack(pre, (4,))), _to_matrix(stack(after, (4,)))
        axis, lever = _keep(_matvec(rot_pre, tree.jnt_axis[:, :, None]), _matvec(rot_pre, tree.jnt_pos[:, :, None]))
        off_joint = _keep(jnp.where(hinge[:, None, None], lever - _matvec(rot_after, tree.jnt_pos[:, :, None]),
                                    axis * disp[:, None, :]))
    pos, anchor = [np.zeros((3, 1))], [None] * nj
    for i in range(1, nb):
        p = pos[tree.parent[i]] + off_body[i - 1]
        for j in tree.body_joints[i]:
            anchor[j] = p + lever[j]
            p = p + off_joint[j]
        pos.append(p)
    xpos = _keep(stack(pos, (3,)))
    xanchor = stack(anchor, (3,))
    if not nj:
        axis = xanchor
    sites = np.array(tree.site_body, int)
    site_xpos = (jnp.take(xpos, sites, axis=0) + _matvec(jnp.take(rot, sites, axis=0), tree.site_pos[:, :, None])
                 if len(sites) else jnp.zeros((0, 3, N), dtype))
    if inertial is None:
        body_mass, body_ipos, body_inertia = (tree.body_mass[:, None], tree.body_ipos[:, :, None],
                                              tree.body_inertia[:, :, None])
    else:
        body_mass, body_ipos, body_inertia = (env_last(inertial[0], (nb,)), env_last(inertial[1], (nb, 3)),
                                              env_last(inertial[2], (nb, 3)))
    same = np.array(tree.body_sameframe) == _SAME_BODY  # as MuJoCo: a body-frame inertial ignores body_ipos
    xipos = jnp.where(same[:, None, None], xpos, xpos + _matvec(rot, body_ipos))
    out = {"xpos": env_first(xpos), "xquat": env_first(xquat), "xmat": env_first(rot.reshape(nb, 9, N)),
           "xanchor": env_first(xanchor), "xaxis": env_first(axis), "site_xpos": env_first(site_xpos),
           "xipos": env_first(xipos)}
    if not nj:
        if bias:
            out["qfrc_bias"] = jnp.zeros(batch + (0,), dtype)
        if mass:
            out["mass"] = jnp.zeros(batch + (0, 0), dtype)
        return out
    if not (bias or mass):
        return out

    # spatial inertias (world frame, about the origin) of the moving bodies
    mv = np.array([i for i in range(nb) if tree.moving[i]], int)
    index = {int(i): k for k, i in enumerate(mv)}
    m = jnp.broadcast_to(jnp.take(jnp.asarray(body_mass, dtype), mv, axis=0), (len(mv), N))
    com = jnp.take(xipos, mv, axis=0)
    iquat = np.where(np.isin(np.array(tree.body_sameframe)[mv], (_SAME_BODY, _SAME_BODYROT))[:, None],
                     [1.0, 0.0, 0.0, 0.0], tree.body_iquat[mv])
    r_in = _to_matrix(_qmul(jnp.take(xquat, mv, axis=0), iquat[:, :, None]))  # (nm, 3, 3, N)
    principal = jnp.take(jnp.asarray(body_inertia, dtype), mv, axis=0)  # (nm, 3, N or 1)
    ibar = small_sum((r_in * principal[:, None, :, :])[:, :, None, :, :] * r_in[:, None, :, :, :], -2)
    ibar = ibar + m[:, None, None, :] * (_dot(com, com)[:, None, None, :] * np.eye(3)[:, :, None]
                                         - com[:, :, None, :] * com[:, None, :, :])
    ibar, h = _keep(ibar, m[:, None, :] * com)

    def inertia_times(ib, hh, mm, w, v):  # (Ibar w + h x v, m v - h x w)
        return _matvec(ib, w) + _cross(hh, v), mm[..., None, :] * v - _cross(hh, w)

    # joint motion subspaces (angular, linear at the origin): hinge (a, x_a x a), slide (0, a)
    s_ang = jnp.where(hinge[:, None, None], axis, 0.0)
    s_lin = jnp.where(hinge[:, None, None], _cross(xanchor, axis), axis)
    body_of = [next(i for i in range(nb) if j in tree.body_joints[i]) for j in range(nj)]
    if bias:
        if qvel is None:
            raise ValueError("fields(..., bias=True) needs qvel")
        qd = env_last(qvel, (nj,))
        u_ang, u_lin = _keep(s_ang * qd[:, None, :], s_lin * qd[:, None, :])
        zero = np.zeros((3, 1))
        vel, acc = {0: (zero, zero)}, {0: (zero, -tree.gravity[:, None])}  # gravity as a base acceleration
        before = [None] * nj
        for i in range(1, nb):
            if not tree.moving[i]:
                vel[i], acc[i] = vel[0], acc[0]
                continue
            v = vel[tree.parent[i]]
            for j in tree.body_joints[i]:
                before[j] = v
                v = (v[0] + u_ang[j], v[1] + u_lin[j])
            vel[i] = v
        b_ang, b_lin = stack([b[0] for b in before], (3,)), stack([b[1] for b in before], (3,))
        c_ang = _cross(b_ang, u_ang)  # velocity-product accelerations v x (S qdot), per joint
        c_lin = _cross(b_ang, u_lin) + _cross(b_lin, u_ang)
        for i in range(1, nb):
            if tree.moving[i]:
                a = acc[tree.parent[i]]
                for j in tree.body_joints[i]:
                    a = (a[0] + c_ang[j], a[1] + c_lin[j])
                acc[i] = a
        v_ang, v_lin = (stack([vel[int(i)][k] for i in mv], (3,)) for k in (0, 1))
        a_ang, a_lin = (stack([acc[int(i)][k] for i in mv], (3,)) for k in (0, 1))
        iv_ang, iv_lin = inertia_times(ibar, h, m, v_ang, v_lin)
        ia_ang, ia_lin = inertia_times(ibar, h, m, a_ang, a_lin)
        f_ang, f_lin = _keep(ia_ang + _cross(v_ang, iv_ang) + _cross(v_lin, iv_lin),  # I a + v x* (I v)
                             ia_lin + _cross(v_ang, iv_lin))
        f = {int(i): (f_ang[k], f_lin[k]) for k, i in enumerate(mv)}
        for i in range(nb - 1, 0, -1):  # subtree sums, leaves first
            p = tree.parent[i]
            if tree.moving[i] and tree.moving[p]:
                f[p] = (f[p][0] + f[i][0], f[p][1] + f[i][1])
        fj_ang, fj_lin = stack([f[b][0] for b in body_of], (3,)), stack([f[b][1] for b in body_of], (3,))
        out["qfrc_bias"] = env_first(_dot(s_ang, fj_ang) + _dot(s_lin, fj_lin))
    if mass:
        comp = {int(i): (m[k], h[k], ibar[k]) for k, i in enumerate(mv)}
        for i in range(nb - 1, 0, -1):  # composite inertias, leaves first
            p = tree.parent[i]
            if tree.moving[i] and tree.moving[p]:
                comp[p] = tuple(x + y for x, y in zip(comp[p], comp[i]))
        cm = jnp.stack([comp[b][0] for b in body_of], axis=0)
        c_h = jnp.stack([comp[b][1] for b in body_of], axis=0)
        ci = jnp.stack([comp[b][2] for b in body_of], axis=0)
        f_ang, f_lin = inertia_times(ci, c_h, cm, s_ang, s_lin)  # (njnt, 3, N): Ic S per joint
        x = (small_sum(s_ang[None, :, :, :] * f_ang[:, None, :, :], -2)
             + small_sum(s_lin[None, :, :, :] * f_lin[:, None, :, :], -2))  # x[d, k] = S_k . Ic_d S_d
        anc = np.zeros((nj, nj), bool)  # anc[d, k]: dof k is dof d or one of its ancestors
        for d in range(nj):
            k = d
            while k >= 0:
                anc[d, k] = True
                k = tree.dof_parent[k]
        full = jnp.where(anc[:, :, None], x, jnp.where(anc.T[:, :, None], jnp.swapaxes(x, 0, 1), 0.0))
        out["mass"] = env_first(full + np.diag(tree.dof_armature)[:, :, None])
    return out
