"""Gradient-based tuning of impedance gains through differentiable MJX rollouts, with optax.

>>> import optax, jax
>>> from impedax import robots, tuning
>>> from impedax.sim import Reach
>>> env = tuning.make_env(robots.load("panda"), task=Reach())             # MJX, reverse-differentiable
>>> space = tuning.gains_space()                                         # Gains.default(), log-bounded
>>> obj = tuning.Objective(env, space, tuning.tracking_loss(), n_steps=300, truncate=50, checkpoint=True)
>>> states = env.reset(jax.random.PRNGKey(0), 256)                       # randomized envs
>>> res = tuning.tune(obj, states, optax.adam(0.05), n_iters=50, patience=10, out_dir="out")
>>> tuning.save_gains("gains.json", res.params); gains = tuning.load_gains("gains.json")

One driver for every method (optax-like ``init``/``update`` pairs; budget in env-steps, time limit, early
stopping on a validation batch, per-iteration env-steps and wall-clock)::

>>> prob = tuning.Problem(obj, batch_size=32)                             # fresh randomized envs each iteration
>>> val = env.reset(jax.random.PRNGKey(1), 256)
>>> r = tuning.run(tuning.methods.gradient(optax.adam(0.2)), prob, budget_env_steps=1e6, validation=val)
>>> r = tuning.run(tuning.methods.many(8, optax.adam(0.2), lr_scales=[0.25, 0.5, 1, 2] * 2), prob, ...)
>>> r = tuning.run(tuning.blackbox.cmaes(16), prob, budget_env_steps=1e7, validation=val)

Modules: :mod:`~impedax.tuning.params` (parameter spaces and transforms), :mod:`~impedax.tuning.losses`
(loss terms), :mod:`~impedax.tuning.objective` (differentiable rollouts), :mod:`~impedax.tuning.loop`
(:func:`tune`, plain gradient descent on the driver), :mod:`~impedax.tuning.problem`, :mod:`~impedax.tuning.methods`
(gradient methods), :mod:`~impedax.tuning.smoothing` (descent on a randomized-smoothing objective),
:mod:`~impedax.tuning.blackbox` (CMA-ES, Sep-CMA-ES, SNES, random search, BO),
:mod:`~impedax.tuning.driver` (:func:`run`), :mod:`~impedax.tuning.io` (JSON in/out, back into ``Command``/``ControllerConfig``).
"""

from impedax.tuning import blackbox, methods, smoothing
from impedax.tuning.driver import RunResult, run
from impedax.tuning.io import POLICIES, apply_to_command, apply_to_config, load_gains, load_policy, save_gains
from impedax.tuning.losses import (RECORDS, TERMS, Loss, LossContext, tracking_loss, wiping_loss,
                                   with_continuous_force)
from impedax.tuning.loop import TuneResult, tune
from impedax.tuning.objective import FilterEnv, Objective, WithFilters, check_differentiable, make_env
from impedax.tuning.params import (POLICY_SPACES, Bounded, Fixed, Free, LogScale, Softplus, Space, Transform, gains_space,
                                   per_element, policy_space, residual_mlp_space, schedule_space)
from impedax.tuning.problem import Problem

#: Method constructors by name (``impedax tune --method``).
METHODS = dict(adam=methods.gradient, many=methods.many, cmaes=blackbox.cmaes, sep_cmaes=blackbox.sep_cmaes,
               snes=blackbox.snes, smoothed=smoothing.smoothed, random=blackbox.random_search, bo=blackbox.bo)

__all__ = [
    "Space", "Transform", "LogScale", "Softplus", "Bounded", "Free", "Fixed", "per_element", "gains_space", "schedule_space",
    "residual_mlp_space", "policy_space", "POLICY_SPACES",
    "Loss", "LossContext", "TERMS", "RECORDS", "tracking_loss", "wiping_loss", "with_continuous_force",
    "Objective", "FilterEnv", "WithFilters", "make_env", "check_differentiable",
    "tune", "TuneResult", "Problem", "run", "RunResult", "methods", "blackbox", "smoothing", "METHODS", "save_gains", "load_gains", "load_policy", "POLICIES", "apply_to_command", "apply_to_config",
]
