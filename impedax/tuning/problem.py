"""A tuning problem: an :class:`Objective` and where its env batches come from.

Every tuning method of :mod:`impedax.tuning.methods` and :mod:`impedax.tuning.blackbox` asks the problem for
env batches: with ``fresh=True`` (stochastic tuning) each call draws new randomized envs from a new key, so
a method never fits one fixed batch; with ``fresh=False`` every call returns the same batch (a deterministic
objective). ``batch_size`` is the training batch B of one evaluation, independent of any validation or test
batch. ``variants`` (optional) are per-learner :class:`impedax.sim.Randomization` s (e.g. payload ranges)
for the K learners of :func:`impedax.tuning.methods.many`.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp

from impedax.tuning.objective import Objective


def gradient_env_steps(objective, n_envs: int) -> int:
    """Simulated env-steps of one gradient of ``objective`` over ``n_envs`` envs:
    :meth:`Objective.gradient_env_steps` (2 x B x T with time-parallel windows), or B x T for objectives
    without it (user objectives that only have ``n_steps``)."""
    f = getattr(objective, "gradient_env_steps", None)
    return int(f(n_envs)) if f is not None else int(n_envs) * int(objective.n_steps)


class Problem:
    """An objective, a training batch size and how batches are drawn.

    Args:
      objective: the :class:`Objective` (its env, space, loss and horizon).
      batch_size: training envs B per evaluation.
      fresh: draw new envs (new key) at every call of :meth:`draw`; ``False``: one fixed batch.
      key: the PRNG key of the draws (default ``PRNGKey(0)``).
      variants: optional sequence of :class:`impedax.sim.Randomization`, one per learner of ``many``.
    """

    def __init__(self, objective: Objective, batch_size: int, fresh: bool = True, key=None,
                 variants: Optional[Sequence[Any]] = None):
        if int(batch_size) < 1:
            raise ValueError("batch_size must be >= 1")
        self.objective, self.batch_size, self.fresh = objective, int(batch_size), bool(fresh)
        self.key = jax.random.PRNGKey(0) if key is None else key
        self.variants = None if variants is None else list(variants)
        self._fixed = {}

    @property
    def space(self):
        return self.objective.space

    @property
    def dim(self) -> int:
        return self.objective.space.size

    @property
    def env(self):
        return self.objective.env

    def env_steps(self, n_envs: int) -> int:
        """Simulated env-steps of one rollout of ``n_envs`` envs (n_envs x horizon)."""
        return int(n_envs) * self.objective.n_steps

    def gradient_env_steps(self, n_envs: int) -> int:
        """Simulated env-steps of one gradient of ``n_envs`` envs (:func:`gradient_env_steps`)."""
        return gradient_env_steps(self.objective, n_envs)

    def _reset(self, key, n, randomization=None):
        env = self.objective.env
        if randomization is None:
            return env.reset(key, n)
        before = env.randomization
        try:  # Env.reset(randomization=) keeps the override: restore the env's own afterwards
            return env.reset(key, n, randomization=randomization)
        finally:
            env.randomization = before

    def draw(self, key, batch_size: Optional[int] = None):
        """A batch of ``batch_size`` (default B) envs: new ones from ``key`` if ``fresh``, else the fixed one."""
        n = self.batch_size if batch_size is None else int(batch_size)
        if not self.fresh:
            if n not in self._fixed:
                self._fixed[n] = self._reset(self.key, n)
            return self._fixed[n]
        return self._reset(key, n)

    def draw_many(self, key, k: int, batch_size: Optional[int] = None):
        """K env batches stacked on a leading axis (K, B, ...): learner i gets ``variants[i]`` if given."""
        n = self.batch_size if batch_size is None else int(batch_size)
        if self.variants is not None:
            if len(self.variants) != k:
                raise ValueError(f"{len(self.variants)} variants for {k} learners")
            keys = jax.random.split(self.key if not self.fresh else key, k)
            batches = [self._reset(kk, n, v) for kk, v in zip(keys, self.variants)]
            return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *batches)
        st = self.draw(key, k * n)
        return jax.tree_util.tree_map(lambda x: x.reshape((k, n) + x.shape[1:]), st)
