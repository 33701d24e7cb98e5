"""Tasks (one module each) and the registry that the CLI, ``experiments/`` and tuning look them up in.

>>> from impedax.sim import tasks
>>> tasks.names()
('hold', 'reach', 'circle', 'teach', 'wipe', 'trajectory', 'track', 'panda_track', 'iiwa_track', 'panda_wipe')
>>> e = tasks.get("panda_track")                  # an Entry: robot + task + randomization (+ space, home)
>>> robot, task = e.load_robot(), e.make_task()
>>> env = e.make_env(backend="mujoco")           # or impedax.tuning.make_env(robot, task=task, **e.env_kwargs(robot))
>>> gains, loss = e.default_gains(), e.loss()    # the task's own defaults

A task class (:class:`~impedax.sim.tasks.base.Task`) owns its reference, disturbance, success rule, scene
(``scene``, ``contacts``, ``bind(env)``), default gains (``default_gains()``), tuning loss (``loss()``) and how
the CLI builds it (``from_options``). An :class:`Entry` names one: a plain task (``robot=None``: any robot,
the caller's) or a complete set-up of a robot, a task configuration and a randomization (the tuning
benchmarks ``panda_track``, ``iiwa_track``, ``panda_wipe``).

Adding a task = one module with its :class:`Task` subclass + one :func:`register` line below.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Optional, Tuple, Union

from impedax.sim.state import Randomization
from impedax.sim.tasks.base import HomePose, Reference, Task
from impedax.sim.tasks.circle import Circle
from impedax.sim.tasks.hold import Hold
from impedax.sim.tasks.reach import Reach
from impedax.sim.tasks.teach import Teach
from impedax.sim.tasks.track import TrackTargets
from impedax.sim.tasks.trajectory import JointTrajectory, min_jerk
from impedax.sim.tasks.wipe import Wipe

__all__ = ["Task", "Reference", "HomePose", "Hold", "Reach", "Circle", "Teach", "JointTrajectory", "Wipe",
           "TrackTargets", "min_jerk", "Entry", "register", "get", "names", "TASKS"]


@dataclasses.dataclass(frozen=True)
class Entry:
    """One registered task.

    Attributes:
      name: the registry name.
      task: a :class:`Task` subclass, or a factory ``(**options) -> Task`` (a fixed configuration).
      robot: ``None`` (any robot: the caller's), an embedded robot name (loaded on the task's ``scene``),
        or a factory ``() -> Robot`` (e.g. :func:`impedax.sim.wiping_robot`).
      randomization: the :class:`impedax.sim.Randomization` the set-up is run with (``None``: none).
      space: optional factory ``() -> impedax.tuning.Space`` of the tunable gains (default
        ``tuning.gains_space(initial=default_gains())``).
      home: optional ``(robot) -> HomePose``: the start pose (e.g. settled in contact), passed to the env.
      contacts: optional ``Env(contacts=...)`` of the set-up (``"tool"``: only the tool collides).
      description: one line for listings and result files.
    """

    name: str
    task: Callable[..., Task]
    robot: Union[None, str, Callable[[], Any]] = None
    randomization: Any = None
    space: Optional[Callable[[], Any]] = None
    home: Optional[Callable[[Any], HomePose]] = None
    contacts: Any = None
    description: str = ""

    def make_task(self, **options) -> Task:
        """The task; ``options`` are the CLI's (``force``, ``normal_force``) for a task class, or the
        factory's keyword arguments."""
        t = self.task
        if isinstance(t, type) and issubclass(t, Task):
            return t.from_options(**options) if options else t()
        return t(**options)

    @property
    def task_class(self) -> type:
        """The :class:`Task` subclass of the entry."""
        t = self.task
        return t if isinstance(t, type) else type(t())

    def load_robot(self, name: Optional[str] = None):
        """The robot: ``name`` (an embedded robot) on the task's scene where the entry has no robot of its
        own, else the entry's."""
        from impedax import robots

        if callable(self.robot):
            return self.robot()
        name = self.robot if self.robot is not None else name
        if name is None:
            raise ValueError(f"task {self.name!r} runs on any robot: give its name")
        return robots.load(name, scene=self.task_class.scene)

    def default_gains(self):
        return self.make_task().default_gains()

    def loss(self):
        return self.make_task().loss()

    def gains_space(self):
        """The tunable gains (``space()``, default :func:`impedax.tuning.gains_space` around the default gains)."""
        if self.space is not None:
            return self.space()
        from impedax import tuning

        return tuning.gains_space(initial=self.default_gains())

    def env_kwargs(self, robot) -> dict:
        """The :class:`impedax.sim.Env` keyword arguments of the set-up (``randomization``, ``home``,
        ``contacts``)."""
        kw: Dict[str, Any] = dict(randomization=self.randomization or Randomization())
        if self.home is not None:
            kw["home"] = self.home(robot)
        if self.contacts is not None:
            kw["contacts"] = self.contacts
        return kw

    def make_env(self, robot=None, **kwargs):
        """An :class:`impedax.sim.Env` of the set-up (``kwargs``: more Env arguments, e.g. ``backend``)."""
        from impedax.sim.env import Env

        robot = robot if robot is not None else self.load_robot()
        return Env(robot, task=self.make_task(), **{**self.env_kwargs(robot), **kwargs})


_REGISTRY: Dict[str, Entry] = {}


def register(name: str, task: Callable[..., Task], **fields) -> Entry:
    """Register ``task`` (a :class:`Task` subclass or factory) under ``name`` (see :class:`Entry`)."""
    if name in _REGISTRY:
        raise ValueError(f"task {name!r} is already registered")
    _REGISTRY[name] = Entry(name=name, task=task, **fields)
    return _REGISTRY[name]


def get(name: str) -> Entry:
    """The :class:`Entry` registered under ``name`` (``ValueError`` naming the known ones otherwise)."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; registered: {', '.join(_REGISTRY)}") from None


def names(plain: bool = False) -> Tuple[str, ...]:
    """Registered names (``plain``: only the tasks that run on any robot)."""
    return tuple(n for n, e in _REGISTRY.items() if not plain or e.robot is None)


# ------------------------------------------------------------------------------------------ set-ups


def _wipe_setup_task():
    return Wipe(normal_force=10.0, speed=0.1, length=0.15, move_start=0.0, score_start=0.1)


def _wiping_robot():
    from impedax.sim.tool import wiping_robot

    return wiping_robot("panda")


def _settled_on_table(robot) -> HomePose:
    """The arm settled on the table (C engine, one env, 2.5 s of ``Gains.wiping()`` with no motion): every
    env of the ``panda_wipe`` set-up starts in contact there."""
    import jax
    import numpy as np

    from impedax.sim.env import Env
    from impedax.sim.rollout import rollout

    pre = Env(robot, task=Wipe(move_start=1e9), backend="mujoco")
    _, traj, _ = rollout(pre, pre.reset(jax.random.PRNGKey(0), 1), params=pre.task.default_gains(), n_steps=2500,
                         record=("q", "position", "orientation"), metrics=False)
    return HomePose(q=np.asarray(traj["q"][-1, 0]), position=np.asarray(traj["position"][-1, 0]),
                    orientation=np.asarray(traj["orientation"][-1, 0]))


def _wipe_space():
    from impedax import tuning
    from impedax.sim.policies import Gains

    return tuning.Space(Gains.wiping(), Gains(
        stiffness=tuning.per_element([tuning.LogScale(50.0, 5000.0)] * 2 + [tuning.Softplus(0.0, 500.0)]
                                     + [tuning.LogScale(5.0, 500.0)] * 3),
        damping_factors=tuning.Fixed(),  # explicit damping replaces the factors
        nullspace_stiffness=tuning.Softplus(0.0, 100.0),
        nullspace_damping_factor=tuning.LogScale(0.05, 4.0),
        damping=tuning.Softplus(0.0, 500.0)))


# plain tasks (any robot)
register("hold", Hold, description="hold the home pose (with --force: Hooke's law)")
register("reach", Reach, description="random target poses")
register("circle", Circle, description="moving circular reference")
register("teach", Teach, description="zero stiffness, pushed at the flange")
register("wipe", Wipe, description="force control on a table")
register("trajectory", JointTrajectory, description="joint waypoints, minimum-jerk blend (needs waypoints)")
register("track", TrackTargets, description="random target step + circular reference")
# tuning set-ups (robot + task + randomization)
_TRACK_DESC = ("free-space tracking: random target step (+-8 cm, <=0.2 rad) + circle (r 2-5 cm, 1 s period); "
               "payload 0-1.5 kg, joint damping/friction x0.7-1.3, q0 +-0.1 rad")
register("panda_track", TrackTargets, robot="panda", randomization=Randomization.robust(), description=_TRACK_DESC)
register("iiwa_track", TrackTargets, robot="iiwa14", randomization=Randomization.robust(), description=_TRACK_DESC)
# only the pad collides (with the table and floor): the same physics as all contacts in this task (no other
# contact occurs: tests/test_sim.py), 2 collision pairs instead of 66 for MJX
register("panda_wipe", _wipe_setup_task, robot=_wiping_robot, space=_wipe_space, home=_settled_on_table, contacts="tool",
         randomization=Randomization(payload_mass=(0.0, 1.0), joint_damping_scale=(0.7, 1.3), friction_scale=(0.7, 1.3)),
         description="wiping on the table: -10 N normal force, 0.1 m/s along y, start in contact; payload 0-1 kg, "
                     "joint damping/friction x0.7-1.3")

#: Deprecated: the plain task classes by name (use :func:`get`).
TASKS = {"hold": Hold, "reach": Reach, "circle": Circle, "teach": Teach, "wipe": Wipe}
