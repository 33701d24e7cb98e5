"""Plain gradient descent: any optax optimizer over an :class:`Objective`, run by the one driver
(:func:`impedax.tuning.run`: progress, early stopping, an env-step budget, a time limit), with a loss curve
(JSON) and the best parameters written out."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Callable, List, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np
import optax

from impedax.tuning.driver import run
from impedax.tuning.methods import Method
from impedax.tuning.objective import Objective
from impedax.tuning.problem import Problem, gradient_env_steps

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
         key=None, time_limit_s: Optional[float] = None, mesh=None, projected: bool = False) -> TuneResult:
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
        iterations (``None``: never); an iteration with a non-finite loss counts as no improvement.
      budget_env_steps: stop before an iteration would exceed this many simulated env-steps.
      progress: a tqdm progress bar.
      callback: called with each iteration's history dict.
      out_dir: write ``loss_curve.json`` and ``best_params.json`` there.
      key: PRNG key for callable ``states``.
      time_limit_s: stop once the loop's wall-clock (compile excluded) exceeds this.
      mesh: a ``jax.sharding.Mesh`` (:func:`impedax.distributed.make_mesh`): every iteration's env batch is
        split over its devices and the parameters replicated, so the batch-mean loss and its gradient are
        reduced across devices by XLA (GSPMD); the batch size must be a multiple of the mesh size.
      projected: projected gradient descent on the two-sided bounds (as :func:`impedax.tuning.methods.gradient`):
        the sigmoid-bounded elements are stepped in the box coordinate ``4 sigmoid(theta) - 2`` and clipped to
        [-2, 2], so an optimum on a bound is reached in finite steps.

    The loop is :func:`impedax.tuning.run` (its budget, time limit, early stopping, history and timing) with
    one gradient step per iteration on the ``theta`` pytree; the answer is chosen and early stopping decided
    on the training loss (the loss of the parameters before each update), there is no validation batch.
    The wall-clock of an iteration includes drawing its env batch (callable ``states``).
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
    sp = objective.space
    theta = sp.init() if theta0 is None else theta0
    box = _Box(sp) if projected else None
    opt_state = opt.init(box.to_z(theta) if box else theta)
    key = jax.random.PRNGKey(0) if key is None else key
    draw = states if callable(states) else (lambda i, k: states)
    if mesh is not None:
        from impedax import distributed

        theta = distributed.replicate(theta, mesh)
        opt_state = distributed.replicate(opt_state, mesh)
        fixed = None if callable(states) else distributed.shard(states, mesh)
        raw = draw
        draw = (lambda i, k: fixed) if fixed is not None else (lambda i, k: distributed.shard(raw(i, k), mesh))
    key, sub = jax.random.split(key)
    first = draw(0, sub)  # drawn ahead: its size prices every iteration for the budget
    x0 = sp.ravel(theta)
    scorer = _TrainingLoss()
    hist: List[dict] = []

    def record(h):
        if h["iteration"] == 0 and not math.isfinite(h["loss"]):
            return  # the run stops ("non_finite") with no history
        e = dict(iteration=h["iteration"], loss=h["loss"], terms=h["info"]["terms"], grad_norm=h["info"]["grad_norm"],
                 env_steps=h["env_steps"], wall_s=h["wall_s"], best=h["best_val"])
        hist.append(e)
        if callback is not None:
            callback(e)

    # "validation": the scorer reads the training loss (any non-None value turns the driver's selection and
    # early stopping on)
    r = run(_step_method(objective, opt, draw, first, key, theta, opt_state, scorer, box),
            Problem(objective, batch_size=max(1, Objective.env_steps(first, 1)), fresh=callable(states)), x0,
            max_iters=n_iters, budget_env_steps=budget_env_steps, time_limit_s=time_limit_s,
            validation="training loss", val_objective=scorer, patience=patience, min_delta=min_delta,
            progress=progress, callback=record)
    best_theta = sp.unravel(jnp.asarray(r.x, x0.dtype))
    res = TuneResult(params=sp.constrain(best_theta), theta=best_theta, best_loss=r.best_val, history=hist,
                     stopped=r.stopped, compile_s=r.compile_s)
    if out_dir is not None:
        from impedax.tuning.io import save_gains

        out = Path(out_dir)
        res.to_json(out / "loss_curve.json")
        save_gains(out / "best_params.json", res.params, meta=dict(best_loss=res.best_loss, iterations=len(hist)))
    return res


class _TrainingLoss:
    """The validation objective :func:`tune` hands :func:`run`: it scores the method's candidate (the parameters
    before the last update) by the training loss that update measured, no rollout."""

    def __init__(self):
        self.compile_s, self.loss = {}, math.nan

    def population(self, vecs, state):
        return np.full(len(vecs), self.loss), {}


class _Box:
    """The box coordinates of :func:`impedax.tuning.methods.gradient` (``projected=True``) on ``theta`` pytrees."""

    def __init__(self, space):
        from impedax.tuning import methods

        self.sp, self.m, self.mask = space, methods, jnp.asarray(space.box_mask())

    def to_z(self, theta):
        return self.sp.unravel(self.m._to_box(self.sp.ravel(theta), self.mask))

    def step(self, step, grad, opt_state, theta):
        """One optimizer step in z (the chain rule's gradient), projected; returns (theta, opt_state)."""
        sp = self.sp

        def flat_step(g, s, z):  # the pytree step on flat vectors
            new, s = step(sp.unravel(g), s, sp.unravel(z))
            return sp.ravel(new), s

        x, _, opt_state = self.m._projected_step(flat_step, sp.ravel(grad), opt_state,
                                                 self.m._to_box(sp.ravel(theta), self.mask), self.mask)
        return sp.unravel(x), opt_state


def _step_method(objective, opt, draw, first, key, theta, opt_state, scorer, box=None) -> Method:
    """One optax step on the ``theta`` pytree per iteration, on ``first`` and then ``draw(i, key)`` batches
    (tune's own key stream; the driver's keys are not used)."""
    step = jax.jit(lambda g, s, p: _update(opt, g, s, p))
    pending = [first]
    cost = gradient_env_steps(objective, first.time.shape[0])

    def init(problem, x0, _):
        return dict(theta=theta, opt=opt_state, scored=theta, key=key, i=0)

    def update(problem, state, _):
        i, k, th = state["i"], state["key"], state["theta"]
        if pending:
            st = pending.pop()
        else:
            k, sub = jax.random.split(k)
            st = draw(i, sub)
        objective.compile(st, ("value_and_grad",))
        (loss, terms), grad = objective.value_and_grad(th, st)
        scorer.loss = loss = float(loss)
        gnorm = float(optax.tree.norm(grad))
        new_th, new_opt = box.step(step, grad, state["opt"], th) if box else step(grad, state["opt"], th)
        if not math.isfinite(gnorm):
            new_th, new_opt = th, state["opt"]
        return (dict(theta=new_th, opt=new_opt, scored=th, key=k, i=i + 1),
                dict(loss=loss, env_steps=gradient_env_steps(objective, st.time.shape[0]), grad_norm=gnorm,
                     terms={n: float(v) for n, v in terms.items()}))

    return Method("tune", init, update, lambda problem: cost,
                  lambda state: objective.space.ravel(state["scored"])[None], pure=False)


def _update(opt, grad, opt_state, theta):
    grad = jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
    updates, opt_state = opt.update(grad, opt_state, theta)
    return optax.apply_updates(theta, updates), opt_state
