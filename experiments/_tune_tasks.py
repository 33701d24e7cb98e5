"""Tasks and parameterisations of the tuning experiments (``tune_gains.py``, ``contact_gradients.py``).

Tasks: the tuning set-ups of the task registry (:mod:`impedax.sim.tasks`): ``panda_track`` / ``iiwa_track``
(free space: a random target step plus a moving circular reference, randomized payloads, joint
damping/friction and initial configurations) and ``panda_wipe`` (the Panda with a wiping tool on the table,
starting pressed on it, wiping along y at 0.1 m/s with a commanded -10 N).
Parameterisations: ``gains`` (14 fixed gains), ``schedule`` (the 14 gains on K knots along the task,
cubic B-spline in time), ``mlp`` (:func:`impedax.sim.mlp_variable_impedance`, 1 735 weights), ``residual_mlp``
(:func:`impedax.sim.residual_mlp_impedance`: the 14 gains and an MLP of 1 900 weights that scales them per step).
"""

from __future__ import annotations

TASKS = ("panda_track", "iiwa_track", "panda_wipe")
PARAMS = ("gains", "schedule", "mlp", "residual_mlp")


def controller(robot, quick):
    """The sim's default controller settings (filters 0.999, exact nullspace, Cholesky); ``quick``: the
    damped projector (a smaller program: about half the CPU compile time)."""
    import impedax as ix

    n = robot.arms[0].n_joints
    return ix.ControllerConfig(n_joints=n, filter_pose=0.999, filter_stiffness=0.999, filter_nullspace=0.999,
                               filter_wrench=0.999, nullspace="damped" if quick else "exact", exact_solver="cholesky")


def soften_contacts(env, solref_time=0.3, solimp_width=0.01, margin=0.0):
    """Soften the tool pad's contact in ``env``'s model (before its MJX model is built): ``solref`` time
    constant [s], ``solimp`` transition width [m], contact ``margin`` [m]. For the differentiated model only."""
    import mujoco

    m = env.model
    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "tool_tip")
    if gid < 0:
        raise ValueError("no tool_tip geom: soften_contacts needs the wiping robot")
    if env._mjx is not None:
        raise ValueError("soften the model before the MJX model is built")
    m.geom_solref[gid, 0] = float(solref_time)
    m.geom_solimp[gid, 2] = float(solimp_width)
    m.geom_margin[gid] = float(margin)
    return env


_CACHE = {}


def build_env(name, quick, soft=None, dynamics_grad="mjx", **solver):
    """(env, base gains Space, loss, description) of a set-up of the task registry
    (:func:`impedax.sim.tasks.get`: robot, task, randomization, start pose, gains space, loss) with the
    controller of :func:`controller`; ``soft``: kwargs of :func:`soften_contacts` (wiping robot only);
    ``dynamics_grad`` and ``solver`` (``solver_iterations``, ``ls_iterations``, ``controller_kernel``):
    :func:`impedax.tuning.make_env`'s."""
    from impedax import tuning
    from impedax.sim import tasks

    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; {TASKS}")
    e = tasks.get(name)
    if name not in _CACHE:  # the robot and its env arguments (the wipe's start pose is settled on the C engine)
        robot = e.load_robot()
        _CACHE[name] = (robot, e.env_kwargs(robot))
    robot, kw = _CACHE[name]
    if soft:  # a fresh robot model: the softened contact must not leak into the nominal env
        robot = e.load_robot()
    env = tuning.make_env(robot, task=e.make_task(), controller=controller(robot, quick), dynamics_grad=dynamics_grad,
                          **solver, **kw)
    if soft:
        soften_contacts(env, **soft)
    return env, e.gains_space(), e.loss(), e.description


def parameterise(kind, base, horizon_s, knots=16, mlp_seed=0):
    """(space, policy) of a parameterisation over a task's base gains space."""
    import jax

    from impedax import tuning
    from impedax.sim import policies

    if kind == "mlp":
        return tuning.Space(policies.init_mlp(jax.random.PRNGKey(mlp_seed)), tuning.Free()), \
            policies.mlp_variable_impedance
    if kind not in PARAMS:
        raise ValueError(f"unknown parameterisation {kind!r}; {PARAMS}")
    return tuning.policy_space(kind, base, duration=horizon_s, n_knots=knots, key=jax.random.PRNGKey(mlp_seed))
