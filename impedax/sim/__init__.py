"""Closed-loop batched simulation: MuJoCo MJX (GPU, differentiable) or MuJoCo C (CPU) with impedax in the loop.

Layers (see docs/GUIDE.md, "Architecture"): :mod:`~impedax.sim.backend` (the physics interface, with
:mod:`~impedax.sim.mjx_backend` and :mod:`~impedax.sim.c_backend`), :mod:`~impedax.sim.env` (``Env.reset`` /
``Env.step``), :mod:`~impedax.sim.tasks` (one module per task and the registry), :mod:`~impedax.sim.metrics`,
:mod:`~impedax.sim.rollout` (drivers), :mod:`~impedax.sim.policies`.
"""

from impedax.sim.env import Env, ModelParams, PhysicsState, Randomization, SimState
from impedax.sim.policies import (ForceGains, Gains, Observation, ResidualMLP, force_feedback_policy, gain_schedule_policy,
                                  impedance_policy, init_mlp, init_residual_mlp, mlp_variable_impedance,
                                  residual_mlp_impedance, tracking_policy)
from impedax.sim.rollout import RECORDABLE, command_policy, evaluate, rollout, rollout_pieces, step, summarize
from impedax.sim.windows import rollout_windows
from impedax.sim.tool import wiping_robot
from impedax.sim import tasks
from impedax.sim.tasks import TASKS, Circle, Hold, JointTrajectory, Reach, Reference, Task, Teach, TrackTargets, Wipe

__all__ = [
    "Env", "SimState", "ModelParams", "PhysicsState", "Randomization", "Gains", "Observation", "impedance_policy",
    "tracking_policy", "gain_schedule_policy", "init_mlp", "mlp_variable_impedance", "ResidualMLP",
    "init_residual_mlp", "residual_mlp_impedance", "rollout", "rollout_pieces",
    "evaluate", "step", "command_policy", "summarize", "RECORDABLE", "rollout_windows", "ForceGains",
    "force_feedback_policy",
    "wiping_robot", "tasks", "Task", "Hold", "Reach", "Circle", "Teach", "JointTrajectory", "Wipe", "TrackTargets",
    "Reference", "TASKS",
]
