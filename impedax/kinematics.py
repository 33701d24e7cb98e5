"""Serial-chain kinematics and dynamics of URDF arms in pure JAX: forward kinematics, geometric Jacobian,
joint-space mass matrix, gravity and Coriolis torques, :class:`Measurement`.

:func:`from_urdf` parses a URDF once (:mod:`impedax.urdf`, ``xml.etree`` only: no torch anywhere) and
extracts the constant geometry and inertia of the path ``base_link -> end_link``. The returned
:class:`SerialChain` is a pytree of numpy constants; its methods are pure JAX (jit, vmap, grad; any leading
batch axes on ``q``). The dynamics (:meth:`SerialChain.mass_matrix`, :meth:`~SerialChain.bias`,
:meth:`~SerialChain.gravity`, :meth:`~SerialChain.inverse_dynamics`) are in :mod:`impedax.dynamics`.

Conventions (those of :mod:`impedax.types`): everything in the ``base_link`` frame; quaternions (w, x, y, z)
with ``w >= 0``; Jacobians 6 x n, translation rows first, geometric, at the end-link origin.

How it is computed (fast enough for a 1 kHz loop on a CPU). Every joint's motion is re-expressed about its
local z axis: a joint of (unit) axis ``a`` is ``A Rz(q) A^T`` with a constant ``A`` taking z to ``a``, and the
``A``, ``A^T`` are folded into the neighbouring constant transforms together with the joint origins and all
fixed joints. The chain is then ``C_0 M_1(q_1) C_1 ... M_n(q_n) C_n`` with constant rigid transforms ``C_k``
(3x3 rotation + 3-vector) and ``M_i`` a rotation about z (revolute) or a translation along z (prismatic).
The loop over the joints is unrolled in Python on scalars at trace time, so the jitted kinematics is
loop-free straight-line XLA code (about 500 flops for a 7-DoF arm); when the chain's arrays are concrete
(closed over, not traced), multiplications by the structural zeros and ones of the ``C_k`` are removed at
trace time (entries within 1e-13 of 0 or +-1, e.g. ``cos(pi/2)``, are rounded to them when the chain is
built). For a real robot's loop, close over the chain: ``measure = jax.jit(chain.measure)``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from impedax import _urdf_chain, urdf
from impedax import dynamics as dynamics_mod
from impedax._folding import _add, _as_consts, _cross, _dot, _matrix_to_quat, _mul, _quat_from_rows, _sub  # noqa: F401
from impedax._urdf_chain import snap as _snap
from impedax.types import Measurement

Array = Any

__all__ = ["SerialChain", "from_urdf"]


from impedax.orientation import to_matrix_np as _quat_matrix_np  # noqa: E402,F401  (the one rotation module)


# --------------------------------------------------------------------------------------------------------------
# the chain
# --------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class SerialChain:
    """Constant geometry of a serial chain (a pytree: arrays are leaves, the structure is static metadata).

    Build it with :func:`from_urdf`. The chain is ``C_0 M_1(q_1) C_1 ... M_n(q_n) C_n`` (see the module
    docstring): ``rot[k]``, ``trans[k]`` is the constant transform ``C_k``; ``link_rot[i]`` the rotation from
    joint i's z-axis-aligned frame to its child link's URDF frame (for :meth:`fk_all`).

    Attributes:
      rot: (n+1, 3, 3), trans: (n+1, 3) constant transforms.
      link_rot: (n, 3, 3).
      q_min, q_max: (n,) position limits [rad or m] (``-inf``/``inf`` for continuous joints).
      dq_max: (n,) velocity limits [rad/s or m/s]; tau_max: (n,) effort limits [Nm or N] (``inf`` if absent).
      joint_types: per joint ``"revolute"`` (continuous included) or ``"prismatic"``.
      joint_names: URDF names of the n moving joints, base to end.
      link_names: the child link of every moving joint, then the end link (the frames of :meth:`fk_all`).
      base_link, end_link: URDF link names of the base frame and of the end frame.

    Dynamics (:mod:`impedax.dynamics`; body i is joint i's child link with everything lumped into it, see
    :func:`from_urdf`), in joint i's z-axis-aligned frame ``F_i`` (the child link frame rotated by
    ``link_rot[i]``: ``v_F = link_rot[i] @ v_link``):
      mass: (n,) [kg]; com: (n, 3) centre of mass [m]; inertia: (n, 3, 3) about the centre of mass [kg m^2].
      damping: (n,) viscous damping [Nm s/rad or N s/m], friction: (n,) [Nm or N]: the URDF's
        ``<dynamics damping friction>``, exposed, not part of :meth:`bias` (add ``-damping * dq`` yourself).
      gravity_vector: (3,) [m/s^2] in the base frame (default 9.81 down the URDF root's z axis; set it with
        :meth:`with_gravity`).
      has_inertials: whether any link of the bodies has an ``<inertial>``; when False the dynamics methods
        raise and :meth:`measure` leaves ``mass_matrix`` and ``bias`` None.
    """

    rot: Array
    trans: Array
    link_rot: Array
    q_min: Array
    q_max: Array
    dq_max: Array
    tau_max: Array
    mass: Array = None
    com: Array = None
    inertia: Array = None
    damping: Array = None
    friction: Array = None
    gravity_vector: Array = None
    joint_types: tuple = ()
    joint_names: tuple = ()
    link_names: tuple = ()
    base_link: str = ""
    end_link: str = ""
    has_inertials: bool = False

    # ---- properties -----------------------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return len(self.joint_types)

    @property
    def dtype(self):
        return jnp.result_type(self.rot)

    def __repr__(self) -> str:
        kinds = "".join("R" if t == "revolute" else "P" for t in self.joint_types)
        return (f"SerialChain({self.base_link!r} -> {self.end_link!r}, {self.n_joints} joints {kinds}, "
                f"dtype={np.dtype(self.dtype).name})")

    def replace(self, **changes) -> "SerialChain":
        return dataclasses.replace(self, **changes)

    def with_gravity(self, gravity) -> "SerialChain":
        """The same chain with the gravity vector ``gravity`` (3,) [m/s^2] in the base frame (zeros: none)."""
        g = gravity if isinstance(gravity, jax.core.Tracer) else np.asarray(gravity, np.dtype(self.dtype))
        if jnp.shape(g) != (3,):
            raise ValueError(f"gravity must be a 3-vector in the base frame [m/s^2], got shape {jnp.shape(g)}")
        if not isinstance(g, jax.core.Tracer) and not np.all(np.isfinite(g)):
            raise ValueError(f"gravity must be finite, got {g.tolist()}")
        return self.replace(gravity_vector=g)

    # ---- tool offset ----------------------------------------------------------------------------------------
    def with_end_offset(self, xyz=(0.0, 0.0, 0.0), quat_wxyz=(1.0, 0.0, 0.0, 0.0)) -> "SerialChain":
        """A chain whose end frame is the current end frame moved by ``xyz`` and rotated by ``quat_wxyz``
        (both expressed in the current end frame), e.g. a tool centre point."""
        if isinstance(self.rot, jax.core.Tracer) or any(isinstance(x, jax.core.Tracer) for x in (xyz, quat_wxyz)):
            rq = _jnp_quat_matrix(jnp.asarray(quat_wxyz, self.dtype))
            r_end, t_end = self.rot[-1], self.trans[-1]
            rot = self.rot.at[-1].set(r_end @ rq)
            trans = self.trans.at[-1].set(t_end + r_end @ jnp.asarray(xyz, self.dtype))
            return self.replace(rot=rot, trans=trans)
        xyz = np.asarray(xyz, dtype=np.float64).reshape(3)
        qn = np.asarray(quat_wxyz, dtype=np.float64).reshape(4)
        if not np.all(np.isfinite(xyz)) or not np.all(np.isfinite(qn)) or np.linalg.norm(qn) < 1e-12:
            raise ValueError(f"with_end_offset: xyz must be finite and quat_wxyz finite and non-zero, "
                             f"got {xyz.tolist()}, {qn.tolist()}")
        dtype = np.dtype(self.dtype)
        rot = np.array(self.rot, dtype=np.float64)
        trans = np.array(self.trans, dtype=np.float64)
        trans[-1] = _snap(trans[-1] + rot[-1] @ xyz, ones=False)
        rot[-1] = _snap(rot[-1] @ _quat_matrix_np(qn), ones=True)
        return self.replace(rot=rot.astype(dtype), trans=trans.astype(dtype))

    # ---- kinematics -----------------------------------------------------------------------------------------
    def _prepare(self, q):
        q = jnp.asarray(q)
        n = self.n_joints
        if q.ndim == 0 or q.shape[-1] != n:
            raise ValueError(f"q must have shape (..., {n}) for the {n} joints {list(self.joint_names)}, "
                             f"got shape {q.shape}")
        dtype = jnp.result_type(q.dtype, self.rot.dtype)
        if not jnp.issubdtype(dtype, jnp.floating):
            dtype = jnp.result_type(float)
        return q.astype(dtype), dtype, q.shape[:-1]

    def _forward(self, q, jacobian=False, links=False):
        """Position (..., 3), rotation rows (3x3 nested (...)-arrays), Jacobian (..., 6, n) or None and, with
        ``links``, the (position, rotation rows) of every joint's child link frame."""
        q, dtype, batch = self._prepare(q)
        if any(isinstance(x, jax.core.Tracer) for x in (self.rot, self.trans, self.link_rot)):
            return self._forward_traced(q, dtype, batch, jacobian, links)
        return self._forward_folded(q, dtype, batch, jacobian, links)

    def _forward_folded(self, q, dtype, batch, jacobian, links):
        """Concrete constants: the chain unrolled on scalars, structural zeros/ones folded at trace time."""
        rot, trans, link_rot = _as_consts(self.rot), _as_consts(self.trans), _as_consts(self.link_rot)
        revolute = [t == "revolute" for t in self.joint_types]
        if any(revolute):
            sq, cq = jnp.sin(q), jnp.cos(q)
        cols = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]  # cols[j][r] = R[r, j]
        p = [0.0, 0.0, 0.0]
        axes, origins, frames = [], [], []
        n = self.n_joints
        for k in range(n + 1):
            ck, tk = rot[k], trans[k]
            p = [_add(p[r], _dot([cols[0][r], cols[1][r], cols[2][r]], tk)) for r in range(3)]
            cols = [[_dot([cols[0][r], cols[1][r], cols[2][r]], [ck[0][j], ck[1][j], ck[2][j]]) for r in range(3)]
                    for j in range(3)]
            if k == n:
                break
            axes.append(cols[2])
            origins.append(p)
            if revolute[k]:
                c, s = cq[..., k], sq[..., k]
                x, y = cols[0], cols[1]
                cols = [[_add(_mul(c, x[r]), _mul(s, y[r])) for r in range(3)],
                        [_sub(_mul(c, y[r]), _mul(s, x[r])) for r in range(3)],
                        cols[2]]
            else:
                qk = q[..., k]
                p = [_add(p[r], _mul(qk, cols[2][r])) for r in range(3)]
            if links:
                lk = link_rot[k]
                lcols = [[_dot([cols[0][r], cols[1][r], cols[2][r]], [lk[0][j], lk[1][j], lk[2][j]])
                          for r in range(3)] for j in range(3)]
                frames.append((p, lcols))

        def arr(x):
            return jnp.full(batch, x, dtype) if isinstance(x, float) else jnp.broadcast_to(x.astype(dtype), batch)

        def vec(xs):
            return jnp.stack([arr(x) for x in xs], axis=-1)

        def rows(cs):
            return [[arr(cs[j][r]) for j in range(3)] for r in range(3)]

        jac = None
        if jacobian:
            jcols = []
            for t, z, o in zip(self.joint_types, axes, origins):
                if t == "revolute":
                    jcols.append(vec(_cross(z, [_sub(p[r], o[r]) for r in range(3)]) + list(z)))
                else:
                    jcols.append(vec(list(z) + [0.0, 0.0, 0.0]))
            jac = jnp.stack(jcols, axis=-1) if jcols else jnp.zeros(batch + (6, 0), dtype)
        frames = [(vec(fp), rows(fc)) for fp, fc in frames] if links else None
        return vec(p), rows(cols), jac, frames

    def _forward_traced(self, q, dtype, batch, jacobian, links):
        """Traced constants (the chain is a jit argument): per joint one small matmul of 3x4 by 4x4 transforms,
        each materialised by XLA (an unrolled scalar graph would be re-evaluated many times over)."""
        n = self.n_joints
        rot, trans = self.rot.astype(dtype), self.trans.astype(dtype)
        ends = jnp.concatenate([rot[n], trans[n][:, None]], axis=-1)  # C_n as 3x4
        ends = jnp.broadcast_to(ends, batch + (3, 4))
        last = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype), batch + (n, 1, 4))
        w = []
        if n:
            rev = np.array([t == "revolute" for t in self.joint_types])
            c = jnp.where(rev, jnp.cos(q), 1.0)[..., None]
            s = jnp.where(rev, jnp.sin(q), 0.0)[..., None]
            r0, r1, r2 = rot[:n, :, 0], rot[:n, :, 1], rot[:n, :, 2]
            t = trans[:n] + jnp.where(rev, 0.0, q)[..., None] * r2
            m = jnp.stack([c * r0 + s * r1, c * r1 - s * r0, jnp.broadcast_to(r2, t.shape), t], axis=-1)
            m = jnp.concatenate([m, last], axis=-2)  # (..., n, 4, 4): C_{k-1} M_k(q_k)
            w.append(m[..., 0, :3, :])
            for k in range(1, n):
                w.append(jnp.matmul(w[-1], m[..., k, :, :]))
            ends = jnp.matmul(w[-1], jnp.concatenate([ends, last[..., 0, :, :]], axis=-2))
        p = ends[..., :, 3]
        rows = [[ends[..., i, j] for j in range(3)] for i in range(3)]
        jac = None
        if jacobian:
            if n:
                z = jnp.stack([wk[..., :, 2] for wk in w], axis=-1)  # (..., 3, n)
                d = p[..., :, None] - jnp.stack([wk[..., :, 3] for wk in w], axis=-1)
                i1, i2 = [1, 2, 0], [2, 0, 1]
                v = z[..., i1, :] * d[..., i2, :] - z[..., i2, :] * d[..., i1, :]
                jac = jnp.concatenate([jnp.where(rev, v, z), jnp.where(rev, z, 0.0)], axis=-2)
            else:
                jac = jnp.zeros(batch + (6, 0), dtype)
        frames = None
        if links:
            link_rot = self.link_rot.astype(dtype)
            frames = []
            for k, wk in enumerate(w):
                rk = jnp.matmul(wk[..., :, :3], link_rot[k])
                frames.append((wk[..., :, 3], [[rk[..., i, j] for j in range(3)] for i in range(3)]))
        return p, rows, jac, frames

    def fk(self, q):
        """End-link pose in the base frame: ``(position (..., 3), orientation (..., 4) (w, x, y, z), w >= 0)``."""
        p, rows, _, _ = self._forward(q)
        return p, _quat_from_rows(rows)

    def fk_matrix(self, q):
        """End-link pose as ``(position (..., 3), rotation matrix (..., 3, 3))`` (columns = end axes)."""
        p, rows, _, _ = self._forward(q)
        return p, jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)

    def fk_all(self, q):
        """Poses of :attr:`link_names` (the child link of every moving joint, then the end link), base frame:
        ``(positions (..., n+1, 3), orientations (..., n+1, 4))``."""
        p, rows, _, frames = self._forward(q, links=True)
        frames = frames + [(p, rows)]
        pos = jnp.stack([fp for fp, _ in frames], axis=-2)
        quat = jnp.stack([_quat_from_rows(fr) for _, fr in frames], axis=-2)
        return pos, quat

    def jacobian(self, q):
        """Geometric Jacobian (..., 6, n) of the end-link origin, base frame, translation rows first."""
        return self._forward(q, jacobian=True)[2]

    def fk_jacobian(self, q):
        """``(position, orientation, jacobian)`` in one pass."""
        p, rows, jac, _ = self._forward(q, jacobian=True)
        return p, _quat_from_rows(rows), jac

    def measure(self, q, dq, dynamics: Optional[bool] = None) -> Measurement:
        """A :class:`impedax.types.Measurement` at joint positions ``q`` and velocities ``dq`` (both (..., n)):
        pose and Jacobian of the end link and, when the chain has inertials (``dynamics=None``, the default)
        or ``dynamics=True``, ``mass_matrix`` (:meth:`mass_matrix`) and ``bias`` (:meth:`bias`); else those
        two are None. ``dynamics=True`` on a chain without inertials raises."""
        position, orientation, jac = self.fk_jacobian(q)
        dtype = position.dtype
        mass = bias = None
        if dynamics or (dynamics is None and self.has_inertials):
            mass, bias = dynamics_mod.mass_matrix_and_bias(self, jnp.asarray(q, dtype), jnp.asarray(dq, dtype))
        return Measurement(q=jnp.asarray(q, dtype), dq=jnp.asarray(dq, dtype), position=position,
                           orientation=orientation, jacobian=jac, mass_matrix=mass, bias=bias)

    # ---- dynamics (impedax.dynamics) ------------------------------------------------------------------------
    def mass_matrix(self, q):
        """Joint-space inertia matrix ``M(q)`` (..., n, n) [kg m^2, kg m, kg] (CRBA), symmetric positive definite
        when every joint moves some mass."""
        return dynamics_mod.mass_matrix(self, q)

    def bias(self, q, dq):
        """``C(q, dq) dq + g(q)`` (..., n) [Nm or N]: Coriolis, centrifugal and gravity torques (RNEA, zero
        acceleration; MuJoCo's ``qfrc_bias``). Joint damping and friction are not included."""
        return dynamics_mod.bias(self, q, dq)

    def gravity(self, q):
        """Gravity torques ``g(q)`` (..., n) [Nm or N] (the torques that hold the chain still)."""
        return dynamics_mod.gravity(self, q)

    def inverse_dynamics(self, q, dq, ddq):
        """``M(q) ddq + C(q, dq) dq + g(q)`` (..., n) [Nm or N] (RNEA)."""
        return dynamics_mod.inverse_dynamics(self, q, dq, ddq)


jax.tree_util.register_dataclass(
    SerialChain,
    data_fields=["rot", "trans", "link_rot", "q_min", "q_max", "dq_max", "tau_max", "mass", "com", "inertia",
                 "damping", "friction", "gravity_vector"],
    meta_fields=["joint_types", "joint_names", "link_names", "base_link", "end_link", "has_inertials"],
)


from impedax.orientation import to_matrix as _jnp_quat_matrix  # noqa: E402,F401  (the one rotation module)


# --------------------------------------------------------------------------------------------------------------
# URDF
# --------------------------------------------------------------------------------------------------------------


def from_urdf(path_or_string, end_link: str, base_link: Optional[str] = None, *, dtype=None) -> SerialChain:
    """Parse a URDF (file path or XML text) and return the :class:`SerialChain` ``base_link -> end_link``.

    The URDF may be a branched tree (an arm with a hand and fingers, sensors, ...): only the path from
    ``base_link`` up to ``end_link`` must be a chain, which it always is in a valid URDF tree. Fixed joints on
    the path are folded into the constant transforms; joints off the path are not degrees of freedom of the
    chain. ``base_link`` defaults to the root of the tree that holds ``end_link``. Joint types: revolute,
    continuous (a revolute joint without position limits), prismatic, fixed. An omitted ``<axis>`` is
    (1, 0, 0) and an omitted ``<origin>`` the identity, as the URDF specification says; axes are normalised.
    Mimic tags are ignored (a mimic joint on the path counts as an independent joint).

    Inertia (for the dynamics): body i lumps the ``<inertial>`` of joint i's child link and of every link
    below it up to the next joint of the chain: links fixed to it, and subtrees that leave the chain (a
    gripper's fingers, the rest of an arm beyond ``end_link``), those taken at zero joint positions (locked).
    Links before the first joint sit on the base and do not count. The gravity vector defaults to
    ``(0, 0, -9.81)`` of the URDF's root link expressed in ``base_link`` (joints between them at zero).

    Parsing (:mod:`impedax.urdf`): only links' inertials and joints are read; ``<visual>``, ``<collision>``,
    ``<transmission>``, ``<gazebo>`` and unknown tags are skipped unread, so junk inside them is harmless; a
    malformed element that matters (a joint's origin, axis, limit, dynamics, a link's inertial) is an error
    naming the element and the attribute.

    Args:
      path_or_string: a path (str or PathLike) to a ``.urdf`` file, or the URDF XML text (str or bytes).
      end_link: name of the end link (the frame of :meth:`SerialChain.fk` and of the Jacobian).
      base_link: name of the base link (the frame everything is expressed in); default: the root.
      dtype: floating dtype of the constants (default: JAX's default float, float64 with ``jax_enable_x64``).

    Raises:
      ValueError: the URDF cannot be read or parsed (:class:`impedax.urdf.URDFError`), a link does not exist,
        ``base_link`` is not an ancestor of ``end_link``, or a joint on the path is of an unsupported type
        (floating, planar) or has a zero axis.
    """
    fields = _urdf_chain.build(urdf.parse(path_or_string), end_link, base_link)
    dt = np.dtype(jax.dtypes.canonicalize_dtype(dtype if dtype is not None else jnp.result_type(float)))
    if not np.issubdtype(dt, np.floating):
        raise ValueError(f"dtype must be a floating dtype, got {dt}")
    return SerialChain(**{k: v.astype(dt) if isinstance(v, np.ndarray) else v for k, v in fields.items()})
