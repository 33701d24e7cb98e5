"""The Cartesian impedance control law: ``init`` and ``step`` over an explicit :class:`ControllerState`.

``tau = J^T (-K e - D J dq) + N^T (k_ns (q_ns - q) - d_ns dq) + J^T F  [+ bias after the rate limiter]``

One step, in the reference library's order: filter the targets (nullspace target, gains, pose, wrench),
saturate the filtered values, compute the pose error and the three torques, rate-limit their sum,
then add the optional bias compensation.

Bad input: :func:`step` checks every shape against the config on every call (static: free under ``jit``)
and, inside the compiled step, flags invalid values per input group and substitutes safe ones, so the
torque stays finite and the state never holds a NaN (the rule and its reasons: :mod:`impedax.faults`).
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp

from impedax import faults
from impedax import filters as flt
from impedax import linalg as la
from impedax import nullspace as ns
from impedax import orientation as ori
from impedax.config import ControllerConfig
from impedax.filters import FilterParams
from impedax.types import CORE_NDIM, Command, ControllerState, Measurement, StepInfo
from impedax.validation import check_step_inputs, validate

_SQRT_FLOOR = 1e-12


@jax.custom_jvp
def safe_sqrt(x):
    """``sqrt(x)`` with a finite derivative at 0 (floored at ``1 / (2 sqrt(1e-12))``)."""
    return jnp.sqrt(x)


@safe_sqrt.defjvp
def _safe_sqrt_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    y = jnp.sqrt(x)
    return y, dx * 0.5 / jnp.sqrt(jnp.maximum(x, _SQRT_FLOOR))


def damping_rule(stiffness, factor):
    """Damping ``factor * 2 sqrt(stiffness)`` (critical damping of a unit mass for factor 1)."""
    return factor * 2.0 * safe_sqrt(stiffness)


def _damping_targets(command: Command):
    d = command.damping if command.damping is not None else damping_rule(command.stiffness, command.damping_factors)
    d_ns = (command.nullspace_damping if command.nullspace_damping is not None
            else damping_rule(command.nullspace_stiffness, command.nullspace_damping_factor))
    return d, d_ns


def saturate_gains(config: ControllerConfig, state: ControllerState) -> ControllerState:
    """Clamp the filtered K, D, k_ns, d_ns and wrench between the config's limits (the saturation stage)."""
    c = config
    return state.replace(
        stiffness=flt.saturate(state.stiffness, c.stiffness_min, c.stiffness_max),
        damping=flt.saturate(state.damping, c.damping_min, c.damping_max),
        nullspace_stiffness=flt.saturate(state.nullspace_stiffness, c.nullspace_stiffness_min,
                                         c.nullspace_stiffness_max),
        nullspace_damping=flt.saturate(state.nullspace_damping, c.nullspace_damping_min, c.nullspace_damping_max),
        wrench=flt.saturate(state.wrench, c.wrench_min, c.wrench_max),
    )


def init(config: ControllerConfig, command: Command, current: Optional[Command] = None) -> ControllerState:
    """Initial controller state: the filtered values start at ``current`` (default: ``command``).

    Damping starts by the same rule as the targets (explicit damping, or factors times 2 sqrt(K)),
    saturation limits apply, and the rate limiter's last torque starts at zero. Batched commands give a
    batched state. Concrete inputs are validated (``ValueError`` naming the field).
    """
    start = command if current is None else current
    validate(config, command=command)
    if current is not None:
        validate(config, command=current)
    return _initial_state(config, start)


def _initial_state(config: ControllerConfig, start: Command) -> ControllerState:
    d, d_ns = _damping_targets(start)
    dtype = jnp.result_type(start.position)
    batch = jnp.shape(start.position)[:-1]
    state = ControllerState(
        position=jnp.asarray(start.position, dtype),
        orientation=ori.normalize(jnp.asarray(start.orientation, dtype)),
        stiffness=jnp.asarray(start.stiffness, dtype),
        damping=jnp.asarray(d, dtype),
        nullspace_stiffness=jnp.asarray(start.nullspace_stiffness, dtype),
        nullspace_damping=jnp.asarray(d_ns, dtype),
        nullspace_q=jnp.asarray(start.nullspace_q, dtype),
        wrench=jnp.asarray(start.wrench, dtype),
        tau=jnp.zeros(batch + (config.n_joints,), dtype),
    )
    return saturate_gains(config, state)


def filter_targets(config: ControllerConfig, state: ControllerState, command: Command,
                   filters: Optional[FilterParams] = None) -> ControllerState:
    """One low-pass step of every filtered group towards ``command`` (the filter stage).

    Groups and their parameters: nullspace target (``filter_nullspace``); K, D, k_ns, d_ns, each
    independently (``filter_stiffness``); pose, position linearly and orientation by slerp
    (``filter_pose``); wrench (``filter_wrench``). ``filters`` overrides the config's parameters.
    """
    p = FilterParams.from_config(config) if filters is None else filters
    f = config.update_frequency
    a_ns, a_k, a_pose, a_w = (flt.filter_coefficient(x, f) for x in (p.nullspace, p.stiffness, p.pose, p.wrench))
    d_t, d_ns_t = _damping_targets(command)
    return state.replace(
        nullspace_q=flt.lowpass(state.nullspace_q, command.nullspace_q, a_ns),
        stiffness=flt.lowpass(state.stiffness, command.stiffness, a_k),
        damping=flt.lowpass(state.damping, d_t, a_k),
        nullspace_stiffness=flt.lowpass(state.nullspace_stiffness, command.nullspace_stiffness, a_k),
        nullspace_damping=flt.lowpass(state.nullspace_damping, d_ns_t, a_k),
        position=flt.lowpass(state.position, command.position, a_pose),
        orientation=flt.lowpass_orientation(state.orientation, command.orientation, a_pose),
        wrench=flt.lowpass(state.wrench, command.wrench, a_w),
    )


def pose_error(measurement: Measurement, state: ControllerState):
    """(6,) current minus reference: ``p - p_d`` [m] and the rotation vector of ``R R_d^T`` [rad], root frame."""
    return jnp.concatenate([measurement.position - state.position,
                            ori.orientation_error(measurement.orientation, state.orientation)], axis=-1)


def _in_frame(rot, diag, vec):
    """``R diag R^T vec`` blockwise on (translation, rotation) of a 6-vector."""
    local = jnp.concatenate([rot.T @ vec[:3], rot.T @ vec[3:]])
    scaled = diag * local
    return jnp.concatenate([rot @ scaled[:3], rot @ scaled[3:]])


def _step_single(config: ControllerConfig, state: ControllerState, m: Measurement, command: Command,
                 filters: Optional[FilterParams]):
    # fault flags per input group, and finite stand-ins for invalid entries before any arithmetic on them
    # (the "double where": no NaN reaches the derivatives of the branch not taken; see impedax.faults)
    # state: each invalid entry restarts at init's value (init from the command with its invalid entries zeroed)
    f_state, state = faults.sanitize(state, fallback=_initial_state(config, faults.sanitize(command)[1]))
    # command: each invalid entry holds the state's current value (its filter does not move), elementwise
    f_cmd, command = faults.hold_command(command, state, damping_rule)
    f_meas, m = faults.sanitize_measurement(config, m)
    # the filters do not move while the measurement (or a traced filter parameter) is invalid
    freeze = f_meas
    if filters is not None:
        f_filt, filters = faults.sanitize_filters(filters)
        f_cmd, freeze = f_cmd | f_filt, freeze | f_filt
    filtered = saturate_gains(config, filter_targets(config, state, command, filters))
    state = faults.select(freeze, state, filtered)

    jac = m.jacobian
    err = pose_error(m, state)
    twist = la.matvec(jac, m.dq)  # no dot: one fused kernel instead of a library call per product
    ee_rot = ori.to_matrix(m.orientation) if "end_effector" in (config.stiffness_frame, config.wrench_frame) else None
    if config.stiffness_frame == "end_effector":
        force = -_in_frame(ee_rot, state.stiffness, err) - _in_frame(ee_rot, state.damping, twist)
    else:
        force = -state.stiffness * err - state.damping * twist
    tau_task = la.rmatvec(jac, force)
    wrench = state.wrench
    if config.wrench_frame == "end_effector":
        wrench = jnp.concatenate([ee_rot @ wrench[:3], ee_rot @ wrench[3:]])
    tau_wrench = la.rmatvec(jac, wrench)
    tau0 = state.nullspace_stiffness * (state.nullspace_q - m.q) - state.nullspace_damping * m.dq
    tau_ns = ns.project(config.nullspace, jac, tau0, damping=config.pinv_damping, rcond=config.rcond,
                        exact_solver=config.exact_solver,
                        mass_matrix=m.mass_matrix)
    tau_desired = tau_task + tau_ns + tau_wrench
    # measurement or numeric fault: the rate limiter ramps the torque towards zero
    f_num = ~jnp.all(jnp.isfinite(tau_desired))
    hold = f_meas | f_num
    zero = jnp.zeros_like(tau_desired)
    tau_task, tau_ns, tau_wrench, tau_desired = (jnp.where(hold, zero, t) for t in (tau_task, tau_ns, tau_wrench,
                                                                                     tau_desired))
    tau = flt.rate_limit(state.tau, tau_desired, config.delta_tau_max)
    tau_bias = m.bias if config.compensate_bias else jnp.zeros_like(tau)
    out = tau + tau_bias
    if config.torque_limit is not None:
        lim = jnp.asarray(config.torque_limit, out.dtype)
        out = jnp.clip(out, -lim, lim)
    info = StepInfo(pose_error=err, tau_task=tau_task, tau_nullspace=tau_ns, tau_wrench=tau_wrench,
                    tau_desired=tau_desired, tau_bias=tau_bias, measurement_fault=f_meas, command_fault=f_cmd,
                    state_fault=f_state, numeric_fault=f_num & ~f_meas, fault=f_meas | f_cmd | f_state | f_num)
    return out, state.replace(tau=tau), info


def _axes(obj, nbatch: int):
    """vmap in_axes for one pytree dataclass: 0 for leaves with ``nbatch`` batch axes, None for unbatched."""
    if obj is None:
        return None
    core = CORE_NDIM.get(type(obj))  # from impedax.schema; FilterParams leaves are scalars
    fields = {}
    for name in obj.__dataclass_fields__:
        x = getattr(obj, name)
        if x is None:
            fields[name] = None
            continue
        extra = jnp.ndim(x) - (core[name] if core else 0)
        if extra not in (0, nbatch):
            raise ValueError(f"{type(obj).__name__}.{name}: shape {jnp.shape(x)} does not match the batch rank "
                             f"{nbatch} of the measurement")
        fields[name] = 0 if extra == nbatch else None
    return type(obj)(**fields)


def step(config: ControllerConfig, state: ControllerState, measurement: Measurement, command: Command,
         filters: Optional[FilterParams] = None):
    """One control step: ``(tau, new_state, info)``.

    Args:
      config: static settings (hashable: pass it as a static argument or close over it under ``jit``).
      state: the controller state from :func:`init` or the previous step.
      measurement: the robot's state (root frame).
      command: the targets; each is low-pass filtered inside the state.
      filters: optional traced filter parameters overriding the config's (e.g. to tune them).

    Returns:
      tau: (n,) commanded joint torque [Nm] (rate-limited, plus bias when ``compensate_bias``).
      state: the new state.
      info: :class:`StepInfo` diagnostics.

    Any leading batch shape on ``measurement.q`` is mapped over (``jax.vmap``); state and command leaves
    either carry the same batch shape or none (broadcast). Pure: works under jit/vmap/scan/grad/jacfwd.

    Checks (every call; shapes are static, so free under ``jit``): every field's shape against
    ``config.n_joints`` and the batch shape, required optional fields (``mass_matrix`` for "dynamic",
    ``bias`` for ``compensate_bias``): ``ValueError`` naming the field, the expected and the given shape.
    Values are not checked in Python; invalid values (NaN/inf, negative gains, zero quaternions) are
    handled inside the step and flagged in ``info`` (``info.fault``, per group ``info.*_fault``): the
    torque stays finite, nothing non-finite enters the state, and the controller recovers with the first
    valid inputs (the rule: :mod:`impedax.faults`).
    """
    check_step_inputs(config, state, measurement, command, filters)
    return _step_compiled(config, state, measurement, command, filters)


@functools.partial(jax.jit, static_argnums=0)
def _step_compiled(config, state, measurement, command, filters):
    """The step as one jitted function (config static): an eager call compiles once per config and input
    structure instead of dispatching ~300 operations one by one; inside an outer ``jit`` it is inlined."""
    fn = lambda s, m, c, f: _step_single(config, s, m, c, f)  # noqa: E731
    for _ in range(jnp.ndim(measurement.q) - 1):
        fn = _vmap_level(fn)
    return fn(state, measurement, command, filters)


def _vmap_level(inner):
    """Map ``inner`` over the outermost batch axis (nested once per batch axis)."""
    def wrapped(s, m, c, f):
        nb = jnp.ndim(m.q) - 1
        axes = (_axes(s, nb), _axes(m, nb), _axes(c, nb), _axes(f, nb) if f is not None else None)
        return jax.vmap(inner, in_axes=axes)(s, m, c, f)
    return wrapped
