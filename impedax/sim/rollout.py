"""Drivers over :meth:`impedax.sim.Env.step`: :func:`rollout`, :func:`rollout_pieces`, :func:`evaluate`, :func:`step`.

They hold no physics: each control step is ``env.step``, the loop is the backend's (``lax.scan`` on MJX, a
Python loop on the C engine: :meth:`impedax.sim.backend.Backend.loop`), and the metrics are accumulated on
the fly by :mod:`impedax.sim.metrics`.
"""

from __future__ import annotations

import functools
import time as _time
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import impedax as ix
from impedax.sim import metrics as M
from impedax.sim import remat
from impedax.sim.env import Env, SimState
from impedax.sim.metrics import summarize
from impedax.sim.policies import Gains, impedance_policy

__all__ = ["RECORDABLE", "rollout", "rollout_pieces", "evaluate", "step", "summarize", "command_policy"]

#: What a rollout can record per step (each (T, B, A, ...) except where noted).
RECORDABLE = ("position", "orientation", "q", "dq", "tau", "tau_controller", "pose_error", "tracking_error",
              "reference_position", "stiffness", "wrench", "contact_force", "commanded_force", "active")


#: jitted so that host loops make one call per step (inside a scan it is inlined)
_update = jax.jit(M.update)


def _check(record, n_steps):
    bad = [r for r in record if r not in RECORDABLE]
    if bad:
        raise ValueError(f"cannot record {bad}; choose from {RECORDABLE}")
    if n_steps < 1:
        raise ValueError("n_steps must be >= 1")


def _run(env: Env, policy, record: tuple, n_steps: int, truncate: Optional[int], checkpoint: bool,
         with_metrics: bool, progress: Optional[str], state: SimState, params, acc, cut_at_contact: bool = False):
    """The rollout loop: ``(final_state, trajectories, metrics accumulator or None)``."""
    engine = env.engine
    tau_max, home = jnp.asarray(env._tau_max), jnp.asarray(env.home.position)

    def one(carry):
        st, acc_ = carry
        new, out = env.step(st, params, policy, jit=False)
        if acc_ is not None:
            acc_ = _update(acc_, {k: out[k] for k in M.INPUTS}, st.controller.tau, env.control_dt, tau_max,
                           env.config.delta_tau_max, home)
        return (new, acc_), {r: out[r] for r in record}

    per_step, remat_policy, every = remat.parse(checkpoint)  # not `policy`: that is the control policy
    if per_step:
        one = engine.checkpoint(one, remat_policy) if remat_policy is not None else engine.checkpoint(one)

    def body(carry, k):
        st, acc_ = carry
        (new, acc_), out = one((engine.truncate(st, k, truncate), acc_))
        if cut_at_contact and engine.traceable:
            new = engine.cut_envs(new, contact_changed(st.contact_force, new.contact_force))
        return (new, acc_), out

    if with_metrics and acc is None:
        acc = M.init(state.time.shape[0], state.time.dtype)
    carry = (state, acc if with_metrics else None)
    if every > 1 and engine.traceable:  # blocks of `every` steps, each rematerialised as a whole
        if n_steps % every:
            raise ValueError(f"checkpoint='every:{every}' needs n_steps ({n_steps}) to be a multiple of {every}")
        block = engine.checkpoint(lambda c, kb: jax.lax.scan(body, c, kb * every + jnp.arange(every)))
        (state, acc), traj = engine.loop(block, carry, n_steps // every, progress)
        traj = jax.tree_util.tree_map(lambda x: x.reshape((n_steps,) + x.shape[2:]), traj)
    else:
        (state, acc), traj = engine.loop(body, carry, n_steps, progress)
    return state, traj, acc


def contact_changed(before, after):
    """(B,) whether an env's contact was made or lost in a control step: some arm's normal contact force
    [N] ``before`` (B, A) and ``after`` it is zero on one side and positive on the other."""
    return jnp.any((before > 0) != (after > 0), axis=-1)


def _rollout_fn(env: Env, policy, record, n_steps, truncate, checkpoint, metrics, progress, jit,
                cut_at_contact=False):
    """The backend-compiled rollout ``(state, params, acc) -> (state, traj, acc)`` (cached per setting)."""
    key = ("rollout", policy, record, n_steps, truncate, checkpoint, metrics, cut_at_contact)
    fn = functools.partial(_run, env, policy, record, n_steps, truncate, checkpoint, metrics, progress,
                           cut_at_contact=cut_at_contact)
    if not jit:
        return fn
    if progress:  # host loops only: a progress bar is no part of the compiled program
        return env.engine.jit(fn)
    if key not in env._cache:
        env._cache[key] = env.engine.jit(fn)
    return env._cache[key]


def rollout(env: Env, state: SimState, policy=impedance_policy, params=None, n_steps: int = 1000,
            record: Sequence[str] = ("position", "tracking_error", "tau"), metrics: bool = True,
            truncate: Optional[int] = None, checkpoint: bool = False, progress: bool = False, jit: bool = True,
            cut_at_contact: bool = False):
    """Run ``n_steps`` control periods of every env in ``state`` (``env.step`` in the backend's loop).

    Args:
      env: the :class:`Env`.
      state: from :meth:`Env.reset`.
      policy: ``(observation, params, key) -> Command`` (default: the task reference with fixed gains).
      params: the policy's parameters (default ``Gains.default()`` for the impedance policy).
      n_steps: control steps.
      record: which per-step outputs to return, from :data:`RECORDABLE`; others are not stored.
      metrics: also return per-env metrics (:mod:`impedax.sim.metrics`, accumulated on the fly).
      truncate: differentiable backends: ``stop_gradient`` on the carried state every ``truncate`` steps
        (truncated BPTT); no effect on the C engine.
      cut_at_contact: differentiable backends: ``stop_gradient`` on an env's carried state after each control
        step in which its contact was made or lost (:func:`contact_changed`), the values unchanged: the step
        map's derivative holds the contact set fixed and misses the event's time, and this drops what it
        carries past an event. A diagnostic: on the wipe it changed nothing (the error there is the force's own
        jump at a lift-off, :func:`impedax.tuning.with_continuous_force`). Combine with ``truncate``; no effect
        on the C engine.
      checkpoint: differentiable backends: rematerialise in reverse mode (``jax.checkpoint``): ``True`` /
        ``"step"`` each step, ``"dots"`` / ``"solver"`` each step keeping matrix products / the constraint
        solver's outputs, ``"every:K"`` blocks of K steps (:mod:`impedax.sim.remat`).
      progress: host loops (C engine): a progress bar.
      jit: MJX: jit the rollout (set False when calling from inside your own ``jit``/``grad``).

    Returns:
      ``(final_state, trajectories, metrics)``: trajectories is a dict of (T, B, A, ...) arrays
      (``contact_force`` and ``commanded_force``: (T, B, A)); metrics a dict of (B,) arrays or ``None``.
    """
    params = Gains.default() if params is None else params
    record = tuple(record)
    _check(record, n_steps)
    desc = f"{env.robot.name} x{state.time.shape[0]} ({env.backend})" if progress else None
    fn = _rollout_fn(env, policy, record, n_steps, truncate, checkpoint, metrics, desc, jit, bool(cut_at_contact))
    final, traj, acc = fn(state, params, None)
    return final, traj, (M.finish(acc, env.task.success) if metrics else None)


def rollout_pieces(env: Env, state: SimState, policy=impedance_policy, params=None, n_steps: int = 1000,
                   pieces: int = 1, record: Sequence[str] = (), callback=None):
    """:func:`rollout` in ``pieces`` equal consecutive pieces (one compilation), for progress and timing.

    ``callback(i, seconds)`` is called after piece i (blocked until it is done). Trajectories are
    concatenated and the metrics are those of the whole rollout (the accumulators merge exactly).
    Returns ``(final_state, trajectories, metrics, seconds per piece)``.
    """
    params = Gains.default() if params is None else params
    record = tuple(record)
    if pieces < 1 or n_steps % pieces:
        raise ValueError(f"n_steps={n_steps} is not a multiple of pieces={pieces}")
    _check(record, n_steps)
    fn = _rollout_fn(env, policy, record, n_steps // pieces, None, False, True, None, True)
    acc = M.init(state.time.shape[0], state.time.dtype)
    trajs, times = [], []
    for i in range(pieces):
        t0 = _time.perf_counter()
        state, tr, acc_i = fn(state, params, None)
        jax.block_until_ready((state, tr, acc_i))
        times.append(_time.perf_counter() - t0)
        acc = M.merge(acc, acc_i)
        trajs.append({r: np.asarray(v) for r, v in tr.items()})
        if callback is not None:
            callback(i, times[-1])
    traj = {r: np.concatenate([t[r] for t in trajs]) for r in record}
    return state, traj, M.finish(acc, env.task.success), times


class _CommandPolicy:
    """Policy that returns its params: an explicit Command per env (``batched_params``)."""

    batched_params = True
    uses_key = False

    def __call__(self, obs, params, key):
        return params

    def __hash__(self):
        return hash(_CommandPolicy)

    def __eq__(self, other):
        return isinstance(other, _CommandPolicy)


#: The policy of :func:`step`: commands its params, one :class:`impedax.Command` per env (B leading).
command_policy = _CommandPolicy()


def step(env: Env, state: SimState, command: ix.Command):
    """One control period with an explicit ``command`` (B, A, ...) for every env: ``(state, outputs)``
    (``env.step(state, command, command_policy)``)."""
    return env.step(state, command, command_policy)


def evaluate(env: Env, policy=impedance_policy, policy_params=None, n_envs: int = 1024, n_steps: int = 1000,
             key=None, progress: bool = False, mesh=None):
    """Batched policy evaluation: ``n_envs`` randomized envs for ``n_steps`` control steps.

    Args:
      mesh: differentiable (MJX) backends only: a ``jax.sharding.Mesh`` (e.g.
        :func:`impedax.distributed.make_mesh`) over which the env batch is split (``n_envs`` a multiple of
        its size); the policy parameters are replicated. The metrics equal the single-device run with the
        same key (up to float reassociation).

    Returns ``{"per_env": {metric: (n_envs,) array}, "summary": {metric: {mean, median, p95, max}},
    "env_steps_per_s": float, "wall_s": float, "compile_s": float}`` (where the backend compiles the
    rollout, it is compiled first and its compile time is reported apart from ``wall_s``).
    """
    key = jax.random.PRNGKey(0) if key is None else key
    params = Gains.default() if policy_params is None else policy_params
    state = env.reset(key, n_envs)
    if mesh is not None:
        if not env.engine.traceable:
            raise ValueError("evaluate(mesh=...) shards MJX rollouts; the C backend runs on the host")
        from impedax import distributed

        state = distributed.shard(state, mesh, batch_size=n_envs)
        params = distributed.replicate(params, mesh)
    desc = f"{env.robot.name} x{n_envs} ({env.backend})" if progress else None
    run = functools.partial(_run, env, policy, (), n_steps, None, False, True, desc)
    ckey = ("evaluate", policy, n_steps, n_envs, bool(jax.config.jax_enable_x64),
            None if mesh is None else tuple(d.id for d in mesh.devices.flat),
            jax.tree_util.tree_structure((state, params)))
    compile_s = 0.0
    if ckey in env._cache and not progress:
        fn = env._cache[ckey]
    else:
        fn, compile_s = env.engine.compile(run, state, params, None)
        if not progress:
            env._cache[ckey] = fn
    t0 = _time.perf_counter()
    _, _, acc = fn(state, params, None)
    metrics = jax.tree_util.tree_map(np.asarray, M.finish(acc, env.task.success))
    wall = _time.perf_counter() - t0
    return dict(per_env=metrics, summary=summarize(metrics), env_steps_per_s=n_envs * n_steps / wall, wall_s=wall,
                compile_s=compile_s)
