"""The MuJoCo C backend: one ``MjData`` per env on the host, one jitted measurement + control call per step.

``SimState.physics`` is a :class:`~impedax.sim.state.PhysicsState` (numpy, B leading). One control period:
``mj_step1`` of every env (position/velocity stages), their raw kinematics copied into (B, ...) buffers
(``mj_jacSite``, ``qfrc_bias``, body and site poses; ``mj_fullM`` only where the control function reads
the mass matrix: decided once per control function by dead-code elimination of its traced jaxpr), ONE
jitted call that turns them into measurements
(:meth:`CBackend.measure`, the same math as :func:`impedax.measure.measure_mujoco`) and runs the caller's
control function for the whole batch, then per env ``ctrl``/``xfrc_applied``, ``mj_step2``,
``substeps - 1`` ``mj_step`` s and the contact force readout (``mj_contactForce``).

Inside :meth:`CBackend.loop` the physics stays in the ``MjData`` between steps (the carried ``physics``
is a :class:`Live` token) and is copied out once, when the loop ends; ``step`` outside a loop returns a
:class:`PhysicsState` snapshot every time. Per-env ``MjModel`` copies exist only for states whose model
fields were drawn per env (``ModelParams.randomized``); the ``MjData`` are reused across calls.
"""

from __future__ import annotations

import copy
from typing import Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from impedax import orientation as ori
from impedax.sim.backend import Layout, flange_xfrc
from impedax.sim.state import PhysicsState
from impedax.types import Measurement


class Live:
    """The physics of a :class:`CBackend` loop that still lives in its ``MjData`` (never leaves the loop)."""

    def __init__(self, batch, version):
        self.batch, self.version = batch, version


def raw_fields(m: mujoco.MjModel, n_arms: int):
    """(name, per-env shape) of the raw quantities the C loop gathers (one (B, ...) buffer each; the mass
    matrix has a buffer of its own: the C loop fills it only where the control function reads it)."""
    return (("qpos", (m.nq,)), ("qvel", (m.nv,)), ("qfrc_bias", (m.nv,)), ("site_xpos", (m.nsite, 3)),
            ("xpos", (m.nbody, 3)), ("xmat", (m.nbody, 9)), ("xquat", (m.nbody, 4)),
            ("jacp", (n_arms, 3, m.nv)), ("jacr", (n_arms, 3, m.nv)))


class _Batch:
    """Per-env ``MjModel``/``MjData`` and the (B, ...) raw buffers the loop writes into."""

    def __init__(self, layout: Layout, B: int, mp):
        base = layout.model
        self.models = []
        for b in range(B):
            if mp.randomized:
                m = copy.deepcopy(base)
                m.body_mass[:], m.body_ipos[:], m.body_inertia[:] = mp.body_mass[b], mp.body_ipos[b], mp.body_inertia[b]
                m.dof_damping[:], m.dof_frictionloss[:] = mp.dof_damping[b], mp.dof_frictionloss[b]
                self.models.append(m)
            else:
                self.models.append(base)
        self.datas = [mujoco.MjData(m) for m in self.models]
        self.sites = [int(s) for s in layout.sites]
        self.table = set(int(g) for g in layout.table_geoms)
        m, A = base, layout.n_arms
        self.state = {k: np.zeros((B,) + s) for k, s in raw_fields(m, A)}  # what the jitted call receives
        self.mass = np.zeros((B, m.nv, m.nv))  # filled only where the control function reads it
        self.raw = dict(self.state, mass=self.mass)
        self.ctrl = np.zeros((B, m.nu))
        self.disturbed = np.zeros(B, bool)  # xfrc_applied set in the last step
        self.version = 0  # bumped by every step: a Live token of an older step is stale

    def load(self, ph: PhysicsState):
        for m, d, qp, qv, wa, t, act in zip(self.models, self.datas, ph.qpos, ph.qvel, ph.qacc_warmstart, ph.time,
                                            ph.act):
            d.qpos[:], d.qvel[:], d.qacc_warmstart[:], d.time = qp, qv, wa, t
            if m.na:
                d.act[:] = act

    def read(self) -> PhysicsState:
        ds = self.datas
        return PhysicsState(qpos=np.stack([d.qpos for d in ds]), qvel=np.stack([d.qvel for d in ds]),
                            act=np.stack([d.act for d in ds]),
                            qacc_warmstart=np.stack([d.qacc_warmstart for d in ds]), time=np.array([d.time for d in ds]))


def _reads_mass(fn, batch: _Batch, inputs) -> bool:
    """Whether the jitted ``fn(state, mass, inputs)`` depends on ``mass``: dead-code elimination of the
    jaxpr it is traced to (``fn.trace``: the trace its first call reuses); True when that cannot be decided.
    Where it does not, the C loop skips ``mj_fullM``."""
    try:
        from jax._src.interpreters import partial_eval as pe

        jaxpr = fn.trace(batch.state, batch.mass, inputs).jaxpr.jaxpr
        _, used = pe.dce_jaxpr(jaxpr, [True] * len(jaxpr.outvars))
        return bool(used[len(batch.state)])  # the flat arguments: the state's leaves, then mass
    except Exception:  # noqa: BLE001 (internal API: keep the mass matrix)
        return True


class CBackend:
    """MuJoCo's C engine on the host (not differentiable); see the module docstring."""

    name = "mujoco"
    traceable = False

    def __init__(self, layout: Layout):
        self.layout = layout
        self._shared = {}  # B -> _Batch of the env's own model
        self._last = None  # (ModelParams, _Batch) of the last per-env-randomized state
        self._jitted = {}  # control fn -> jitted measurement + control
        self._live = False

    # ------------------------------------------------------------------------------------ state

    def init(self, qpos, model):
        B, m = qpos.shape[0], self.layout.model
        return PhysicsState(qpos=np.asarray(qpos, float), qvel=np.zeros((B, m.nv)), act=np.zeros((B, m.na)),
                            qacc_warmstart=np.zeros((B, m.nv)), time=np.zeros(B))

    def model_params(self, model):
        return model

    def place(self, state):
        return state

    def batch(self, B: int, model) -> _Batch:
        """The ``_Batch`` of ``B`` envs with model fields ``model`` (reused while the same ones come back)."""
        if not model.randomized:
            if B not in self._shared:
                self._shared[B] = _Batch(self.layout, B, model)
            return self._shared[B]
        if self._last is None or self._last[0] is not model:
            self._last = (model, _Batch(self.layout, B, model))
        return self._last[1]

    # ------------------------------------------------------------------------------------ one period

    def measure(self, raw) -> Measurement:
        """(B, A, ...) measurements from the raw per-env kinematics (jnp; the math of
        :func:`impedax.measure.measure_mujoco`, batched: root frame, translation rows first)."""
        L = self.layout
        dtype = jnp.result_type(float)
        raw = {k: jnp.asarray(v, dtype) for k, v in raw.items()}
        sites, bases = L.sites, L.bases
        rot_t = jnp.swapaxes(raw["xmat"][:, bases].reshape(-1, len(bases), 3, 3), -1, -2)  # (B, A, 3, 3)
        position = jnp.einsum("baij,baj->bai", rot_t, raw["site_xpos"][:, sites] - raw["xpos"][:, bases])
        take = jax.vmap(lambda j, d: j[:, :, d], in_axes=(1, 0), out_axes=1)  # (B, A, 3, nv) -> (B, A, 3, n)
        jac = jnp.concatenate([rot_t @ take(raw["jacp"], L.dof_adr), rot_t @ take(raw["jacr"], L.dof_adr)], -2)
        q_site = ori.multiply(raw["xquat"][:, L.flange_bodies], jnp.asarray(L.model.site_quat[sites], dtype))
        orientation = ori.multiply(ori.conjugate(raw["xquat"][:, bases]), q_site)
        mass = jax.vmap(lambda d: raw["mass"][:, d[:, None], d[None, :]], out_axes=1)(L.dof_adr)
        return Measurement(q=raw["qpos"][:, L.qpos_adr], dq=raw["qvel"][:, L.dof_adr], position=position,
                           orientation=orientation, jacobian=jac, mass_matrix=mass, bias=raw["qfrc_bias"][:, L.dof_adr])

    def sense(self, batch: _Batch, mass: bool = True):
        """``mj_step1`` of every env; the raw quantities in ``batch.raw`` (also usable
        after ``mj_forward``); ``mass=False``: no ``mj_fullM`` (the control function does not read it)."""
        raw = batch.raw
        jp, jr, M = raw["jacp"], raw["jacr"], raw["mass"]
        qp, qv, qb, sx, xp, xm, xq = (raw[k] for k in ("qpos", "qvel", "qfrc_bias", "site_xpos", "xpos", "xmat",
                                                       "xquat"))
        sites = tuple(enumerate(batch.sites))
        step1, jac, full = mujoco.mj_step1, mujoco.mj_jacSite, mujoco.mj_fullM
        for b, (m, d) in enumerate(zip(batch.models, batch.datas)):  # _gather inlined: the hot loop
            step1(m, d)
            for i, s in sites:
                jac(m, d, jp[b, i], jr[b, i], s)
            if mass:
                full(m, d, M[b])
            qp[b], qv[b], qb[b] = d.qpos, d.qvel, d.qfrc_bias
            sx[b], xp[b], xm[b], xq[b] = d.site_xpos, d.xpos, d.xmat, d.xquat
        return raw

    @staticmethod
    def _gather(batch, b, m, d):
        raw = batch.raw
        for i, s in enumerate(batch.sites):
            mujoco.mj_jacSite(m, d, raw["jacp"][b, i], raw["jacr"][b, i], s)
        mujoco.mj_fullM(m, d, raw["mass"][b])
        raw["qpos"][b], raw["qvel"][b], raw["qfrc_bias"][b] = d.qpos, d.qvel, d.qfrc_bias
        raw["site_xpos"][b], raw["xpos"][b], raw["xmat"][b], raw["xquat"][b] = d.site_xpos, d.xpos, d.xmat, d.xquat

    def measure_at(self, qpos, model) -> Measurement:
        """(B, A, ...) measurements of envs at rest at ``qpos`` (``mj_forward``; used by ``Env.reset``)."""
        batch = _Batch(self.layout, qpos.shape[0], model)
        for b, (m, d) in enumerate(zip(batch.models, batch.datas)):
            d.qpos[:] = qpos[b]
            mujoco.mj_forward(m, d)
            self._gather(batch, b, m, d)
        return self.measure(batch.raw)

    def _control_call(self, control, batch: _Batch, inputs):
        """``(jitted (state, mass, inputs) -> control's outputs, whether it reads the mass matrix)``."""
        got = self._jitted.get(control)
        if got is None:
            fn = jax.jit(lambda state, mass, inputs: control(self.measure(dict(state, mass=mass)), inputs))
            got = self._jitted[control] = (fn, _reads_mass(fn, batch, inputs))
        return got

    def step(self, physics, model, control, inputs):
        L = self.layout
        B, A = int(np.shape(model.body_mass)[0]), L.n_arms
        batch = self.batch(B, model)
        if isinstance(physics, Live):
            if physics.batch is not batch or physics.version != batch.version:
                raise ValueError("a loop's intermediate state was reused after the loop moved on")
        else:
            batch.load(physics)
        fn, mass = self._control_call(control, batch, inputs)
        self.sense(batch, mass)
        tau, wrench, inputs, out = fn(batch.state, batch.mass, inputs)
        ctrl = batch.ctrl
        ctrl[:, L.actuators.ravel()] = np.asarray(tau, float).reshape(B, -1)
        w = np.asarray(wrench, float)
        disturbed = np.any(w != 0.0, axis=(1, 2))
        cf = np.zeros((B, A))
        touch = (disturbed | batch.disturbed).tolist() if disturbed.any() or batch.disturbed.any() else None
        more = range(L.substeps - 1)
        for b, (m, d) in enumerate(zip(batch.models, batch.datas)):
            d.ctrl[:] = ctrl[b]
            if touch is not None and touch[b]:
                d.xfrc_applied[:] = 0.0
                if disturbed[b]:
                    d.xfrc_applied[L.flange_bodies] = flange_xfrc(np, w[b], d.site_xpos[L.sites], d.xipos[L.flange_bodies],
                                                                  d.xmat[L.bases].reshape(-1, 3, 3))
            mujoco.mj_step2(m, d)
            for _ in more:
                mujoco.mj_step(m, d)
            if batch.table:
                cf[b] = self._contact_force_one(batch, m, d)
        batch.disturbed = disturbed
        batch.version += 1
        physics = Live(batch, batch.version) if self._live else batch.read()
        return physics, cf.astype(np.dtype(jnp.result_type(float))), inputs, out

    def contact_force(self, physics):
        batch = physics.batch if isinstance(physics, Live) else None
        if batch is None:
            raise ValueError("contact_force of the C backend reads a loop's live MjData")
        return np.stack([self._contact_force_one(batch, m, d) for m, d in zip(batch.models, batch.datas)])

    def _contact_force_one(self, batch, m, d):
        out = np.zeros(self.layout.n_arms)
        if not batch.table:
            return out
        f = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if g1 in batch.table or g2 in batch.table:
                a = self.layout.geom_arm[g2 if g1 in batch.table else g1]
                if a >= 0:
                    mujoco.mj_contactForce(m, d, i, f)
                    out[a] += f[0]
        return out

    # ------------------------------------------------------------------------------------ drivers

    def loop(self, body, carry, n_steps: int, progress: Optional[str] = None):
        it = range(n_steps)
        if progress:
            from tqdm.auto import tqdm
            it = tqdm(it, desc=progress, unit="step")
        ys, live = [], self._live
        self._live = True
        try:
            for k in it:
                carry, y = body(carry, k)
                ys.append(jax.tree_util.tree_map(np.asarray, y))
        finally:
            self._live = live
        if not live:  # the outermost loop copies the physics out of the MjData
            carry = jax.tree_util.tree_map(lambda x: x.batch.read() if isinstance(x, Live) else x, carry)
        stacked = jax.tree_util.tree_map(lambda *x: np.stack(x), *ys) if ys else {}
        return carry, stacked

    def jit(self, fn):
        return fn

    def compile(self, fn, *args):
        return fn, 0.0

    def checkpoint(self, fn, policy=None):
        return fn

    def truncate(self, state, k, every: Optional[int]):
        return state
