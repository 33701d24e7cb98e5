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

``alpha="auto"`` chooses the weight every iteration from the same rollouts. With ``v1`` and ``v0`` the variances
of the two estimates (the spread of the K pairs' estimates, divided by K) and ``b2`` the squared bias of the
first-order one (``g0`` is unbiased for ``L_sigma``), ``alpha = v0 / (v0 + v1 + b2)`` minimises the expected squared
error of the combination (the two treated as independent). Noise averages out over the optimizer's memory, bias
does not, so the three are measured as that memory sees them: exponential moving averages (decay
``alpha_memory``, Adam's beta1 by default, bias-corrected as Adam's moments) of ``d = g1 - g0`` and of the two
variances, the variances scaled by the EMA's variance factor ``c`` (with ``projected``, ``g1`` here is the
derivative of the clipped points, 0 along a clipped element, as ``g0`` sees them), and
``b2 = max(|EMA(d)|^2 - c (v0 + v1), 0)``: ``alpha = c v0 / (c (v0 + v1) + b2)``. Smooth loss: ``g1`` agrees with ``g0`` within their noise, ``alpha -> 1``;
derivatives that miss the jumps: the disagreement persists, ``b2`` grows and ``alpha -> 0``. Needs ``pairs >= 2``
and the reverse pass.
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
def _samples(losses, grads_theta, ys, eps, sigma, mask):
    """``(g, z)``: the (2K, n) derivatives at the perturbed points in the y coordinates and the (K, n) pairs'
    finite-difference estimates (a non-finite pair contributes 0)."""
    k = eps.shape[0]
    g = jax.vmap(_grad_in_box, in_axes=(0, 0, None))(grads_theta, ys, mask)
    diff = (losses[:k] - losses[k:]) / (2.0 * sigma)
    return g, jnp.where(jnp.isfinite(diff), diff, 0.0)[:, None] * eps


@jax.jit
def _means(g, z):
    """``(g1, g0)``: first- and zeroth-order estimates of grad L_sigma (a non-finite derivative element: 0)."""
    g1 = jnp.mean(g, 0)
    return jnp.where(jnp.isfinite(g1), g1, 0.0), jnp.mean(z, 0)


def _estimates(losses, grads_theta, ys, eps, sigma, mask):
    """``(g1, g0)``: first- and zeroth-order estimates of grad L_sigma in the y coordinates."""
    return _means(*_samples(losses, grads_theta, ys, eps, sigma, mask))


@jax.jit
def _pair_stats(g, z, ys, mask):
    """``(d, v1, v0)``: the pairs' mean disagreement g1 - g0 and the variances of the two means (module docstring)."""
    k = z.shape[0]
    # the derivative of the clipped point y_i = clip(y +- sigma eps) along y: 0 where the box clipped it (what g0 sees)
    g = jnp.where(jnp.isfinite(g) & ~(mask & (jnp.abs(ys) >= 2.0)), g, 0.0)
    g1k = 0.5 * (g[:k] + g[k:])  # one first-order sample per pair (the antithetic points are not independent)
    v1 = jnp.sum(jnp.var(g1k, 0, ddof=1)) / k  # variance of the mean of K samples, summed over coordinates
    v0 = jnp.sum(jnp.var(z, 0, ddof=1)) / k
    return jnp.mean(g1k, 0) - jnp.mean(z, 0), v1, v0


@jax.jit
def _auto_alpha(mem, d, v1, v0, beta):
    """One EMA update of (d, v1, v0) and the weight ``alpha = c v0 / (c (v0 + v1) + b2)`` (module docstring)."""
    t = mem["t"] + 1
    ema = {k: beta * mem[k] + (1.0 - beta) * x for k, x in (("d", d), ("v1", v1), ("v0", v0))}
    corr = 1.0 - beta ** t  # Adam's bias correction of a zero-initialised EMA
    dh, v1h, v0h = ema["d"] / corr, ema["v1"] / corr, ema["v0"] / corr
    c = (1.0 - beta) * (1.0 - beta ** (2 * t)) / ((1.0 + beta) * corr * corr)  # Var(EMA) / Var(sample); 1 at t = 1
    b2 = jnp.maximum(jnp.sum(dh * dh) - c * (v0h + v1h), 0.0)
    den = c * (v0h + v1h) + b2
    alpha = jnp.where(den > 0, c * v0h / jnp.where(den > 0, den, 1.0), 1.0)
    alpha = jnp.where(jnp.isfinite(alpha), alpha, 0.0)
    return dict(ema, t=t), alpha, b2


def _cos(a, b):
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    return float(np.dot(a, b) / (na * nb)) if na > 0 and nb > 0 else float("nan")


def smoothed(optimizer: Optional[optax.GradientTransformation] = None, pairs: int = 4, sigma: Schedule = 0.3,
             alpha: Union[float, str] = 0.5, clip_norm: Optional[float] = 1.0, batch_size: Optional[int] = None,
             name: str = "smoothed", projected: bool = False, alpha_memory: float = 0.9) -> Method:
    """Descent on the Gaussian smoothing of the loss with the alpha-order gradient estimate (module docstring).

    Args:
      optimizer: any optax optimizer (default Adam 0.1), in the y coordinates.
      pairs: K antithetic perturbation pairs per iteration (2K rollouts of ``batch_size`` envs, one env batch).
      sigma: the smoothing scale in y units (unconstrained units; box units [-2, 2] for the bounded elements
        with ``projected``), or a schedule ``iteration -> sigma`` (e.g. ``optax.linear_schedule``) to anneal it.
      alpha: weight of the first-order estimate in [0, 1] (1: the simulation's derivatives averaged over the
        perturbations; 0: the loss values only, no reverse pass), or ``"auto"``: chosen every iteration from the
        two estimates' spread and persistent disagreement (module docstring; needs ``pairs >= 2``).
      clip_norm: global-norm clip of the combined estimate (None: off).
      batch_size: envs per rollout (default the problem's B); one iteration simulates 2K x that many envs.
      projected: the bounded elements in box coordinates, clipped to the box (see ``methods.gradient``).
      alpha_memory: ``alpha="auto"``: the decay of its moving averages in [0, 1) (0: this iteration alone).

    ``info`` per iteration: ``loss`` (mean over the 2K perturbed rollouts: an estimate of L_sigma),
    ``env_steps``, ``grad_norm`` (of the combined estimate), ``fo_norm``, ``zo_norm``, ``cos_fo_zo`` and ``alpha``
    (with ``"auto"`` also ``fo_var``, ``zo_var`` and ``fo_bias2``: this iteration's v1 and v0, and b2).
    """
    pairs = int(pairs)
    if pairs < 1:
        raise ValueError("pairs must be >= 1")
    auto = isinstance(alpha, str)
    if auto:
        if alpha != "auto":
            raise ValueError(f"alpha must be a number in [0, 1] or 'auto', got {alpha!r}")
        if pairs < 2:
            raise ValueError("alpha='auto' needs pairs >= 2 (the spread of the pairs' estimates)")
        if not 0.0 <= float(alpha_memory) < 1.0:
            raise ValueError(f"alpha_memory must be in [0, 1), got {alpha_memory}")
    else:
        alpha = float(alpha)
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    reverse = auto or alpha > 0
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
        st = dict(x=_from_box(y, m), y=y, opt=opt.init(y), it=0)
        if auto:
            zero = jnp.zeros((), y.dtype)
            st["mem"] = dict(d=jnp.zeros_like(y), v1=zero, v0=zero, t=jnp.zeros((), jnp.int32))
        return st

    def _rollout_steps(problem, n):
        return problem.gradient_env_steps(n) if reverse else problem.env_steps(n)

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
        if reverse:
            (losses, terms), grads = obj.population_value_and_grad(thetas, st)
        else:
            losses, terms = obj.population(thetas, st)
            grads = jnp.zeros_like(thetas)
        sj = jnp.asarray(s, y.dtype)
        g_all, z_all = _samples(losses, grads, ys, eps, sj, m)
        g1, g0 = _means(g_all, z_all)
        extra, new = {}, {}
        if auto:
            d, v1, v0 = _pair_stats(g_all, z_all, ys, m)
            new["mem"], a, b2 = _auto_alpha(state["mem"], d, v1, v0, jnp.asarray(alpha_memory, y.dtype))
            extra = dict(fo_var=float(v1), zo_var=float(v0), fo_bias2=float(b2))
        else:
            a = alpha
        g = a * g1 + (1.0 - a) * g0
        y, opt_state = step(g, state["opt"], y)
        y = _project(y, m)
        g1n, g0n = np.asarray(g1, float), np.asarray(g0, float)
        losses = np.asarray(losses, float)
        info = dict(loss=float(np.nanmean(losses)) if np.any(np.isfinite(losses)) else float("nan"),
                    env_steps=2 * pairs * _rollout_steps(problem, st.time.shape[0]),
                    grad_norm=float(np.linalg.norm(np.asarray(g, float))), fo_norm=float(np.linalg.norm(g1n)),
                    zo_norm=float(np.linalg.norm(g0n)), cos_fo_zo=_cos(g1n, g0n), sigma=s, alpha=float(a), **extra,
                    terms={k: float(np.nanmean(np.asarray(v, float))) for k, v in terms.items()})
        return dict(x=_from_box(y, m), y=y, opt=opt_state, it=state["it"] + 1, **new), info

    return Method(name, init, update, cost, lambda s: s["x"][None])
