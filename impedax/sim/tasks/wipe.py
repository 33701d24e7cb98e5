"""Force control on the table: wiping."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from impedax.sim.tasks.base import Reference, Task


class Wipe(Task):
    """Force control on the table: press with ``normal_force`` [N] while moving along a line (wiping).

    The flange starts ``approach`` [m] above the table surface at ``start`` (root frame, x, y) and, from
    ``move_start`` [s], moves ``length`` [m] along ``direction`` at ``speed`` [m/s]. The commanded wrench
    pushes down (-z) with ``normal_force``; run it with zero (or low) z stiffness (``Gains.wiping()``).
    Contact-force error is scored from ``score_start`` [s]. The table geometry comes from the scene.

    Use a robot with a wiping tool (:func:`impedax.sim.wiping_robot`: a compliant spherical pad on the
    flange axis): on the bare ``"table"`` scene the wrist capsule touches the table off-axis and the
    contact chatters while sliding (see :mod:`impedax.sim.tool`). For the commanded force within ~1 % at
    5 cm/s, close the force loop (:func:`impedax.sim.force_feedback_policy`).
    """

    name = "wipe"
    scene = "table"
    contacts = True
    metrics = ("force_error",)

    @classmethod
    def from_options(cls, normal_force=None, **_):
        return cls() if normal_force is None else cls(normal_force=normal_force)

    def default_gains(self):
        from impedax.sim.policies import Gains

        return Gains.wiping()

    def loss(self):
        from impedax.tuning.losses import wiping_loss

        return wiping_loss()

    def bind(self, env) -> "Wipe":
        """The task with the table surface (``scene_info["table_top_z"]`` + the tool length) and the start
        (the home flange x, y) filled in where they were not given."""
        if self.surface_z is not None and self.start_xy is not None:
            return self
        info = getattr(env.robot, "scene_info", {}) or {}
        if "table_top_z" not in info:
            raise ValueError("Wipe needs a scene with a table: impedax.robots.load(name, scene='table')")
        if "tool_length" not in info:
            import warnings
            warnings.warn("Wipe on a robot without a tool: the wrist touches the table off-axis and the contact "
                          "chatters while sliding; use impedax.sim.wiping_robot()", stacklevel=4)
        # the tool tip (tool_length below the flange) touches the surface
        return Wipe(self.normal_force, self.length, self.speed, self.direction[:2], self.move_start,
                    self.score_start, surface_z=float(info["table_top_z"]) + float(info.get("tool_length", 0.0)),
                    start_xy=tuple(env.home.position[0, :2]))

    def __init__(self, normal_force=10.0, length=0.15, speed=0.05, direction=(0.0, 1.0), move_start=2.0,
                 score_start=2.5, surface_z=None, start_xy=None):
        self.normal_force, self.length, self.speed = float(normal_force), float(length), float(speed)
        self.direction = tuple(np.asarray(direction, float) / np.linalg.norm(direction))
        self.move_start, self.score_start = float(move_start), float(score_start)
        self.surface_z = None if surface_z is None else float(surface_z)
        self.start_xy = None if start_xy is None else tuple(map(float, start_xy))

    def init(self, key, home):
        if self.surface_z is None or self.start_xy is None:
            raise ValueError("Wipe: build the env on scene='table' (it fills in the table surface)")
        a = home.q.shape[0]
        pos = jnp.broadcast_to(jnp.asarray(self.start_xy + (self.surface_z,)), (a, 3))
        # tool pointing down: flange z axis along -z (rotation of pi about x of the identity frame)
        down = jnp.broadcast_to(jnp.asarray([0.0, 1.0, 0.0, 0.0]), (a, 4))
        return dict(position=pos, orientation=down, q=jnp.asarray(home.q))

    def reference(self, ts, t):
        s = jnp.clip((t - self.move_start) * self.speed, 0.0, self.length)
        d = jnp.asarray(self.direction + (0.0,)) * s
        a = ts["q"].shape[0]
        wrench = jnp.broadcast_to(jnp.asarray([0.0, 0.0, -self.normal_force, 0.0, 0.0, 0.0]), (a, 6))
        active = jnp.broadcast_to(jnp.asarray(t >= self.score_start, jnp.result_type(float)), (a,))
        return Reference(ts["position"] + d, ts["orientation"], ts["q"], wrench, active)

    def success(self, metrics):
        # a wipe that never reached the scored contact phase is a failure, not a zero force error
        return (metrics["force_error_rel"] < 0.05) & (metrics["force_scored_steps"] > 0)
