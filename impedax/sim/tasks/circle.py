"""Track a moving circular reference."""

from __future__ import annotations

import jax.numpy as jnp

from impedax.sim.tasks.base import Reference, Task


class Circle(Task):
    """Track a moving reference: a circle of ``radius`` [m] in the root x-y plane with ``period`` [s].

    The circle passes through the home position at t = 0; orientation and nullspace target are fixed.
    """

    name = "circle"

    def __init__(self, radius=0.05, period=4.0):
        self.radius, self.period = float(radius), float(period)

    def reference(self, ts, t):
        w = 2 * jnp.pi / self.period
        d = self.radius * jnp.stack([jnp.cos(w * t) - 1.0, jnp.sin(w * t), 0.0 * t])
        a = ts["q"].shape[0]
        return Reference(ts["position"] + d, ts["orientation"], ts["q"], jnp.zeros((a, 6)), jnp.zeros((a,)))

    def success(self, metrics):
        return (metrics["rms_position_error"] < 0.01) & (metrics["rms_orientation_error"] < 0.05)
