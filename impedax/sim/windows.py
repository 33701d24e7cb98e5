"""Time-parallel truncated rollouts: the windows of truncated backpropagation run side by side.

Truncated backpropagation through time (``rollout(..., truncate=W)``) cuts the gradient at every W-th
step: the gradient of the loss is the sum, over the T / W windows, of each window's effect of the
parameters with the window's start state held fixed. Run sequentially, its reverse pass is still T steps
long, and on a GPU (where a batched MJX step is launch-bound, not size-bound) its wall-clock is that of
full backpropagation.

:func:`rollout_windows` computes the same values and the same truncated gradient with a reverse pass only
W steps long:

1. a forward rollout without gradient (``stop_gradient`` on the parameters: nothing is stored for the
   reverse pass) keeps the state at the start of each window, (T / W, B, ...);
2. the T / W windows are stacked into one batch of (T / W) x B envs and rolled out W steps with the
   parameters live (this is what reverse mode differentiates);
3. the windows' trajectories are put back in time order, (T, B, ...), so any loss of the whole
   trajectory applies unchanged (torque rate across window edges, filtered forces, maxima over time).

The trajectory equals that of :func:`impedax.sim.rollout` (the same deterministic steps, from the same
states; float reassociation aside) and the gradient equals that of ``rollout(..., truncate=W)``. The cost:
2 x B x T env-steps (the forward pass is simulated twice) and a reverse pass over (T / W) x B envs for W
steps instead of B envs for T steps: about T / W times fewer sequential steps to differentiate. Measured on
an H200 (256 envs x 300 steps, the tuning loss): one value_and_grad 2.40x its forward rollout with W = 50 and
3.28x with W = 100, against 6.05x for full backpropagation (``experiments/PERFORMANCE.md``).
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from impedax.sim.rollout import _check, _run
from impedax.sim.env import Env, SimState
from impedax.sim.policies import Gains, impedance_policy

__all__ = ["rollout_windows", "check_window"]


def check_window(n_steps: int, window: int) -> int:
    """The number of windows T / W; ``ValueError`` unless ``window`` >= 1 divides ``n_steps``."""
    n_steps, window = int(n_steps), int(window)
    if window < 1:
        raise ValueError(f"window must be >= 1 control steps, got {window}")
    if n_steps % window:
        raise ValueError(f"window ({window}) must divide n_steps ({n_steps}) for time-parallel windows")
    return n_steps // window


def _windows(env: Env, policy, record: tuple, n_steps: int, window: int, checkpoint, state: SimState, params):
    nw = check_window(n_steps, window)
    batch = state.time.shape[0]
    frozen = jax.lax.stop_gradient(params)

    def block(st, _):  # one window forward, no gradient: emits the window's start state
        end, _, _ = _run(env, policy, (), window, None, False, False, None, st, frozen, None)
        return end, st

    final, starts = jax.lax.scan(block, jax.lax.stop_gradient(state), None, length=nw)
    stacked = jax.tree_util.tree_map(lambda x: x.reshape((nw * batch,) + x.shape[2:]), starts)
    if getattr(policy, "batched_params", False):  # one set per env: the same for each of its windows
        params = jax.tree_util.tree_map(lambda x: jnp.tile(x, (nw,) + (1,) * (jnp.ndim(x) - 1)), params)
    _, traj, _ = _run(env, policy, record, window, None, checkpoint, False, None, stacked, params, None)

    def to_time_order(x):  # (W, nw * B, ...) -> (T, B, ...)
        x = x.reshape((window, nw, batch) + x.shape[2:])
        return jnp.swapaxes(x, 0, 1).reshape((n_steps, batch) + x.shape[3:])

    return final, jax.tree_util.tree_map(to_time_order, traj)


def rollout_windows(env: Env, state: SimState, policy=impedance_policy, params=None, n_steps: int = 300,
                    window: int = 50, record: Sequence[str] = ("position", "tracking_error", "tau"),
                    checkpoint=False, jit: bool = True):
    """Roll ``state``'s envs out for ``n_steps`` with the reverse pass ``window`` steps long (module docstring).

    Args:
      env: an MJX :class:`~impedax.sim.Env` (``backend="mjx"``).
      state: from :meth:`Env.reset`, B envs.
      policy, params: as in :func:`impedax.sim.rollout`.
      n_steps: control steps T (a multiple of ``window``).
      window: the truncation window W [control steps]: gradients reach W steps back at most.
      record: per-step outputs to return (:data:`impedax.sim.RECORDABLE`).
      checkpoint: remat inside the windows (as :func:`impedax.sim.rollout`).
      jit: jit it (False inside your own ``jit``/``grad``).

    Returns:
      ``(final_state, trajectories)``: the final state (of the gradient-free pass: no gradient flows through
      it) and a dict of (T, B, A, ...) arrays, time-ordered, equal to :func:`impedax.sim.rollout`'s.
    """
    if not env.engine.traceable:
        raise ValueError("rollout_windows needs a traceable backend (backend='mjx')")
    params = Gains.default() if params is None else params
    record = tuple(record)
    _check(record, n_steps)
    check_window(n_steps, window)
    fn = lambda st, p: _windows(env, policy, record, int(n_steps), int(window), checkpoint, st, p)  # noqa: E731
    if jit:
        key = ("rollout_windows", policy, record, int(n_steps), int(window), checkpoint)
        if key not in env._cache:
            env._cache[key] = env.engine.jit(fn)
        fn = env._cache[key]
    return fn(state, params)
