"""Rollout losses: weighted, user-extensible terms over a batch of recorded closed-loop trajectories.

A *term* is a function ``term(traj, ctx) -> (B,)`` of the recorded trajectories (a dict of (T, B, A, ...)
arrays from :func:`impedax.sim.rollout`, see :data:`RECORDS`) returning one value per env; ``ctx`` is a
:class:`LossContext` (time step, torque limits, rate limit). :class:`Loss` sums weighted terms and averages
over envs. Built-in terms (all dimensionless or in SI units, documented per term):

=================  ==========================================================================================
``tracking``       mean over steps of ``|p - p_ref|^2 / scale^2`` (position error vs the *task* reference,
                   root frame; ``position_scale`` default 1 cm)
``orientation``    mean over steps of ``|e_o|^2 / scale^2`` (rotation-vector error, ``orientation_scale``
                   default 0.05 rad)
``force``          mean over scored (``active``) steps of ``((f - f_cmd) / f_cmd)^2``: normal contact force vs
                   the commanded normal force
``force_smooth``   ``force`` on the force low-passed over ``force_tau`` [s] (first-order, causal): the same
                   target, without the per-step contact chatter (a smoother loss to differentiate)
``force_continuous`` ``force`` on the force faded to 0 over the last ``contact_fade`` [m] of the tool tip's depth
                   below the contact plane: continuous in the gains across lift-off and touch-down (where the
                   per-step force jumps: the training surrogate of ``force`` in contact)
``effort``         mean over steps and joints of ``(tau / tau_max)^2`` (controller torque, before bias
                   compensation)
``torque_rate``    mean over steps and joints of ``(delta tau / delta_tau_max)^2``
``overshoot``      ``max_t softplus(-(e_t . e_0) / |e_0|)`` scaled by ``position_scale``: how far the flange goes
                   past the target along the initial error direction (step responses)
``settling``       smoothed fraction of steps with ``|e_p| > settle_band`` (settling time / horizon for a
                   monotone response)
=================  ==========================================================================================
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Dict, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

Array = Any

#: What the built-in terms read from a rollout (pass as ``record=`` to :func:`impedax.sim.rollout`).
RECORDS = ("tracking_error", "tau_controller", "contact_force", "commanded_force", "active")
#: What ``force_continuous`` reads besides (the flange pose: the tool tip's depth).
DEPTH_RECORDS = ("position", "orientation")


@dataclasses.dataclass(frozen=True)
class LossContext:
    """Constants the terms need.

    Attributes:
      dt: control period [s]; tau_max: (A, n) torque limits [Nm]; delta_tau_max: rate limit [Nm/step];
      tau0: (B, A, n) controller torque before the first recorded step (for the first torque-rate sample).
      position_scale [m], orientation_scale [rad], settle_band [m], settle_width [m], force_tau [s]: scales
      of the terms.
      contact_plane_z [m]: height (root frame) the flange has when the tool tip just touches the contact plane
        with the tool pointing down (the wipe: table top + tool length; ``None``: no plane, and
        ``force_continuous`` cannot be used); tool_offset [m]: flange to the tip sphere's centre along the
        flange z axis; contact_fade [m]: the tip depth over which ``force_continuous`` fades the force in.
    """

    dt: float
    tau_max: Array
    delta_tau_max: float
    tau0: Optional[Array] = None
    position_scale: float = 0.01
    orientation_scale: float = 0.05
    settle_band: float = 0.005
    settle_width: float = 0.001
    force_tau: float = 0.02
    contact_plane_z: Optional[float] = None
    tool_offset: float = 0.0
    contact_fade: float = 1e-5

    @classmethod
    def of(cls, env, state, **scales) -> "LossContext":
        """The context of ``env``'s arms (torque and rate limits, control period) for the batch ``state``; the
        contact plane from the task's ``surface_z`` (:class:`impedax.sim.tasks.Wipe`) and the tool from the
        robot's ``scene_info`` (:func:`impedax.sim.wiping_robot`), where they exist."""
        plane = getattr(getattr(env, "task", None), "surface_z", None)
        info = getattr(getattr(env, "robot", None), "scene_info", None) or {}
        tool = dict(contact_plane_z=float(plane)) if plane is not None else {}
        if plane is not None and "tool_length" in info:
            tool["tool_offset"] = float(info["tool_length"]) - float(info.get("tip_radius", 0.0))
        return cls(dt=env.control_dt, tau_max=jnp.asarray(np.asarray(env._tau_max, float), state.time.dtype),
                   delta_tau_max=env.config.delta_tau_max, tau0=state.controller.tau, **{**tool, **scales})


def _safe_norm(x, axis=-1, eps=1e-12):
    """``|x|`` with a finite gradient at 0."""
    return jnp.sqrt(jnp.sum(x * x, axis=axis) + eps)


def _per_env(x):
    """Mean over every axis but the batch axis (axis 1 of a (T, B, ...) array)."""
    x = jnp.moveaxis(x, 1, 0)
    return jnp.mean(x.reshape(x.shape[0], -1), axis=-1)


def tracking(traj, ctx: LossContext):
    e = traj["tracking_error"][..., :3] / ctx.position_scale
    return _per_env(jnp.sum(e * e, -1))


def orientation(traj, ctx: LossContext):
    e = traj["tracking_error"][..., 3:] / ctx.orientation_scale
    return _per_env(jnp.sum(e * e, -1))


def force(traj, ctx: LossContext):
    f, fc, act = traj["contact_force"], traj["commanded_force"], traj["active"]
    rel = (f - fc) / jnp.maximum(jnp.abs(fc), 1e-3)
    num = jnp.sum(jnp.moveaxis(act * rel * rel, 1, 0).reshape(f.shape[1], -1), -1)
    den = jnp.sum(jnp.moveaxis(act, 1, 0).reshape(f.shape[1], -1), -1)
    return num / jnp.maximum(den, 1.0)


def force_smooth(traj, ctx: LossContext):
    a = math.exp(-float(ctx.dt) / float(ctx.force_tau))  # static: dt and tau are Python numbers
    f = traj["contact_force"]

    def ema(carry, x):
        y = a * carry + (1.0 - a) * x
        return y, y

    _, fs = jax.lax.scan(ema, f[0], f)
    return force(dict(traj, contact_force=fs), ctx)


def tip_depth(traj, ctx: LossContext):
    """(T, B, A) depth [m] of the tool tip's lowest point below the contact plane (negative: above it), from
    the flange pose (root frame, z up, the plane level in it; quaternion w, x, y, z): a tip sphere centred
    ``tool_offset`` along the flange z axis, whose lowest point is ``contact_plane_z`` high when the tool points
    straight down."""
    if ctx.contact_plane_z is None:
        raise ValueError("force_continuous needs LossContext.contact_plane_z (a task with a contact plane: Wipe)")
    q = traj["orientation"]
    axis_z = 1.0 - 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2)  # z component of the flange z axis
    return ctx.contact_plane_z - traj["position"][..., 2] - ctx.tool_offset * (1.0 + axis_z)


def force_continuous(traj, ctx: LossContext):
    # MuJoCo's soft contact holds ~d0 x the push at zero depth and drops to 0 when the tip separates: the force
    # of the step where that happens jumps, and the loss with it, at a time no derivative sees. Faded in over
    # the last contact_fade of depth, the force is 0 on both sides of the event and the term is continuous.
    w = jnp.clip(tip_depth(traj, ctx) / ctx.contact_fade, 0.0, 1.0)
    return force(dict(traj, contact_force=traj["contact_force"] * w), ctx)


def effort(traj, ctx: LossContext):
    u = traj["tau_controller"] / jnp.asarray(ctx.tau_max)
    return _per_env(u * u)


def torque_rate(traj, ctx: LossContext):
    tau = traj["tau_controller"]
    first = tau[:1] if ctx.tau0 is None else jnp.asarray(ctx.tau0)[None]
    d = jnp.diff(jnp.concatenate([first, tau], 0), axis=0) / ctx.delta_tau_max
    return _per_env(d * d)


def overshoot(traj, ctx: LossContext):
    e = traj["tracking_error"][..., :3]  # (T, B, A, 3)
    e0 = e[0]
    d = e0 / _safe_norm(e0)[..., None]
    past = -jnp.sum(e * d, -1) / ctx.position_scale  # > 0: beyond the target
    peak = jnp.max(jax.nn.softplus(past * 10.0) / 10.0, axis=0)  # smooth max(0, .), (B, A)
    return jnp.mean(peak.reshape(peak.shape[0], -1), -1)


def settling(traj, ctx: LossContext):
    err = _safe_norm(traj["tracking_error"][..., :3])
    outside = jax.nn.sigmoid((err - ctx.settle_band) / ctx.settle_width)
    return _per_env(outside)


#: Built-in terms by name.
TERMS: Dict[str, Callable] = dict(tracking=tracking, orientation=orientation, force=force, force_smooth=force_smooth,
                                  force_continuous=force_continuous, effort=effort,
                                  torque_rate=torque_rate, overshoot=overshoot, settling=settling)


class Loss:
    """A weighted sum of terms, averaged over envs.

    Args:
      weights: ``{name: weight}``; a name is a built-in term (:data:`TERMS`) or a key of ``terms``.
      terms: extra user terms ``{name: fn(traj, ctx) -> (B,)}``.
      records: extra trajectories the user terms need (names from :data:`impedax.sim.RECORDABLE`).

    ``loss(traj, ctx) -> (scalar, {name: (B,) per-env value})``.
    """

    def __init__(self, weights: Mapping[str, float], terms: Optional[Mapping[str, Callable]] = None,
                 records=()):
        self.terms = dict(TERMS)
        self.terms.update(terms or {})
        unknown = [k for k in weights if k not in self.terms]
        if unknown:
            raise ValueError(f"Loss: unknown terms {unknown}; built-in: {sorted(TERMS)}")
        if not weights:
            raise ValueError("Loss: give at least one weighted term")
        self.weights = {k: float(v) for k, v in weights.items()}
        depth = DEPTH_RECORDS if "force_continuous" in self.weights else ()
        self.records = tuple(dict.fromkeys(RECORDS + depth + tuple(records)))

    def per_env(self, traj, ctx: LossContext):
        """(B,) weighted per-env loss and the per-env terms."""
        vals = {k: self.terms[k](traj, ctx) for k in self.weights}
        total = sum(self.weights[k] * v for k, v in vals.items())
        return total, vals

    def __call__(self, traj, ctx: LossContext):
        total, vals = self.per_env(traj, ctx)
        return jnp.mean(total), vals

    def __repr__(self):
        return f"Loss({self.weights})"


def with_continuous_force(loss: Loss) -> Loss:
    """``loss`` with its ``force`` term replaced by ``force_continuous`` (same weight): the surrogate to
    differentiate in contact; score with ``loss`` itself."""
    if "force" not in loss.weights:
        raise ValueError(f"with_continuous_force: {loss} has no 'force' term")
    weights = {("force_continuous" if k == "force" else k): w for k, w in loss.weights.items()}
    extra = {k: f for k, f in loss.terms.items() if k not in TERMS}
    return Loss(weights, terms=extra, records=loss.records)


def tracking_loss(position=1.0, orientation_w=0.5, effort_w=1.0, rate_w=0.1) -> Loss:
    """The free-space tracking loss of the experiment: position and orientation tracking, effort, torque rate."""
    return Loss(dict(tracking=position, orientation=orientation_w, effort=effort_w, torque_rate=rate_w))


def wiping_loss(force_w=1.0, position=0.3, orientation_w=0.3, effort_w=1.0, rate_w=0.1, smooth=False,
                continuous=False) -> Loss:
    """The wiping loss: normal-force tracking first, then the motion along the surface (``smooth``: the force
    term on the low-passed force, ``force_smooth``; ``continuous``: on the force faded in with the tip's depth,
    ``force_continuous``, continuous across lift-offs: a surrogate to differentiate, not a score)."""
    if smooth and continuous:
        raise ValueError("wiping_loss: smooth or continuous, not both")
    loss = Loss({"force_smooth" if smooth else "force": force_w, "tracking": position, "orientation": orientation_w,
                 "effort": effort_w, "torque_rate": rate_w})
    return with_continuous_force(loss) if continuous else loss
