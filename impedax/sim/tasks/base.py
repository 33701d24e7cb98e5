"""The task contract and its shared types: :class:`Task`, :class:`Reference`, :class:`HomePose`.

A task is a small frozen object with

- ``init(key, home) -> task_state``: a pytree drawn from ``key``; ``home`` is a :class:`HomePose` of the arms
  (numpy, from the loaded model);
- ``reference(task_state, t) -> Reference``: the pose, nullspace target and wrench to command at time ``t``
  [s] (jittable; every array has a leading arm axis);
- ``disturbance(task_state, t) -> (A, 6)``: an external wrench [N, Nm] acting AT THE FLANGE SITE,
  expressed in each arm's root frame; zeros by default. The env converts it to MuJoCo's
  ``xfrc_applied`` of the flange body (world frame, applied at the body's centre of mass) by adding the
  moment ``(p_site - p_com) x F``, so the net wrench about the site is exactly the one given;
- ``success(metrics) -> bool array``: the task's success rule on the per-env metrics
  (:mod:`impedax.sim.metrics`);
- what it needs around it: ``scene``, ``contacts``, ``bind(env)`` (scene geometry, precomputed
  references), ``default_gains()``, ``loss()`` (for tuning) and ``from_options(...)`` (the CLI).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax.numpy as jnp
import numpy as np

from impedax._struct import pytree_dataclass

Array = Any


@pytree_dataclass
class Reference:
    """Per-arm reference at one instant (leading axis: arms). Root frame of each arm."""

    position: Array  # (A, 3) [m]
    orientation: Array  # (A, 4) w, x, y, z
    nullspace_q: Array  # (A, n) [rad]
    wrench: Array  # (A, 6) [N, Nm]
    active: Array  # (A,) 1.0 where force tracking is scored (contact phase), else 0.0
    velocity: Optional[Array] = None  # (A, 6) reference twist [m/s, rad/s], filled by the env (d/dt of the pose)
    acceleration: Optional[Array] = None  # (A, 6) its time derivative [m/s^2, rad/s^2], filled by the env


@dataclasses.dataclass(frozen=True)
class HomePose:
    """The arms' home configuration and flange pose (root frames), numpy."""

    q: np.ndarray  # (A, n)
    position: np.ndarray  # (A, 3)
    orientation: np.ndarray  # (A, 4)


def _zeros_wrench(home):
    return jnp.zeros((home.q.shape[0], 6))


def _tile(x, a):
    return jnp.broadcast_to(jnp.asarray(x), (a,) + jnp.shape(x)[-1:])


class Task:
    """Base task: hold the home pose. Subclasses override what they change (see the module docstring).

    Class attributes: ``name``; ``scene``: the robot scene the task needs (``impedax.robots.load(name,
    scene=...)``); ``contacts``: whether the env keeps collisions by default; ``accepts_force``: the CLI's
    ``--force`` applies; ``metrics``: the metrics the CLI reports for it (beside the common ones).
    """

    name = "hold"
    scene = "floor"
    contacts = False
    accepts_force = False
    metrics: tuple = ()

    @classmethod
    def from_options(cls, force=None, normal_force=None, **_):
        """The task as the CLI builds it from its options (``force`` [N], ``normal_force`` [N]; unused
        ones are ignored)."""
        return cls()

    def bind(self, env) -> "Task":
        """The task completed with what it needs from the env (scene geometry, precomputed references);
        called once by :class:`impedax.sim.Env`. Default: itself."""
        return self

    def default_gains(self):
        """The gains the task is run with by default (:class:`impedax.sim.Gains`)."""
        from impedax.sim.policies import Gains

        return Gains.default()

    def loss(self):
        """The tuning loss of the task (:class:`impedax.tuning.Loss`)."""
        from impedax.tuning.losses import tracking_loss

        return tracking_loss()

    def init(self, key, home: HomePose):
        return dict(position=jnp.asarray(home.position), orientation=jnp.asarray(home.orientation),
                    q=jnp.asarray(home.q))

    def reference(self, ts, t) -> Reference:
        a = ts["q"].shape[0]
        return Reference(ts["position"], ts["orientation"], ts["q"], jnp.zeros((a, 6)), jnp.zeros((a,)))

    def disturbance(self, ts, t):
        return jnp.zeros((ts["q"].shape[0], 6))

    def success(self, metrics):
        return (metrics["final_position_error"] < 0.01) & (metrics["final_orientation_error"] < 0.05)

    # Tasks are static configuration: hash by identity of their settings.
    def __hash__(self):
        return hash((type(self), tuple(sorted((k, _hashable(v)) for k, v in vars(self).items()))))

    def __eq__(self, other):
        return type(self) is type(other) and hash(self) == hash(other)


def _hashable(v):
    if isinstance(v, np.ndarray):
        return v.tobytes()
    if isinstance(v, (list, tuple)):
        return tuple(_hashable(x) for x in v)
    return v


