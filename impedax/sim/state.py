"""The pytrees a closed-loop rollout carries (:class:`SimState`, :class:`ModelParams`, :class:`PhysicsState`)
and the :class:`Randomization` that :meth:`impedax.sim.Env.reset` draws them with."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax

from impedax._struct import pytree_dataclass

Array = Any


@dataclasses.dataclass(frozen=True)
class Randomization:
    """Per-env randomization drawn at :meth:`Env.reset` (uniform ranges; defaults: none).

    Attributes:
      payload_mass: (lo, hi) point mass at each arm's flange [kg].
      joint_damping_scale: (lo, hi) factor on every joint's viscous damping.
      friction_scale: (lo, hi) factor on every joint's friction loss.
      q_noise: initial joint offset from home, uniform in +-q_noise [rad].
    """

    payload_mass: tuple = (0.0, 0.0)
    joint_damping_scale: tuple = (1.0, 1.0)
    friction_scale: tuple = (1.0, 1.0)
    q_noise: float = 0.0

    @classmethod
    def robust(cls) -> "Randomization":
        """The randomization used for tuning: payloads up to 1.5 kg, +-30 % damping/friction, 0.1 rad."""
        return cls(payload_mass=(0.0, 1.5), joint_damping_scale=(0.7, 1.3), friction_scale=(0.7, 1.3), q_noise=0.1)

    @property
    def draws_model(self) -> bool:
        """Whether it draws per-env model fields (payload, joint damping/friction), not only initial joints."""
        return (self.payload_mass[1] > 0 or tuple(self.joint_damping_scale) != (1.0, 1.0)
                or tuple(self.friction_scale) != (1.0, 1.0))


@dataclasses.dataclass(frozen=True)
class ModelParams:
    """The per-env model fields that randomization changes (B leading).

    ``randomized`` (static, not a leaf): whether these fields were drawn per env. When False every env has
    the env's own model and the backends step that one model (MJX keeps its model-only precomputations
    unbatched: about twice the physics throughput; the C engine shares one ``MjModel``).
    """

    body_mass: Array
    body_ipos: Array
    body_inertia: Array
    dof_damping: Array
    dof_frictionloss: Array
    randomized: bool = False

    def replace(self, **changes) -> "ModelParams":
        return dataclasses.replace(self, **changes)


jax.tree_util.register_dataclass(
    ModelParams, data_fields=["body_mass", "body_ipos", "body_inertia", "dof_damping", "dof_frictionloss"],
    meta_fields=["randomized"])


@pytree_dataclass
class PhysicsState:
    """MuJoCo C backend state as arrays (B leading, numpy float64): enough to resume ``MjData`` exactly."""

    qpos: Array
    qvel: Array
    act: Array
    qacc_warmstart: Array
    time: Array


@pytree_dataclass
class SimState:
    """Everything a rollout carries (B leading).

    Attributes:
      physics: the backend's physics state, one type per backend: ``mujoco.mjx.Data`` batched (backend
        "mjx") or :class:`PhysicsState` (backend "mujoco").
      controller: :class:`impedax.ControllerState` (B, A, ...).
      task: the task's state pytree.
      model: :class:`ModelParams` of each env.
      time: (B,) control time [s].
      contact_force: (B, A) normal contact force on each arm at the last step [N].
      key: (B, 2) PRNG keys for stochastic policies.
    """

    physics: Any
    controller: Any
    task: Any
    model: ModelParams
    time: Array
    contact_force: Array
    key: Array
