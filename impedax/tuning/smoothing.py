"""Gradient descent on a randomized-smoothing objective: for losses that are not smooth at the scale of a step.

In contact the rollout loss, seen as a function of the gains on a fixed env batch, is piecewise smooth: contact
made or lost, saturation and the rate limiter make jumps that no derivative of the simulation sees (the
exact derivative along a gain can be ~0 where the loss still falls over a larger step,
``experiments/wipe_gradient_bias.py``). :func:`smoothed` descends the Gaussian smoothing of the loss,

    L_sigma(y) = E_eps[ L(y + sigma eps) ],   eps ~ N(0, I),

in the optimizer's coordinates ``y`` (the unconstrained parameters; with ``projected`` the box coordinate of
the bounded ones, as :func:`impedax.tuning.methods.gradient`), with two estimates of its gradient from the
same ``2 K`` perturbed rollouts (``K`` antithetic pairs ``y +- sigma eps_k``, every one on the same env batch
so that their differences measure the parameters, not the envs):

- first order (the simulation's derivatives at the perturbed points): ``g1 = mean_i grad L(y_i)``;
- zeroth order (the loss values only): ``g0 = mean_k (L(y + sigma eps_k) - L(y - sigma eps_k)) / (2 sigma) eps_k``,

and steps along ``alpha g1 + (1 - alpha) g0`` (the alpha-order estimate of Suh et al., "Do differentiable
simulators give better policy gradients?", ICML 2022). ``g1`` has low variance but misses the jumps (biased
where the loss is discontinuous); ``g0`` is unbiased for ``L_sigma`` but its variance grows with the
dimension. The cosine between the two is recorded every iteration (``cos_fo_zo``): a direct measurement of
how far the simulation's derivatives are from the smoothed loss's slope along the way. ``alpha = 0`` needs no
reverse pass (forward rollouts only, :meth:`Objective.population`): an evolution strategy with the
optimizer's steps, reported as a black-box method.
"""

from __future__ import annotations

from typing import Callable, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np
import optax

from impedax.tuning.methods import (Method, _apply, _chain, _from_box, _grad_in_box, _mask_cache, _project,
                                    _to_box)

Schedule = Union[float, Callable[[int], float]]


def _value_at(s: Schedule, i: int) -> float:
    return float(s(i)) if callable(s) else float(s)


@jax.jit
def _perturb(y, eps, sigma, mask):
    """The 2K antithetic points ``y +- sigma eps_k`` (box elements clipped to the box) and their thetas."""
    ys = jnp.concatenate([y[None] + sigma * eps, y[None] - sigma * eps], 0)
    ys = _project(ys, mask)
    return ys, _from_box(ys, mask)


@jax.jit
def _estimates(losses, grads_theta, ys, eps, sigma, mask):
    """``(g1, g0)``: first- and zeroth-order estimates of grad L_sigma in the y coordinates."""
    k = eps.shape[0]
    g1 = jnp.mean(jax.vmap(_grad_in_box, in_axes=(0, 0, None))(grads_theta, ys, mask), 0)
    g1 = jnp.where(jnp.isfinite(g1), g1, 0.0)
    diff = (losses[:k] - losses[k:]) / (2.0 * sigma)
    diff = jnp.where(jnp.isfinite(diff), diff, 0.0)  # a non-finite pair contributes nothing
    g0 = jnp.mean(diff[:, None] * eps, 0)
    return g1, g0


def _cos(a, b):
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    return float(np.dot(a, b) / (na * nb)) if na > 0 and nb > 0 else float("nan")


def smoothed(optimizer: Optional[optax.GradientTransformation] = None, pairs: int = 4, sigma: Schedule = 0.3,
             alpha: float = 0.5, clip_norm: Optional[float] = 1.0, batch_size: Optional[int] = None,
             name: str = "smoothed", projected: bool = False) -> Method:
    """Descent on the Gaussian smoothing of the loss with the alpha-order gradient estimate (module docstring).

    Args:
      optimizer: any optax optimizer (default Adam 0.1), in the y coordinates.
      pairs: K antithetic perturbation pairs per iteration (2K rollouts of ``batch_size`` envs, one env batch).
      sigma: the smoothing scale in y units (unconstrained units; box units [-2, 2] for the bounded elements
        with ``projected``), or a schedule ``iteration -> sigma`` (e.g. ``optax.linear_schedule``) to anneal it.
      alpha: weight of the first-order estimate in [0, 1] (1: the simulation's derivatives averaged over the
        perturbations; 0: the loss values only, no reverse pass).
      clip_norm: global-norm clip of the combined estimate (None: off).
      batch_size: envs per rollout (default the problem's B); one iteration simulates 2K x that many envs.
      projected: the bounded elements in box coordinates, clipped to the box (see ``methods.gradient``).

    ``info`` per iteration: ``loss`` (mean over the 2K perturbed rollouts: an estimate of L_sigma),
    ``env_steps``, ``grad_norm`` (of the combined estimate), ``fo_norm``, ``zo_norm`` and ``cos_fo_zo``.
    """
    pairs = int(pairs)
    if pairs < 1:
        raise ValueError("pairs must be >= 1")
    alpha = float(alpha)
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if not callable(sigma) and not float(sigma) > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    opt = _chain(optimizer, clip_norm)
    step = jax.jit(lambda g, s, x: _apply(opt, g, s, x))
    mask_of = _mask_cache(projected)

    def _mask(problem):
        return mask_of(problem) if projected else jnp.zeros(problem.space.size, bool)

    def init(problem, x0, key):
        x = jnp.asarray(x0, jnp.result_type(float))
        m = _mask(problem)
        y = _to_box(x, m)
        return dict(x=_from_box(y, m), y=y, opt=opt.init(y), it=0)

    def _rollout_steps(problem, n):
        return problem.gradient_env_steps(n) if alpha > 0 else problem.env_steps(n)

    def cost(problem):
        return 2 * pairs * _rollout_steps(problem, batch_size or problem.batch_size)

    def update(problem, state, key):
        obj, m = problem.objective, _mask(problem)
        k_env, k_eps = jax.random.split(key)
        st = problem.draw(k_env, batch_size)
        s = _value_at(sigma, state["it"])
        if not s > 0:
            raise ValueError(f"sigma schedule gave {s} at iteration {state['it']}")
        y = state["y"]
        eps = jax.random.normal(k_eps, (pairs, y.shape[0]), y.dtype)
        ys, thetas = _perturb(y, eps, jnp.asarray(s, y.dtype), m)
        if alpha > 0:
            (losses, terms), grads = obj.population_value_and_grad(thetas, st)
        else:
            losses, terms = obj.population(thetas, st)
            grads = jnp.zeros_like(thetas)
        g1, g0 = _estimates(losses, grads, ys, eps, jnp.asarray(s, y.dtype), m)
        g = alpha * g1 + (1.0 - alpha) * g0
        y, opt_state = step(g, state["opt"], y)
        y = _project(y, m)
        g1n, g0n = np.asarray(g1, float), np.asarray(g0, float)
        losses = np.asarray(losses, float)
        info = dict(loss=float(np.nanmean(losses)) if np.any(np.isfinite(losses)) else float("nan"),
                    env_steps=2 * pairs * _rollout_steps(problem, st.time.shape[0]),
                    grad_norm=float(np.linalg.norm(np.asarray(g, float))), fo_norm=float(np.linalg.norm(g1n)),
                    zo_norm=float(np.linalg.norm(g0n)), cos_fo_zo=_cos(g1n, g0n), sigma=s,
                    terms={k: float(np.nanmean(np.asarray(v, float))) for k, v in terms.items()})
        return dict(x=_from_box(y, m), y=y, opt=opt_state, it=state["it"] + 1), info

    return Method(name, init, update, cost, lambda s: s["x"][None])
