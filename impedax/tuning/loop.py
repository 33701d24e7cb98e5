"""The gradient tuning loop: any optax optimizer over an :class:`Objective`, with progress, early stopping,
an env-step budget, a loss curve (JSON) and the best parameters written out."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any, Callable, List, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np
import optax

from impedax.tuning.driver import stop_reason
from impedax.tuning.objective import Objective

Array = Any


@dataclasses.dataclass
class TuneResult:
    """What :func:`tune` returns.

    Attributes:
      params: the best physical parameters found (lowest evaluated loss), e.g. a :class:`Gains`.
      theta: their unconstrained values.
      best_loss: that loss.
      history: one dict per iteration: ``iteration``, ``loss`` (of the parameters *before* the update),
        ``terms``, ``grad_norm`` (before clipping), ``env_steps`` (cumulative simulated env-steps, forward
        rollouts), ``wall_s`` (cumulative, compile excluded), ``best``.
      stopped: why the loop ended ("iterations", "budget", "early_stop", "time", "non_finite").
      compile_s: compile time of the gradient function [s].
    """

    params: Any
    theta: Any
    best_loss: float
    history: List[dict]
    stopped: str
    compile_s: float

    def curve(self):
        """(env_steps, loss) arrays of the loss curve."""
        return (np.asarray([h["env_steps"] for h in self.history]), np.asarray([h["loss"] for h in self.history]))

    def to_json(self, path: Union[str, Path]):
        """Write the loss curve and the summary to ``path`` (JSON)."""
        from impedax.tuning.io import params_to_json

        out = dict(best_loss=self.best_loss, stopped=self.stopped, compile_s=self.compile_s,
                   best_params=params_to_json(self.params), history=self.history)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(out, indent=1))


def tune(objective: Objective, states, optimizer: Optional[optax.GradientTransformation] = None,
         n_iters: int = 100, theta0=None, clip_norm: Optional[float] = 1.0, patience: Optional[int] = None,
         min_delta: float = 1e-3, budget_env_steps: Optional[int] = None, progress: bool = True,
         callback: Optional[Callable[[dict], Any]] = None, out_dir: Optional[Union[str, Path]] = None,
         key=None, time_limit_s: Optional[float] = None, mesh=None) -> TuneResult:
    """Gradient descent on ``objective`` with an optax optimizer.

    Args:
      objective: the :class:`Objective` (an MJX env built with :func:`make_env`).
      states: the env batch, a :class:`impedax.sim.SimState` (the same envs every iteration), or a callable
        ``(iteration, key) -> SimState`` drawing fresh envs each iteration (same batch size).
      optimizer: any ``optax.GradientTransformation`` (default ``optax.adam(0.05)``).
      n_iters: maximum number of gradient steps.
      theta0: starting unconstrained parameters (default ``objective.space.init()``).
      clip_norm: global-norm gradient clipping before the optimizer (``None``: off).
      patience: stop when the best loss has not improved by a relative ``min_delta`` for this many
        iterations (``None``: never).
      budget_env_steps: stop before an iteration would exceed this many simulated env-steps.
      progress: a tqdm progress bar.
      callback: called with each iteration's history dict.
      out_dir: write ``loss_curve.json`` and ``best_params.json`` there.
      key: PRNG key for callable ``states``.
      time_limit_s: stop once the loop's wall-clock (compile excluded) exceeds this.
      mesh: a ``jax.sharding.Mesh`` (:func:`impedax.distributed.make_mesh`): every iteration's env batch is
        split over its devices and the parameters replicated, so the batch-mean loss and its gradient are
        reduced across devices by XLA (GSPMD); the batch size must be a multiple of the mesh size.

    Non-finite gradients skip the update (``optax.apply_if_finite`` semantics); a non-finite loss on the
    first iteration stops the loop. Returns a :class:`TuneResult`.
    """
    opt = optimizer if optimizer is not None else optax.adam(0.05)
    if clip_norm is not None:
        if clip_norm <= 0:
            raise ValueError("clip_norm must be > 0 or None")
        opt = optax.chain(optax.clip_by_global_norm(float(clip_norm)), opt)
    if n_iters < 1:
        raise ValueError("n_iters must be >= 1")
    theta = objective.space.init() if theta0 is None else theta0
    opt_state = opt.init(theta)
    update = jax.jit(lambda g, s, p: _update(opt, g, s, p))
    key = jax.random.PRNGKey(0) if key is None else key
    draw = states if callable(states) else (lambda i, k: states)
    if mesh is not None:
        from impedax import distributed

        theta = distributed.replicate(theta, mesh)
        opt_state = distributed.replicate(opt_state, mesh)
        fixed = None if callable(states) else distributed.shard(states, mesh)
        raw = draw
        draw = (lambda i, k: fixed) if fixed is not None else (lambda i, k: distributed.shard(raw(i, k), mesh))

    it = range(n_iters)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = it = tqdm(it, desc="tune", unit="it")
    hist: List[dict] = []
    best, best_theta, since_best, stopped = math.inf, theta, 0, "iterations"
    env_steps, wall = 0, 0.0
    compile_before = objective.compile_s.get("value_and_grad", 0.0)
    compile_s = 0.0
    for i in it:
        key, sub = jax.random.split(key)
        st = draw(i, sub)
        cost = Objective.env_steps(st, objective.n_steps)
        if budget_env_steps is not None and env_steps + cost > budget_env_steps:
            stopped = "budget"
            break
        objective.compile(st, ("value_and_grad",))
        compile_s = objective.compile_s.get("value_and_grad", 0.0) - compile_before
        t0 = time.perf_counter()
        (loss, terms), grad = objective.value_and_grad(theta, st)
        loss = float(loss)
        gnorm = float(optax.tree.norm(grad))
        new_theta, new_opt_state = update(grad, opt_state, theta)
        jax.block_until_ready(new_theta)
        wall += time.perf_counter() - t0
        env_steps += cost
        if not math.isfinite(loss):
            if i == 0:
                stopped = "non_finite"
                break
        elif loss < best:
            if loss < best - min_delta * abs(best) or not math.isfinite(best):
                since_best = 0
            else:
                since_best += 1
            best, best_theta = loss, theta
        else:
            since_best += 1
        if math.isfinite(gnorm):
            theta, opt_state = new_theta, new_opt_state
        h = dict(iteration=i, loss=loss, terms={k: float(v) for k, v in terms.items()}, grad_norm=gnorm,
                 env_steps=env_steps, wall_s=wall, best=best)
        hist.append(h)
        if bar is not None:
            bar.set_postfix(loss=f"{loss:.4g}", best=f"{best:.4g}", g=f"{gnorm:.2g}")
        if callback is not None:
            callback(h)
        reason = stop_reason(since_best, patience, wall, time_limit_s)
        if reason is not None:
            stopped = reason
            break
    if bar is not None:
        bar.close()
    res = TuneResult(params=objective.space.constrain(best_theta), theta=best_theta, best_loss=best, history=hist,
                     stopped=stopped, compile_s=compile_s)
    if out_dir is not None:
        from impedax.tuning.io import save_gains

        out = Path(out_dir)
        res.to_json(out / "loss_curve.json")
        save_gains(out / "best_params.json", res.params, meta=dict(best_loss=best, iterations=len(hist)))
    return res


def _update(opt, grad, opt_state, theta):
    grad = jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
    updates, opt_state = opt.update(grad, opt_state, theta)
    return optax.apply_updates(theta, updates), opt_state
