"""Per-env rollout metrics, accumulated step by step (nothing stored): the one place they are derived.

A rollout carries an accumulator (a dict of (B,) arrays, :func:`init`), updates it from each control step's
outputs (:func:`update`, pure JAX, batched: B, A, ...) and turns it into the metrics at the end
(:func:`finish`). Accumulators of consecutive pieces of one rollout combine exactly (:func:`merge`), so a
rollout run in pieces (the CLI's MJX progress) has the metrics of the whole.

Metrics (each (B,), float; arms: max or mean as stated):

=============================  ==========================================================================
``rms_position_error``         RMS over steps of the flange position error vs the task reference [m] (mean over arms of the square)
``rms_orientation_error``      same for the rotation-vector orientation error [rad]
``final_position_error``       position error at the last step [m] (max over arms)
``final_orientation_error``    orientation error at the last step [rad] (max over arms)
``force_error``                mean |contact force - commanded normal force| over scored steps [N]
``force_error_rel``            sum |f - f_cmd| / sum |f_cmd| over scored steps [-]
``force_scored_steps``         arm-steps scored for the force error (0: no contact phase was scored)
``peak_torque_ratio``          max over steps and joints of |tau| / tau_max [-] (tau: the applied torque)
``torque_rate_violations``     count of joint-steps where the controller torque changed by more than the
                               rate limit ``delta_tau_max`` (1e-4 relative + 1e-6 Nm slack)
``energy``                     sum over steps of |tau . dq| dt [J]
``final_displacement``         flange distance from its home position at the last step [m] (max over arms)
``final_speed``                flange linear speed |J_p dq| at the last step [m/s] (max over arms)
``success``                    the task's success rule on the metrics above (1.0 / 0.0)
``nan``                        1.0 if ANY step of the rollout had a non-finite torque, joint position or
                               velocity or flange position, else 0.0
=============================  ==========================================================================
"""

from __future__ import annotations

from typing import Any, Callable, Dict

import jax.numpy as jnp

Array = Any

#: The per-step outputs :func:`update` reads (see :data:`impedax.sim.RECORDABLE`; ``jacobian`` too).
INPUTS = ("tracking_error", "tau", "tau_controller", "dq", "q", "position", "jacobian", "active",
          "contact_force", "commanded_force")

_SUMS = ("sq_pos", "sq_ori", "n", "rate_violations", "energy", "force_abs_err", "force_cmd", "n_active")
_MAXES = ("tau_ratio", "nan")
_LAST = ("final_pos", "final_ori", "final_disp", "final_speed")


def init(batch: int, dtype=None) -> Dict[str, Array]:
    """An empty accumulator for ``batch`` envs (dict of (B,) zeros)."""
    dtype = dtype or jnp.result_type(float)
    return {k: jnp.zeros((int(batch),), dtype) for k in _SUMS + _MAXES + _LAST}


def update(acc, out, tau_prev, dt: float, tau_max, delta_tau_max: float, home_position) -> Dict[str, Array]:
    """The accumulator after one control step.

    Args:
      acc: from :func:`init` or a previous :func:`update`.
      out: the step's outputs (B, A, ...), at least :data:`INPUTS`.
      tau_prev: (B, A, n) controller torque before the step [Nm] (for the rate check).
      dt: control period [s]; tau_max: (A, n) torque limits [Nm]; delta_tau_max: rate limit [Nm/step].
      home_position: (A, 3) flange home positions, root frames [m].
    """
    te = out["tracking_error"]
    pos, orr = jnp.linalg.norm(te[..., :3], axis=-1), jnp.linalg.norm(te[..., 3:], axis=-1)  # (B, A)
    tau, tc, dq = out["tau"], out["tau_controller"], out["dq"]
    act, f, fc = out["active"], out["contact_force"], out["commanded_force"]
    viol = jnp.abs(tc - tau_prev) > delta_tau_max * (1.0 + 1e-4) + 1e-6
    finite = (jnp.all(jnp.isfinite(tau), axis=(-1, -2)) & jnp.all(jnp.isfinite(out["q"]), axis=(-1, -2))
              & jnp.all(jnp.isfinite(dq), axis=(-1, -2)) & jnp.all(jnp.isfinite(out["position"]), axis=(-1, -2)))
    speed = jnp.linalg.norm(jnp.einsum("baij,baj->bai", out["jacobian"][..., :3, :], dq), axis=-1)
    disp = jnp.linalg.norm(out["position"] - home_position, axis=-1)
    dtype = acc["n"].dtype
    new = dict(
        sq_pos=acc["sq_pos"] + jnp.mean(pos ** 2, -1),
        sq_ori=acc["sq_ori"] + jnp.mean(orr ** 2, -1),
        n=acc["n"] + 1.0,
        rate_violations=acc["rate_violations"] + jnp.sum(viol, axis=(-1, -2)),
        energy=acc["energy"] + jnp.sum(jnp.abs(tau * dq), axis=(-1, -2)) * dt,
        force_abs_err=acc["force_abs_err"] + jnp.sum(act * jnp.abs(f - fc), -1),
        force_cmd=acc["force_cmd"] + jnp.sum(act * jnp.abs(fc), -1),
        n_active=acc["n_active"] + jnp.sum(act, -1),
        tau_ratio=jnp.maximum(acc["tau_ratio"], jnp.max(jnp.abs(tau) / tau_max, axis=(-1, -2))),
        nan=jnp.maximum(acc["nan"], (~finite).astype(dtype)),
        final_pos=jnp.max(pos, -1), final_ori=jnp.max(orr, -1), final_disp=jnp.max(disp, -1),
        final_speed=jnp.max(speed, -1),
    )
    return {k: jnp.asarray(v, dtype) for k, v in new.items()}


def merge(first, second) -> Dict[str, Array]:
    """The accumulator of a rollout made of ``first`` and then ``second`` (exact)."""
    out = {k: first[k] + second[k] for k in _SUMS}
    out.update({k: jnp.maximum(first[k], second[k]) for k in _MAXES})
    out.update({k: second[k] for k in _LAST})
    return out


def finish(acc, success: Callable[[dict], Array]) -> Dict[str, Array]:
    """The metrics (see the module docstring) of an accumulator; ``success``: the task's rule."""
    n = jnp.maximum(acc["n"], 1.0)
    m = dict(
        rms_position_error=jnp.sqrt(acc["sq_pos"] / n),
        rms_orientation_error=jnp.sqrt(acc["sq_ori"] / n),
        final_position_error=acc["final_pos"],
        final_orientation_error=acc["final_ori"],
        force_error=acc["force_abs_err"] / jnp.maximum(acc["n_active"], 1.0),
        force_error_rel=acc["force_abs_err"] / jnp.maximum(acc["force_cmd"], 1e-9),
        force_scored_steps=acc["n_active"],
        peak_torque_ratio=acc["tau_ratio"],
        torque_rate_violations=acc["rate_violations"],
        energy=acc["energy"],
        final_displacement=acc["final_disp"],
        final_speed=acc["final_speed"],
    )
    m["success"] = success(m).astype(jnp.float32)
    m["nan"] = acc["nan"].astype(jnp.float32)
    return m


def summarize(metrics) -> dict:
    """Mean, median, p95 and max over envs of each per-env metric (floats)."""
    import numpy as np

    out = {}
    for k, v in metrics.items():
        v = np.asarray(v, float)
        out[k] = dict(mean=float(np.mean(v)), median=float(np.median(v)), p95=float(np.percentile(v, 95)),
                      max=float(np.max(v)))
    return out
