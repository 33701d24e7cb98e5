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
  bias compensation is still added where the bias is finite (a non-finite bias entry counts as 0: the arm
  is not dropped because one sensor failed), and the filtered targets do not move (the controller resumes
  where it stopped).
- command fault (a non-finite entry, a negative gain, a zero quaternion): each invalid entry keeps the last
  valid target (the state's current value: its filter does not move; a bad damping factor or stiffness
  holds that damping entry; a bad quaternion holds the whole orientation), the valid entries go on, and so
  does control. Elementwise, so no reduction sits on the torque path. A traced filter parameter outside
  (0, 1] or NaN is a command fault too; then no filter moves.
- state fault (a state passed in with a non-finite value or a negative gain; ``step`` itself never stores
  one): each such entry restarts at the value :func:`impedax.init` gives it from the command (the rate
  limiter's memory at 0) and the step goes on.
- numeric fault (valid inputs but a non-finite torque, e.g. an overflow): treated like a measurement fault.

The controller recovers at the first step whose inputs are valid again. ``StepInfo.fault`` is the any-flag
(``StepInfo.ok`` its negation): the torque was not the control law's, and the caller decides when to stop
the robot (e.g. after a few consecutive faults).

Gradients: the "double where". Every invalid input entry is first replaced elementwise by a finite
stand-in (:func:`sanitize`), before any arithmetic, and only then does the law run and the flags select
its result; so no NaN or inf reaches the derivative of the branch that is not taken (a faulty step
contributes zero gradient instead of NaN), and on the nominal path the derivatives are exactly the law's.
Only inside a numeric fault can a derivative be non-finite.

Cost: the sanitisation is elementwise and fuses into the law; on the torque path only the measurement's
flag (one reduction over its concatenated entries) and the torque's finiteness are reductions; the other
flags feed only ``StepInfo`` (XLA drops them when the info is unused). Measured: ``docs/GUIDE.md``, "Bad input
and faults".
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from impedax import schema
from impedax.linalg import small_sum
from impedax.validation import QUAT_MIN_NORM2


def _finite(x):
    return jnp.all(jnp.isfinite(x))


def quaternion_ok(q):
    """``True`` for a finite quaternion of non-zero norm (``|q|^2 > 1e-12``); NaN gives ``False``."""
    return _finite(q) & (small_sum(q * q, -1) > QUAT_MIN_NORM2)


def _any(parts):
    """Whether any entry of the (boolean) parts is set: a balanced tree of ORs over the single entries of all the
    parts. Elementwise, so on a GPU the flag fuses into the kernels that use it, where a reduction is a kernel of
    its own (``jnp.any``: the controller step 16 -> 14 GPU kernels at 4 096 robots, ``bench_kernels.py --target
    h200``); the same value."""
    flat = jnp.concatenate([jnp.ravel(p) for p in parts])
    xs = jax.lax.split(flat, [1] * flat.shape[0])
    while len(xs) > 1:
        xs = [xs[i] | xs[i + 1] for i in range(0, len(xs) - 1, 2)] + ([xs[-1]] if len(xs) % 2 else [])
    return xs[0][0]


def sanitize(obj, names=None, fallback=None):
    """``(bad, safe)``: the group's fault flag and a copy whose invalid entries are finite stand-ins.

    Elementwise, before any arithmetic (the first "where" of the double-where trick): a non-finite entry,
    or a negative gain, becomes ``fallback``'s entry (default 0). ``bad`` is one reduction over the group:
    any such entry, or a quaternion of norm^2 <= 1e-12. Only fields in ``names`` (default: all) are flagged;
    the others pass unchanged. Absent (``None``) fields stay absent.
    """
    parts, safe = [], {}
    for f in schema.fields(type(obj)):
        x = getattr(obj, f.name)
        if x is None or (names is not None and f.name not in names):
            continue
        ok = jnp.isfinite(x)
        if f.non_negative:
            ok = ok & (x >= 0)
        fb = 0.0 if fallback is None else jnp.asarray(getattr(fallback, f.name), x.dtype)
        safe[f.name] = jnp.where(ok, x, fb)
        parts.append(~ok)
        if f.quaternion:
            parts.append(small_sum(safe[f.name] ** 2, -1, keepdims=True) <= QUAT_MIN_NORM2)
    return _any(parts), obj.replace(**safe)


def measurement_names(config) -> tuple:
    """The measurement fields the control law reads with this config."""
    names = ("q", "dq", "position", "orientation", "jacobian")
    if config.nullspace == "dynamic":
        names += ("mass_matrix",)
    if config.compensate_bias:
        names += ("bias",)
    return names


def sanitize_measurement(config, m):
    """``(bad, safe)`` for a measurement; a non-finite mass-matrix entry becomes the identity's."""
    fb = None
    if config.nullspace == "dynamic" and m.mass_matrix is not None:
        fb = jax.tree_util.tree_map(lambda x: 0.0, m).replace(
            mass_matrix=jnp.eye(m.mass_matrix.shape[-1], dtype=m.mass_matrix.dtype))
    return sanitize(m, measurement_names(config), fb)


def hold_command(command, state, damping_rule):
    """``(bad, safe)`` for a command, elementwise: each invalid entry takes the state's current value of that
    target, so its filter does not move (``lowpass(x, x, a) == x``) while the valid entries go on.

    Invalid: non-finite, a negative gain, or (the whole orientation) a quaternion of norm^2 <= 1e-12. A damping
    factor, or the stiffness it multiplies, being invalid holds that damping entry (the safe command carries
    explicit damping). No reduction is needed on the torque path: ``bad`` only feeds ``StepInfo``.
    """
    parts, safe = [], {}
    ok = {}
    for f in schema.fields(type(command)):
        x = getattr(command, f.name)
        if x is None:
            continue
        o = jnp.isfinite(x)
        if f.non_negative:
            o = o & (x >= 0)
        if f.quaternion:  # one reduction: |q|^2 is non-finite if any entry is, and must exceed the floor
            n2 = small_sum(x * x, -1, keepdims=True)
            o = jnp.isfinite(n2) & (n2 > QUAT_MIN_NORM2)
        ok[f.name] = o
        parts.append(~o)
    hold = {"position": state.position, "orientation": state.orientation, "stiffness": state.stiffness,
            "nullspace_stiffness": state.nullspace_stiffness, "nullspace_q": state.nullspace_q, "wrench": state.wrench,
            "damping": state.damping, "nullspace_damping": state.nullspace_damping}
    for name, cur in hold.items():
        x = getattr(command, name)
        if x is not None:
            safe[name] = jnp.where(ok[name], x, jnp.asarray(cur, x.dtype))
    if command.damping is None:  # factor rule on the safe stiffness; held where the factor or K is invalid
        okd = ok["stiffness"] & ok["damping_factors"]
        zeta = jnp.where(okd, command.damping_factors, 0.0)
        safe["damping"] = jnp.where(okd, damping_rule(safe["stiffness"], zeta), state.damping)
    if command.nullspace_damping is None:
        okd = ok["nullspace_stiffness"] & ok["nullspace_damping_factor"]
        zeta = jnp.where(okd, command.nullspace_damping_factor, 0.0)
        safe["nullspace_damping"] = jnp.where(okd, damping_rule(safe["nullspace_stiffness"], zeta),
                                              state.nullspace_damping)
    return _any(parts), command.replace(**safe)


def sanitize_filters(filters):
    """``(bad, safe)`` for traced filter parameters: outside (0, 1] or NaN is a fault (stand-in: 1)."""
    if filters is None:
        return jnp.asarray(False), None
    vals = [jnp.asarray(p) for p in (filters.nullspace, filters.stiffness, filters.pose, filters.wrench)]
    oks = [(p > 0) & (p <= 1) for p in vals]  # NaN fails both
    bad = _any([~o for o in oks])
    return bad, type(filters)(*(jnp.where(o, p, 1.0) for o, p in zip(oks, vals)))


def select(flag, fallback, value):
    """Leafwise ``where(flag, fallback, value)`` (``None`` leaves stay ``None``)."""
    return jax.tree_util.tree_map(lambda fb, x: jnp.where(flag, fb, x), fallback, value)
