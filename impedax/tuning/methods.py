"""Tuning methods as ``init`` / ``update`` pairs (the optax pattern) over a common driver state.

A :class:`Method` works on the flat parameter vector ``x`` (``Space.ravel`` of the unconstrained
parameters) of a :class:`~impedax.tuning.problem.Problem`:

- ``init(problem, x0, key) -> state``;
- ``update(problem, state, key) -> (state, info)`` runs one iteration (one gradient step, one
  generation, one evaluation), ``info`` holds ``loss`` (the training-batch loss of this iteration) and
  ``env_steps`` (simulated env-steps it cost: forward rollouts, B x T per rollout);
- ``cost(problem) -> int``: the env-steps one ``update`` will cost (for the driver's budget);
- ``candidates(state) -> (K, d)``: the method's current answer(s), K = 1 but for :func:`many`: what the
  driver scores on the validation batch;
- ``pure``: ``update`` returns its new state without mutating the old one (False for BO's optimizer object).

:func:`impedax.tuning.driver.run` runs any method (budget, time limit, early stopping, history).
This module holds the gradient methods; :mod:`impedax.tuning.blackbox` the black-box ones.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from impedax.tuning.params import EDGE, _logit


@dataclasses.dataclass(frozen=True)
class Method:
    """A tuning method (see the module docstring). ``name`` labels its results."""

    name: str
    init: Callable
    update: Callable
    cost: Callable
    candidates: Callable
    #: ``update`` has no side effects (its state is returned, not mutated): the driver may run one update
    #: and discard it as a warm-up (:func:`impedax.tuning.driver.run`, ``warmup=True``)
    pure: bool = True


def _clean(g):
    return jnp.where(jnp.isfinite(g), g, 0.0)


def _chain(optimizer, clip_norm):
    opt = optimizer if optimizer is not None else optax.adam(0.1)
    if clip_norm is not None:
        if clip_norm <= 0:
            raise ValueError("clip_norm must be > 0 or None")
        opt = optax.chain(optax.clip_by_global_norm(float(clip_norm)), opt)
    return opt


def gradient(optimizer: Optional[optax.GradientTransformation] = None, clip_norm: Optional[float] = 1.0,
             batch_size: Optional[int] = None, name: str = "adam", projected: bool = False) -> Method:
    """Stochastic gradient descent with any optax optimizer (schedules included: ``optax.adam(
    optax.cosine_decay_schedule(0.3, 200))``), reverse mode through the MJX rollout.

    Every update draws its env batch from the problem (fresh randomized envs when ``problem.fresh``) of
    ``batch_size`` envs (default: the problem's B), independent of the validation batch. Non-finite gradient
    entries are zeroed; one iteration costs B x T env-steps (the backward pass costs wall-clock only; 2 x B x T
    with time-parallel windows, ``Objective(parallel=True)``).

    ``projected``: projected gradient descent on the two-sided bounds. A sigmoid transform (``LogScale``,
    ``Bounded``, ``Softplus(lo, hi)``: :meth:`Space.box_mask`) reaches its bound only as theta -> +-inf, where its
    derivative vanishes, so plain descent approaches an optimum on a bound asymptotically (the 14-gain tracking
    optimum has every stiffness at its upper and every damping factor at its lower bound). With
    ``projected=True`` those elements are optimised in the box coordinate ``z = 4 sigmoid(theta) - 2`` in
    [-2, 2] (slope 1 at theta = 0: the same step sizes near the middle of the range), clipped to the box after
    every step (so a bound is reached in finite steps and left again when the gradient turns), with the chain
    rule's gradient ``dL/dz = dL/dtheta / (4 sigmoid'(theta))``; the other elements are unchanged.
    """
    opt = _chain(optimizer, clip_norm)
    step = jax.jit(lambda g, s, x: _apply(opt, g, s, x))
    mask_of = _mask_cache(projected)

    def init(problem, x0, key):
        x = jnp.asarray(x0, jnp.result_type(float))
        if not projected:
            return dict(x=x, opt=opt.init(x))
        z = _to_box(x, mask_of(problem))
        return dict(x=_from_box(z, mask_of(problem)), z=z, opt=opt.init(z))

    def update(problem, state, key):
        sp, obj = problem.space, problem.objective
        st = problem.draw(key, batch_size)
        (loss, terms), grad = obj.value_and_grad(sp.unravel(state["x"]), st)
        g = sp.ravel(grad)
        if projected:
            new = dict(zip(("x", "z", "opt"), _projected_step(step, g, state["opt"], state["z"], mask_of(problem))))
        else:
            new = dict(zip(("x", "opt"), step(g, state["opt"], state["x"])))
        gnorm = float(jnp.linalg.norm(g))
        return new, dict(loss=float(loss), env_steps=problem.gradient_env_steps(st.time.shape[0]),
                                           grad_norm=gnorm, terms={k: float(v) for k, v in terms.items()})

    return Method(name, init, update, lambda p: p.gradient_env_steps(batch_size or p.batch_size),
                  lambda s: s["x"][None])


@jax.jit
def _to_box(theta, mask):
    return jnp.where(mask, 4.0 * jax.nn.sigmoid(theta) - 2.0, theta)


@jax.jit
def _from_box(z, mask):
    return jnp.where(mask, _logit(jnp.clip((z + 2.0) / 4.0, EDGE, 1.0 - EDGE)), z)


@jax.jit
def _grad_in_box(g_theta, z, mask):
    """dL/dz = dL/dtheta dtheta/dz of the masked elements (theta = logit((z + 2) / 4))."""
    u = jnp.clip((z + 2.0) / 4.0, EDGE, 1.0 - EDGE)  # = sigmoid(theta) of the current parameters
    return jnp.where(mask, g_theta / (4.0 * u * (1.0 - u)), g_theta)


@jax.jit
def _project(z, mask):
    """The projection onto the box: masked elements clipped to [-2, 2]."""
    return jnp.where(mask, jnp.clip(z, -2.0, 2.0), z)


def _projected_step(step, g_theta, opt_state, z, mask, *args):
    """``step`` (an optimizer step ``(g, opt_state, x, *args) -> (x, opt_state)``) in the box coordinates z with
    the chain rule's gradient, then the projection: ``(theta, z, opt_state)``."""
    z, opt_state = step(_grad_in_box(g_theta, z, mask), opt_state, z, *args)
    z = _project(z, mask)
    return _from_box(z, mask), z, opt_state


def _mask_cache(projected):
    """``problem -> (size,)`` bool mask of the elements descended in box coordinates (``projected`` only)."""
    masks = {}

    def mask_of(problem):
        key = id(problem.space)
        if key not in masks:
            masks[key] = jnp.asarray(problem.space.box_mask())
        return masks[key]

    return mask_of


def _apply(opt, g, opt_state, x):
    updates, opt_state = opt.update(_clean(g), opt_state, x)
    return optax.apply_updates(x, updates), opt_state


def many(k: int, optimizer: Optional[optax.GradientTransformation] = None, lr_scales: Optional[Sequence[float]] = None,
         init_spread: float = 0.0, clip_norm: Optional[float] = 1.0, batch_size: Optional[int] = None,
         name: str = "many", projected: bool = False, average: Optional[float] = None) -> Method:
    """K independent gradient learners in one compiled iteration (``vmap`` over learners).

    Learner i draws its own env batch (fresh envs; from ``problem.variants[i]`` when the problem has task
    variants, e.g. payload ranges), takes its own gradient and optax step. They differ by
    ``lr_scales[i]`` (a factor on the optimizer's update, i.e. on its learning rate), by their start
    (``x0`` plus ``init_spread`` x N(0, 1) for learners 1..K-1, from the init key: seeds) and by their
    env draws. One iteration costs K x B x T env-steps. :func:`impedax.tuning.driver.run` scores all K
    on the validation batch and returns the best. ``projected``: as :func:`gradient`'s, per learner.

    ``average``: the learners' answers (:attr:`Method.candidates`) are exponential moving averages of their
    iterates with this decay (bias-corrected: the mean of the iterates so far while few; in the box coordinates
    when ``projected``, so an average stays inside the box) instead of the last iterates: with few envs per
    gradient and a constant learning rate the iterates jitter around the minimum and their average lies closer
    to it (Polyak-Ruppert averaging); the descent itself is unchanged. After a decaying schedule the last
    iterates may be better (measured: experiments/README_tuning.md, session 17).
    """
    k = int(k)
    if k < 1:
        raise ValueError("k must be >= 1")
    scales = jnp.ones(k) if lr_scales is None else jnp.asarray(lr_scales, float)
    if scales.shape != (k,):
        raise ValueError(f"lr_scales needs {k} values, got {scales.shape}")
    if average is not None and not 0.0 < float(average) < 1.0:
        raise ValueError(f"average must be a decay in (0, 1) or None, got {average}")
    opt = _chain(optimizer, clip_norm)

    def one(g, s, x, scale):
        updates, s = opt.update(_clean(g), s, x)
        return optax.apply_updates(x, jax.tree_util.tree_map(lambda u: scale * u, updates)), s

    step = jax.jit(jax.vmap(one))
    mask_of = _mask_cache(projected)

    def init(problem, x0, key):
        x0 = jnp.asarray(x0, jnp.result_type(float))
        noise = jax.random.normal(key, (k,) + x0.shape, x0.dtype).at[0].set(0.0)
        xs = x0[None] + init_spread * noise
        if not projected:
            return _with_average(dict(x=xs, opt=jax.vmap(opt.init)(xs)), xs)
        zs = _to_box(xs, mask_of(problem))
        return _with_average(dict(x=_from_box(zs, mask_of(problem)), z=zs, opt=jax.vmap(opt.init)(zs)), zs)

    def _with_average(state, u):
        if average is not None:  # EMA of the descent coordinates (z when projected), its weight for the bias
            state.update(avg=jnp.zeros_like(u), avg_w=jnp.zeros((), u.dtype))
        return state

    def _averaged(old, new, problem):
        if average is None:
            return new
        u = new["z"] if projected else new["x"]
        new["avg"] = average * old["avg"] + (1.0 - average) * u
        new["avg_w"] = average * old["avg_w"] + (1.0 - average)
        m = new["avg"] / new["avg_w"]
        new["avg_x"] = _from_box(m, mask_of(problem)) if projected else m
        return new

    def update(problem, state, key):
        st = problem.draw_many(key, k, batch_size)
        (losses, terms), grads = problem.objective.many_value_and_grad(state["x"], st)
        sc = scales.astype(state["x"].dtype)
        if projected:
            new = dict(zip(("x", "z", "opt"), _projected_step(step, grads, state["opt"], state["z"], mask_of(problem), sc)))
        else:
            new = dict(zip(("x", "opt"), step(grads, state["opt"], state["x"], sc)))
        new = _averaged(state, new, problem)
        losses = np.asarray(losses, float)
        best = float(np.nanmin(losses)) if np.any(np.isfinite(losses)) else float("nan")
        return new, dict(loss=best, losses=losses.tolist(),
                                      env_steps=k * problem.gradient_env_steps(st.time.shape[1]),
                                      grad_norm=np.linalg.norm(np.asarray(grads), axis=-1).tolist())

    return Method(name, init, update, lambda p: k * p.gradient_env_steps(batch_size or p.batch_size),
                  lambda s: s.get("avg_x", s["x"]))
