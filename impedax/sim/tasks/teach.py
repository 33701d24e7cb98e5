"""Kinesthetic teaching: zero stiffness, pushed at the flange."""

from __future__ import annotations

import jax.numpy as jnp

from impedax.sim.tasks.base import Task


class Teach(Task):
    """Kinesthetic teaching: a push ``force`` [N] at the flange from ``start`` to ``stop`` [s].

    Run it with zero stiffness (``Gains.teaching()``): the arm moves with the push and stays where it
    was left. Success: it moved at least ``min_displacement`` and stopped (speed below 1 mm/s).
    """

    name = "teach"
    accepts_force = True
    metrics = ("final_displacement",)

    @classmethod
    def from_options(cls, force=None, **_):
        return cls(force=tuple(force)) if force is not None else cls()

    def default_gains(self):
        from impedax.sim.policies import Gains

        return Gains.teaching()

    def __init__(self, force=(0.0, 10.0, 0.0), start=0.1, stop=0.6, min_displacement=0.02):
        self.force, self.start, self.stop = tuple(map(float, force)), float(start), float(stop)
        self.min_displacement = float(min_displacement)

    def disturbance(self, ts, t):
        on = (t >= self.start) & (t < self.stop)
        return jnp.broadcast_to(jnp.asarray(self.force + (0.0, 0.0, 0.0)) * on, (ts["q"].shape[0], 6))

    def success(self, metrics):
        return (metrics["final_displacement"] > self.min_displacement) & (metrics["final_speed"] < 1e-3)
