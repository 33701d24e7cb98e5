"""Run-time fault flags and safe substitutes for :func:`impedax.step` (inside ``jit``, no Python branching).

Inside a compiled loop the values are unknown to Python, so :func:`impedax.validate` cannot run; a sensor
glitch (a NaN joint velocity, a dropped orientation sample read as a zero quaternion) or a bad command
(a NaN target, a negative gain from a buggy tuner) arrives at the control law unchecked. Without a rule,
one NaN sample gives a NaN torque and, stored in the rate limiter's memory ``state.tau``, every later
torque is NaN too. The rule of impedax, per input group (one flag each, in :class:`impedax.StepInfo`):

- measurement fault (non-finite ``q``, ``dq``, pose or Jacobian, the mass matrix or bias the config uses,
  or a zero quaternion): the control law cannot be evaluated, and holding the last torque would keep
  pushing an arm whose state is unknown, so the torque is **ramped to zero at the rate limit**
  (``tau <- tau_prev + clip(0 - tau_prev, +-delta_tau_max)``: no torque step, the limiter's own rule), the
  bias compensation is still added when the bias itself is finite (the arm does not drop), and the
  filtered targets do not move (the controller resumes where it stopped).
- command fault (a non-finite field, a negative gain, a zero quaternion, or non-finite / out-of-range traced
  filter parameters): the last valid targets are kept (the filters do not move) and control goes on.
- state fault (a state passed in with a non-finite value; ``step`` itself never stores one): the state is
  restarted as :func:`impedax.init` would from the command (zero rate-limiter memory) and the step goes on.
- numeric fault (valid inputs but a non-finite torque, e.g. an overflow): treated like a measurement fault.

The controller recovers at the first step whose inputs are valid again. ``StepInfo.fault`` is the any-flag
(``StepInfo.ok`` its negation): the torque was not the control law's, and the caller decides when to stop
the robot (e.g. after a few consecutive faults).

Gradients: every substitution is a ``jnp.where`` on *inputs* that are already safe (the "double where":
the faulty input is replaced by a finite stand-in before any arithmetic, so no NaN or inf reaches the
derivative of the branch that is not taken); on the nominal path the derivatives are exactly those of the
law. Only inside a numeric fault can a derivative be non-finite.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from impedax import schema
from impedax.validation import QUAT_MIN_NORM2


def _finite(x):
    return jnp.all(jnp.isfinite(x))


def quaternion_ok(q):
    """``True`` for a finite quaternion of non-zero norm (``|q|^2 > 1e-12``); NaN gives ``False``."""
    return _finite(q) & (jnp.sum(q * q, axis=-1) > QUAT_MIN_NORM2)


def _fields_ok(obj, names=None):
    """All listed (present) fields finite, gains non-negative, quaternions non-zero."""
    ok = jnp.asarray(True)
    for f in schema.fields(type(obj)):
        x = getattr(obj, f.name)
        if x is None or (names is not None and f.name not in names):
            continue
        ok = ok & _finite(x)
        if f.non_negative:
            ok = ok & jnp.all(x >= 0)
        if f.quaternion:
            ok = ok & quaternion_ok(x)
    return ok


def measurement_names(config) -> tuple:
    """The measurement fields the control law reads with this config."""
    names = ("q", "dq", "position", "orientation", "jacobian")
    if config.nullspace == "dynamic":
        names += ("mass_matrix",)
    if config.compensate_bias:
        names += ("bias",)
    return names


def measurement_fault(config, m):
    return ~_fields_ok(m, measurement_names(config))


def command_fault(command, filters=None):
    bad = ~_fields_ok(command)
    if filters is not None:
        for p in (filters.nullspace, filters.stiffness, filters.pose, filters.wrench):
            p = jnp.asarray(p)
            bad = bad | ~(jnp.all(p > 0) & jnp.all(p <= 1))  # NaN fails both comparisons
    return bad


def state_fault(state):
    """Any non-finite value in the state (gains are not re-checked: saturation made them what they are)."""
    ok = jnp.asarray(True)
    for x in jax.tree_util.tree_leaves(state):
        ok = ok & _finite(x)
    return ~ok


def select(flag, fallback, value):
    """Leafwise ``where(flag, fallback, value)``, the fallback cast to each value's dtype (``None`` stays)."""
    return jax.tree_util.tree_map(lambda fb, x: jnp.where(flag, jnp.asarray(fb, x.dtype), x), fallback, value)


def _identity_quaternion(q):
    return jnp.zeros_like(q).at[..., 0].set(1.0)


def fallback_command(command):
    """A finite stand-in for a faulty command (zero gains and targets, identity orientation)."""
    zero = jax.tree_util.tree_map(jnp.zeros_like, command)
    return zero.replace(orientation=_identity_quaternion(command.orientation))


def fallback_filters(filters):
    return None if filters is None else jax.tree_util.tree_map(lambda p: jnp.ones_like(jnp.asarray(p)), filters)


def fallback_measurement(m, state):
    """A finite stand-in for a faulty measurement: at the reference pose, at rest, zero Jacobian, ``M = I``.

    The bias keeps its measured value where it is finite (zero elsewhere): gravity compensation goes on.
    """
    zero = jax.tree_util.tree_map(jnp.zeros_like, m)
    out = zero.replace(position=jnp.asarray(state.position, m.position.dtype),
                       orientation=jnp.asarray(state.orientation, m.orientation.dtype))
    if m.mass_matrix is not None:
        out = out.replace(mass_matrix=jnp.eye(m.mass_matrix.shape[-1], dtype=m.mass_matrix.dtype))
    if m.bias is not None:
        out = out.replace(bias=jnp.where(_finite(m.bias), m.bias, 0.0))
    return out
