"""Black-box tuning methods behind the same :class:`~impedax.tuning.methods.Method` interface as the
gradient methods (run by :func:`impedax.tuning.driver.run`).

- :func:`cmaes`: evosax CMA-ES (full covariance: d^2 state, for tens of parameters).
- :func:`sep_cmaes`: evosax Sep-CMA-ES (diagonal covariance: scales to thousands of parameters); :func:`snes`
  the separable natural ES of evosax.
- :func:`random_search`: uniform candidates in the box ``[-box, box]^d`` of the unconstrained parameters.
- :func:`bo`: Bayesian optimisation (``bayesian-optimization``: a Gaussian process + acquisition), one
  candidate per update, sequential.

Population methods evaluate their P candidates in one batched rollout of P x B envs, all candidates on the
same env batch (common random numbers); with ``problem.fresh`` every generation draws new envs. The
search runs on the flat unconstrained vector ``x``; ``box`` bounds it (sigmoid(+-6) spans 0.25 %..99.75 %
of a bounded parameter's range).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from impedax.tuning.methods import Method


def _require(module: str, package: str):
    """Import ``module`` or say which package (the ``experiments`` extra) provides it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"this tuning method needs {package}: pip install 'impedax[experiments]'") from e


def _finite(losses):
    return np.where(np.isfinite(losses), losses, np.inf)


def _evosax(cls_name: str, popsize: int, sigma: float, box: float, name: str) -> Method:
    algorithms = _require("evosax.algorithms", "evosax")
    cls = getattr(algorithms, cls_name)
    P = int(popsize)
    cache = {}

    def es_for(d):
        if d not in cache:
            es = cls(population_size=P, solution=jnp.zeros(d))
            params = es.default_params.replace(std_init=jnp.asarray(float(sigma)))
            cache[d] = (es, params, jax.jit(es.ask), jax.jit(es.tell))
        return cache[d]

    def init(problem, x0, key):
        es, params, _, _ = es_for(problem.dim)
        x0 = jnp.asarray(x0, jnp.float32)
        return dict(es=es.init(key, x0, params), best_x=np.asarray(x0, float), best_loss=math.inf)

    def update(problem, state, key):
        es, params, ask, tell = es_for(problem.dim)
        k1, k2, k3 = jax.random.split(key, 3)
        x, es_state = ask(k1, state["es"], params)
        x = jnp.clip(x, -box, box)
        st = problem.draw(k3)
        losses, _ = problem.objective.population(jnp.asarray(x, jnp.result_type(float)), st)
        losses = np.asarray(losses, float)
        fit = jnp.asarray(np.where(np.isfinite(losses), losses, 1e9), jnp.float32)
        es_state, _ = tell(k2, x, fit, es_state, params)
        i = int(np.argmin(_finite(losses)))
        new = dict(es=es_state, best_x=state["best_x"], best_loss=state["best_loss"])
        if losses[i] < state["best_loss"]:
            new.update(best_x=np.asarray(x[i], float), best_loss=float(losses[i]))
        return new, dict(loss=float(losses[i]), env_steps=P * problem.env_steps(st.time.shape[0]))

    def candidates(state):
        # the search distribution's mean (with fresh envs the best single candidate is a noisy pick)
        return jnp.asarray(state["es"].mean, jnp.result_type(float))[None]

    return Method(name, init, update, lambda p: P * p.env_steps(p.batch_size), candidates)


def cmaes(popsize: int = 16, sigma: float = 1.0, box: float = 18.0, name: str = "cmaes") -> Method:
    """evosax CMA-ES with ``popsize`` candidates per generation, initial step ``sigma`` (unconstrained units)."""
    return _evosax("CMA_ES", popsize, sigma, box, name)


def sep_cmaes(popsize: int = 16, sigma: float = 1.0, box: float = 18.0, name: str = "sep_cmaes") -> Method:
    """evosax Sep-CMA-ES: diagonal covariance, O(d) per generation (high-dimensional parameters)."""
    return _evosax("Sep_CMA_ES", popsize, sigma, box, name)


def snes(popsize: int = 16, sigma: float = 1.0, box: float = 18.0, name: str = "snes") -> Method:
    """evosax SNES: separable natural evolution strategy (diagonal, O(d))."""
    return _evosax("SNES", popsize, sigma, box, name)


def random_search(popsize: int = 16, box: float = 6.0, name: str = "random") -> Method:
    """``popsize`` uniform candidates in ``[-box, box]^d`` per update; the answer is the best seen."""
    P = int(popsize)

    def init(problem, x0, key):
        return dict(best_x=np.asarray(x0, float), best_loss=math.inf)

    def update(problem, state, key):
        k1, k2 = jax.random.split(key)
        x = jax.random.uniform(k1, (P, problem.dim), jnp.result_type(float), -box, box)
        st = problem.draw(k2)
        losses = np.asarray(problem.objective.population(x, st)[0], float)
        i = int(np.argmin(_finite(losses)))
        new = dict(state)
        if losses[i] < state["best_loss"]:
            new.update(best_x=np.asarray(x[i], float), best_loss=float(losses[i]))
        return new, dict(loss=float(losses[i]), env_steps=P * problem.env_steps(st.time.shape[0]))

    return Method(name, init, update, lambda p: P * p.env_steps(p.batch_size),
                  lambda s: jnp.asarray(s["best_x"], jnp.result_type(float))[None])


def bo(box: float = 6.0, n_init: int = 5, pad_to: int = 0, seed: int = 0, name: str = "bo") -> Method:
    """Bayesian optimisation (``bayesian-optimization``), one candidate per update: first ``x0``, then
    ``n_init - 1`` uniform ones in the box, then the acquisition's suggestions. Its GP costs grow with every
    point (cap the iterations). ``pad_to=P`` evaluates through the population program of P candidates (one
    compile shared with the population methods; the wall-clock then includes P - 1 padded candidates)."""
    def init(problem, x0, key):
        BayesianOptimization = _require("bayes_opt", "bayesian-optimization").BayesianOptimization

        names = [f"x{i:04d}" for i in range(problem.dim)]
        opt = BayesianOptimization(f=None, pbounds={n: (-box, box) for n in names}, random_state=seed, verbose=0,
                                   allow_duplicate_points=True)
        return dict(opt=opt, names=names, i=0, x0=np.clip(np.asarray(x0, float), -box, box),
                    rng=np.random.default_rng(seed), best_x=np.asarray(x0, float), best_loss=math.inf)

    def update(problem, state, key):
        i, names = state["i"], state["names"]
        if i == 0:
            x = state["x0"]
        elif i < n_init:
            x = state["rng"].uniform(-box, box, problem.dim)
        else:
            s = state["opt"].suggest()
            x = np.asarray([s[n] for n in names])
        st = problem.draw(key)
        xj = jnp.asarray(x, jnp.result_type(float))
        if pad_to:
            loss = float(problem.objective.population(jnp.broadcast_to(xj, (int(pad_to), problem.dim)), st)[0][0])
        else:
            loss = float(problem.objective.value(problem.space.unravel(xj), st)[0])
        state["opt"].register(dict(zip(names, x)), -loss if math.isfinite(loss) else -1e9)
        new = dict(state, i=i + 1)
        if loss < state["best_loss"]:
            new.update(best_x=np.asarray(x, float), best_loss=loss)
        return new, dict(loss=loss, env_steps=problem.env_steps(st.time.shape[0]))

    return Method(name, init, update, lambda p: p.env_steps(p.batch_size),
                  lambda s: jnp.asarray(s["best_x"], jnp.result_type(float))[None], pure=False)
