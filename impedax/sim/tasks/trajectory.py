"""Joint-trajectory execution with minimum-jerk interpolation."""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from impedax import orientation as ori
from impedax.sim.tasks.base import Reference, Task


def min_jerk(s):
    """Quintic blend 0 -> 1 with zero velocity and acceleration at both ends."""
    s = jnp.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


class JointTrajectory(Task):
    """Joint-trajectory execution, as the reference library does it, with smooth interpolation.

    Waypoints ``(times[i], q[i])`` (s, rad; ``times[0]`` may be 0) become nullspace targets and, through the
    forward kinematics, reference poses. Between waypoints the joint target follows a minimum-jerk blend
    (the reference library jumps from one waypoint to the next). The pose references are precomputed by
    the environment on a grid at the control rate (``env`` fills ``poses`` through :meth:`with_poses`).
    """

    name = "trajectory"

    def __init__(self, times: Sequence[float], q: Sequence[Sequence[float]], interpolate: bool = True):
        self.times = np.asarray(times, float)
        self.q = np.asarray(q, float)
        if self.times.ndim != 1 or self.q.ndim != 2 or len(self.times) != len(self.q) or len(self.times) < 1:
            raise ValueError("JointTrajectory: times (K,) and q (K, n) with K >= 1 waypoints")
        if np.any(np.diff(self.times) <= 0):
            raise ValueError("JointTrajectory.times must be strictly increasing")
        self.interpolate = bool(interpolate)
        # (T, A, 19) filled by the env on the control grid: position (3), quaternion (4), twist (6) and its
        # time derivative (6), root frames
        self.poses = None
        self.dt = None

    def joint_target(self, t):
        """(n,) joint target at time t (numpy or jax)."""
        times, q = jnp.asarray(self.times), jnp.asarray(self.q)
        if len(self.times) == 1:
            return q[0]
        i = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, len(self.times) - 2)
        t0, t1 = times[i], times[i + 1]
        s = (t - t0) / (t1 - t0)
        if self.interpolate:
            s = min_jerk(s)
        else:
            s = (s >= 1.0).astype(q.dtype)
        s = jnp.where(t < times[0], 0.0, s)
        return q[i] + s * (q[i + 1] - q[i])

    def bind(self, env) -> "JointTrajectory":
        """The task with its reference poses precomputed on the env's control grid: forward kinematics of
        the joint target (:meth:`impedax.sim.Env.measure_at`), twist ``J(q) dq/dt`` and its finite-difference
        derivative, root frames."""
        if self.q.shape[1] != env.n_joints:
            raise ValueError(f"JointTrajectory waypoints have {self.q.shape[1]} joints, the arm {env.n_joints}")
        dt = env.control_dt
        steps = int(np.ceil(self.times[-1] / dt)) + 1
        ts = jnp.arange(steps) * dt
        qs, dqs = jax.vmap(lambda t: jax.jvp(self.joint_target, (t,), (jnp.ones_like(t),)))(ts)
        qs, dqs = np.asarray(qs, float), np.asarray(dqs, float)
        poses = np.zeros((steps, env.n_arms, 19))
        qpos = env.robot.make_data().qpos.copy()
        for k in range(steps):
            for arm in env.arms:
                qpos[arm.qpos_adr] = qs[k]
            for i, mm in enumerate(env.measure_at(qpos)):
                poses[k, i, :3], poses[k, i, 3:7] = mm.position, mm.orientation
                poses[k, i, 7:13] = np.asarray(mm.jacobian) @ dqs[k]
        if steps > 1:
            poses[:, :, 13:19] = np.gradient(poses[:, :, 7:13], dt, axis=0)
        return self.with_poses(poses, dt)

    def with_poses(self, poses: np.ndarray, dt: float) -> "JointTrajectory":
        out = JointTrajectory(self.times, self.q, self.interpolate)
        out.poses, out.dt = np.asarray(poses, float), float(dt)
        return out

    def init(self, key, home):
        if self.poses is None:
            raise ValueError("JointTrajectory: build the env with this task (it precomputes the reference poses)")
        return dict(position=jnp.asarray(home.position), orientation=jnp.asarray(home.orientation),
                    q=jnp.asarray(home.q), poses=jnp.asarray(self.poses))

    def reference(self, ts, t):
        poses = ts["poses"]
        # linear interpolation between grid points (exact on the grid; differentiable in t)
        u = jnp.clip(t / self.dt, 0.0, poses.shape[0] - 1.0)
        k0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, poses.shape[0] - 2) if poses.shape[0] > 1 else 0
        k1 = jnp.minimum(k0 + 1, poses.shape[0] - 1)
        w = (u - k0)[..., None]
        p0, p1 = poses[k0], poses[k1]
        q1 = p1[:, 3:7] * jnp.sign(jnp.sum(p0[:, 3:7] * p1[:, 3:7], -1, keepdims=True) + 1e-30)
        quat = ori.normalize((1.0 - w) * p0[:, 3:7] + w * q1)
        lin = (1.0 - w) * p0 + w * p1
        a = p0.shape[0]
        qn = jnp.broadcast_to(self.joint_target(t), (a, self.q.shape[1]))
        vel = acc = None
        if poses.shape[-1] >= 19:  # twist J(q) dq/dt and its finite-difference derivative on the grid
            # past the last waypoint the reference is at rest
            rest = jnp.asarray(t < self.times[-1], lin.dtype)
            vel, acc = lin[:, 7:13] * rest, lin[:, 13:19] * rest
        return Reference(lin[:, :3], quat, qn, jnp.zeros((a, 6)), jnp.zeros((a,)), vel, acc)
