"""Long randomized runs: the controller never returns NaN, never exceeds the torque limits or the torque rate.

Two parts:

- ``controller``: the jitted controller alone in a ``lax.scan`` over randomized measurements and commands
  (joint states, near-singular Jacobians, mass matrices, bias torques, stiffness/damping/wrench/pose jumps),
  ``--envs`` robots for ``--steps`` control steps (default 1024 x 100 000), scanned in chunks with a
  progress bar.
- ``closed_loop``: the MuJoCo C backend with randomized models and a policy whose gains, targets and
  wrenches jump every 100 ms (``--c-envs`` x ``--c-steps``).

Usage::

    python experiments/long_run.py --out results/long_run            # full run
    python experiments/long_run.py --quick --out /tmp/long_run        # well under a minute
    python experiments/long_run.py --device gpu --skip-closed-loop --out results/long_run   # GPU box

Writes ``long_run.json`` to ``--out``: counts of NaN, the largest |tau| / limit and the largest excess of
|tau_k - tau_{k-1}| over ``delta_tau_max``, wall time and robot-steps/s.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import impedax as ix
from impedax.sim.policies import Observation

PANDA_TAU = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)


def _config(n=7, tau=PANDA_TAU):
    return ix.ControllerConfig(n_joints=n, filter_pose=0.999, filter_stiffness=0.999, filter_nullspace=0.999,
                               filter_wrench=0.999, nullspace="exact", exact_solver="cholesky", compensate_bias=True, delta_tau_max=1.0,
                               torque_limit=tau)


def _random_quat(key, shape):
    q = jax.random.normal(key, shape + (4,))
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def _random_inputs(key, B, n, dtype):
    """One step's randomized measurement and command for B robots."""
    ks = jax.random.split(key, 12)
    u = lambda k, s, lo, hi: jax.random.uniform(k, s, dtype, lo, hi)  # noqa: E731
    jac = jax.random.normal(ks[0], (B, 6, n), dtype) * 0.5
    # every 8th robot: a singular Jacobian (two equal rows, one zero column)
    sing = (jnp.arange(B) % 8 == 0)[:, None, None]
    jac_s = jac.at[:, 1].set(jac[:, 0]).at[:, :, -1].set(0.0)
    jac = jnp.where(sing, jac_s, jac)
    a = jax.random.normal(ks[1], (B, n, n), dtype) * 0.3
    mass = a @ jnp.swapaxes(a, -1, -2) + 0.1 * jnp.eye(n, dtype=dtype)
    meas = ix.Measurement(q=u(ks[2], (B, n), -3.0, 3.0), dq=u(ks[3], (B, n), -3.0, 3.0),
                          position=u(ks[4], (B, 3), -1.0, 1.0), orientation=_random_quat(ks[5], (B,)),
                          jacobian=jac, mass_matrix=mass, bias=u(ks[6], (B, n), -60.0, 60.0))
    k_scale = jnp.asarray([3000.0] * 3 + [300.0] * 3, dtype)
    cmd = ix.Command(position=u(ks[7], (B, 3), -1.0, 1.0), orientation=_random_quat(ks[8], (B,)),
                     stiffness=u(ks[9], (B, 6), 0.0, 1.0) * k_scale,
                     nullspace_stiffness=u(ks[10], (B,), 0.0, 50.0), damping_factors=u(ks[10], (B, 6), 0.0, 2.0),
                     nullspace_damping_factor=u(ks[11], (B,), 0.0, 2.0), nullspace_q=u(ks[11], (B, n), -3.0, 3.0),
                     wrench=u(ks[3], (B, 6), -80.0, 80.0))
    return meas, cmd


def _chunk_fn(config, B, n, chunk, dtype):
    lim = jnp.asarray(config.torque_limit, dtype)
    delta = config.delta_tau_max

    def body(carry, key):
        state, acc = carry
        meas, cmd = _random_inputs(key, B, n, dtype)
        tau, new, _ = ix.step(config, state, meas, cmd)
        d = jnp.abs(new.tau - state.tau)
        acc = dict(
            nan=acc["nan"] + jnp.sum(~jnp.isfinite(tau)) + jnp.sum(~jnp.isfinite(new.tau)),
            ratio=jnp.maximum(acc["ratio"], jnp.max(jnp.abs(tau) / lim)),
            rate_excess=jnp.maximum(acc["rate_excess"], jnp.max(d - delta)),
            saturated=acc["saturated"] + jnp.sum(d >= delta * (1 - 1e-9)),
        )
        return (new, acc), None

    def run(state, acc, key):
        (state, acc), _ = jax.lax.scan(body, (state, acc), jax.random.split(key, chunk))
        return state, acc

    return jax.jit(run)


def controller_long_run(n_envs: int = 1024, n_steps: int = 100_000, seed: int = 0, chunk: int = 1000,
                        progress: bool = False, dtype=None, callback=None) -> dict:
    """Randomized controller-only run (see the module docstring); returns the summary dict.

    Runs ``n_steps / chunk`` jitted scans of ``chunk`` steps on JAX's default device; nothing per step is
    stored (host and device memory stay O(n_envs)). ``callback(get_summary)``, if given, is called after every
    chunk; ``get_summary()`` (which waits for the device) returns the partial summary, e.g. for a checkpoint."""
    dtype = dtype or jnp.result_type(float)
    n = 7
    config = _config(n)
    key = jax.random.PRNGKey(seed)
    meas0, cmd0 = _random_inputs(key, n_envs, n, dtype)
    state = ix.init(config, cmd0)
    acc = dict(nan=jnp.asarray(0, int), ratio=jnp.asarray(0.0, dtype), rate_excess=jnp.asarray(-jnp.inf, dtype),
               saturated=jnp.asarray(0, int))  # not weakly typed: the carry the chunk returns (one compile)
    chunk = min(chunk, n_steps)
    if n_steps % chunk:
        raise ValueError(f"n_steps={n_steps} must be a multiple of chunk={chunk}")
    fn = _chunk_fn(config, n_envs, n, chunk, dtype)
    t0 = time.perf_counter()
    state, acc = fn(state, acc, jax.random.fold_in(key, 0))  # compile + first chunk
    jax.block_until_ready(acc)
    t_first = time.perf_counter() - t0
    it = range(1, n_steps // chunk)
    if progress:
        from tqdm.auto import tqdm
        it = tqdm(it, desc=f"controller {n_envs} x {n_steps}", unit="chunk", initial=1, total=n_steps // chunk)

    def summary(done, t_rest):
        n_rest = done - chunk
        return dict(n_envs=n_envs, n_steps=done, n_steps_requested=n_steps, dtype=str(np.dtype(dtype)),
                    device=str(jax.devices()[0]), nan=int(acc["nan"]),
                    max_torque_ratio=float(acc["ratio"]), max_rate_excess=float(acc["rate_excess"]),
                    rate_saturated_fraction=float(acc["saturated"]) / (n_envs * done * n),
                    first_chunk_s_incl_compile=t_first, wall_s=t_first + t_rest,
                    robot_steps_per_s=(n_envs * n_rest / t_rest) if n_rest else n_envs * chunk / t_first)

    if callback is not None:
        callback(lambda: summary(chunk, 0.0))
    t1 = time.perf_counter()
    for c in it:
        state, acc = fn(state, acc, jax.random.fold_in(key, c))
        if callback is not None:
            done, tr = (c + 1) * chunk, time.perf_counter() - t1
            callback(lambda: summary(done, tr))
    jax.block_until_ready(acc)
    return summary(n_steps, time.perf_counter() - t1)


# ------------------------------------------------------------------------------------------ closed loop


def random_params(seed: int = 0, period: float = 0.1):
    """Parameters of :func:`random_command_policy`."""
    return dict(key=jax.random.PRNGKey(seed), period=jnp.asarray(period))


def random_command_policy(obs: Observation, params, key=None) -> ix.Command:
    """A policy whose stiffness (0-2000 N/m, 0-150 Nm/rad), damping factors, nullspace gains, pose offsets
    (+-0.15 m, +-0.5 rad) and wrench (+-20 N, +-2 Nm) jump to new random values every ``period`` s, different
    per env (the draw is keyed by the time segment and the env's task target)."""
    ref = obs.reference
    a, n = ref.nullspace_q.shape
    seg = jnp.floor(obs.time / params["period"]).astype(jnp.int32)
    salt = jnp.sum(jnp.abs(ref.position) * 1e5).astype(jnp.int32)
    k = jax.random.fold_in(jax.random.fold_in(params["key"], seg), salt)
    ks = jax.random.split(k, 8)
    dtype = ref.position.dtype
    u = lambda kk, s, lo, hi: jax.random.uniform(kk, s, dtype, lo, hi)  # noqa: E731
    stiff = u(ks[0], (a, 6), 0.0, 1.0) * jnp.asarray([2000.0] * 3 + [150.0] * 3, dtype)
    rv = u(ks[1], (a, 3), -0.5, 0.5)
    ang = jnp.linalg.norm(rv, axis=-1, keepdims=True)
    dq = jnp.concatenate([jnp.cos(ang / 2), jnp.sin(ang / 2) * rv / jnp.maximum(ang, 1e-9)], -1)
    from impedax import orientation as ori
    return ix.Command(
        position=ref.position + u(ks[2], (a, 3), -0.15, 0.15), orientation=ori.multiply(dq, ref.orientation),
        stiffness=stiff, nullspace_stiffness=u(ks[3], (a,), 0.0, 30.0), damping_factors=u(ks[4], (a, 6), 0.3, 1.5),
        nullspace_damping_factor=u(ks[5], (a,), 0.3, 1.5), nullspace_q=ref.nullspace_q,
        wrench=u(ks[6], (a, 6), -1.0, 1.0) * jnp.asarray([20.0] * 3 + [2.0] * 3, dtype))


def closed_loop_long_run(n_envs: int = 32, n_steps: int = 20_000, seed: int = 0, progress: bool = False) -> dict:
    from impedax.robots import load
    from impedax.sim import Env, Randomization, Reach, rollout

    robot = load("panda")
    env = Env(robot, task=Reach(), randomization=Randomization.robust())
    state = env.reset(jax.random.PRNGKey(seed), n_envs)
    t0 = time.perf_counter()
    _, _, m = rollout(env, state, random_command_policy, random_params(seed), n_steps=n_steps, record=(),
                      progress=progress)
    wall = time.perf_counter() - t0
    return dict(n_envs=n_envs, n_steps=n_steps, nan=int(np.sum(m["nan"])),
                max_torque_ratio=float(np.max(m["peak_torque_ratio"])),
                torque_rate_violations=int(np.sum(m["torque_rate_violations"])), wall_s=wall,
                env_steps_per_s=n_envs * n_steps / wall)


# --device -> jax_platforms ("gpu" would make JAX initialise ROCm too and fail on a CUDA machine)
_PLATFORMS = {"cpu": "cpu", "gpu": "cuda,cpu", "cuda": "cuda,cpu", "rocm": "rocm,cpu", "tpu": "tpu,cpu"}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", type=int, default=1024)
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--chunk", type=int, default=1000)
    p.add_argument("--c-envs", type=int, default=32)
    p.add_argument("--c-steps", type=int, default=20_000)
    p.add_argument("--float32", action="store_true", help="run the controller part in float32 (default float64)")
    p.add_argument("--skip-closed-loop", action="store_true")
    p.add_argument("--quick", action="store_true", help="256 x 2000 controller, 4 x 1000 closed loop")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "gpu", "cuda", "rocm", "tpu"),
                   help="JAX platform of the controller scan (auto: JAX's default, the GPU where present; gpu: "
                        "CUDA, since jax_platforms='gpu' also asks for ROCm); the closed-loop part always runs "
                        "on MuJoCo C (CPU)")
    p.add_argument("--out", default="results/long_run")
    a = p.parse_args(argv)
    if a.device != "auto":  # JAX's platform names; the CPU stays available for host-side work
        jax.config.update("jax_platforms", _PLATFORMS[a.device])
        if jax.default_backend() != {"cuda": "gpu", "rocm": "gpu"}.get(a.device, a.device):
            p.error(f"--device {a.device}: JAX's default backend is {jax.default_backend()!r}")
    if not a.float32:
        jax.config.update("jax_enable_x64", True)
    if a.quick:
        a.envs, a.steps, a.c_envs, a.c_steps = 256, 2000, 4, 1000
    if a.steps % a.chunk:
        p.error(f"--steps {a.steps} must be a multiple of --chunk {a.chunk}")
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, "long_run.json")
    last = [0.0]

    def checkpoint(get_summary):  # partial results survive an interrupted run (written at most every 30 s)
        if time.perf_counter() - last[0] > 30.0:
            last[0] = time.perf_counter()
            summary = get_summary()
            with open(path, "w") as f:
                json.dump(dict(device=summary["device"], controller=summary, partial=True), f, indent=1)

    res = dict(device=str(jax.devices()[0]), controller=controller_long_run(a.envs, a.steps, chunk=a.chunk,
                                                                           progress=True, callback=checkpoint))
    print(json.dumps(res["controller"], indent=1))
    if not a.skip_closed_loop:
        res["closed_loop"] = closed_loop_long_run(a.c_envs, a.c_steps, progress=True)
        print(json.dumps(res["closed_loop"], indent=1))
    ok = res["controller"]["nan"] == 0 and res["controller"]["max_torque_ratio"] <= 1 + 1e-12 \
        and res["controller"]["max_rate_excess"] <= 1e-9
    if "closed_loop" in res:
        cl = res["closed_loop"]
        ok = ok and cl["nan"] == 0 and cl["max_torque_ratio"] <= 1 + 1e-12 and cl["torque_rate_violations"] == 0
    res["ok"] = bool(ok)
    res["partial"] = False
    with open(path, "w") as f:
        json.dump(res, f, indent=1)
    print("ok" if ok else "FAILED", "->", path)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
