"""Free-space tracking for gain tuning: a random target step plus a circular moving reference."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from impedax import orientation as ori
from impedax.sim.tasks.base import Reference, Task


class TrackTargets(Task):
    """A random target pose (step from the home pose) plus a circular moving reference around it.

    Position: ``home + offset + r (cos(w t + phi) - cos phi, sin(w t + phi) - sin phi, 0)`` with offset
    uniform in +-``offset`` [m], r uniform in ``radius`` [m], w = 2 pi / ``period``, random phase phi;
    orientation: a random rotation of up to ``max_angle`` [rad] from home, fixed.
    """

    name = "track"

    def __init__(self, offset=(0.08, 0.08, 0.08), max_angle=0.2, radius=(0.02, 0.05), period=1.0):
        self.offset, self.max_angle = tuple(map(float, offset)), float(max_angle)
        self.radius, self.period = tuple(map(float, radius)), float(period)

    def init(self, key, home):
        a = home.q.shape[0]
        k1, k2, k3, k4, k5 = jax.random.split(key, 5)
        off = jax.random.uniform(k1, (a, 3), minval=-1.0, maxval=1.0) * jnp.asarray(self.offset)
        axis = jax.random.normal(k2, (a, 3))
        axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
        angle = jax.random.uniform(k3, (a, 1), minval=0.0, maxval=self.max_angle)
        dq = jnp.concatenate([jnp.cos(angle / 2), jnp.sin(angle / 2) * axis], -1)
        r = jax.random.uniform(k4, (a,), minval=self.radius[0], maxval=self.radius[1])
        phi = jax.random.uniform(k5, (a,), minval=0.0, maxval=2 * jnp.pi)
        return dict(position=jnp.asarray(home.position) + off,
                    orientation=ori.multiply(dq, jnp.asarray(home.orientation)), q=jnp.asarray(home.q),
                    radius=r, phase=phi)

    def reference(self, ts, t):
        w = 2 * jnp.pi / self.period
        r, phi = ts["radius"], ts["phase"]
        d = jnp.stack([r * (jnp.cos(w * t + phi) - jnp.cos(phi)), r * (jnp.sin(w * t + phi) - jnp.sin(phi)),
                       jnp.zeros_like(r)], -1)
        a = ts["q"].shape[0]
        return Reference(ts["position"] + d, ts["orientation"], ts["q"], jnp.zeros((a, 6)), jnp.zeros((a,)))
