"""The MuJoCo MJX backend: batched, pure JAX (jit, vmap, grad through ``lax.scan``).

``SimState.physics`` is a batched ``mujoco.mjx.Data`` (B leading). One control period: ``mjx.fwd_position``
and ``mjx.fwd_velocity`` (vmapped over envs), :func:`impedax.measure.measure_mjx` of every arm, the
caller's control function, then ``mjx.fwd_actuation``, ``mjx.fwd_acceleration``, ``mjx.solve`` (skipped
without constraints) and the model's integrator (``mjx.euler``/``implicit``/``rungekutta4``): the
ctrl-dependent rest of ``mjx.step``; then ``substeps - 1`` plain ``mjx.step`` s with the torque held.

Public MJX names only, except the contact force readout: MJX has no public per-contact force, so
:meth:`MJXBackend.contact_force` reads ``Data._impl.contact`` and ``mjx._src.support.contact_force_dim``
(present in mujoco-mjx 3.x and 4.x).
"""

from __future__ import annotations

import contextlib
import io
import time
from typing import Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from impedax import codegen
from impedax.measure import measure_mjx
from impedax.sim.backend import Layout, flange_xfrc, table_contact_arms, wrench_or_zeros


def mjx_module():
    """``mujoco.mjx`` (imported quietly: it prints a note about the optional warp backend)."""
    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    return mjx


DYNAMICS_GRADS = ("mjx", "tree", "tree_constraints")  # the values of MJXBackend.dynamics_grad


def check_dynamics_grad(value: str) -> str:
    """``value`` if it is one of :data:`DYNAMICS_GRADS`, else ``ValueError``."""
    if value not in DYNAMICS_GRADS:
        raise ValueError(f"dynamics_grad must be one of {DYNAMICS_GRADS}, got {value!r}")
    return value


def _table_force(efc_force, weights):
    """(B, A) arms' normal forces on the table from the row forces (B, nefc) and weights (B, nefc, A)."""
    return jnp.einsum("br,bra->ba", efc_force, weights)


class MJXBackend:
    """MuJoCo MJX (``impl="jax"`` needed for gradients); see the module docstring."""

    name = "mjx"
    traceable = True
    #: How reverse mode treats the constraint solver (set before the env's first compile):
    #: ``"full"`` differentiates ``mjx.solve`` (warm start, Hessian factor, line search);
    #: ``"straight_through"`` keeps its value but differentiates only the unconstrained ``qacc_smooth``
    #: (the solver's correction ``qacc - qacc_smooth`` is held constant): the solver drops out of the
    #: reverse pass; the gradient is exact where no constraint force acts and ignores the constraint
    #: forces' dependence on the parameters elsewhere (frictionloss, active limits, contacts).
    solver_grad = "full"
    #: Whose derivatives reverse mode takes (set before the env's first compile): ``"mjx"`` differentiates MJX
    #: itself; ``"tree"`` keeps MJX's values and takes the derivatives of :mod:`impedax.tree`'s measurement and
    #: transition at the same inputs (:mod:`impedax.sim.tree_grad`: a much smaller reverse program; constraint
    #: forces held, like ``"straight_through"``; free space only); ``"tree_constraints"`` also differentiates the
    #: constraint solve (contacts, limits, frictionloss) on MJX's active set (:mod:`impedax.sim.constraint_grad`).
    dynamics_grad = "mjx"

    def __init__(self, layout: Layout, impl: str = "jax"):
        self.layout, self.impl = layout, impl
        self._mx = None

    def set_dynamics_grad(self, value: str) -> None:
        """Set :attr:`dynamics_grad` (before the first compile), refusing a value or a model it cannot serve with
        a ``ValueError`` that says why (:func:`impedax.sim.tree_grad.check_model`)."""
        if check_dynamics_grad(value) != "mjx":
            from impedax.sim.tree_grad import check_model

            check_model(self.layout, constraints=value == "tree_constraints")
        self.dynamics_grad = value

    @property
    def mjx_model(self):
        """The ``mjx.Model`` of ``layout.model`` (put on first use, so option changes made after building the
        env are seen)."""
        if self._mx is None:
            self._mx = mjx_module().put_model(self.layout.model, impl=self.impl)
        return self._mx

    # ------------------------------------------------------------------------------------ state

    def init(self, qpos, model):
        dtype = jnp.result_type(float)
        return self._init_fn(dtype)(np.asarray(qpos, dtype))

    def _init_fn(self, dtype):
        """``qpos (B, nq) -> Data`` (``mjx.make_data`` with ``qpos`` set, B leading), jitted; built once per
        ``mjx.Model`` (by identity) and dtype."""
        mx = self.mjx_model
        cache = self.__dict__.setdefault("_init_cache", {})
        hit = cache.get(np.dtype(dtype).name)
        if hit is not None and hit[0] is mx:
            return hit[1]
        dx0 = mjx_module().make_data(mx)
        fn = codegen.jit(lambda q: jax.vmap(lambda qq: dx0.replace(qpos=qq))(q))
        cache[np.dtype(dtype).name] = (mx, fn)
        return fn

    def model_params(self, model):
        dtype = jnp.result_type(float)
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), model)

    def place(self, state):
        # committed to the device like a rollout's outputs: feeding a returned state back into a jitted
        # rollout then hits the same compiled program (uncommitted inputs compiled a second one)
        return jax.device_put(state, jax.local_devices()[0])

    # ------------------------------------------------------------------------------------ one period

    def _model(self, mp):
        """The model of one env: per-env fields only when they were drawn per env (static flag)."""
        mx = self.mjx_model
        if not mp.randomized:  # the static model: MJX keeps its model-only precomputations unbatched
            return mx
        return mx.replace(body_mass=mp.body_mass, body_ipos=mp.body_ipos, body_inertia=mp.body_inertia,
                          dof_damping=mp.dof_damping, dof_frictionloss=mp.dof_frictionloss)

    def measure(self, dx):
        """(A, ...) measurements of one env's arms (vmap it for a batch)."""
        ms = [measure_mjx(self.mjx_model, dx, arm) for arm in self.layout.arms]
        return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ms)

    def _sense(self, dx, mp):
        mjx, mxi = mjx_module(), self._model(mp)
        dx = mjx.fwd_position(mxi, dx)
        return mjx.fwd_velocity(mxi, dx)

    def _actuate(self, dx, mp, tau, wrench):
        mjx, mxi, L = mjx_module(), self._model(mp), self.layout
        ctrl = dx.ctrl.at[L.actuators.ravel()].set(tau.ravel().astype(dx.ctrl.dtype))
        if wrench is None:  # no disturbance: xfrc_applied stays as reset left it (zero)
            dx = dx.replace(ctrl=ctrl)
        else:
            w = flange_xfrc(jnp, jnp.asarray(wrench, dx.xfrc_applied.dtype), dx.site_xpos[L.sites],
                            dx.xipos[L.flange_bodies], dx.xmat[L.bases])
            dx = dx.replace(ctrl=ctrl, xfrc_applied=dx.xfrc_applied.at[L.flange_bodies].set(w))
        dx = mjx.fwd_actuation(mxi, dx)
        dx = mjx.fwd_acceleration(mxi, dx)
        dx = dx.replace(qacc=dx.qacc_smooth) if dx._impl.efc_J.size == 0 else self._solve(mxi, dx)
        held = [dx.qfrc_constraint]  # each physics step's constraint force (the tree's transition holds them)
        first_force = dx._impl.efc_force  # the period's first solve (the rows' model is built on it)
        integ = mxi.opt.integrator
        if integ == mujoco.mjtIntegrator.mjINT_EULER:
            dx = mjx.euler(mxi, dx)
        elif integ == mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
            dx = mjx.implicit(mxi, dx)
        elif integ == mujoco.mjtIntegrator.mjINT_RK4:
            dx = mjx.rungekutta4(mxi, mjx.forward(mxi, dx))
        else:
            raise NotImplementedError(f"integrator {integ}")
        for _ in range(L.substeps - 1):
            dx = mjx.step(mxi, dx)
            held.append(dx.qfrc_constraint)
        return dx, self._contact_force_one(dx), jnp.stack(held), first_force

    def _solve(self, mxi, dx):
        """``mjx.solve`` with the reverse-mode treatment :attr:`solver_grad`; its outputs are tagged
        ``"mjx_solver"`` for remat policies (``jax.checkpoint_policies.save_only_these_names``)."""
        from jax.ad_checkpoint import checkpoint_name

        mjx = mjx_module()
        if self.solver_grad == "full":
            sol = mjx.solve(mxi, dx)
            qacc = sol.qacc
        elif self.solver_grad == "straight_through":
            sol = mjx.solve(mxi, jax.lax.stop_gradient(dx))
            qacc = dx.qacc_smooth + (sol.qacc - jax.lax.stop_gradient(dx.qacc_smooth))
        else:
            raise ValueError(f"solver_grad must be 'full' or 'straight_through', got {self.solver_grad!r}")
        qacc, qfrc, efc = checkpoint_name((qacc, sol.qfrc_constraint, sol._impl.efc_force), "mjx_solver")
        return dx.replace(qacc=qacc, qfrc_constraint=qfrc, _impl=dx._impl.replace(efc_force=efc))

    def step(self, physics, model, control, inputs):
        if check_dynamics_grad(self.dynamics_grad) != "mjx":
            return self._step_tree_grad(physics, model, control, inputs)
        dx = jax.vmap(self._sense)(physics, model)
        meas = jax.vmap(self.measure)(dx)
        tau, wrench, inputs, out = control(meas, inputs)
        dx, cf, _, _ = jax.vmap(self._actuate)(dx, model, tau, wrench)
        return dx, cf, inputs, out

    def _step_tree_grad(self, physics, model, control, inputs):
        """:meth:`step` with MJX's values and :mod:`impedax.sim.tree_grad`'s derivatives."""
        from impedax.sim.tree_grad import TreeDynamics

        constraints = self.dynamics_grad == "tree_constraints"
        cache = self.__dict__.setdefault("_tree_dynamics", {})
        td = cache.get(constraints)
        if td is None:
            td = cache[constraints] = TreeDynamics(self.layout, constraints)
        sg = jax.lax.stop_gradient
        ph, mp = sg(physics), sg(model)
        inertial = (model.body_mass, model.body_ipos, model.body_inertia) if model.randomized else None
        dx = jax.vmap(self._sense)(ph, mp)
        q, v = physics.qpos, physics.qvel
        raw, meas = td.sense(q, v, inertial, td.fields_of_mjx(self.mjx_model, dx), jax.vmap(self.measure)(dx))
        tau, wrench, inputs, out = control(meas, inputs)
        new, cf, held, first_force = jax.vmap(self._actuate)(dx, mp, sg(tau), sg(wrench))
        wrench = wrench_or_zeros(wrench, tau)  # the tree's transition takes the flange wrench
        held = jnp.swapaxes(held, 0, 1)
        if not constraints or dx._impl.efc_J.shape[1] == 0:
            qpos, qvel = td.advance(raw, q, v, tau, wrench, inertial, model.dof_damping, held, dx.ctrl,
                                    (new.qpos, new.qvel))
            return new.replace(qpos=qpos, qvel=qvel), cf, inputs, out
        from impedax.sim import constraint_grad

        m = self.layout.model
        rows = jax.vmap(lambda d, f: constraint_grad.rows_of_mjx(m, d, f))(dx, first_force)
        qpos, qvel, efc = td.advance(raw, q, v, tau, wrench, inertial, model.dof_damping, held, dx.ctrl,
                                     (new.qpos, new.qvel, new._impl.efc_force), rows)
        if self.layout.contacts:  # the table force: MJX's value, the row forces' derivative
            from impedax.sim.tree_grad import surrogate

            w = jax.vmap(lambda d: constraint_grad.contact_weights(self.layout, d))(new)
            cf = surrogate(_table_force, cf, (efc, w))
        return new.replace(qpos=qpos, qvel=qvel), cf, inputs, out

    def contact_force(self, physics):
        return jax.vmap(self._contact_force_one)(physics)

    def _contact_force_one(self, dx):
        """(A,) normal force of each arm's contacts with the table geoms [N] (pyramidal or elliptic cones)."""
        L = self.layout
        A = L.n_arms
        c = dx._impl.contact
        if not L.contacts or L.table_geoms.size == 0 or np.size(c.dim) == 0:
            return jnp.zeros(A, dx.qpos.dtype)
        with contextlib.redirect_stdout(io.StringIO()):
            from mujoco.mjx._src import support  # no public per-contact force in MJX
        total = jnp.zeros(A, dx.qpos.dtype)
        for dim in np.unique(c.dim):
            f, idx = support.contact_force_dim(self.mjx_model, dx, int(dim))
            total = total + jnp.sum(table_contact_arms(jnp, L, jnp.asarray(c.geom)[idx]) * f[:, :1], axis=0)
        return total

    # ------------------------------------------------------------------------------------ drivers

    def loop(self, body, carry, n_steps: int, progress: Optional[str] = None):
        return jax.lax.scan(body, carry, jnp.arange(n_steps))

    def jit(self, fn):
        return codegen.jit(fn)

    def compile(self, fn, *args):
        t0 = time.perf_counter()
        compiled = codegen.jit(fn).lower(*args).compile()
        return compiled, time.perf_counter() - t0

    def checkpoint(self, fn, policy=None):
        return jax.checkpoint(fn, policy=policy)

    def truncate(self, state, k, every: Optional[int]):
        if not every:
            return state
        return jax.lax.cond(k % every == 0, jax.lax.stop_gradient, lambda c: c, state)

    def cut_envs(self, state, mask):
        b = mask.shape[0]

        def cut(x):
            if not hasattr(x, "shape") or x.ndim == 0 or x.shape[0] != b or not jnp.issubdtype(x.dtype, jnp.inexact):
                return x  # shared or integer leaves carry no per-env gradient
            return jnp.where(mask.reshape((b,) + (1,) * (x.ndim - 1)), jax.lax.stop_gradient(x), x)

        return jax.tree_util.tree_map(cut, state)
