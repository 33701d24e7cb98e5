"""The tuning objective: a differentiable batched MJX rollout of the closed loop, scored by a :class:`Loss`.

``Objective(env, space, loss, n_steps)`` maps the unconstrained parameters ``theta`` of a :class:`Space` to
the mean loss over a batch of envs (a :class:`impedax.sim.SimState` from ``env.reset(key, B)``):

- :meth:`Objective.value_and_grad`: reverse mode through ``lax.scan`` over control steps (for gradient
  descent); truncated backpropagation with ``truncate=k`` (``stop_gradient`` on the carried simulation
  state every k steps: the gradient keeps the within-window effect of the parameters), ``checkpoint=True``
  rematerialises each step (``jax.checkpoint``) so memory does not grow with the horizon; with
  ``parallel=True`` the truncation windows run side by side (:func:`impedax.sim.windows.rollout_windows`:
  the same values and gradient, a reverse pass ``truncate`` steps long instead of ``n_steps``).
- :meth:`Objective.value`: the forward rollout only (for black-box methods).
- :meth:`Objective.population`: the forward rollout of P candidate parameter vectors at once, every
  candidate on the same env batch (``vmap`` over candidates: one program of P x B envs).
- :meth:`Objective.population_value_and_grad`: value and gradient of P parameter vectors on one env batch.
- :meth:`Objective.many_value_and_grad`: K independent gradients (K learners, each on its own env batch)
  in one program (``vmap`` over learners).

Differentiable physics needs an :class:`impedax.sim.Env` with ``backend="mjx"``, ``impl="jax"`` and
``solver_iterations=1``: MJX runs its constraint solver in a ``while_loop`` (not reverse-differentiable)
unless exactly one iteration is requested; the line search is a fixed-length scan. :func:`make_env` builds
such an env. Each method is compiled once per input structure; :attr:`Objective.compile_s` holds the
compile times [s].
"""

from __future__ import annotations

import time
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

import impedax as ix
from impedax import codegen
from impedax._struct import pytree_dataclass
from impedax.filters import FilterParams
from impedax.sim import Env, impedance_policy, rollout, windows
from impedax.tuning.losses import Loss, LossContext
from impedax.tuning.params import Space

Array = Any


@pytree_dataclass
class WithFilters:
    """Parameters of a :class:`FilterEnv`: the policy's own parameters plus traced filter parameters."""

    policy: Any
    filters: FilterParams


class FilterEnv(Env):
    """An :class:`impedax.sim.Env` whose controller filter parameters can be tuned.

    With ``params`` a :class:`WithFilters`, the policy gets ``params.policy`` and :func:`impedax.step` gets
    ``filters=params.filters`` (each in (0, 1]; use ``Bounded`` transforms); any other ``params`` behave
    as in :class:`Env`. Same constructor as :class:`Env`.
    """

    def control(self, cstate, meas, task_state, t, params, key, contact_force, policy):
        if not isinstance(params, WithFilters):
            return super().control(cstate, meas, task_state, t, params, key, contact_force, policy)
        return super().control(cstate, meas, task_state, t, params.policy, key, contact_force, policy,
                               filters=params.filters)


def make_env(robot, task=None, controller: Optional[ix.ControllerConfig] = None, tune_filters: bool = False,
             ls_iterations: int = 4, dynamics_grad: str = "mjx", solver_iterations: Optional[int] = None,
             **kwargs) -> Env:
    """An MJX env that reverse-mode can pass through: ``impl="jax"``, a fixed-length line search of
    ``ls_iterations``. ``tune_filters``: a :class:`FilterEnv`. ``dynamics_grad`` (``MJXBackend.dynamics_grad``):
    ``"mjx"`` (MJX's own derivatives: one solver iteration, as MJX's multi-iteration solver is a
    ``while_loop``), ``"tree"`` (MJX's values with the derivatives of :mod:`impedax.tree`'s smooth dynamics,
    constraint forces held: a smaller reverse program; free space only, :mod:`impedax.sim.tree_grad`) or
    ``"tree_constraints"`` (also the constraint solve's derivatives on its active set: contacts,
    :mod:`impedax.sim.constraint_grad`). With the tree's derivatives MJX's solver is not differentiated, so
    ``solver_iterations`` may be more than 1 (default 1 for every choice)."""
    from impedax.sim.mjx_backend import check_dynamics_grad

    check_dynamics_grad(dynamics_grad)
    iterations = 1 if solver_iterations is None else int(solver_iterations)
    if dynamics_grad == "mjx" and iterations != 1:
        raise ValueError("dynamics_grad='mjx' needs solver_iterations=1 (MJX's multi-iteration solver is a "
                         "while_loop, which reverse mode cannot differentiate)")
    cls = FilterEnv if tune_filters else Env
    env = cls(robot, controller=controller, task=task, backend="mjx", impl="jax", solver_iterations=iterations,
              ls_iterations=ls_iterations, **kwargs)
    env.engine.set_dynamics_grad(dynamics_grad)  # refused now, not when traced
    return env


def check_differentiable(env: Env):
    """Raise ``ValueError`` if ``env`` cannot be differentiated in reverse mode."""
    if not env.engine.traceable:
        raise ValueError("gradients need backend='mjx' (the C engine is not differentiable)")
    if env.impl != "jax":
        raise ValueError(f"gradients need MJX impl='jax', got {env.impl!r}")
    if env.model.opt.iterations != 1 and getattr(env.engine, "dynamics_grad", "mjx") == "mjx":
        raise ValueError("gradients need solver_iterations=1 (MJX's multi-iteration solver is a while_loop, "
                         "which reverse mode cannot differentiate); build the env with impedax.tuning.make_env")


def _signature(args):
    leaves, tree = jax.tree_util.tree_flatten(args)
    return tree, tuple((np.shape(x), str(jnp.result_type(x))) for x in leaves)


class Objective:
    """Mean rollout loss of parameters ``theta`` over a batch of envs.

    Args:
      env: an :class:`impedax.sim.Env` with ``backend="mjx"`` (see :func:`make_env` for gradients).
      space: the :class:`Space` of tunable parameters (``space.constrain(theta)`` is passed to ``policy``).
      loss: a :class:`Loss`.
      n_steps: control steps per rollout (the horizon).
      policy: ``(observation, params, key) -> Command`` (default :func:`impedax.sim.impedance_policy`).
      truncate: truncated backpropagation every ``truncate`` steps (``None``: full backpropagation).
      checkpoint: rematerialise each step in the backward pass (bounded memory, ~1.3-2x compute).
      parallel: with ``truncate``: the windows side by side, stacked on the env batch (time-parallel
        truncated backpropagation, :mod:`impedax.sim.windows`); one rollout then simulates 2 x B x T
        env-steps (:meth:`gradient_env_steps`).
      cut_at_contact: cut an env's gradient history after each control step in which its contact was made or
        lost (``rollout(cut_at_contact=True)``, a diagnostic; the values are unchanged). Not with ``parallel``.
      context: keyword overrides of :class:`LossContext` (e.g. ``position_scale``).

    All methods take ``(theta, state)`` with ``state`` from ``env.reset(key, B)``; the loss is the mean over
    the B envs (and arms). They return ``(loss, terms)`` with ``terms`` the env-mean of each loss term.
    """

    #: windows side by side / the cut at contact events in the gradient programs (set by ``__init__``; the class
    #: defaults serve subclasses that build their own state)
    parallel = False
    cut_at_contact = False

    def __init__(self, env: Env, space: Space, loss: Loss, n_steps: int, policy=impedance_policy,
                 truncate: Optional[int] = None, checkpoint: bool = False, parallel: bool = False,
                 cut_at_contact: bool = False, **context):
        if not env.engine.traceable:
            raise ValueError("Objective needs an MJX env (backend='mjx')")
        if int(n_steps) < 1:
            raise ValueError("n_steps must be >= 1")
        if truncate is not None and int(truncate) < 1:
            raise ValueError("truncate must be a positive number of steps or None")
        self.env, self.space, self.loss, self.policy = env, space, loss, policy
        self.n_steps = int(n_steps)
        self.truncate = None if truncate is None else int(truncate)
        self.parallel = bool(parallel)
        if self.parallel:
            if self.truncate is None:
                raise ValueError("parallel=True runs the truncation windows side by side: give truncate=W")
            windows.check_window(self.n_steps, self.truncate)
        self.cut_at_contact = bool(cut_at_contact)
        if self.cut_at_contact and self.parallel:
            raise ValueError("cut_at_contact runs one rollout; it does not combine with parallel windows")
        # True/False, or a remat option of impedax.sim.rollout ('step', 'dots', 'solver', 'every:K')
        self.checkpoint = checkpoint if isinstance(checkpoint, str) else bool(checkpoint)
        self.context = dict(context)
        self.compile_s = {}
        self._compiled = {}

    # ------------------------------------------------------------------------------------ pure functions

    def rollout_loss(self, theta, state):
        """Pure (traceable) ``(loss, terms)`` of one parameter set on the env batch ``state``."""
        return self._loss(theta, state, windowed=False)

    def gradient_loss(self, theta, state):
        """:meth:`rollout_loss` as the gradient programs compute it: the same value; with ``parallel`` the
        truncation windows side by side (what :meth:`value_and_grad` differentiates), with ``cut_at_contact``
        the rollout cut at contact events; otherwise :meth:`rollout_loss` itself (which subclasses may override)."""
        if self.parallel:
            return self._loss(theta, state, windowed=True)
        if self.cut_at_contact:  # the gradient programs only: the forward ones need no cut
            return self._loss(theta, state, windowed=False, cut=True)
        return self.rollout_loss(theta, state)

    def _loss(self, theta, state, windowed, cut=False):
        params = self.space.constrain(theta)
        if windowed:
            _, traj = windows.rollout_windows(self.env, state, self.policy, params, self.n_steps, self.truncate,
                                              record=self.loss.records, checkpoint=self.checkpoint, jit=False)
        else:
            _, traj, _ = rollout(self.env, state, self.policy, params, self.n_steps, record=self.loss.records,
                                 metrics=False, truncate=self.truncate, checkpoint=self.checkpoint, jit=False,
                                 cut_at_contact=cut)
        ctx = LossContext.of(self.env, state, **self.context)
        total, terms = self.loss(traj, ctx)
        return total, {k: jnp.mean(v) for k, v in terms.items()}

    def _population_loss(self, vecs, state):
        thetas = jax.vmap(self.space.unravel)(vecs)
        return jax.vmap(self.rollout_loss, in_axes=(0, None))(thetas, state)

    def _population_value_and_grad(self, vecs, state):
        def one(vec):
            return jax.value_and_grad(lambda v: self.gradient_loss(self.space.unravel(v), state), has_aux=True)(vec)
        return jax.vmap(one)(vecs)

    def _many_value_and_grad(self, vecs, states):
        def one(vec, st):
            return jax.value_and_grad(lambda v: self.gradient_loss(self.space.unravel(v), st), has_aux=True)(vec)
        return jax.vmap(one)(vecs, states)

    # ------------------------------------------------------------------------------------ compiled calls

    def _get(self, name, fn, *args):
        """The compiled ``fn`` for these argument shapes (compiled on first use; time in ``compile_s``)."""
        key = (name, _signature(args))
        if key not in self._compiled:
            t0 = time.perf_counter()
            self._compiled[key] = codegen.jit(fn).lower(*args).compile()
            self.compile_s[name] = self.compile_s.get(name, 0.0) + time.perf_counter() - t0
        return self._compiled[key]

    def _call(self, name, fn, *args):
        return self._get(name, fn, *args)(*args)

    def value(self, theta, state):
        """Forward rollout: ``(loss, terms)``."""
        return self._call("value", self.rollout_loss, theta, state)

    def value_and_grad(self, theta, state):
        """``((loss, terms), d loss / d theta)`` by reverse mode through the rollout."""
        check_differentiable(self.env)
        return self._call("value_and_grad", jax.value_and_grad(self.gradient_loss, has_aux=True), theta, state)

    def population(self, vecs, state):
        """Forward rollouts of P flat parameter vectors ``vecs`` (P, space.size) on the same env batch:
        ``(losses (P,), terms {name: (P,)})``."""
        return self._call("population", self._population_loss, jnp.asarray(vecs), state)

    def population_value_and_grad(self, vecs, state):
        """Value and gradient of P flat parameter vectors ``vecs`` (P, space.size) on the same env batch, in
        one program: ``((losses (P,), terms {name: (P,)}), grads (P, space.size))`` (for perturbation
        estimates, :func:`impedax.tuning.smoothing.smoothed`)."""
        check_differentiable(self.env)
        return self._call("population_value_and_grad", self._population_value_and_grad, jnp.asarray(vecs), state)

    def many_value_and_grad(self, vecs, states):
        """K independent gradients in one program: ``vecs`` (K, space.size) flat parameters, ``states`` K env
        batches stacked on a leading axis (K, B, ...); returns ``((losses (K,), terms {name: (K,)}), grads
        (K, space.size))`` (``vmap`` of :meth:`value_and_grad` over the K learners)."""
        check_differentiable(self.env)
        return self._call("many_value_and_grad", self._many_value_and_grad, jnp.asarray(vecs), states)

    def compile(self, state, methods=("value_and_grad",), population: Optional[int] = None) -> dict:
        """Compile ``methods`` ahead of time for this state's shapes (``population``: the number of
        candidates P); returns :attr:`compile_s`."""
        theta = self.space.init()
        for m in methods:
            if m == "population":
                if not population:
                    raise ValueError("compile('population') needs the population size")
                vecs = jnp.zeros((int(population), self.space.size), jnp.result_type(float))
                self._get("population", self._population_loss, vecs, state)
            elif m == "value":
                self._get("value", self.rollout_loss, theta, state)
            elif m == "value_and_grad":
                check_differentiable(self.env)
                self._get("value_and_grad", jax.value_and_grad(self.gradient_loss, has_aux=True), theta, state)
            else:
                raise ValueError(f"unknown method {m!r}")
        return dict(self.compile_s)

    @staticmethod
    def env_steps(state, n_steps) -> int:
        """Simulated env-steps of one rollout of ``state``'s batch: B x n_steps."""
        return int(state.time.shape[0]) * int(n_steps)

    def gradient_env_steps(self, n_envs: int) -> int:
        """Simulated env-steps of one gradient of ``n_envs`` envs: B x T, twice that with ``parallel`` (the
        gradient-free pass that finds the windows' start states, then the windows)."""
        return int(n_envs) * self.n_steps * (2 if self.parallel else 1)
