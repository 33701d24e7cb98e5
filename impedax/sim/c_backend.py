"""The MuJoCo C backend: MuJoCo's C engine on the host, one batched jitted measurement + control per step.

Two ways to step a batch (``CBackend(gather=...)``; the default picks by batch size, :data:`STATE_MIN_BATCH`):
large batches of arms of hinges and slides without a table are threaded (``"state"``: every env's physics a
MuJoCo state vector, stepped by ``mujoco.rollout``'s C++ thread pool, no per-env Python; the measurement
from qpos/qvel in JAX, :mod:`impedax.tree`; :mod:`impedax.sim.c_threads`); the rest loop over one ``MjData``
per env in Python, as follows.

``SimState.physics`` is a :class:`~impedax.sim.state.PhysicsState` (numpy, B leading). One control period:
``mj_step1`` of every env (position/velocity stages), their raw kinematics copied into (B, ...) buffers
(by default one copy per env of the span of MuJoCo's buffer that holds qpos, qvel and the body, joint and
site frames, plus ``qfrc_bias``; ``gather="fields"``: field by field and ``mj_jacSite``; ``mj_fullM`` only
where the control function reads the mass matrix: decided once per control function by dead-code
elimination of its traced jaxpr), ONE jitted call that turns them into measurements
(:meth:`CBackend.measure`, the quantities of :func:`impedax.measure.measure_mujoco`, the site Jacobians
formed from the joint axes and anchors) and runs the caller's control function for the whole batch, then
per env ``ctrl``/``xfrc_applied``, ``mj_step2``, ``substeps - 1`` ``mj_step`` s and the contact force
readout (``mj_contactForce``). Every per-env array view is made once per batch (an ``MjData`` attribute
access builds a new array object each time: ~0.4 us, the loop's largest Python cost after the copies).

Inside :meth:`CBackend.loop` the physics stays in the ``MjData`` between steps (the carried ``physics``
is a :class:`Live` token) and is copied out once, when the loop ends; ``step`` outside a loop returns a
:class:`PhysicsState` snapshot every time. Per-env ``MjModel`` copies exist only for states whose model
fields were drawn per env (``ModelParams.randomized``); the ``MjData`` are reused across calls.
"""

from __future__ import annotations

import ctypes
from typing import Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from impedax import codegen
from impedax import tree as tree_mod
from impedax.measure import _static_joint_info, jacobian_from_axes
from impedax.sim.backend import Layout, flange_xfrc, measure_frames, wrench_or_zeros
from impedax.sim.c_threads import StateBatch, default_threads, env_models
from impedax.sim.state import PhysicsState
from impedax.types import Measurement


class Live:
    """The physics of a :class:`CBackend` loop that still lives in its ``MjData`` (never leaves the loop)."""

    def __init__(self, batch, version):
        self.batch, self.version = batch, version


def raw_fields(m: mujoco.MjModel, n_arms: int):
    """(name, per-env shape) of the raw quantities the C loop gathers field by field (``gather="fields"``: one
    (B, ...) buffer each; the mass matrix has a buffer of its own: the C loop fills it only where the control
    function reads it)."""
    return (("qpos", (m.nq,)), ("qvel", (m.nv,)), ("qfrc_bias", (m.nv,)), ("site_xpos", (m.nsite, 3)),
            ("xpos", (m.nbody, 3)), ("xmat", (m.nbody, 9)), ("xquat", (m.nbody, 4)),
            ("jacp", (n_arms, 3, m.nv)), ("jacr", (n_arms, 3, m.nv)))


#: what ``gather="block"`` reads from MuJoCo's kinematics (the Jacobian is formed from the joint axes and anchors)
BLOCK_FIELDS = ("qpos", "qvel", "xpos", "xquat", "xmat", "xanchor", "xaxis", "site_xpos")
_BLOCK_MAX = 1 << 16  # doubles: a span larger than this is copied field by field


def block_layout(datas):
    """``{field: (offset, size)}`` in float64 units of :data:`BLOCK_FIELDS` inside the one contiguous span of
    every ``MjData`` that holds them all, and the span's length; ``None`` where they do not lie at the same
    offsets of every env's buffer (MuJoCo allocates them in one arena, in a fixed order; this is checked, not
    assumed)."""
    layout = None
    for d in datas:
        arrays = {k: getattr(d, k) for k in BLOCK_FIELDS}
        if any(a.dtype != np.float64 or not a.flags.c_contiguous for a in arrays.values()):
            return None
        addr = {k: a.__array_interface__["data"][0] for k, a in arrays.items()}
        lo = min(addr.values())
        if any((x - lo) % 8 for x in addr.values()):
            return None
        here = {k: ((addr[k] - lo) // 8, arrays[k].size) for k in BLOCK_FIELDS}
        span = max(o + n for o, n in here.values())
        if span > _BLOCK_MAX or (layout is not None and (here, span) != layout):
            return None
        layout = (here, span)
    return layout


def _block_view(d, span: int) -> np.ndarray:
    """A float64 view of ``span`` values of ``d``'s buffer from the first of :data:`BLOCK_FIELDS`; valid while
    ``d`` lives (the ``_Batch`` holding the view holds ``d``)."""
    lo = min(getattr(d, k).__array_interface__["data"][0] for k in BLOCK_FIELDS)
    view = np.ctypeslib.as_array((ctypes.c_double * span).from_address(lo))
    view.flags.writeable = False
    return view


class _Batch:
    """Per-env ``MjModel``/``MjData`` and the (B, ...) raw buffers the loop writes into."""

    def __init__(self, layout: Layout, B: int, mp, block=None):
        base = layout.model
        self.models = env_models(base, B, mp)
        self.datas = [mujoco.MjData(m) for m in self.models]
        self.sites = [int(s) for s in layout.sites]
        self.table = set(int(g) for g in layout.table_geoms)
        m, A = base, layout.n_arms
        # the block gather where every env's buffer has the backend's block layout (else field by field)
        found = block_layout(self.datas) if block is not None else None
        self.block = found if found is not None and found == block else None
        if self.block is not None:  # one copy of the kinematics' span per env, plus qfrc_bias
            self.state = {"block": np.zeros((B, found[1])), "qfrc_bias": np.zeros((B, m.nv))}
            sources = [(_block_view(d, found[1]), d.qfrc_bias) for d in self.datas]  # views: made once
            names = ("block", "qfrc_bias")
        else:
            self.state = {k: np.zeros((B,) + s) for k, s in raw_fields(m, A)}
            names = [k for k, _ in raw_fields(m, A) if not k.startswith("jac")]
            sources = [tuple(getattr(d, k) for k in names) for d in self.datas]
        self.mass = np.zeros((B, m.nv, m.nv))  # filled only where the control function reads it
        self.raw = dict(self.state, mass=self.mass)  # what the jitted call receives: state, mass
        self.ctrl = np.zeros((B, m.nu))
        # per env, made once (every MjData attribute access builds a new array object): (model, data, the raw
        # copies as (destination row, source view) pairs, the mj_jacSite arguments (fields gather only), the
        # mass-matrix row, the ctrl view and its row of self.ctrl)
        jac_sites = () if self.block is not None else tuple(enumerate(self.sites))
        self.envs = [(mb, d, tuple((self.state[k][b], src) for k, src in zip(names, sources[b])),
                      tuple((self.state["jacp"][b, i], self.state["jacr"][b, i], s) for i, s in jac_sites),
                      self.mass[b], d.ctrl, self.ctrl[b])
                     for b, (mb, d) in enumerate(zip(self.models, self.datas))]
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


def _reads_mass(fn, state, mass, inputs) -> bool:
    """Whether the jitted ``fn(state, mass, inputs)`` depends on ``mass``: dead-code elimination of the
    jaxpr it is traced to (``fn.trace``: the trace its first call reuses; arrays or shape structs); True when
    that cannot be decided. Where it does not, the C loop skips ``mj_fullM`` (or the tree's CRBA)."""
    try:
        from jax._src.interpreters import partial_eval as pe

        jaxpr = fn.trace(state, mass, inputs).jaxpr.jaxpr
        _, used = pe.dce_jaxpr(jaxpr, [True] * len(jaxpr.outvars))
        return bool(used[len(jax.tree_util.tree_leaves(state))])  # the flat arguments: state's leaves, then mass
    except Exception:  # noqa: BLE001 (internal API: keep the mass matrix)
        return True


def _tree_fields(tree, randomized: bool, mass: bool):
    """``(qpos, qvel, inertial) -> (fields, mass matrix or None)``: :func:`impedax.tree.fields` in the backend's
    float dtype, with qpos/qvel among the fields (the raw quantities :meth:`CBackend.measure` reads)."""
    def fields(qpos, qvel, inertial):
        dtype = jnp.result_type(float)
        qpos, qvel = jnp.asarray(qpos, dtype), jnp.asarray(qvel, dtype)
        out = tree_mod.fields(tree, qpos, qvel, inertial if randomized else None, bias=True, mass=mass)
        mass_matrix = out.pop("mass", None)
        return dict(out, qpos=qpos, qvel=qvel), mass_matrix

    return fields


#: the smallest batch that ``gather="auto"`` steps with ``mujoco.rollout`` (development CPU, 2 cores, panda Hold,
#: env-steps/s of the threaded vs the MjData loop: 0.66-0.82x at 64 envs, 1.05-1.65x at 256, 1.75x at 1024;
#: results/cpu/closed_loop_s9*, experiments/PERFORMANCE.md, session 9)
STATE_MIN_BATCH = 256


class CBackend:
    """MuJoCo's C engine on the host (not differentiable); see the module docstring."""

    name = "mujoco"
    traceable = False

    def __init__(self, layout: Layout, gather: str = "auto", threads: Optional[int] = None):
        """``gather``: what leaves MuJoCo per step and how the physics is stepped.

        ``"state"``: only qpos/qvel; the batch is stepped by ``mujoco.rollout``'s thread pool (``threads``:
        default every CPU this process may use, at most B) and the frames, bias forces and (where the control
        function reads it) the mass matrix are computed from qpos/qvel in JAX (:mod:`impedax.tree`;
        :mod:`impedax.sim.c_threads`). Possible where the model's joints are hinges and slides and the scene
        has no table (the contact-force readout needs each env's ``MjData``); elsewhere ``"block"`` is used.
        ``"block"``: per env in Python, ``mj_step1``, one copy of the contiguous span of MuJoCo's buffer that
        holds qpos, qvel and the body, joint and site frames (where every env's buffer has the same layout:
        checked), the site Jacobians formed from the joint axes and anchors in the jitted call, then
        ``mj_step2``. ``"fields"``: like ``"block"`` with one copy per field and ``mj_jacSite`` per arm.
        ``"auto"`` (default): ``"state"`` for batches of at least :data:`STATE_MIN_BATCH` envs where possible
        (faster there: no per-env Python; the tree's kinematics and dynamics compile into the control call: its
        first call at 256 envs ~14 s vs ~8 s for the MjData loop's on the development CPU), ``"block"`` below.
        All give the same closed loop (tests/test_tree.py)."""
        if gather not in ("auto", "state", "block", "fields"):
            raise ValueError(f"gather must be 'auto', 'state', 'block' or 'fields', got {gather!r}")
        if threads is not None and (not isinstance(threads, (int, np.integer)) or threads < 1):
            raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
        self.layout = layout
        m = layout.model
        self.tree = None
        if gather in ("auto", "state") and not len(layout.table_geoms):
            try:
                self.tree = tree_mod.from_mjmodel(m)
            except ValueError:
                pass
        self.gather = gather if self.tree is not None or gather in ("block", "fields") else "block"
        self.threads = threads
        self.block = block_layout([mujoco.MjData(m)]) if self.gather != "fields" else None
        try:  # the Jacobians' joint indices; arms of other joint types are gathered field by field
            info = [_static_joint_info(m.jnt_type, m.dof_jntid, m.jnt_bodyid, m.body_parentid,
                                       int(m.site_bodyid[s]), d) for s, d in zip(layout.sites, layout.dof_adr)]
            self._jid, self._hinge, self._moves = (np.stack(x) for x in zip(*info))  # (A, n) each
        except ValueError:
            self.block = None
            if self.gather == "block":
                self.gather = "fields"
        self._shared = {}  # B -> _Batch (or StateBatch) of the env's own model
        self._last = None  # (ModelParams, batch) of the last per-env-randomized state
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

    def batch(self, B: int, model):
        """The batch of ``B`` envs with model fields ``model`` (reused while the same ones come back): a
        :class:`~impedax.sim.c_threads.StateBatch` (``gather="state"``) or a ``_Batch`` of ``MjData``."""
        def make():
            if self.steps_state(B):
                threads = self.threads if self.threads is not None else default_threads(B)
                return StateBatch(self.layout.model, B, model, self.layout.substeps, min(threads, B))
            return _Batch(self.layout, B, model, self.block)

        if not model.randomized:
            if B not in self._shared:
                self._shared[B] = make()
            return self._shared[B]
        if self._last is None or self._last[0] is not model:
            self._last = (model, make())
        return self._last[1]

    # ------------------------------------------------------------------------------------ one period

    def measure(self, raw) -> Measurement:
        """(B, A, ...) measurements from the raw per-env kinematics (jnp; the math of
        :func:`impedax.measure.measure_mujoco`, batched: root frame, translation rows first)."""
        L = self.layout
        dtype = jnp.result_type(float)
        raw = {k: jnp.asarray(v, dtype) for k, v in raw.items()}
        sites, bases = L.sites, L.bases
        if "block" in raw:  # the block gather: fields sliced out at their static offsets
            m, offsets = L.model, self.block[0]
            shapes = dict(qpos=(m.nq,), qvel=(m.nv,), xpos=(m.nbody, 3), xquat=(m.nbody, 4), xmat=(m.nbody, 9),
                          xanchor=(m.njnt, 3), xaxis=(m.njnt, 3), site_xpos=(m.nsite, 3))
            blk = raw.pop("block")
            raw.update({k: blk[:, o:o + n].reshape((-1,) + shapes[k]) for k, (o, n) in offsets.items()})
        if "xaxis" in raw:  # block or state gather: the site Jacobians from the joint axes and anchors
            jacp, jacr = (jnp.swapaxes(j, -1, -2) for j in jacobian_from_axes(  # (B, A, 3, n) x 2
                raw["xaxis"][:, self._jid], raw["xanchor"][:, self._jid], raw["site_xpos"][:, sites], self._hinge,
                self._moves))
        else:
            take = jax.vmap(lambda j, d: j[:, :, d], in_axes=(1, 0), out_axes=1)  # (B, A, 3, nv) -> (B, A, 3, n)
            jacp, jacr = take(raw["jacp"], L.dof_adr), take(raw["jacr"], L.dof_adr)
        return measure_frames(L, raw, jacp, jacr)

    def sense(self, batch: _Batch, mass: bool = True):
        """``mj_step1`` of every env; the raw quantities in ``batch.raw`` (also usable
        after ``mj_forward``); ``mass=False``: no ``mj_fullM`` (the control function does not read it)."""
        step1, jac, full = mujoco.mj_step1, mujoco.mj_jacSite, mujoco.mj_fullM
        for m, d, copies, jacs, mass_row, _, _ in batch.envs:  # the hot loop: cached views, no attribute access
            step1(m, d)
            for jp, jr, s in jacs:
                jac(m, d, jp, jr, s)
            if mass:
                full(m, d, mass_row)
            for dst, src in copies:
                dst[...] = src
        return batch.raw

    @staticmethod
    def _gather(batch, b):
        """Env ``b``'s raw quantities (after ``mj_forward``), with the mass matrix."""
        m, d, copies, jacs, mass_row, _, _ = batch.envs[b]
        for jp, jr, s in jacs:
            mujoco.mj_jacSite(m, d, jp, jr, s)
        mujoco.mj_fullM(m, d, mass_row)
        for dst, src in copies:
            dst[...] = src

    def measure_at(self, qpos, model) -> Measurement:
        """(B, A, ...) measurements of envs at rest at ``qpos`` (``mj_forward``; used by ``Env.reset``)."""
        batch = _Batch(self.layout, qpos.shape[0], model, self.block)
        for b, (m, d) in enumerate(zip(batch.models, batch.datas)):
            d.qpos[:] = qpos[b]
            mujoco.mj_forward(m, d)
            self._gather(batch, b)
        return self.measure(batch.raw)

    def _control_call(self, control, batch: _Batch, inputs):
        """``(jitted (state, mass, inputs) -> control's outputs, whether it reads the mass matrix)``."""
        got = self._jitted.get(control)
        if got is None:
            fn = codegen.jit(lambda state, mass, inputs: control(self.measure(dict(state, mass=mass)), inputs))
            got = self._jitted[control] = (fn, _reads_mass(fn, batch.state, batch.mass, inputs))
        return got

    def _state_call(self, control, qpos, qvel, inertial, inputs):
        """For ``gather="state"``: ONE jitted ``(qpos, qvel, inertial, inputs) -> (tau, flange xfrc_applied rows
        (B, A, 6), inputs, out)``: the tree's fields (:func:`impedax.tree.fields`: frames, bias, and the mass
        matrix only where the control function reads it: decided once by dead-code elimination of the traced
        control call), the measurement and the control function in one program (one XLA launch sequence per
        period instead of two: 1.9-2.1 vs 2.6-3.0 ms at 256 envs on the development CPU)."""
        randomized = inertial is not None
        key = (control, "state", randomized)
        fn = self._jitted.get(key)
        if fn is None:
            L = self.layout

            def act(state, mass, inputs):
                if mass is None:  # not read by the control function (decided below): a placeholder
                    nv = L.model.nv
                    mass = jnp.zeros(state["qvel"].shape[:-1] + (nv, nv), state["qvel"].dtype)
                raw = dict(state, mass=mass)
                tau, wrench, inputs, out = control(self.measure(raw), inputs)
                xfrc = jax.vmap(lambda w, sp, cp, r: flange_xfrc(jnp, w, sp, cp, r))(
                    jnp.asarray(wrench_or_zeros(wrench, tau), raw["xpos"].dtype), raw["site_xpos"][:, L.sites],
                    raw["xipos"][:, L.flange_bodies], raw["xmat"][:, L.bases].reshape(-1, L.n_arms, 3, 3))
                return tau, xfrc, inputs, out

            state, mass = jax.eval_shape(_tree_fields(self.tree, randomized, True), qpos, qvel, inertial)
            fields = _tree_fields(self.tree, randomized, _reads_mass(jax.jit(act), state, mass, inputs))
            fn = self._jitted[key] = codegen.jit(lambda qpos, qvel, inertial, inputs: act(*fields(qpos, qvel, inertial),
                                                                                          inputs))
        return fn

    def _resume(self, physics, B: int, model):
        """The batch that steps ``physics`` (a loop's :class:`Live` token, checked to be current, or a
        :class:`PhysicsState` loaded into it)."""
        batch = self.batch(B, model)
        if isinstance(physics, Live):
            if physics.batch is not batch or physics.version != batch.version:
                raise ValueError("a loop's intermediate state was reused after the loop moved on")
        else:
            batch.load(physics)
        return batch

    def _step_state(self, physics, model, control, inputs):
        """One control period of ``gather="state"``: one jitted call, one ``mujoco.rollout`` of every env."""
        L = self.layout
        B = int(np.shape(model.body_mass)[0])
        batch = self._resume(physics, B, model)
        inertial = (model.body_mass, model.body_ipos, model.body_inertia) if model.randomized else None
        qpos, qvel = batch.view("qpos"), batch.view("qvel")
        tau, xfrc, inputs, out = self._state_call(control, qpos, qvel, inertial, inputs)(qpos, qvel, inertial, inputs)
        batch.set_control(L.actuators.ravel(), np.asarray(tau, float).reshape(B, -1), L.flange_bodies,
                          np.asarray(xfrc, float))
        batch.step()
        physics = Live(batch, batch.version) if self._live else batch.read()
        return physics, np.zeros((B, L.n_arms), np.dtype(jnp.result_type(float))), inputs, out

    def steps_state(self, B: int) -> bool:
        """Whether a batch of ``B`` envs is stepped by ``mujoco.rollout`` with the tree's measurements."""
        return self.tree is not None and (self.gather == "state" or (self.gather == "auto" and B >= STATE_MIN_BATCH))

    def step(self, physics, model, control, inputs):
        if self.steps_state(int(np.shape(model.body_mass)[0])):
            return self._step_state(physics, model, control, inputs)
        L = self.layout
        B, A = int(np.shape(model.body_mass)[0]), L.n_arms
        batch = self._resume(physics, B, model)
        fn, mass = self._control_call(control, batch, inputs)
        self.sense(batch, mass)
        tau, wrench, inputs, out = fn(batch.state, batch.mass, inputs)
        ctrl = batch.ctrl
        ctrl[:, L.actuators.ravel()] = np.asarray(tau, float).reshape(B, -1)
        w = np.zeros((B, A, 6)) if wrench is None else np.asarray(wrench, float)
        disturbed = np.any(w != 0.0, axis=(1, 2))
        cf = np.zeros((B, A))
        touch = (disturbed | batch.disturbed).tolist() if disturbed.any() or batch.disturbed.any() else None
        more = range(L.substeps - 1)
        if touch is None and not batch.table and not more:  # the common case: one lean loop
            step2 = mujoco.mj_step2
            for m, d, _, _, _, ctrl_view, ctrl_row in batch.envs:
                ctrl_view[...] = ctrl_row
                step2(m, d)
        else:
            for b, (m, d, _, _, _, ctrl_view, ctrl_row) in enumerate(batch.envs):
                ctrl_view[...] = ctrl_row
                if touch is not None and touch[b]:
                    d.xfrc_applied[:] = 0.0
                    if disturbed[b]:
                        d.xfrc_applied[L.flange_bodies] = flange_xfrc(np, w[b], d.site_xpos[L.sites],
                                                                      d.xipos[L.flange_bodies],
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
        if isinstance(batch, StateBatch):  # no table in the scene (else the MjData path is used)
            return np.zeros((len(batch.models), self.layout.n_arms))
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

    def cut_envs(self, state, mask):
        return state
