"""Reach a random target pose."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from impedax import orientation as ori
from impedax.sim.tasks.base import Task


class Reach(Task):
    """Reach a random target pose: home + uniform offset in a box (m) and a random rotation (rad)."""

    name = "reach"

    def __init__(self, offset=(0.1, 0.1, 0.1), max_angle=0.3):
        self.offset, self.max_angle = tuple(map(float, offset)), float(max_angle)

    def init(self, key, home):
        a = home.q.shape[0]
        k1, k2, k3 = jax.random.split(key, 3)
        off = jax.random.uniform(k1, (a, 3), minval=-1.0, maxval=1.0) * jnp.asarray(self.offset)
        axis = jax.random.normal(k2, (a, 3))
        axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
        angle = jax.random.uniform(k3, (a, 1), minval=0.0, maxval=self.max_angle)
        dq = jnp.concatenate([jnp.cos(angle / 2), jnp.sin(angle / 2) * axis], -1)
        return dict(position=jnp.asarray(home.position) + off,
                    orientation=ori.multiply(dq, jnp.asarray(home.orientation)), q=jnp.asarray(home.q))
