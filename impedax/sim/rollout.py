"""Closed-loop stepping, rollouts and batched policy evaluation on both physics backends."""

from __future__ import annotations

import contextlib
import io
import time as _time
from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import impedax as ix
from impedax import orientation as ori
from impedax.measure import measure_mjx
from impedax.sim.env import Env, PhysicsState, SimState
from impedax.sim.policies import impedance_policy

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx
    from mujoco.mjx._src import forward as _mjx_forward
    from mujoco.mjx._src import smooth as _mjx_smooth
    from mujoco.mjx._src import solver as _mjx_solver
    from mujoco.mjx._src import support as _mjx_support

#: What a rollout can record per step (each (T, B, A, ...) except where noted).
RECORDABLE = ("position", "orientation", "q", "dq", "tau", "tau_controller", "pose_error", "tracking_error",
              "reference_position", "stiffness", "wrench", "contact_force", "commanded_force", "active")


# ------------------------------------------------------------------------------------------------- metrics


def _metrics_init(B, A, dtype):
    z = lambda *s: jnp.zeros((B,) + s, dtype)  # noqa: E731
    return dict(sq_pos=z(), sq_ori=z(), n=z(), tau_ratio=z(), rate_violations=z(), energy=z(), force_abs_err=z(),
                force_cmd=z(), n_active=z())


def _metrics_update(acc, out, tau_prev, dt, tau_max, delta_max):
    """Accumulate per-env metrics from one step's outputs (batched: B, A, ...)."""
    te = out["tracking_error"]
    pos, orr = jnp.linalg.norm(te[..., :3], axis=-1), jnp.linalg.norm(te[..., 3:], axis=-1)  # (B, A)
    tau, tc = out["tau"], out["tau_controller"]
    acc = dict(acc)
    acc["sq_pos"] = acc["sq_pos"] + jnp.mean(pos ** 2, -1)
    acc["sq_ori"] = acc["sq_ori"] + jnp.mean(orr ** 2, -1)
    acc["n"] = acc["n"] + 1.0
    acc["tau_ratio"] = jnp.maximum(acc["tau_ratio"], jnp.max(jnp.abs(tau) / tau_max, axis=(-1, -2)))
    viol = jnp.abs(tc - tau_prev) > delta_max * (1.0 + 1e-4) + 1e-6
    acc["rate_violations"] = acc["rate_violations"] + jnp.sum(viol, axis=(-1, -2))
    acc["energy"] = acc["energy"] + jnp.sum(jnp.abs(tau * out["dq"]), axis=(-1, -2)) * dt
    act = out["active"]
    acc["force_abs_err"] = acc["force_abs_err"] + jnp.sum(act * jnp.abs(out["contact_force"] - out["commanded_force"]), -1)
    acc["force_cmd"] = acc["force_cmd"] + jnp.sum(act * jnp.abs(out["commanded_force"]), -1)
    acc["n_active"] = acc["n_active"] + jnp.sum(act, -1)
    return acc


_LAST_INPUTS = ("tracking_error", "position", "jacobian", "dq", "tau")
_METRIC_INPUTS = ("tracking_error", "tau", "tau_controller", "dq", "active", "contact_force", "commanded_force")


def _metrics_finish(env: Env, acc, last, home_position):
    n = jnp.maximum(acc["n"], 1.0)
    te = last["tracking_error"]
    disp = jnp.linalg.norm(last["position"] - home_position, axis=-1)
    speed = jnp.linalg.norm(jnp.einsum("baij,baj->bai", last["jacobian"][..., :3, :], last["dq"]), axis=-1)
    m = dict(
        rms_position_error=jnp.sqrt(acc["sq_pos"] / n),
        rms_orientation_error=jnp.sqrt(acc["sq_ori"] / n),
        final_position_error=jnp.max(jnp.linalg.norm(te[..., :3], axis=-1), -1),
        final_orientation_error=jnp.max(jnp.linalg.norm(te[..., 3:], axis=-1), -1),
        force_error=acc["force_abs_err"] / jnp.maximum(acc["n_active"], 1.0),
        force_error_rel=acc["force_abs_err"] / jnp.maximum(acc["force_cmd"], 1e-9),
        force_scored_steps=acc["n_active"],  # steps scored for the force error (0: no contact was scored)
        peak_torque_ratio=acc["tau_ratio"],
        torque_rate_violations=acc["rate_violations"],
        energy=acc["energy"],
        final_displacement=jnp.max(disp, -1),
        final_speed=jnp.max(speed, -1),
    )
    m["success"] = env.task.success(m).astype(jnp.float32)
    m["nan"] = (~jnp.all(jnp.isfinite(last["tau"]), axis=(-1, -2))).astype(jnp.float32)
    return m


def summarize(metrics) -> dict:
    """Mean, median, p95 and max over envs of each per-env metric (floats)."""
    out = {}
    for k, v in metrics.items():
        v = np.asarray(v, float)
        out[k] = dict(mean=float(np.mean(v)), median=float(np.median(v)), p95=float(np.percentile(v, 95)),
                      max=float(np.max(v)))
    return out


# ------------------------------------------------------------------------------------------------- MJX backend


def _geom_arm(env: Env) -> np.ndarray:
    """geom id -> index of the arm owning it (-1: none), from the bodies' subtrees."""
    m = env.model
    owner = -np.ones(m.nbody, int)
    for i, arm in enumerate(env.arms):
        for b in range(m.nbody):
            p = b
            while p > 0 and p != arm.base_body_id:
                p = m.body_parentid[p]
            if p == arm.base_body_id:
                owner[b] = i
    return owner[m.geom_bodyid]


def _mjx_contact_force(env: Env, mx, dx):
    """(A,) normal force of each arm's contacts with the table geoms [N] (MJX, pyramidal or elliptic cones)."""
    A = env.n_arms
    c = dx._impl.contact
    if not env.contacts or env.table_geoms.size == 0 or np.size(c.dim) == 0:
        return jnp.zeros(A, dx.qpos.dtype)
    geom_arm = jnp.asarray(_geom_arm(env))
    table = jnp.asarray(env.table_geoms)
    total = jnp.zeros(A, dx.qpos.dtype)
    for dim in np.unique(c.dim):
        f, idx = _mjx_support.contact_force_dim(mx, dx, int(dim))
        g = c.geom[idx]
        g1_table = jnp.isin(g[:, 0], table)
        g2_table = jnp.isin(g[:, 1], table)
        other = jnp.where(g1_table, g[:, 1], g[:, 0])
        hit = (g1_table | g2_table)
        arm_of = geom_arm[other]
        onehot = (arm_of[:, None] == jnp.arange(A)[None]) & hit[:, None]
        total = total + jnp.sum(onehot * f[:, :1], axis=0)
    return total


def _mjx_finish_step(mx, dx):
    """The ctrl-dependent rest of ``mjx.step`` after fwd_position/fwd_velocity (same integrators)."""
    dx = _mjx_forward.fwd_actuation(mx, dx)
    dx = _mjx_forward.fwd_acceleration(mx, dx)
    if dx._impl.efc_J.size == 0:
        dx = dx.replace(qacc=dx.qacc_smooth)
    else:
        dx = _mjx_solver.solve(mx, dx)
    integ = mx.opt.integrator
    if integ == mujoco.mjtIntegrator.mjINT_EULER:
        return _mjx_forward.euler(mx, dx)
    if integ == mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
        return _mjx_forward.implicit(mx, dx)
    if integ == mujoco.mjtIntegrator.mjINT_RK4:
        return _mjx_forward.rungekutta4(mx, _mjx_forward.forward(mx, dx))
    raise NotImplementedError(f"integrator {integ}")


def _mjx_env_step(env: Env, policy, mx, single, params, disturbance_fn):
    """One control period of one env on MJX: ``single`` = (dx, cstate, task, model, t, cf, key)."""
    dx, cstate, ts, mp, t, cf, key = single
    if env.model_randomized:  # per-env model fields (batched under vmap): only when randomization draws them
        mxi = mx.replace(body_mass=mp.body_mass, body_ipos=mp.body_ipos, body_inertia=mp.body_inertia,
                         dof_damping=mp.dof_damping, dof_frictionloss=mp.dof_frictionloss)
    else:  # the static model: MJX keeps its model-only precomputations unbatched (~2x faster physics)
        mxi = mx
    dx = _mjx_forward.fwd_position(mxi, dx)
    dx = _mjx_forward.fwd_velocity(mxi, dx)
    meas = [measure_mjx(mxi, dx, arm) for arm in env.arms]
    meas = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *meas)
    key, sub = jax.random.split(key)
    tau, cstate, out = env.control(cstate, meas, ts, t, params, sub, cf, policy)
    ctrl = dx.ctrl.at[env._act.ravel()].set(tau.ravel().astype(dx.ctrl.dtype))
    xfrc = dx.xfrc_applied
    w = disturbance_fn(ts, t)  # (A, 6) at the flange sites, root frames -> flange bodies' xfrc (world, at CoM)
    site_ids = np.array([a.site_id for a in env.arms])
    base_ids = np.array([a.base_body_id for a in env.arms])
    w = env.flange_xfrc(jnp.asarray(w, xfrc.dtype), dx.site_xpos[site_ids], dx.xipos[env._flange_body],
                        dx.xmat[base_ids])
    xfrc = xfrc.at[env._flange_body].set(w)
    dx = dx.replace(ctrl=ctrl, xfrc_applied=xfrc)
    dx = _mjx_finish_step(mxi, dx)
    for _ in range(env.physics_substeps - 1):
        dx = mjx.step(mxi, dx)
    cf = _mjx_contact_force(env, mxi, dx)
    out["contact_force"] = cf
    out["jacobian"] = meas.jacobian
    return (dx, cstate, ts, mp, t + env.control_dt, cf, key), out


# ------------------------------------------------------------------------------------------------- C backend


class _CBatch:
    """Per-env ``MjModel``/``MjData`` of the C backend and the (B, ...) buffers its loop writes into.

    The physics of a rollout stays in the ``MjData`` between control steps (a state whose ``physics`` is
    ``None`` means "what the ``MjData`` hold"); each step copies the raw kinematics (``mj_step1``'s output)
    into the buffers, and the jitted controller call turns them into :class:`~impedax.Measurement` s."""

    def __init__(self, env: Env, B: int, mp):
        self.env = env
        base = env.model
        self.models = []
        for b in range(B):
            if env.model_randomized:
                m = _copy(base)
                m.body_mass[:] = mp.body_mass[b]
                m.body_ipos[:] = mp.body_ipos[b]
                m.body_inertia[:] = mp.body_inertia[b]
                m.dof_damping[:] = mp.dof_damping[b]
                m.dof_frictionloss[:] = mp.dof_frictionloss[b]
                self.models.append(m)
            else:
                self.models.append(base)
        self.datas = [mujoco.MjData(m) for m in self.models]
        self.geom_arm = _geom_arm(env)
        self.site_ids = np.array([a.site_id for a in env.arms])
        self.sites = [int(s) for s in self.site_ids]  # for mj_jacSite in the loop
        self.base_ids = np.array([a.base_body_id for a in env.arms])
        self.table = set(int(g) for g in env.table_geoms)
        m, A = base, env.n_arms
        z = lambda *s: np.zeros((B,) + s)  # noqa: E731
        self.raw = dict(qpos=z(m.nq), qvel=z(m.nv), qfrc_bias=z(m.nv), site_xpos=z(m.nsite, 3),
                        xpos=z(m.nbody, 3), xmat=z(m.nbody, 9), xquat=z(m.nbody, 4), jacp=z(A, 3, m.nv),
                        jacr=z(A, 3, m.nv), mass=z(m.nv, m.nv))
        self.ctrl = z(m.nu)
        self.disturbed = np.zeros(B, bool)  # xfrc_applied set in the last step

    def load(self, ph: PhysicsState):
        """Write ``ph`` into the ``MjData``."""
        for b, (m, d) in enumerate(zip(self.models, self.datas)):
            d.qpos[:], d.qvel[:], d.qacc_warmstart[:], d.time = ph.qpos[b], ph.qvel[b], ph.qacc_warmstart[b], ph.time[b]
            if m.na:
                d.act[:] = ph.act[b]

    def read(self) -> PhysicsState:
        """The physics the ``MjData`` hold, as a :class:`PhysicsState` (copies)."""
        ds = self.datas
        return PhysicsState(qpos=np.stack([d.qpos for d in ds]), qvel=np.stack([d.qvel for d in ds]),
                            act=np.stack([d.act for d in ds]),
                            qacc_warmstart=np.stack([d.qacc_warmstart for d in ds]), time=np.array([d.time for d in ds]))


def _c_batch(env: Env, B: int, mp) -> _CBatch:
    """A :class:`_CBatch` for ``B`` envs; reused across calls when the envs share ``env.model``."""
    if env.model_randomized:
        return _CBatch(env, B, mp)
    key = ("c_batch", B)
    if key not in env._jit_cache:
        env._jit_cache[key] = _CBatch(env, B, mp)
    return env._jit_cache[key]


def _copy(m):
    import copy

    return copy.deepcopy(m)


def _c_contact_force(batch: _CBatch, m, d, A):
    out = np.zeros(A)
    if not batch.table:
        return out
    f = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        g1, g2 = int(c.geom1), int(c.geom2)
        if g1 in batch.table or g2 in batch.table:
            other = g2 if g1 in batch.table else g1
            a = batch.geom_arm[other]
            if a >= 0:
                mujoco.mj_contactForce(m, d, i, f)
                out[a] += f[0]
    return out


def _c_measurement(env: Env, raw) -> ix.Measurement:
    """(B, A, ...) measurements from the raw per-env kinematics of :class:`_CBatch` (same math as
    :func:`impedax.measure.measure_mujoco`, batched, in the jitted controller call)."""
    dtype = jnp.result_type(float)
    raw = {k: jnp.asarray(v, dtype) for k, v in raw.items()}
    sites, bases = np.array([a.site_id for a in env.arms]), np.array([a.base_body_id for a in env.arms])
    site_bodies, site_quat = env._flange_body, jnp.asarray(env.model.site_quat[sites], dtype)
    qadr, dadr = env._qadr, env._dadr  # (A, n)
    rot_b = raw["xmat"][:, bases].reshape(-1, len(bases), 3, 3)  # (B, A, 3, 3)
    rot_t = jnp.swapaxes(rot_b, -1, -2)
    position = jnp.einsum("baij,baj->bai", rot_t, raw["site_xpos"][:, sites] - raw["xpos"][:, bases])
    take = jax.vmap(lambda j, d: j[:, :, d], in_axes=(1, 0), out_axes=1)  # (B, A, 3, nv) -> (B, A, 3, n)
    jac = jnp.concatenate([rot_t @ take(raw["jacp"], dadr), rot_t @ take(raw["jacr"], dadr)], -2)
    q_site = ori.multiply(raw["xquat"][:, site_bodies], site_quat)
    orientation = ori.multiply(ori.conjugate(raw["xquat"][:, bases]), q_site)
    mass = jax.vmap(lambda d: raw["mass"][:, d[:, None], d[None, :]], out_axes=1)(dadr)
    return ix.Measurement(q=raw["qpos"][:, qadr], dq=raw["qvel"][:, dadr], position=position,
                          orientation=orientation, jacobian=jac, mass_matrix=mass, bias=raw["qfrc_bias"][:, dadr])


def _c_control_fn(env: Env, policy, batched_params: bool = False):
    """Jitted batched measurement + policy + controller of the C loop:
    ``(cstate, raw, task, time, params, keys, contact_force) -> (tau, cstate, out, keys, disturbance, time)``;
    ``params`` shared by all envs, or with ``batched_params`` one per env (B leading, e.g. a Command)."""
    key = ("c_control", policy, batched_params)
    if key not in env._jit_cache:
        def fn(cstate, raw, ts, t, params, keys, cf):
            meas = _c_measurement(env, raw)

            def one(c, m, s, tt, p, k, f):
                k, sub = jax.random.split(k)
                tau, c, out = env.control(c, m, s, tt, p, sub, f, policy)
                return tau, c, out, k, env.task.disturbance(s, tt)
            tau, c, out, k, dist = jax.vmap(one, in_axes=(0, 0, 0, 0, 0 if batched_params else None, 0, 0))(
                cstate, meas, ts, t, params, keys, cf)
            out["jacobian"] = meas.jacobian
            return tau, c, out, k, dist, t + env.control_dt
        env._jit_cache[key] = jax.jit(fn)
    return env._jit_cache[key]


def _c_step(env: Env, batch: _CBatch, state: SimState, control_step, sync: bool = True):
    """One control period of all envs on the C engine.

    ``control_step(cstate, raw, task, time, keys, contact_force) -> (tau, cstate, out, keys, disturbance,
    time)`` is the jitted batched measurement + policy + controller (:func:`_c_control_fn`). With
    ``sync=False`` the new state's ``physics`` is ``None``: it stays in ``batch``'s ``MjData`` (``batch.read()``
    copies it out), which a state with ``physics=None`` continues from; what a rollout does between its steps.
    """
    if state.physics is not None:
        batch.load(state.physics)
    B, A = len(batch.datas), env.n_arms
    raw = batch.raw
    jp, jr, M = raw["jacp"], raw["jacr"], raw["mass"]
    for b, (m, d) in enumerate(zip(batch.models, batch.datas)):
        mujoco.mj_step1(m, d)
        for i, s in enumerate(batch.sites):
            mujoco.mj_jacSite(m, d, jp[b, i], jr[b, i], s)
        mujoco.mj_fullM(m, d, M[b])
        raw["qpos"][b], raw["qvel"][b], raw["qfrc_bias"][b] = d.qpos, d.qvel, d.qfrc_bias
        raw["site_xpos"][b], raw["xpos"][b], raw["xmat"][b], raw["xquat"][b] = d.site_xpos, d.xpos, d.xmat, d.xquat
    tau, cstate, out, keys, dist, t_new = control_step(state.controller, raw, state.task, state.time, state.key,
                                                       state.contact_force)
    ctrl = batch.ctrl
    ctrl[:, env._act.ravel()] = np.asarray(tau, float).reshape(B, -1)
    dist_np = np.asarray(dist, float)
    disturbed = np.any(dist_np != 0.0, axis=(1, 2))
    cf = np.zeros((B, A))
    for b, (m, d) in enumerate(zip(batch.models, batch.datas)):
        d.ctrl[:] = ctrl[b]
        if disturbed[b] or batch.disturbed[b]:
            d.xfrc_applied[:] = 0.0
            if disturbed[b]:
                d.xfrc_applied[env._flange_body] = env.flange_xfrc(
                    dist_np[b], d.site_xpos[batch.site_ids], d.xipos[env._flange_body],
                    d.xmat[batch.base_ids].reshape(-1, 3, 3))
        mujoco.mj_step2(m, d)
        for _ in range(env.physics_substeps - 1):
            mujoco.mj_step(m, d)
        if batch.table:
            cf[b] = _c_contact_force(batch, m, d, A)
    batch.disturbed = disturbed
    dtype = np.dtype(jnp.result_type(float))
    out = dict(out)
    out["contact_force"] = cf.astype(dtype)
    physics = batch.read() if sync else None
    new = state.replace(physics=physics, controller=cstate, key=keys, time=t_new, contact_force=out["contact_force"])
    return new, out


# ------------------------------------------------------------------------------------------------- public API


def _mjx_scan_fn(env: Env, policy, record: tuple, n_steps: int, truncate: Optional[int], checkpoint: bool,
                 with_metrics: bool):
    mx = env.mjx_model
    tau_max = jnp.asarray(env._tau_max)
    delta = env.config.delta_tau_max
    home = jnp.asarray(env.home.position)

    def step_batch(carry, params):
        state, acc = carry
        single = (state.physics, state.controller, state.task, state.model, state.time, state.contact_force,
                  state.key)
        f = lambda s: _mjx_env_step(env, policy, mx, s, params, env.task.disturbance)  # noqa: E731
        new, out = jax.vmap(f)(single)
        dx, cstate, ts, mp, t, cf, key = new
        if acc is not None:
            acc = _metrics_update(acc, out, state.controller.tau, env.control_dt, tau_max, delta)
        new_state = state.replace(physics=dx, controller=cstate, time=t, contact_force=cf, key=key)
        return (new_state, acc), out

    if checkpoint:
        step_batch = jax.checkpoint(step_batch)

    def run(state, params):
        B = state.time.shape[0]
        acc = _metrics_init(B, env.n_arms, state.time.dtype) if with_metrics else None

        def body(carry, k):
            (st, acc_), _ = carry
            if truncate:  # truncated BPTT: cut the state's history, keep the accumulated loss terms
                st = jax.lax.cond(k % truncate == 0, jax.lax.stop_gradient, lambda c: c, st)
            carry = (st, acc_)
            carry, out = step_batch(carry, params)
            last = {k_: out[k_] for k_ in _LAST_INPUTS}
            return (carry, last), {r: out[r] for r in record}

        # the last step's outputs ride in the carry (for the final metrics) instead of being stored
        shapes = jax.eval_shape(lambda c: step_batch(c, params)[1], (state, acc))
        last0 = {k_: jnp.zeros(shapes[k_].shape, shapes[k_].dtype) for k_ in _LAST_INPUTS}
        ((state, acc), last), rec = jax.lax.scan(body, ((state, acc), last0), jnp.arange(n_steps))
        metrics = _metrics_finish(env, acc, last, home) if with_metrics else None
        return state, rec, metrics

    return run


def rollout(env: Env, state: SimState, policy=impedance_policy, params=None, n_steps: int = 1000,
            record: Sequence[str] = ("position", "tracking_error", "tau"), metrics: bool = True,
            truncate: Optional[int] = None, checkpoint: bool = False, progress: bool = False, jit: bool = True):
    """Run ``n_steps`` control periods of every env in ``state``.

    Args:
      env: the :class:`Env`.
      state: from :meth:`Env.reset`.
      policy: ``(observation, params, key) -> Command`` (default: the task reference with fixed gains).
      params: the policy's parameters (default ``Gains.default()`` for the impedance policy).
      n_steps: control steps.
      record: which per-step outputs to return, from :data:`RECORDABLE`; others are not stored.
      metrics: also return per-env metrics (accumulated on the fly, nothing stored).
      truncate: MJX only: ``stop_gradient`` on the carried state every ``truncate`` steps (truncated BPTT).
      checkpoint: MJX only: rematerialise each step in reverse mode (``jax.checkpoint``), bounding memory.
      progress: C backend only: a progress bar.
      jit: MJX only: jit the rollout (set False when calling from inside your own ``jit``/``grad``).

    Returns:
      ``(final_state, trajectories, metrics)``: trajectories is a dict of (T, B, A, ...) arrays
      (``contact_force`` and ``commanded_force``: (T, B, A)); metrics a dict of (B,) arrays or ``None``.
    """
    from impedax.sim.policies import Gains

    params = Gains.default() if params is None else params
    record = tuple(record)
    bad = [r for r in record if r not in RECORDABLE]
    if bad:
        raise ValueError(f"cannot record {bad}; choose from {RECORDABLE}")
    if n_steps < 1:
        raise ValueError("n_steps must be >= 1")
    if env.backend == "mjx":
        key = ("mjx_rollout", policy, record, n_steps, truncate, checkpoint, metrics, env.model_randomized)
        fn = _mjx_scan_fn(env, policy, record, n_steps, truncate, checkpoint, metrics)
        if jit:
            if key not in env._jit_cache:
                env._jit_cache[key] = jax.jit(fn)
            fn = env._jit_cache[key]
        return fn(state, params)
    # C backend: Python loop over control steps, one jitted controller call per step for the batch
    B = state.time.shape[0]
    batch = _c_batch(env, B, state.model)
    acc = _metrics_init(B, env.n_arms, jnp.result_type(float))
    control = _c_control_fn(env, policy)
    control_step = lambda c, m, s, t, k, f: control(c, m, s, t, params, k, f)  # noqa: E731
    tau_max = jnp.asarray(env._tau_max)
    recs = {r: [] for r in record}
    it = range(n_steps)
    if progress:
        from tqdm.auto import tqdm
        it = tqdm(it, desc=f"{env.robot.name} x{B} (mujoco)", unit="step")
    out = None
    mkey = ("c_metrics",)
    if mkey not in env._jit_cache:
        env._jit_cache[mkey] = jax.jit(lambda a, o, p: _metrics_update(a, o, p, env.control_dt, tau_max,
                                                                          env.config.delta_tau_max))
    update = env._jit_cache[mkey]
    for i in it:
        prev_tau = state.controller.tau
        state, out = _c_step(env, batch, state, control_step, sync=i == n_steps - 1)
        if metrics:
            acc = update(acc, {k: out[k] for k in _METRIC_INPUTS}, prev_tau)
        for r in record:
            recs[r].append(np.asarray(out[r]))
    traj = {r: np.stack(v) for r, v in recs.items()}
    mets = _metrics_finish(env, acc, out, jnp.asarray(env.home.position)) if metrics else None
    return state, traj, mets


def step(env: Env, state: SimState, command: ix.Command):
    """One control period with an explicit ``command`` (B, A, ...) for every env: ``(state, outputs)``."""
    policy = _CommandPolicy()
    key = ("step_command", env.backend, env.model_randomized)
    if env.backend == "mujoco":
        fn = _c_control_fn(env, policy, batched_params=True)  # splits each env's key, as the MJX step does
        batch = _c_batch(env, state.time.shape[0], state.model)
        return _c_step(env, batch, state, lambda c, m, s, t, k, f: fn(c, m, s, t, command, k, f))
    mx = env.mjx_model
    if key not in env._jit_cache:
        def fn(state, command):
            single = (state.physics, state.controller, state.task, state.model, state.time, state.contact_force,
                      state.key)
            new, out = jax.vmap(lambda s, c: _mjx_env_step(env, policy, mx, s, c, env.task.disturbance))(
                single, command)
            dx, cstate, ts, mp, t, cf, k = new
            return state.replace(physics=dx, controller=cstate, time=t, contact_force=cf, key=k), out
        env._jit_cache[key] = jax.jit(fn)
    return env._jit_cache[key](state, command)


class _CommandPolicy:
    """Policy that returns its params (an explicit Command per env)."""

    def __call__(self, obs, params, key):
        return params

    def __hash__(self):
        return hash(_CommandPolicy)

    def __eq__(self, other):
        return isinstance(other, _CommandPolicy)


def evaluate(env: Env, policy=impedance_policy, policy_params=None, n_envs: int = 1024, n_steps: int = 1000,
             key=None, progress: bool = False, mesh=None):
    """Batched policy evaluation: ``n_envs`` randomized envs for ``n_steps`` control steps.

    Args:
      mesh: MJX only: a ``jax.sharding.Mesh`` (e.g. :func:`impedax.distributed.make_mesh`) over which the env
        batch is split (``n_envs`` a multiple of its size); the policy parameters are replicated. The metrics
        equal the single-device run with the same key (up to float reassociation).

    Returns ``{"per_env": {metric: (n_envs,) array}, "summary": {metric: {mean, median, p95, max}},
    "env_steps_per_s": float, "wall_s": float, "compile_s": float}`` (MJX: the rollout is compiled first and
    its compile time is reported apart from ``wall_s``).
    """
    key = jax.random.PRNGKey(0) if key is None else key
    state = env.reset(key, n_envs)
    compile_s = 0.0
    if mesh is not None:
        if env.backend != "mjx":
            raise ValueError("evaluate(mesh=...) shards MJX rollouts; the C backend runs on the host")
        from impedax import distributed

        state = distributed.shard(state, mesh, batch_size=n_envs)
        if policy_params is not None:
            policy_params = distributed.replicate(policy_params, mesh)
    if env.backend == "mjx":  # compile apart, so env_steps_per_s is the rollout's own rate
        from impedax.sim.policies import Gains

        params = Gains.default() if policy_params is None else policy_params
        ckey = ("evaluate", policy, n_steps, env.model_randomized, n_envs, bool(jax.config.jax_enable_x64),
                None if mesh is None else tuple(d.id for d in mesh.devices.flat),
                jax.tree_util.tree_structure(params))
        compiled = env._jit_cache.get(ckey)
        if compiled is None:
            t0 = _time.perf_counter()
            fn = jax.jit(_mjx_scan_fn(env, policy, (), n_steps, None, False, True))
            compiled = env._jit_cache[ckey] = fn.lower(state, params).compile()
            compile_s = _time.perf_counter() - t0
        t0 = _time.perf_counter()
        _, _, metrics = compiled(state, params)
        metrics = jax.tree_util.tree_map(np.asarray, metrics)
    else:
        t0 = _time.perf_counter()
        _, _, metrics = rollout(env, state, policy, policy_params, n_steps, record=(), metrics=True,
                                progress=progress)
        metrics = jax.tree_util.tree_map(np.asarray, metrics)
    wall = _time.perf_counter() - t0
    return dict(per_env=metrics, summary=summarize(metrics), env_steps_per_s=n_envs * n_steps / wall, wall_s=wall,
                compile_s=compile_s)
