"""Policies: jittable ``(observation, params, key) -> Command`` functions, batched over arms.

The default, :func:`impedance_policy`, commands the task's reference with the gains in ``params`` (a
:class:`Gains` pytree): what gain tuning optimises. A learned variable-impedance policy is any function
of the same signature that also outputs stiffness and wrench (see :func:`mlp_variable_impedance`).

``key`` is a fresh PRNG key per env and step, for stochastic policies. A policy that never reads it may say so
with the attribute ``uses_key = False`` (every policy here does): the env then does not split its envs' keys
each step (their keys stay as reset drew them; one GPU kernel and one copy less per step).
"""

from __future__ import annotations

from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from impedax._struct import pytree_dataclass
from impedax.types import Command, Measurement

Array = Any


@pytree_dataclass
class Observation:
    """What a policy sees at one control step (leading axis: arms).

    Attributes:
      measurement: the arms' :class:`Measurement` (root frames).
      reference: the task's :class:`~impedax.sim.tasks.Reference` at this time.
      time: () simulated time [s].
      contact_force: (A,) normal contact force on each arm from the previous step [N].
    """

    measurement: Measurement
    reference: Any
    time: Array
    contact_force: Array


def _strong(x):
    """``x`` as a strongly typed array of JAX's default float."""
    return jnp.asarray(x, jnp.result_type(float))


@pytree_dataclass
class Gains:
    """Impedance gains (the default policy's parameters); scalars broadcast, arms share them.

    Attributes:
      stiffness: (6,) [N/m x3, Nm/rad x3]; damping_factors: (6,) [-];
      nullspace_stiffness: () [Nm/rad]; nullspace_damping_factor: () [-];
      damping: optional (6,) explicit Cartesian damping [Ns/m, Nms/rad] replacing the factor rule.
    """

    stiffness: Array
    damping_factors: Array
    nullspace_stiffness: Array
    nullspace_damping_factor: Array
    damping: Optional[Array] = None

    @classmethod
    def of(cls, stiffness, damping_factors, nullspace_stiffness, nullspace_damping_factor, damping=None) -> "Gains":
        """Gains as strongly typed arrays of JAX's default float (Python numbers would make weakly typed ones: a
        jitted function called with these and then with tuned gains, strongly typed, would compile twice)."""
        return cls(_strong(stiffness), _strong(damping_factors), _strong(nullspace_stiffness),
                   _strong(nullspace_damping_factor), None if damping is None else _strong(damping))

    @classmethod
    def default(cls, translational=500.0, rotational=50.0, nullspace=10.0, damping_factor=1.0) -> "Gains":
        """The reference library's typical gains: K = 500 N/m / 50 Nm/rad, unit damping factors."""
        return cls.of([translational] * 3 + [rotational] * 3, [damping_factor] * 6, nullspace, 1.0)

    @classmethod
    def teaching(cls, damping=(40.0, 40.0, 40.0, 4.0, 4.0, 4.0)) -> "Gains":
        """Kinesthetic teaching: zero stiffness, explicit damping so the arm stops when released."""
        return cls.of(np.zeros(6), np.ones(6), 0.0, 1.0, damping)

    @classmethod
    def wiping(cls, translational=800.0, rotational=60.0, z_damping=40.0) -> "Gains":
        """Force control along root z: zero z stiffness (the wrench sets the force), damped, stiff elsewhere."""
        k = np.array([translational, translational, 0.0, rotational, rotational, rotational], float)
        d = 2.0 * np.sqrt(k)
        d[2] = z_damping
        return cls.of(k, np.ones(6), 5.0, 1.0, d)


def _per_arm(x, a, size):
    x = jnp.asarray(x)
    return jnp.broadcast_to(x, (a,) + ((size,) if size else ()))


def impedance_policy(obs: Observation, gains: Gains, key=None) -> Command:
    """Command the task reference with fixed ``gains`` (all arms alike)."""
    ref = obs.reference
    a, n = ref.nullspace_q.shape
    return Command(
        position=ref.position, orientation=ref.orientation,
        stiffness=_per_arm(gains.stiffness, a, 6),
        nullspace_stiffness=_per_arm(gains.nullspace_stiffness, a, 0),
        damping_factors=_per_arm(gains.damping_factors, a, 6),
        nullspace_damping_factor=_per_arm(gains.nullspace_damping_factor, a, 0),
        nullspace_q=ref.nullspace_q, wrench=ref.wrench,
        damping=None if gains.damping is None else _per_arm(gains.damping, a, 6),
        nullspace_damping=None,
    )


def gain_schedule_policy(obs: Observation, params, key=None) -> Command:
    """A time-varying schedule: ``params = (times (K,), gains)`` with gains leaves of shape (K, ...),
    linearly interpolated in time (a schedule can be tuned like fixed gains)."""
    times, gains = params
    t = obs.time
    interp = lambda v: jax.vmap(lambda col: jnp.interp(t, times, col), in_axes=-1, out_axes=-1)(  # noqa: E731
        v.reshape(v.shape[0], -1)).reshape(v.shape[1:])
    return impedance_policy(obs, jax.tree_util.tree_map(interp, gains), key)


@pytree_dataclass
class GainSchedule:
    """Time-varying impedance gains on K knots spread uniformly over ``[0, duration]`` (seconds of task
    time), blended by a uniform cubic B-spline (C2-smooth in time; every blended gain is a convex combination
    of four neighbouring knots, so it stays inside the knots' bounds: positive stiffness stays positive).

    Attributes:
      knots: a :class:`Gains` whose leaves have a leading knot axis K (stiffness (K, 6), damping_factors
        (K, 6), nullspace_stiffness (K,), nullspace_damping_factor (K,), damping None or (K, 6)).
      duration: () [s]; after it the last knots hold.
    """

    knots: Gains
    duration: Array

    @classmethod
    def constant(cls, gains: Gains, n_knots: int, duration: float) -> "GainSchedule":
        """A schedule that holds ``gains`` at every one of ``n_knots`` knots over ``duration`` [s]."""
        if int(n_knots) < 2:
            raise ValueError("a schedule needs >= 2 knots")
        tile = lambda x: None if x is None else jnp.stack([jnp.asarray(x)] * int(n_knots))  # noqa: E731
        k = Gains(tile(gains.stiffness), tile(gains.damping_factors), tile(gains.nullspace_stiffness),
                  tile(gains.nullspace_damping_factor), tile(gains.damping))
        return cls(k, jnp.asarray(float(duration)))

    def at(self, t) -> Gains:
        """The blended :class:`Gains` at time ``t`` [s] (traceable, differentiable in the knots and in t)."""
        leaves = jax.tree_util.tree_leaves(self.knots)
        n = leaves[0].shape[0]
        u = jnp.clip(jnp.asarray(t) / self.duration, 0.0, 1.0) * (n - 1)
        i = jnp.clip(jnp.floor(u), 0, n - 2)
        f = u - i
        w = jnp.stack([(1 - f) ** 3, 3 * f ** 3 - 6 * f ** 2 + 4, -3 * f ** 3 + 3 * f ** 2 + 3 * f + 1, f ** 3]) / 6.0
        idx = jnp.clip(i.astype(jnp.int32) + jnp.arange(-1, 3), 0, n - 1)  # clamped ends: repeated end knots
        return jax.tree_util.tree_map(lambda v: jnp.tensordot(w.astype(v.dtype), v[idx], axes=1), self.knots)


def schedule_policy(obs: Observation, params: GainSchedule, key=None) -> Command:
    """:func:`impedance_policy` with the gains of a :class:`GainSchedule` at the observation's time."""
    return impedance_policy(obs, params.at(obs.time), key)


def init_mlp(key, sizes=(13, 32, 32, 7)):
    """Weights of a small MLP for :func:`mlp_variable_impedance` (input 13, output 7 by default)."""
    params = []
    for k, (i, o) in zip(jax.random.split(key, len(sizes) - 1), zip(sizes[:-1], sizes[1:])):
        params.append((jax.random.normal(k, (i, o)) * (1.0 / jnp.sqrt(i)) * 0.1, jnp.zeros(o)))
    return params


def _mlp_features(obs: Observation):
    """(A, 13) MLP input per arm: position error [0.1 m], end-effector twist [m/s, rad/s] (root frame), contact
    normal force [10 N], zero-padded."""
    m, ref = obs.measurement, obs.reference
    err = m.position - ref.position
    twist = jnp.einsum("aij,aj->ai", m.jacobian, m.dq)
    x = jnp.concatenate([err * 10.0, twist, obs.contact_force[:, None] / 10.0], -1)  # (A, 7)
    return jnp.concatenate([x, jnp.zeros(x.shape[:-1] + (13 - x.shape[-1],))], -1)


def _mlp_forward(weights, x):
    """A tanh MLP: ``weights`` a sequence of ``(w, b)`` layers, linear output."""
    for i, (w, b) in enumerate(weights):
        x = x @ w + b
        if i < len(weights) - 1:
            x = jnp.tanh(x)
    return x


def mlp_variable_impedance(obs: Observation, params, key=None, k_min=50.0, k_max=1500.0, f_max=20.0) -> Command:
    """A learned variable-impedance policy: an MLP maps (pose error, twist, contact force) to translational
    stiffness (3, in [k_min, k_max] N/m) and a feed-forward force (3, |f| <= f_max N) added to the reference
    wrench; rotational stiffness stays at 50 Nm/rad. ``params`` from :func:`init_mlp`. It cannot represent
    gains outside those ranges; :func:`residual_mlp_impedance` varies any :class:`Gains` instead."""
    ref = obs.reference
    x = _mlp_forward(params, _mlp_features(obs))
    k_t = k_min + (k_max - k_min) * jax.nn.sigmoid(x[:, :3] + 0.5)
    f = f_max * jnp.tanh(x[:, 3:6])
    a = k_t.shape[0]
    stiffness = jnp.concatenate([k_t, jnp.full((a, 3), 50.0)], -1)
    gains = Gains(stiffness, jnp.ones(6), jnp.asarray(10.0), jnp.asarray(1.0))
    cmd = impedance_policy(obs, gains, key)
    return cmd.replace(stiffness=stiffness, wrench=ref.wrench + jnp.concatenate([f, jnp.zeros((a, 3))], -1))


@pytree_dataclass
class ResidualMLP:
    """Variable impedance around constant gains: an MLP of the observation scales the base gains per step.

    Attributes:
      base: the :class:`Gains` the policy varies (tuned with the weights, in its own bounds).
      weights: ``[(w, b), ...]`` tanh MLP 13 -> ... -> 12 (see :func:`residual_mlp_impedance`).
      max_log_scale: () [-]; each of the 12 outputs scales its gain by ``exp(max_log_scale * tanh(out))``,
        within ``[e^-s, e^s]`` of the base (``e^1 = 2.7x`` by default).
    """

    base: Gains
    weights: list
    max_log_scale: Array


def init_residual_mlp(key, base: Gains, hidden=(32, 32), max_log_scale=1.0) -> ResidualMLP:
    """A :class:`ResidualMLP` that starts at ``base`` exactly: hidden layers drawn like :func:`init_mlp`, the
    output layer zero (its gradient is not: the hidden features are nonzero)."""
    sizes = (13, *hidden, 12)
    weights = init_mlp(key, sizes)
    w, b = weights[-1]
    weights[-1] = (jnp.zeros_like(w), jnp.zeros_like(b))
    return ResidualMLP(jax.tree_util.tree_map(_strong, base), weights, _strong(max_log_scale))


def residual_mlp_impedance(obs: Observation, params: ResidualMLP, key=None) -> Command:
    """:func:`impedance_policy` with per-arm, per-step gains ``base * exp(s * tanh(MLP(obs)))``: outputs 0-5
    scale the stiffness (translational [N/m], rotational [Nm/rad]), outputs 6-11 the damping (the explicit
    ``base.damping`` [Ns/m, Nms/rad] where the base has it, else the damping factors). Inputs as
    :func:`mlp_variable_impedance`'s (position error, twist, contact force). The nullspace gains stay the base's.
    At zero output weights the command equals the base gains' exactly."""
    base, s = params.base, params.max_log_scale
    scale = jnp.exp(s * jnp.tanh(_mlp_forward(params.weights, _mlp_features(obs))))  # (A, 12)
    k = base.stiffness * scale[:, :6]
    if base.damping is None:
        gains = Gains(k, base.damping_factors * scale[:, 6:], base.nullspace_stiffness, base.nullspace_damping_factor)
    else:
        gains = Gains(k, base.damping_factors, base.nullspace_stiffness, base.nullspace_damping_factor,
                      base.damping * scale[:, 6:])
    return impedance_policy(obs, gains, key)


def tracking_policy(obs: Observation, gains: Gains, key=None, inertia: bool = True) -> Command:
    """:func:`impedance_policy` plus feed-forward wrenches for moving references.

    The control law damps the absolute end-effector twist (``-D J dq``), so a reference moving at twist
    ``v`` lags by ``D v / K`` at steady state (7 mm at 0.08 m/s with K = 500 N/m, D = 2 sqrt(K)); and
    accelerating the arm's task-space inertia ``Lambda`` needs ``Lambda a`` (5 mm on a 5 cm, 4 s circle
    with the Panda's reflected rotor inertia). This policy adds the wrench ``D v + Lambda a`` (root frame),
    ``Lambda = (J M^-1 J^T + 1e-6 I)^-1`` from the measured mass matrix (``inertia=False`` or no
    ``mass_matrix``: the damping term only). ``v``, ``a`` are the reference's ``velocity`` and
    ``acceleration`` (filled by the env from the task's time derivatives); zero when absent.
    Stream the reference unfiltered (``filter_pose=1``) or the pose filter adds its own lag.
    """
    from impedax.controller import damping_rule  # safe sqrt: finite gradients at zero stiffness

    cmd = impedance_policy(obs, gains, key)
    ref, meas = obs.reference, obs.measurement
    if ref.velocity is None:
        return cmd
    d = cmd.damping if cmd.damping is not None else damping_rule(cmd.stiffness, cmd.damping_factors)
    ff = d * ref.velocity
    if inertia and ref.acceleration is not None and meas.mass_matrix is not None:
        jac = meas.jacobian  # (A, 6, n)
        minv_jt = jnp.linalg.solve(meas.mass_matrix, jnp.swapaxes(jac, -1, -2))  # (A, n, 6)
        a_inv = jac @ minv_jt + 1e-6 * jnp.eye(6, dtype=jac.dtype)
        ff = ff + jnp.linalg.solve(a_inv, ref.acceleration[..., None])[..., 0]
    return cmd.replace(wrench=cmd.wrench + ff)



@pytree_dataclass
class ForceGains:
    """Parameters of :func:`force_feedback_policy`: impedance ``gains`` and the proportional normal-force
    feedback gain ``force_gain`` [-] (N of extra command per N of force error)."""

    gains: Gains
    force_gain: Array

    @classmethod
    def wiping(cls, force_gain=4.0, **kw) -> "ForceGains":
        return cls(Gains.wiping(**kw), _strong(force_gain))


def force_feedback_policy(obs: Observation, params: ForceGains, key=None) -> Command:
    """:func:`impedance_policy` plus explicit feedback of the measured contact force (a force sensor).

    Along the commanded force direction ``n = F / |F|`` (the reference wrench's force part) the policy
    commands ``F + k_f (|F| - f_meas) n`` where ``f_meas = obs.contact_force`` (previous step, N). The
    controller's wrench filter low-passes this command (time constant ~0.15 s at filter 0.999, 1 kHz),
    so the loop is a proportional force controller with a lag: it reduces a steady force deficit ``b``
    (joint viscous damping and dry friction the impedance law does not see: ~0.5 N at 5 cm/s on the
    Panda) to ``b / (1 + k_f)``. Feedback acts only while in contact (``f_meas > 0``); in free space it is
    the plain feed-forward wrench (no wind-up towards the surface).
    """
    cmd = impedance_policy(obs, params.gains, key)
    f = obs.reference.wrench[:, :3]  # (A, 3)
    mag = jnp.linalg.norm(f, axis=-1)
    n = f / jnp.maximum(mag, 1e-9)[:, None]
    err = jnp.where(obs.contact_force > 0.0, mag - obs.contact_force, 0.0)
    corr = params.force_gain * err
    wrench = obs.reference.wrench.at[:, :3].add(corr[:, None] * n)
    return cmd.replace(wrench=wrench)


for _policy in (impedance_policy, gain_schedule_policy, schedule_policy, mlp_variable_impedance,
                residual_mlp_impedance, tracking_policy, force_feedback_policy):
    _policy.uses_key = False  # deterministic: no fresh key per step (see the module docstring)
del _policy
