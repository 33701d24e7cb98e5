"""B MuJoCo envs as state vectors, stepped together by ``mujoco.rollout``'s C++ thread pool.

The C backend's threaded stepping (:class:`impedax.sim.c_backend.CBackend`, ``gather="state"``): no per-env
Python at all. The envs' physics are the rows of one (B, nstate) array of MuJoCo's ``mjSTATE_FULLPHYSICS``
vectors (time, qpos, qvel, act, ...); one call of :meth:`StateBatch.step` sets every env's ``ctrl`` and
``xfrc_applied`` from one (B, ncontrol) array and advances it ``substeps`` physics steps, on ``nthread``
threads (the GIL released). The measurement of the next control period is formed from qpos/qvel alone in
JAX (:mod:`impedax.tree`).

One difference from stepping each ``MjData`` in Python: ``mujoco.rollout`` starts every call from a zero
``qacc_warmstart`` (it takes one in, gives none back), so the constraint solver (joint friction, limits) is
cold-started every control period: the same solution to the solver's tolerance, possibly more iterations.
"""

from __future__ import annotations

import copy
import os
import weakref

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from impedax.sim.state import PhysicsState

FULL = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
CONTROL = int(mujoco.mjtState.mjSTATE_CTRL) | int(mujoco.mjtState.mjSTATE_XFRC_APPLIED)


def state_slices(m: mujoco.MjModel) -> dict:
    """``{"time"|"qpos"|"qvel"|"act": slice}`` of an ``mjSTATE_FULLPHYSICS`` vector (components in bit order)."""
    out, at = {}, 0
    names = {int(mujoco.mjtState.mjSTATE_TIME): "time", int(mujoco.mjtState.mjSTATE_QPOS): "qpos",
             int(mujoco.mjtState.mjSTATE_QVEL): "qvel", int(mujoco.mjtState.mjSTATE_ACT): "act"}
    bit = 1
    while bit <= FULL:
        if bit & FULL:
            n = mujoco.mj_stateSize(m, bit)
            if bit in names:
                out[names[bit]] = slice(at, at + n)
            at += n
        bit <<= 1
    if at != mujoco.mj_stateSize(m, FULL):  # pragma: no cover (MuJoCo's layout changed)
        raise RuntimeError("unexpected mjSTATE_FULLPHYSICS layout")
    return out


def env_models(base: mujoco.MjModel, B: int, mp) -> list:
    """One ``MjModel`` per env: copies with the per-env fields of ``mp`` where they were drawn per env
    (``mp.randomized``), else ``base`` B times."""
    if not mp.randomized:
        return [base] * B
    models = []
    for b in range(B):
        m = copy.deepcopy(base)
        m.body_mass[:], m.body_ipos[:], m.body_inertia[:] = mp.body_mass[b], mp.body_ipos[b], mp.body_inertia[b]
        m.dof_damping[:], m.dof_frictionloss[:] = mp.dof_damping[b], mp.dof_frictionloss[b]
        models.append(m)
    return models


def default_threads(B: int) -> int:
    """Threads for B envs: the CPUs this process may run on, at most B."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover (not Linux)
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, B))


class StateBatch:
    """B envs' physics as (B, nstate) MuJoCo state vectors and the (B, substeps, ncontrol) controls
    (``ctrl`` then ``xfrc_applied`` (nbody, 6) per env) of the next period; see the module docstring."""

    def __init__(self, base: mujoco.MjModel, B: int, mp, substeps: int, nthread: int):
        self.models = env_models(base, B, mp)
        self.slices = state_slices(base)
        nstate, ncontrol = mujoco.mj_stateSize(base, FULL), mujoco.mj_stateSize(base, CONTROL)
        self.state = np.zeros((B, nstate))
        self.out = np.zeros((B, substeps, nstate))
        self.control = np.zeros((B, substeps, ncontrol))
        self.nu, self.nbody, self.substeps = base.nu, base.nbody, substeps
        self.nthread = int(nthread)
        self.datas = [mujoco.MjData(base) for _ in range(max(1, self.nthread))]
        self.pool = mj_rollout.Rollout(nthread=self.nthread if self.nthread > 1 else 0)
        weakref.finalize(self, self.pool.close)
        self.version = 0  # bumped by every step: a Live token of an older step is stale

    def view(self, name: str) -> np.ndarray:
        """(B, n) view of one component of the state vectors: ``"time"``, ``"qpos"``, ``"qvel"``, ``"act"``."""
        return self.state[:, self.slices[name]]

    def load(self, ph: PhysicsState):
        for name in ("qpos", "qvel", "act"):
            self.view(name)[...] = np.asarray(getattr(ph, name), np.float64).reshape(self.view(name).shape)
        self.view("time")[...] = np.asarray(ph.time, np.float64).reshape(-1, 1)

    def read(self) -> PhysicsState:
        B = self.state.shape[0]
        return PhysicsState(qpos=self.view("qpos").copy(), qvel=self.view("qvel").copy(),
                            act=self.view("act").copy(), qacc_warmstart=np.zeros((B, self.models[0].nv)),
                            time=self.view("time")[:, 0].copy())

    def set_control(self, ctrl_cols, ctrl, xfrc_bodies=None, xfrc=None):
        """Next period's inputs: ``ctrl`` (B, k) into actuator columns ``ctrl_cols``; ``xfrc`` (B, A, 6) on bodies
        ``xfrc_bodies`` (A,), every other body's ``xfrc_applied`` zero (None: all zero)."""
        c = self.control[:, 0]
        c[:, np.asarray(ctrl_cols)] = ctrl
        x = c[:, self.nu:].reshape(-1, self.nbody, 6)
        x[...] = 0.0
        if xfrc is not None:
            x[:, np.asarray(xfrc_bodies)] = xfrc
        if self.substeps > 1:
            self.control[:, 1:] = self.control[:, :1]

    def step(self):
        """Every env ``substeps`` physics steps with the set controls (``mujoco.rollout``, GIL released)."""
        self.pool.rollout(self.models, self.datas, self.state, self.control, control_spec=CONTROL,
                          skip_checks=True, nstep=self.substeps, state=self.out)
        self.state[...] = self.out[:, -1]
        self.version += 1
