"""Hold the home pose, optionally against an external flange wrench (Hooke's law)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from impedax.sim.tasks.base import Task


class Hold(Task):
    """Hold the home pose; optionally an external flange wrench ``force``/``torque`` from ``start`` [s].

    The wrench acts at the flange site, in the arm's root frame (see :meth:`Task.disturbance`). It lives in
    the task state as ``task["wrench"]`` (A, 6), so a batch can push each env differently: replace
    ``state.task["wrench"]`` (B, A, 6) after :meth:`Env.reset`.

    With the reference fixed, the steady-state flange displacement is ``F / K`` (Hooke's law).
    """

    name = "hold"
    accepts_force = True

    @classmethod
    def from_options(cls, force=None, **_):
        return cls(force=tuple(force)) if force is not None else cls()

    def __init__(self, force=(0.0, 0.0, 0.0), torque=(0.0, 0.0, 0.0), start=0.0, stop=np.inf):
        self.force, self.torque = tuple(map(float, force)), tuple(map(float, torque))
        self.start, self.stop = float(start), float(stop)

    def init(self, key, home):
        ts = super().init(key, home)
        ts["wrench"] = jnp.broadcast_to(jnp.asarray(self.force + self.torque), (home.q.shape[0], 6))
        return ts

    def disturbance(self, ts, t):
        on = (t >= self.start) & (t < self.stop)
        return ts["wrench"] * on
