"""A batched closed-loop environment: an embedded (or user) robot, the impedax controller, a task.

The physics runs on one backend object chosen at construction (:mod:`impedax.sim.backend`):

- ``"mjx"``: MuJoCo MJX (:mod:`impedax.sim.mjx_backend`), pure JAX; :meth:`Env.step` can be jitted,
  vmapped, differentiated and scanned.
- ``"mujoco"``: MuJoCo's C engine on the CPU (:mod:`impedax.sim.c_backend`), one ``MjData`` per env, the
  jitted measurement, policy and controller called once per control step for the whole batch.

Per control period (both backends): position/velocity stages of the physics, the arms' measurements, the
policy's command, ``impedax.step`` (with gravity + Coriolis compensation added after the rate limiter,
as a robot's firmware would), actuation and integration; then ``physics_substeps - 1`` more physics steps
with the torque held (zero-order hold).

Every per-env array carries a leading batch axis B and, for per-arm quantities, an arm axis A (A = 1 for a
single arm): e.g. ``SimState.controller.stiffness`` is (B, A, 6).
"""

from __future__ import annotations

import copy
import functools
import threading
from typing import Any, Callable, Optional, Sequence, Union

import jax
import jax.extend
import jax.numpy as jnp
import mujoco
import numpy as np

import impedax as ix
from impedax import fused as _fused
from impedax import orientation as ori
from impedax.linalg import small_sum
from impedax.measure import measure_mujoco
from impedax.sim import backend as _backend
from impedax.sim.backend import flange_xfrc as _flange_xfrc
from impedax.sim.policies import Gains, Observation, impedance_policy
from impedax.sim.state import ModelParams, PhysicsState, Randomization, SimState
from impedax.sim.tasks import HomePose, Hold, Task
from impedax.validation import validate

Array = Any
Policy = Callable[[Observation, Any, Any], ix.Command]

__all__ = ["Env", "Randomization", "ModelParams", "PhysicsState", "SimState"]

_SCRATCH_LOCK = threading.Lock()  # the envs' scratch MjData (measure_at, reset)
_split4 = jax.jit(lambda key: tuple(jax.random.split(key, 4)))  # reset's four keys in one dispatch


def _home_signature(home):
    """What a cached reset depends on in ``home``: its fields' dtypes, shapes and bytes."""
    fields = vars(home) if hasattr(home, "__dict__") else {}
    return tuple((k, np.asarray(v).dtype.str, np.shape(v), np.asarray(v).tobytes())
                 for k, v in sorted(fields.items()))


class _Replay:
    """``fn`` traced once per argument signature (``make_jaxpr``, cached) and replayed eagerly: the same
    primitives dispatched one by one as calling ``fn`` eagerly would, so bitwise the same results (a ``jit``
    would let XLA fuse them, e.g. ``a * b + c`` into an FMA, changing the rounding), without re-tracing
    ``fn`` (and its ``vmap`` s) on every call."""

    def __init__(self, fn):
        self.fn, self._cache = fn, {}

    def __call__(self, *args):
        flat, tree = jax.tree_util.tree_flatten(args)
        flat = [x if isinstance(x, jax.Array) else jnp.asarray(x) for x in flat]
        sig = (tree, tuple((x.shape, x.dtype, x.weak_type) for x in flat))
        hit = self._cache.get(sig)
        if hit is None:
            closed, out_shape = jax.make_jaxpr(lambda *f: self.fn(*jax.tree_util.tree_unflatten(tree, f)),
                                               return_shape=True)(*flat)
            hit = self._cache[sig] = (jax.extend.core.jaxpr_as_fun(closed), jax.tree_util.tree_structure(out_shape))
        run, out_tree = hit
        return jax.tree_util.tree_unflatten(out_tree, run(*flat))


def _only_colliding(m: mujoco.MjModel, robot, contacts) -> tuple:
    """Keep the collisions of the geoms named by ``contacts`` (``"tool"`` or names) in ``m`` (modified): every
    other geom not on the world body gets ``contype = conaffinity = 0``. Returns the kept names."""
    if isinstance(contacts, str):
        if contacts != "tool":
            raise ValueError(f"contacts must be a bool, 'tool' or a sequence of geom names, got {contacts!r}")
        if "tool_geom" not in robot.scene_info:
            raise ValueError("contacts='tool' needs a robot with a tool (scene_info['tool_geom'], e.g. "
                             "impedax.sim.wiping_robot)")
        names = (robot.scene_info["tool_geom"],)
    else:
        names = tuple(contacts)
        if not names or not all(isinstance(n, str) for n in names):
            raise ValueError(f"contacts: a non-empty sequence of geom names, got {contacts!r}")
    keep = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names}
    if -1 in keep:
        have = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)]
        raise ValueError(f"contacts: unknown geom in {list(names)}; the model's geoms: {have}")
    for g in range(m.ngeom):
        if g not in keep and m.geom_bodyid[g] != 0:
            m.geom_contype[g] = m.geom_conaffinity[g] = 0
    return names


class Env:
    """A batched closed loop of one robot model (one or more arms), the impedax controller and a task.

    Args:
      robot: an :class:`impedax.robots.Robot` (``impedax.robots.load("panda")``).
      controller: a :class:`ControllerConfig` or ``None`` (:meth:`default_config`). ``n_joints`` must match;
        ``compensate_bias`` is set from ``gravity_compensation`` and ``torque_limit`` defaults to the
        arm's torque limits.
      task: a :class:`~impedax.sim.tasks.Task` (default :class:`Hold`).
      backend: "mujoco" (C engine, CPU), "mjx", or "auto" (MJX where a GPU is present, else the C engine).
      physics_substeps: physics steps per control period; default ``round(1 / (f * timestep))``.
      gravity_compensation: add gravity + Coriolis torques (``qfrc_bias``), as the arms' firmware does.
      contacts: keep collisions; default: the task's ``contacts`` (True for :class:`Wipe`). ``"tool"`` or a
        sequence of geom names: only the collisions of those geoms (``"tool"``: the robot's
        ``scene_info["tool_geom"]``, e.g. :func:`impedax.sim.wiping_robot`'s pad) with the static (world) geoms
        and each other; every other geom keeps its shape and mass but collides with nothing. The same physics
        wherever no other contact would occur (the wiping task: tests/test_sim.py), with far fewer collision
        pairs for MJX, which evaluates every candidate pair at every step (the wiping Panda: 2 instead of 66).
      randomization: :class:`Randomization` applied at :meth:`reset`.
      solver_iterations, ls_iterations: constraint solver iterations; default 4 / 8 on MJX (small keeps it
        fast and reverse-mode friendly), the model's own (100 / 50, early exit at tolerance) on the C engine,
        where 4 iterations leave contact forces unconverged (a few % off in the wiping task).
      impl: MJX implementation (``"jax"`` is needed for gradients).
      controller_kernel: how the control step is compiled: ``"xla"`` (default: :func:`impedax.step`, XLA's
        kernels) or ``"fused"`` (:func:`impedax.fused.step`: the same step as one Pallas kernel for all envs'
        arms on a GPU, :func:`impedax.step` elsewhere; derivatives are :func:`impedax.step`'s). Needs a
        config without an SVD or eigendecomposition (:func:`impedax.fused.supported`: the default config is).
      home: the arms' start pose (:class:`HomePose`, root frames); default: the robot's home keyframe.
        The task is bound (:meth:`Task.bind`) against the keyframe's pose in either case.

    Attributes:
      backend: the backend's name ("mjx" or "mujoco"); engine: the backend object
        (:class:`impedax.sim.backend.Backend`); model: the simulated ``MjModel``; config: the controller's
        :class:`ControllerConfig`; task: the bound task; home: the arms' :class:`HomePose` (replaceable:
        :meth:`reset` starts from it); control_dt: control period [s]; contacts: whether collisions are on;
        contact_geoms: the names of the only colliding geoms (``contacts="tool"`` or names), else ``None``.
    """

    def __init__(self, robot, controller: Optional[ix.ControllerConfig] = None, task: Task = None,
                 backend: str = "mujoco", physics_substeps: Optional[int] = None, gravity_compensation: bool = True,
                 contacts: Union[None, bool, str, Sequence[str]] = None, randomization: Randomization = Randomization(),
                 solver_iterations: Optional[int] = None, ls_iterations: Optional[int] = None, impl: str = "jax",
                 home: Optional[HomePose] = None, controller_kernel: str = "xla"):
        task = Hold() if task is None else task
        if backend == "auto":
            backend = "mjx" if any(d.platform == "gpu" for d in jax.devices()) else "mujoco"
        if backend not in ("mujoco", "mjx"):
            raise ValueError(f"backend must be 'mujoco', 'mjx' or 'auto', got {backend!r}")
        arms = robot.arms
        n = arms[0].n_joints
        if any(a.n_joints != n for a in arms):
            raise ValueError("all arms of a model must have the same number of joints")
        cfg = controller or self.default_config(n)
        if cfg.n_joints != n:
            raise ValueError(f"ControllerConfig.n_joints={cfg.n_joints} but the robot has {n} joints")
        if cfg.torque_limit is None:
            cfg = cfg.replace(torque_limit=tuple(float(x) for x in arms[0].tau_max))
        self.config = cfg.replace(compensate_bias=bool(gravity_compensation))
        if controller_kernel not in ("xla", "fused"):
            raise ValueError(f"controller_kernel must be 'xla' or 'fused', got {controller_kernel!r}")
        if controller_kernel == "fused" and not _fused.supported(self.config):
            raise ValueError(f"controller_kernel='fused' needs nullspace='damped' or 'exact' with "
                             f"exact_solver='cholesky' (impedax.fused.supported), got nullspace="
                             f"{self.config.nullspace!r}, exact_solver={self.config.exact_solver!r}")
        self.controller_kernel = controller_kernel
        self.robot, self.arms, self.backend, self.impl = robot, arms, backend, impl
        self.randomization = randomization

        m = copy.deepcopy(robot.model)
        contacts = task.contacts if contacts is None else contacts
        self.contact_geoms = None  # names of the only colliding geoms, or None: all (where contacts are on)
        if not isinstance(contacts, (bool, np.bool_, int)):  # "tool" or geom names
            self.contact_geoms, contacts = _only_colliding(m, robot, contacts), True
        contacts = bool(contacts)
        if not contacts:
            m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        if backend == "mjx":  # fixed, small iteration counts: fast and reverse-mode friendly
            solver_iterations = 4 if solver_iterations is None else solver_iterations
            ls_iterations = 8 if ls_iterations is None else ls_iterations
        # the C engine exits early at its tolerance: keep the model's (converged) settings unless asked
        if solver_iterations is not None:
            m.opt.iterations = int(solver_iterations)
        if ls_iterations is not None:
            m.opt.ls_iterations = int(ls_iterations)
        self.model = m
        self.control_dt = 1.0 / cfg.update_frequency
        sub = physics_substeps or max(1, int(round(self.control_dt / m.opt.timestep)))
        if abs(sub * m.opt.timestep - self.control_dt) > 1e-9:
            raise ValueError(f"control period {self.control_dt} s is not a multiple of the timestep {m.opt.timestep} s")
        self.physics_substeps = sub
        self.contacts = contacts
        self.n_arms, self.n_joints = len(arms), n
        self.layout = _backend.Layout.of(m, arms, sub, self.control_dt, contacts)
        self.engine = _backend.make(backend, self.layout, impl=impl)
        self._tau_max = np.stack([a.tau_max for a in arms])
        self.table_geoms = self.layout.table_geoms
        self.home = self._home_pose()
        self.task = task.bind(self)
        if home is not None:
            self.home = home
        self._cache = {}

    # deprecated spellings of the layout's indices (kept for scripts that used them)
    _qadr = property(lambda self: self.layout.qpos_adr)
    _dadr = property(lambda self: self.layout.dof_adr)
    _act = property(lambda self: self.layout.actuators)
    _flange_body = property(lambda self: self.layout.flange_bodies)
    _mjx = property(lambda self: getattr(self.engine, "_mx", None))  # the built mjx.Model, or None

    @property
    def model_randomized(self) -> bool:
        """Whether :attr:`randomization` draws per-env model fields (payload, joint damping/friction).

        The backends decide from each state's ``model.randomized`` (set by :meth:`reset`)."""
        return self.randomization.draws_model

    @property
    def mjx_model(self):
        """The ``mjx.Model`` of an MJX env."""
        if self.backend != "mjx":
            raise AttributeError("mjx_model: this env runs on MuJoCo's C engine")
        return self.engine.mjx_model

    @staticmethod
    def default_config(n_joints: int, **overrides) -> ix.ControllerConfig:
        """The simulation's default controller: filters 0.999 (time constant ~0.145 s) and the exact
        nullspace projector (SVD-free ``exact_solver="cholesky"``: ~30x cheaper than the SVD for a batch, same
        torque to ~1e-8 relative away from singularities); ``overrides`` replace any field (e.g. ``filter_pose=1.0`` to stream a moving
        reference unfiltered)."""
        kw = dict(filter_pose=0.999, filter_stiffness=0.999, filter_nullspace=0.999, filter_wrench=0.999,
                  nullspace="exact", exact_solver="cholesky")
        kw.update(overrides)
        return ix.ControllerConfig(n_joints=int(n_joints), **kw)

    # ------------------------------------------------------------------------------------------ set-up

    def measure_at(self, qpos: np.ndarray, qvel: Optional[np.ndarray] = None) -> list:
        """Per arm :func:`impedax.measure.measure_mujoco` (numpy) of the env's model at ``qpos`` (nq,)
        after ``mj_forward``: host-side set-up (home pose, reset, task references), not the loop's path.

        Runs on a scratch ``MjData`` of the env (``mj_resetData`` first: what a fresh one would give)."""
        with _SCRATCH_LOCK:
            d = self._scratch_data()
            mujoco.mj_resetData(self.model, d)
            d.qpos[:] = qpos
            if qvel is not None:
                d.qvel[:] = qvel
            mujoco.mj_forward(self.model, d)
            return [measure_mujoco(self.model, d, a) for a in self.arms]

    def _scratch_data(self) -> mujoco.MjData:
        """The env's scratch ``MjData`` of :attr:`model` (a new one if the model was replaced)."""
        s = self.__dict__.get("_scratch")
        if s is None or s[0] is not self.model:
            s = self._scratch = (self.model, mujoco.MjData(self.model))
        return s[1]

    def _measure_poses(self, qpos: np.ndarray):
        """(q (B, A, n), position (B, A, 3), orientation (B, A, 4)) of :func:`impedax.measure.measure_mujoco`
        at each row of ``qpos`` (B, nq), float64, bitwise the same: ``mj_kinematics`` (the first stage of
        ``mj_forward``; these fields depend on nothing else) on the scratch data, then its arithmetic
        vectorised over the batch (the same NumPy operations: element-wise products and per-env matmuls)."""
        m, arms = self.model, self.arms
        B = qpos.shape[0]
        xpos, xmat = np.empty((B, m.nbody, 3)), np.empty((B, m.nbody, 9))
        xquat, site_xpos = np.empty((B, m.nbody, 4)), np.empty((B, m.nsite, 3))
        with _SCRATCH_LOCK:
            d = self._scratch_data()
            mujoco.mj_resetData(m, d)
            for b in range(B):
                d.qpos[:] = qpos[b]
                mujoco.mj_kinematics(m, d)
                xpos[b], xmat[b], xquat[b], site_xpos[b] = d.xpos, d.xmat, d.xquat, d.site_xpos
        q, pos, quat = [], [], []
        for a in arms:
            site, base = int(a.site_id), int(a.base_body_id)
            rot_t = np.swapaxes(xmat[:, base].reshape(B, 3, 3), -1, -2)
            pos.append(np.matmul(rot_t, (site_xpos[:, site] - xpos[:, base])[..., None])[..., 0])
            q_site = ori.multiply_np(xquat[:, m.site_bodyid[site]], m.site_quat[site])
            base_conj = np.asarray(xquat[:, base], dtype=float) * np.array([1.0, -1.0, -1.0, -1.0])
            quat.append(ori.multiply_np(base_conj, q_site))
            q.append(np.array(qpos[:, np.asarray(a.qpos_adr)], dtype=float))
        return np.stack(q, 1), np.stack(pos, 1), np.stack(quat, 1)

    def _home_pose(self) -> HomePose:
        ms = self.measure_at(self.robot.make_data().qpos)
        return HomePose(q=np.stack([np.asarray(mm.q) for mm in ms]),
                        position=np.stack([np.asarray(mm.position) for mm in ms]),
                        orientation=np.stack([np.asarray(mm.orientation) for mm in ms]))

    def nominal_model_params(self, batch: int) -> ModelParams:
        """The env's own model fields tiled over ``batch`` envs (numpy; ``randomized=False``)."""
        m = self.model
        tile = lambda x: np.broadcast_to(np.asarray(x, float), (batch,) + np.shape(x)).copy()  # noqa: E731
        return ModelParams(tile(m.body_mass), tile(m.body_ipos), tile(m.body_inertia), tile(m.dof_damping),
                           tile(m.dof_frictionloss))

    def _randomize_model(self, key, batch, randomization: Optional[Randomization] = None) -> ModelParams:
        r, m = randomization or self.randomization, self.model
        mp = self.nominal_model_params(batch)
        if not r.draws_model:
            return mp
        k1, k2, k3 = jax.random.split(key, 3)
        u = lambda k, shape, lo_hi: np.asarray(jax.random.uniform(k, shape, minval=lo_hi[0], maxval=lo_hi[1]))  # noqa
        if r.payload_mass[1] > 0:
            pm = u(k1, (batch, self.n_arms), r.payload_mass)
            for i, arm in enumerate(self.arms):
                b = int(self.layout.flange_bodies[i])
                r_site = np.asarray(m.site_pos[arm.site_id])  # payload at the site, body frame
                m0, c0 = mp.body_mass[:, b].copy(), mp.body_ipos[:, b].copy()
                mt = m0 + pm[:, i]
                c = (m0[:, None] * c0 + pm[:, i, None] * r_site) / mt[:, None]
                # parallel-axis terms (diagonal approximation in the body's inertia frame)
                d0, d1 = c0 - c, r_site - c
                par = lambda dd, mm: mm[:, None] * (np.sum(dd * dd, -1, keepdims=True) - dd * dd)  # noqa
                mp.body_inertia[:, b] += par(d0, m0) + par(d1, pm[:, i])
                mp.body_mass[:, b], mp.body_ipos[:, b] = mt, c
        mp.dof_damping[:] *= u(k2, (batch, 1), r.joint_damping_scale)
        mp.dof_frictionloss[:] *= u(k3, (batch, 1), r.friction_scale)
        return mp.replace(randomized=True)

    # ------------------------------------------------------------------------------------------ reset

    def reset(self, key, batch_size=1, randomization: Optional[Randomization] = None) -> SimState:
        """Initial states of ``batch_size`` envs drawn from ``key`` (pure: the env is not changed).

        Args:
          key: a PRNG key; the same key gives the same draws, different keys different ones.
          batch_size: number of envs B (an int or a 1-tuple ``(B,)``).
          randomization: replaces the env's :class:`Randomization` for this reset only (the drawn model
            fields travel in ``state.model``, which the backends use).

        Draws: initial joint offsets (``q_noise``), payload mass at each flange, joint damping and
        friction scales, and the task's own state (e.g. :class:`Reach` targets). The controller starts
        holding the initial pose and filters towards the task's reference.
        """
        if isinstance(batch_size, (tuple, list)):
            if len(batch_size) != 1:
                raise ValueError(f"batch_shape must be one-dimensional, got {tuple(batch_size)}")
            batch_size = batch_size[0]
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        rnd = self.randomization if randomization is None else randomization
        B, A, n = int(batch_size), self.n_arms, self.n_joints
        kq, km, kt, kp = _split4(key)
        q0 = np.broadcast_to(self.home.q, (B, A, n)).copy()
        if rnd.q_noise > 0:
            q0 += np.asarray(jax.random.uniform(kq, (B, A, n), minval=-1.0, maxval=1.0)) * rnd.q_noise
            q0 = np.clip(q0, np.stack([a.q_min for a in self.arms]), np.stack([a.q_max for a in self.arms]))
        mp = self._randomize_model(km, B, rnd)
        qpos = np.broadcast_to(self._qpos_start(), (B, self.model.nq)).copy()
        for i in range(A):
            qpos[:, self.layout.qpos_adr[i]] = q0[:, i]
        # the controller starts holding the initial pose, then filters towards the task reference
        dtype = jnp.result_type(float)
        if B > 1 and rnd.q_noise <= 0:  # every env starts at the same pose: measure it once
            pose0 = tuple(np.broadcast_to(x, (B,) + x.shape[1:]) for x in self._measure_poses(qpos[:1]))
        else:
            pose0 = self._measure_poses(qpos)
        pose0 = tuple(np.asarray(x, dtype) for x in pose0)
        task_state, cstate, keys, cmds = self._reset_jax(B, dtype)(kt, kp, *pose0)
        for c in cmds:  # ix.init's value checks (jitted above: they need concrete values)
            validate(self.config, command=c)
        state = SimState(physics=self.engine.init(qpos, mp), controller=cstate, task=task_state,
                         model=self.engine.model_params(mp), time=jnp.zeros(B, dtype),
                         contact_force=jnp.zeros((B, A), dtype), key=keys)
        return self.engine.place(state)

    def _qpos_start(self) -> np.ndarray:
        """The model's ``qpos`` before the arms' start pose is written: its ``home`` keyframe, else ``qpos0``."""
        key_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_KEY, "home")
        return self.model.key_qpos[key_id] if key_id >= 0 else self.model.qpos0

    def _reset_jax(self, B: int, dtype):
        """The JAX rest of :meth:`reset` for ``B`` envs: ``(kt, kp, q0, position0, orientation0) ->
        (task_state, controller_state, keys, (command, current))``, a :class:`_Replay` (traced once, replayed
        op by op: bitwise the eager result) cached for the current :attr:`task` and :attr:`config` (by
        identity) and :attr:`home` (by identity and contents: the home is closed over, as eagerly)."""
        task, cfg, home, A = self.task, self.config, self.home, self.n_arms
        ck = ("reset", B, np.dtype(dtype).name)
        hsig = _home_signature(home)
        hit = self._cache.get(ck)
        if hit is not None and hit[0] is task and hit[1] is cfg and hit[2] is home and hit[3] == hsig:
            return hit[4]

        def run(kt, kp, q0, position0, orientation0):
            task_state = jax.vmap(lambda k: task.init(k, home))(jax.random.split(kt, B))
            ref = jax.vmap(lambda ts: task.reference(ts, 0.0))(task_state)
            # only the pose enters the state (command, current, ix.init): the Jacobian, mass matrix and bias
            # are not measured (the fixed impedance_policy reads the reference only)
            meas0 = ix.Measurement(q0, jnp.zeros_like(q0), position0, orientation0, None)
            obs = Observation(meas0, ref, jnp.zeros(B), jnp.zeros((B, A)))
            cmd = jax.vmap(lambda o: impedance_policy(o, Gains.default()))(obs)
            current = cmd.replace(position=meas0.position, orientation=meas0.orientation, nullspace_q=meas0.q,
                                  wrench=jnp.zeros_like(cmd.wrench))
            cstate = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), ix.init(cfg, cmd, current=current))
            return task_state, cstate, jax.random.split(kp, B), (cmd, current)

        fn = _Replay(run)
        self._cache[ck] = (task, cfg, home, hsig, fn)
        return fn

    # ------------------------------------------------------------------------------------------ step

    def step(self, state: SimState, params=None, policy: Policy = impedance_policy, jit: bool = True):
        """One control period of every env: ``(state, outputs)`` (pure: neither ``self`` nor ``state`` change).

        Args:
          state: from :meth:`reset` or a previous step.
          params: the policy's parameters (default ``Gains.default()``), shared by all envs; a policy
            with the attribute ``batched_params = True`` gets one per env (B leading, e.g. a Command).
          policy: ``(observation, params, key) -> Command`` for one env's arms (``key``: fresh per env and
            step, unless the policy has the attribute ``uses_key = False``).
          jit: MJX: jit the step (False inside your own ``jit``/``grad``/``scan``); the C engine runs host
            code with one jitted call in any case.

        Returns:
          the next state, and a dict of (B, A, ...) outputs: every name of :data:`impedax.sim.RECORDABLE`
          plus ``jacobian`` (the measured (B, A, 6, n) Jacobian).
        """
        params = Gains.default() if params is None else params
        if not jit:
            return self._step(state, params, policy)
        key = ("step", policy)
        if key not in self._cache:
            self._cache[key] = self.engine.jit(functools.partial(self._step, policy=policy))
        return self._cache[key](state, params)

    def _step(self, state, params, policy):
        control = self.control_fn(policy)
        inputs = (state.controller, state.task, state.time, params, state.key, state.contact_force)
        physics, cf, (cstate, t, keys), out = self.engine.step(state.physics, state.model, control, inputs)
        out = dict(out)
        out["contact_force"] = cf
        return state.replace(physics=physics, controller=cstate, time=t, contact_force=cf, key=keys), out

    def control_fn(self, policy: Policy):
        """The batched measurement-to-torque function of ``policy`` that the backends call (see
        :mod:`impedax.sim.backend`): ``(meas (B, A, ...), inputs) -> (tau, disturbance, (controller, time,
        keys), outputs)`` with ``inputs = (controller, task, time, params, keys, contact_force)``. Cached per
        policy (the C backend jits it once)."""
        key = ("control", policy)
        if key not in self._cache:
            batched = bool(getattr(policy, "batched_params", False))

            disturbs = type(self.task).disturbance is not Task.disturbance  # the base task's: none
            keyed = bool(getattr(policy, "uses_key", True))  # a deterministic policy: no split per step

            def one(c, m, s, t, p, k, f):
                k, sub = jax.random.split(k) if keyed else (k, k)
                tau, c, out = self.control(c, m, s, t, p, sub, f, policy)
                return tau, c, out, k, self.task.disturbance(s, t) if disturbs else None

            def control(meas, inputs):
                cstate, ts, t, params, keys, cf = inputs
                tau, c, out, k, dist = jax.vmap(one, in_axes=(0, 0, 0, 0, 0 if batched else None, 0, 0))(
                    cstate, meas, ts, t, params, keys, cf)
                out["jacobian"] = meas.jacobian
                return tau, dist, (c, t + self.control_dt, k), out

            self._cache[key] = control
        return self._cache[key]

    def control(self, cstate, meas, task_state, t, params, key, contact_force, policy: Policy, filters=None):
        """One env's policy + controller (pure JAX, arm axis leading): ``(tau (A, n), cstate, outputs)``.

        ``filters``: optional traced :class:`impedax.FilterParams` passed to :func:`impedax.step` (tuning)."""
        ref = self.reference(task_state, t)
        obs = Observation(meas, ref, t, contact_force)
        cmd = policy(obs, params, key)
        step = _fused.step if self.controller_kernel == "fused" else ix.step
        tau, cstate, info = step(self.config, cstate, meas, cmd, filters=filters)
        pos_err = meas.position - ref.position
        ori_err = ori.orientation_error(meas.orientation, ref.orientation)
        out = dict(position=meas.position, orientation=meas.orientation, q=meas.q, dq=meas.dq, tau=tau,
                   tau_controller=cstate.tau, pose_error=info.pose_error,
                   tracking_error=jnp.concatenate([pos_err, ori_err], -1),
                   reference_position=ref.position, stiffness=cstate.stiffness, wrench=cstate.wrench,
                   commanded_force=-ref.wrench[:, 2], active=ref.active)
        return tau, cstate, out

    def reference(self, task_state, t):
        """The task's reference at ``t`` with its twist ``velocity`` and ``acceleration`` (A, 6) filled in:
        time derivatives of the reference pose by forward-mode AD (root frame; for a unit quaternion q,
        angular velocity ``w = 2 vec(q' q*)`` and acceleration ``2 vec(q'' q*)``)."""
        t = jnp.asarray(t, jnp.result_type(float))
        one = jnp.ones_like(t)

        def unit_ref(tt):
            r = self.task.reference(task_state, tt)
            o = r.orientation  # unit length; the norm's sum unrolled (no reduction: one GPU kernel less per step)
            return r.replace(orientation=o / jnp.sqrt(small_sum(o * o, -1, keepdims=True)))

        def d1(tt):
            return jax.jvp(unit_ref, (tt,), (one,))

        ref0 = self.task.reference(task_state, t)
        if ref0.velocity is not None and ref0.acceleration is not None:  # the task provides its own
            return ref0
        (ref, dref), (_, ddref) = jax.jvp(d1, (t,), (one,))
        qc = ori.conjugate(ref.orientation)
        omega = 2.0 * ori.multiply(dref.orientation, qc)[..., 1:]
        alpha = 2.0 * ori.multiply(ddref.orientation, qc)[..., 1:]
        return ref.replace(velocity=jnp.concatenate([dref.position, omega], -1),
                           acceleration=jnp.concatenate([ddref.position, alpha], -1))

    def flange_xfrc(self, wrench, site_pos, com_pos, base_rot):
        """MuJoCo ``xfrc_applied`` rows (A, 6) of the flange bodies for a wrench (A, 6) acting at the
        flange sites in the arms' root frames (see :func:`impedax.sim.backend.flange_xfrc`); numpy or jax."""
        return _flange_xfrc(jnp if isinstance(wrench, jax.Array) else np, wrench, site_pos, com_pos, base_rot)

    @staticmethod
    def _mjx_module():
        from impedax.sim.mjx_backend import mjx_module

        return mjx_module()
