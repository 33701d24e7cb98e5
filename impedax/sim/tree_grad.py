"""MJX's values with the derivatives of :mod:`impedax.tree`'s rigid-body dynamics (``MJXBackend.dynamics_grad``).

Reverse mode through an MJX rollout spends most of its kernels in the transpose of MJX's smooth dynamics
(kinematics, composite inertia, RNE, the mass-matrix factorisation: 58-66 % of the reverse program on the CPU,
``experiments/PERFORMANCE.md``). :mod:`impedax.tree` computes the same quantities (frames, site Jacobians,
bias forces, joint-space inertia; to 1e-12 of MuJoCo's in float64) as one small elementwise program. With
``dynamics_grad="tree"`` the forward pass stays MJX's, bit for bit, and the backward pass differentiates the
tree's version of the same functions of each control period at the same inputs:

- what both of the following read of the state, :data:`FIELDS` ``(qpos, qvel, inertial) -> frames, joint axes,
  bias forces, inertia`` (:meth:`TreeDynamics.fields`; one node, so that its reverse pass runs once a period);
- the measurement ``(qpos, qvel, inertial) -> Measurement`` (:meth:`TreeDynamics.measure`);
- the transition ``(qpos, qvel, tau, wrench, inertial, damping) -> (qpos', qvel')`` (:meth:`TreeDynamics.transition`):
  MuJoCo's Euler / implicitfast step of motor actuators (ctrl clamped to ``ctrlrange``), joint damping
  (implicit in the velocity, as MuJoCo integrates it), the flange wrench as ``xfrc_applied`` at the flange
  body's centre of mass, gravity and velocity products, the torque held for every physics substep; the
  constraint force ``qfrc_constraint`` of each substep (joint friction, active limits) held at MJX's value.

What the derivatives are: those of the smooth dynamics, exact; like ``solver_grad="straight_through"`` they ignore
how the constraint forces depend on the inputs (the Panda's joint frictionloss: a 0.6 % gradient difference in
session 4's CPU measurement). They flow through the state's ``qpos`` and ``qvel`` only (what the next period
depends on); the other ``mjx.Data`` fields of a state carry none. Reverse mode only (``jax.grad``/``vjp``;
``jax.jvp`` of a ``custom_vjp`` raises). Models with contacts are refused (the contact force readout would
lose its derivative), as are actuators other than joint motors, joint springs, gravity compensation, tendons,
equality constraints and the RK4 integrator: :func:`check_model` says which.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from impedax import tree as tree_mod
from impedax.linalg import cholesky_solve, small_sum
from impedax.measure import _static_joint_info, jacobian_from_axes
from impedax.sim import constraint_grad
from impedax.sim.backend import Layout, flange_xfrc, measure_frames

# what the measurement and the transition read of a state (MuJoCo's names; ``xmat`` flat (..., nbody, 9), ``mass``
# dense (..., nv, nv)): in the MJX step one surrogate node of these per period, shared by both, so that the
# reverse pass differentiates the tree's kinematics and dynamics at a state once
FIELDS = ("xpos", "xquat", "xmat", "xanchor", "xaxis", "site_xpos", "xipos", "qfrc_bias", "mass")
_EULER = int(mujoco.mjtIntegrator.mjINT_EULER)
_IMPLICITFAST = int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)


def check_model(layout: Layout, constraints: bool = False) -> None:
    """Raise ``ValueError`` naming what the tree's transition does not model in ``layout.model``;
    ``constraints``: with the constraint solve's linear model (:mod:`impedax.sim.constraint_grad`: contacts
    allowed, what that model does not cover refused)."""
    m, bad = layout.model, []
    if constraints:
        bad += constraint_grad.check_model(m)
    elif layout.contacts and not m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT):
        bad.append("contacts (build the env with contacts=False, or use dynamics_grad='tree_constraints')")
    if int(m.opt.integrator) not in (_EULER, _IMPLICITFAST):
        bad.append(f"integrator {mujoco.mjtIntegrator(m.opt.integrator).name} (Euler and implicitfast only)")
    if m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP) and np.any(m.dof_damping > 0):
        bad.append("explicit joint damping (mjDSBL_EULERDAMP)")
    if m.ntendon or m.neq or m.na:
        bad.append("tendons, equality constraints or actuator activations")
    if np.any(m.jnt_stiffness != 0) or np.any(m.body_gravcomp != 0):
        bad.append("joint springs or gravity compensation")
    if m.opt.density or m.opt.viscosity:
        bad.append("fluid forces")
    joint = int(mujoco.mjtTrn.mjTRN_JOINT)
    for i in range(m.nu):
        if (int(m.actuator_trntype[i]) != joint or int(m.actuator_dyntype[i]) != 0 or int(m.actuator_gaintype[i]) != 0
                or int(m.actuator_biastype[i]) != 0):
            bad.append(f"actuator {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) or i} (joint motors only)")
    if bad:
        raise ValueError(f"dynamics_grad='{'tree_constraints' if constraints else 'tree'}' cannot model: "
                         + "; ".join(bad))


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def surrogate(fn, value, args):
    """``value`` (carrying no derivative) with the reverse-mode derivatives of ``fn(*args)`` at ``args``:
    ``value`` should be what ``fn(*args)`` computes (the same pytree), by other means."""
    return value


def _surrogate_fwd(fn, value, args):
    return value, args


def _surrogate_bwd(fn, args, ct):
    _, vjp = jax.vjp(fn, *args)
    return None, vjp(ct)


surrogate.defvjp(_surrogate_fwd, _surrogate_bwd)


class TreeDynamics:
    """The tree's measurement and transition of a :class:`~impedax.sim.backend.Layout` (batched, B leading)."""

    def __init__(self, layout: Layout, constraints: bool = False):
        check_model(layout, constraints)
        m = layout.model
        self.layout, self.tree = layout, tree_mod.from_mjmodel(m)
        info = [_static_joint_info(m.jnt_type, m.dof_jntid, m.jnt_bodyid, m.body_parentid, int(m.site_bodyid[s]), d)
                for s, d in zip(layout.sites, layout.dof_adr)]
        self._jid, self._hinge, self._moves = (np.stack(x) for x in zip(*info))  # (A, n) each
        # every dof's hinge flag and whether it moves each flange body (xfrc_applied acts on all of them)
        all_dofs = np.arange(m.nv)
        flange = [_static_joint_info(m.jnt_type, m.dof_jntid, m.jnt_bodyid, m.body_parentid, int(b), all_dofs)
                  for b in layout.flange_bodies]
        self._dof_jnt = flange[0][0]
        self._dof_hinge = flange[0][1]
        self._flange_moves = np.stack([f[2] for f in flange])  # (A, nv)
        self._act_dof = np.asarray(m.jnt_dofadr[m.actuator_trnid[:, 0]], int)  # (nu,)
        self._gain = np.asarray(m.actuator_gear[:, 0] * m.actuator_gainprm[:, 0])  # (nu,) [Nm per ctrl]
        self._ctrl_lo = np.where(m.actuator_ctrllimited, m.actuator_ctrlrange[:, 0], -np.inf)
        self._ctrl_hi = np.where(m.actuator_ctrllimited, m.actuator_ctrlrange[:, 1], np.inf)
        if m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL):
            self._ctrl_lo, self._ctrl_hi = np.full(m.nu, -np.inf), np.full(m.nu, np.inf)
        self._force_lo = np.where(m.actuator_forcelimited, m.actuator_forcerange[:, 0], -np.inf)
        self._force_hi = np.where(m.actuator_forcelimited, m.actuator_forcerange[:, 1], np.inf)
        self.timestep, self.substeps = float(m.opt.timestep), int(layout.substeps)
        self._kinematics = constraint_grad.Kinematics(m) if constraints else None

    def fields(self, qpos, qvel, inertial=None) -> dict:
        """The tree's :data:`FIELDS` at ``qpos`` (B, nq), ``qvel`` (B, nv) (MuJoCo's names and layouts, B
        leading); ``inertial``: per-env ``(body_mass, body_ipos, body_inertia)`` or None (the model's)."""
        out = tree_mod.fields(self.tree, qpos, qvel, inertial, bias=True, mass=True)
        return {k: out[k] for k in FIELDS}

    @staticmethod
    def fields_of_mjx(mx, dx) -> dict:
        """The same :data:`FIELDS` read from a batch of ``mjx.Data`` after ``fwd_position``/``fwd_velocity``."""
        from mujoco import mjx

        out = {k: getattr(dx, k) for k in FIELDS if k != "mass"}
        out["xmat"] = out["xmat"].reshape(out["xmat"].shape[:-2] + (9,))
        out["mass"] = jax.vmap(mjx.full_m, in_axes=(None, 0))(mx, dx)
        return out

    def measure(self, qpos, qvel, inertial=None):
        """(B, A, ...) :class:`impedax.Measurement` s at ``qpos`` (B, nq), ``qvel`` (B, nv); ``inertial``:
        per-env ``(body_mass, body_ipos, body_inertia)`` or None (the model's)."""
        return self.measure_from(self.fields(qpos, qvel, inertial), qpos, qvel)

    def measure_from(self, raw, qpos, qvel):
        """:meth:`measure` from the :data:`FIELDS` ``raw`` at ``qpos``, ``qvel``."""
        jacp, jacr = (jnp.swapaxes(j, -1, -2) for j in jacobian_from_axes(  # (B, A, 3, n) x 2
            raw["xaxis"][:, self._jid], raw["xanchor"][:, self._jid], raw["site_xpos"][:, self.layout.sites],
            self._hinge, self._moves))
        return measure_frames(self.layout, dict(raw, qpos=qpos, qvel=qvel), jacp, jacr)

    def sense(self, qpos, qvel, inertial, fields_value, measurement_value):
        """``(raw, measurement)``: the given values (another engine's :data:`FIELDS` and measurements at ``qpos``,
        ``qvel``) with the tree's derivatives; ``raw`` is one node, to be passed on to :meth:`advance` so that
        the reverse pass differentiates the tree's fields at this state once."""
        raw = surrogate(self.fields, fields_value, (qpos, qvel, inertial))
        return raw, surrogate(self.measure_from, measurement_value, (raw, qpos, qvel))

    def advance(self, raw, qpos, qvel, tau, wrench, inertial, damping, qfrc_constraint, ctrl, value, rows=None):
        """``value`` (another engine's ``(qpos', qvel')`` after the period, or ``(qpos', qvel', efc_force)`` with
        ``rows``) with the derivatives of :meth:`transition_from` at ``raw`` (from :meth:`sense`) and the other
        arguments."""
        return surrogate(self.transition_from, value,
                         (raw, qpos, qvel, tau, wrench, inertial, damping, qfrc_constraint, ctrl, rows))

    def transition_from(self, first, qpos, qvel, tau, wrench, inertial, damping, qfrc_constraint, ctrl, rows=None):
        """:meth:`transition` with the :data:`FIELDS` ``first`` at ``(qpos, qvel)`` given (its first substep's)."""
        return self.transition(qpos, qvel, tau, wrench, inertial, damping, qfrc_constraint, ctrl, first=first,
                               rows=rows)

    def transition(self, qpos, qvel, tau, wrench, inertial, damping, qfrc_constraint, ctrl, first=None, rows=None):
        """``(qpos', qvel')`` after one control period: ``tau`` (B, A, n) [Nm] on the arms' actuators (the other
        actuators at ``ctrl`` (B, nu)), ``wrench`` (B, A, 6) at the flange sites in the root frames [N, Nm],
        ``damping`` (B, nv) [Nm s/rad], ``qfrc_constraint`` (substeps, B, nv) held constraint forces; ``first``:
        the :data:`FIELDS` at ``(qpos, qvel)`` if known (else computed).

        ``rows``: a batch of :class:`impedax.sim.constraint_grad.Rows` (B leading; the period's first substep's):
        the constraint forces then keep their held values but take the derivatives of the solve's linear model on
        its active set at every substep's state and forces, and ``(qpos', qvel', efc_force)`` is returned,
        ``efc_force`` (B, nefc) the last substep's row forces [N, Nm]."""
        L, h = self.layout, self.timestep
        dtype = qpos.dtype
        qfrc_constraint, ctrl = jax.lax.stop_gradient((jnp.asarray(qfrc_constraint), jnp.asarray(ctrl)))  # held
        ctrl = ctrl.astype(dtype).at[:, L.actuators.ravel()].set(tau.reshape(tau.shape[0], -1).astype(dtype))
        c = lambda x: jnp.asarray(x, dtype)  # noqa: E731  (the model's constants in the state's dtype)
        force = jnp.clip(jnp.clip(ctrl, c(self._ctrl_lo), c(self._ctrl_hi)) * c(self._gain), c(self._force_lo),
                         c(self._force_hi))
        qfrc_act = jnp.zeros_like(qvel).at[:, self._act_dof].add(force)
        xfrc = None
        for s in range(self.substeps):
            f = first if s == 0 and first is not None else self.fields(qpos, qvel, inertial)
            if xfrc is None:  # the world-frame wrench at the flange bodies' COMs, held (as xfrc_applied is)
                xfrc = jax.vmap(lambda w, sp, cp, r: flange_xfrc(jnp, w, sp, cp, r))(
                    jnp.asarray(wrench, dtype), f["site_xpos"][:, L.sites], f["xipos"][:, L.flange_bodies],
                    f["xmat"][:, L.bases].reshape(-1, L.n_arms, 3, 3))
            jacp, jacr = jacobian_from_axes(  # (B, A, nv, 3): every dof's Jacobian at each flange body's COM
                f["xaxis"][:, self._dof_jnt][:, None], f["xanchor"][:, self._dof_jnt][:, None],
                f["xipos"][:, L.flange_bodies], self._dof_hinge, self._flange_moves)
            qfrc_xfrc = small_sum(small_sum(jacp * xfrc[:, :, None, :3] + jacr * xfrc[:, :, None, 3:], -1), 1)
            qfrc_smooth = qfrc_act - damping * qvel + qfrc_xfrc - f["qfrc_bias"]
            qfrc_c = qfrc_constraint[s]
            if rows is not None:  # the held value, the linear model's derivative (straight through)
                J = jax.vmap(functools.partial(constraint_grad.row_jacobian, kin=self._kinematics))(
                    rows, xpos=f["xpos"], xmat=f["xmat"].reshape(f["xmat"].shape[:-1] + (3, 3)), xaxis=f["xaxis"],
                    xanchor=f["xanchor"])
                force = jax.vmap(constraint_grad.efc_force)(rows, qpos, qvel, f["mass"], qfrc_smooth, J)
                model = small_sum(J * force[:, :, None], 1)
                qfrc_c = qfrc_c + (model - jax.lax.stop_gradient(model))
            m_hat = f["mass"] + h * jax.vmap(jnp.diag)(damping)  # damping implicit (Euler and implicitfast)
            qacc = jax.vmap(cholesky_solve)(m_hat, qfrc_smooth + qfrc_c)
            qvel = qvel + h * qacc
            qpos = qpos + h * qvel
        return (qpos, qvel) if rows is None else (qpos, qvel, force)
