"""The physics backend interface of :class:`impedax.sim.Env`, and the static model layout both backends share.

An :class:`Env` picks one backend object at construction (:func:`make`): :class:`~impedax.sim.mjx_backend.MJXBackend`
(MuJoCo MJX, pure JAX: jit, vmap, grad) or :class:`~impedax.sim.c_backend.CBackend` (MuJoCo's C engine on
the host, one ``MjData`` per env). Everything above it (``Env.step``, :func:`impedax.sim.rollout`,
:func:`impedax.sim.evaluate`, tuning) talks to this interface only.

One control period, on either backend (``Backend.step``): the position/velocity stages of the physics, the
arms' measurement (the backend's one measurement path, ``Backend.measure``), the caller's ``control``
function (policy + controller, pure JAX, batched), actuation of its torques and external wrenches,
integration and ``substeps - 1`` more physics steps with the torque held, then the contact force on each
arm (``Backend.contact_force``).

``control(measurement, inputs) -> (tau, disturbance, inputs, outputs)``: ``measurement`` an
:class:`impedax.Measurement` (B, A, ...); ``inputs`` any pytree the caller threads through (controller and
task state, time, keys, parameters); ``tau`` (B, A, n) joint torques [Nm]; ``disturbance`` (B, A, 6) an
external wrench at each flange site in its arm's root frame [N, Nm], or ``None`` for none (a task without a
disturbance: the flange bodies' ``xfrc_applied`` stay zero and are not written, one GPU kernel less per step);
``outputs`` a dict of (B, ...) arrays.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional, Protocol, Tuple

import mujoco
import numpy as np

Array = Any
ControlFn = Callable[[Any, Any], Tuple[Array, Array, Any, dict]]


@dataclasses.dataclass(frozen=True, eq=False)
class Layout:
    """Static description of the simulated model: the ``MjModel`` and the arms' indices in it (numpy).

    Attributes:
      model: the env's ``mujoco.MjModel`` (options as the env set them; the backends read it when they
        first step, so changes to its options made right after building the env are seen).
      arms: the :class:`impedax.robots.Arm` s; qpos_adr, dof_adr, actuators: (A, n) indices;
      sites, bases, flange_bodies: (A,) site, root body and site-body ids; table_geoms: ids of the geoms whose
      name starts with "table"; geom_arm: (ngeom,) index of the arm owning each geom (-1: none);
      substeps: physics steps per control period; control_dt: control period [s]; contacts: collisions on.
    """

    model: mujoco.MjModel
    arms: tuple
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    actuators: np.ndarray
    sites: np.ndarray
    bases: np.ndarray
    flange_bodies: np.ndarray
    table_geoms: np.ndarray
    geom_arm: np.ndarray
    substeps: int
    control_dt: float
    contacts: bool

    @classmethod
    def of(cls, model: mujoco.MjModel, arms, substeps: int, control_dt: float, contacts: bool) -> "Layout":
        act = np.stack([a.actuator_ids for a in arms])
        if np.any(act < 0):
            raise ValueError("every controlled joint needs a motor actuator")
        sites = np.array([a.site_id for a in arms])
        table = np.array([i for i in range(model.ngeom)
                          if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or "").startswith("table")],
                         dtype=int)
        return cls(model=model, arms=tuple(arms), qpos_adr=np.stack([a.qpos_adr for a in arms]),
                   dof_adr=np.stack([a.dof_adr for a in arms]), actuators=act, sites=sites,
                   bases=np.array([a.base_body_id for a in arms]), flange_bodies=np.asarray(model.site_bodyid[sites]),
                   table_geoms=table, geom_arm=_geom_arm(model, arms), substeps=int(substeps),
                   control_dt=float(control_dt), contacts=bool(contacts))

    @property
    def n_arms(self) -> int:
        return len(self.arms)


def _geom_arm(m: mujoco.MjModel, arms) -> np.ndarray:
    """geom id -> index of the arm owning it (-1: none), from the bodies' subtrees."""
    owner = -np.ones(m.nbody, int)
    for i, arm in enumerate(arms):
        for b in range(m.nbody):
            p = b
            while p > 0 and p != arm.base_body_id:
                p = m.body_parentid[p]
            if p == arm.base_body_id:
                owner[b] = i
    return owner[m.geom_bodyid]


def measure_frames(layout: Layout, raw: dict, jacp, jacr):
    """(B, A, ...) :class:`impedax.Measurement` s (root frames, translation rows first: the math of
    :func:`impedax.measure.measure_mujoco`, batched, jnp) from per-env world-frame quantities: ``raw`` holds
    MuJoCo's ``qpos`` (B, nq), ``qvel`` (B, nv), ``xpos`` (B, nbody, 3), ``xquat`` (B, nbody, 4), ``xmat``
    (B, nbody, 9), ``site_xpos`` (B, nsite, 3), ``mass`` (B, nv, nv) and ``qfrc_bias`` (B, nv); ``jacp``, ``jacr``
    (B, A, 3, n) the world-frame site Jacobians of the arms' joints."""
    import jax
    import jax.numpy as jnp

    from impedax import orientation as ori
    from impedax.linalg import small_sum
    from impedax.types import Measurement

    L, dtype = layout, raw["xpos"].dtype
    sites, bases = L.sites, L.bases
    rot_t = jnp.swapaxes(raw["xmat"][:, bases].reshape(-1, len(bases), 3, 3), -1, -2)  # (B, A, 3, 3)
    # products as elementwise sums over the 3 axis (no dot: a library call per product on the CPU)
    position = small_sum(rot_t * (raw["site_xpos"][:, sites] - raw["xpos"][:, bases])[..., None, :], -1)
    rotate = lambda j: small_sum(rot_t[..., None] * j[..., None, :, :], -2)  # noqa: E731  (R^T j)
    jac = jnp.concatenate([rotate(jacp), rotate(jacr)], -2)
    q_site = ori.multiply(raw["xquat"][:, L.flange_bodies], jnp.asarray(L.model.site_quat[sites], dtype))
    orientation = ori.multiply(ori.conjugate(raw["xquat"][:, bases]), q_site)
    mass = jax.vmap(lambda d: raw["mass"][:, d[:, None], d[None, :]], out_axes=1)(L.dof_adr)
    return Measurement(q=raw["qpos"][:, L.qpos_adr], dq=raw["qvel"][:, L.dof_adr], position=position,
                       orientation=orientation, jacobian=jac, mass_matrix=mass, bias=raw["qfrc_bias"][:, L.dof_adr])


def table_contact_arms(xp, layout: Layout, geom):
    """(ncon, A) 0/1: contact i (geom pair ``geom[i]``, (ncon, 2)) is between arm a's geoms and the table."""
    table = xp.asarray(layout.table_geoms)
    g1_table, g2_table = xp.isin(geom[:, 0], table), xp.isin(geom[:, 1], table)
    other = xp.where(g1_table, geom[:, 1], geom[:, 0])
    return (xp.asarray(layout.geom_arm)[other][:, None] == xp.arange(layout.n_arms)[None]) & \
        (g1_table | g2_table)[:, None]


def wrench_or_zeros(wrench, tau):
    """A control function's disturbance as an array: ``wrench``, or zeros (B, A, 6) like ``tau`` (B, A, n) for
    ``None`` (no disturbance)."""
    if wrench is not None:
        return wrench
    import jax.numpy as jnp

    return jnp.zeros(tau.shape[:-1] + (6,), tau.dtype)


def flange_xfrc(xp, wrench, site_pos, com_pos, base_rot):
    """MuJoCo ``xfrc_applied`` rows (A, 6) of the flange bodies for a wrench (A, 6) acting at the flange
    sites in the arms' root frames: world force ``R_b f`` and moment ``R_b m + (p_site - p_com) x R_b f``
    (``xfrc_applied`` acts at the body's centre of mass). ``xp``: ``numpy`` or ``jax.numpy``."""
    f = xp.einsum("aij,aj->ai", base_rot, wrench[:, :3])
    m = xp.einsum("aij,aj->ai", base_rot, wrench[:, 3:]) + xp.cross(site_pos - com_pos, f)
    return xp.concatenate([f, m], -1)


class Backend(Protocol):
    """What :class:`impedax.sim.Env` and the drivers need from a physics engine.

    Attributes:
      name: ``"mjx"`` or ``"mujoco"``.
      traceable: ``step`` is pure JAX (jit/vmap/grad, ``lax.scan``); False: host code with one jitted call.
      layout: the :class:`Layout`.
    """

    name: str
    traceable: bool
    layout: Layout

    def init(self, qpos: np.ndarray, model) -> Any:
        """Physics state of B envs at rest at ``qpos`` (B, nq) with model fields ``model`` (ModelParams)."""

    def model_params(self, model):
        """``model`` (numpy ModelParams) in the form this backend's states carry."""

    def step(self, physics, model, control: ControlFn, inputs) -> tuple:
        """One control period of B envs: ``(physics, contact_force (B, A), inputs, outputs)``."""

    def measure(self, sensed) -> Any:
        """The arms' :class:`impedax.Measurement` (B, A, ...) from what the position/velocity stages left."""

    def contact_force(self, physics) -> Array:
        """(B, A) normal force of each arm's contacts with the table geoms [N]."""

    def loop(self, body: Callable, carry, n_steps: int, progress: Optional[str] = None):
        """``body(carry, k) -> (carry, y)`` for k = 0..n_steps-1: ``(carry, ys stacked on a leading T axis)``."""

    def jit(self, fn: Callable) -> Callable:
        """``fn`` compiled as this backend runs it (``jax.jit``, or ``fn`` itself for host code)."""

    def compile(self, fn: Callable, *args) -> Tuple[Callable, float]:
        """``fn`` compiled ahead of time for ``args`` and the seconds it took (0.0 where nothing compiles)."""

    def checkpoint(self, fn: Callable, policy=None) -> Callable:
        """``fn`` rematerialised in reverse mode (``jax.checkpoint`` with the remat ``policy``; ``fn`` itself
        where there is none)."""

    def truncate(self, state, k, every: Optional[int]):
        """Truncated BPTT: ``state`` with its gradient history cut when ``k % every == 0``."""

    def cut_envs(self, state, mask):
        """``state`` with the gradient history of the envs where ``mask`` (B,) is True cut (values unchanged)."""

    def place(self, state):
        """``state`` placed where this backend computes (MJX: committed to the default device)."""


def make(name: str, layout: Layout, impl: str = "jax") -> Backend:
    """The backend ``name`` ("mjx" or "mujoco") for ``layout``."""
    if name == "mjx":
        from impedax.sim.mjx_backend import MJXBackend

        return MJXBackend(layout, impl=impl)
    if name == "mujoco":
        from impedax.sim.c_backend import CBackend

        return CBackend(layout)
    raise ValueError(f"backend must be 'mujoco', 'mjx' or 'auto', got {name!r}")
