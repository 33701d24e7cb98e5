"""``impedax bench``: small built-in benchmarks, and the ``experiments/bench_*.py`` modules of a checkout.

Built in (they need only the installed package):

- ``controller``: the single-robot jitted :func:`impedax.step` from a Panda/iiwa measurement, per-call
  latency p50/p99/max over ``--calls`` calls after warm-up (the real robot's 1 kHz path), against the 1 ms
  and 0.3 ms budgets; and the batched (``vmap``) controller step for ``--batches`` robots: time per batch
  step and per robot-step.
- ``closed-loop``: the MuJoCo C backend, env-steps/s of physics alone (driven by gravity-compensation
  torques, so the arm holds still as under the controller) against physics + measurement + impedax
  (:func:`impedax.sim.rollout`), same model, same batch.

Other names run ``experiments/bench_<name>.py --out <out>/<name> [--quick]`` from the source checkout
(the full benchmark suite of the performance issue: GPU batches, gradients, compile times).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from impedax.cli._common import UsageError, _device_line, _out_dir, _say, _setup_jax, write_json

BUILTIN = ("controller", "closed-loop")


def _experiment_dirs() -> list:
    here = Path(__file__).resolve().parents[2] / "experiments"  # a source checkout / editable install
    cwd = Path.cwd() / "experiments"
    return [d for d in dict.fromkeys([here, cwd]) if d.is_dir()]


def experiments() -> dict:
    """``name -> path`` of the ``experiments/bench_<name>.py`` scripts found."""
    out = {}
    for d in _experiment_dirs():
        for p in sorted(d.glob("bench_*.py")):
            out.setdefault(p.stem[len("bench_"):], p)
    return out


def _table(rows) -> str:
    rows = [tuple(str(c) for c in r) for r in rows]
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    line = lambda r: "  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(r))  # noqa: E731
    return "\n".join([line(rows[0]), "  ".join("-" * x for x in w)] + [line(r) for r in rows[1:]])


def _measurement(robot):
    import impedax as ix
    from impedax.measure import measure_mujoco

    d = robot.make_data()
    m = measure_mujoco(robot.model, d, robot.arm)
    import jax.numpy as jnp

    f = jnp.result_type(float)
    return ix.Measurement(*(jnp.asarray(np.asarray(getattr(m, k)), f) for k in
                            ("q", "dq", "position", "orientation", "jacobian", "mass_matrix", "bias")))


def bench_controller(args) -> dict:
    import jax
    import jax.numpy as jnp

    import impedax as ix
    from impedax import robots
    from impedax.sim import Gains

    robot = robots.load(args.robot)
    n = robot.n_joints
    cfg = ix.ControllerConfig(n_joints=n)  # the reference library's settings (damped nullspace)
    meas = _measurement(robot)
    g = Gains.default()
    f = jnp.result_type(float)
    cmd = ix.Command(position=meas.position + jnp.asarray([0.05, 0.0, 0.0], f), orientation=meas.orientation,
                     stiffness=jnp.asarray(g.stiffness, f), nullspace_stiffness=jnp.asarray(10.0, f),
                     damping_factors=jnp.ones(6, f), nullspace_damping_factor=jnp.asarray(1.0, f),
                     nullspace_q=meas.q, wrench=jnp.zeros(6, f))
    state = ix.init(cfg, cmd)
    step = jax.jit(lambda s, m, c: ix.step(cfg, s, m, c)[:2])
    calls = args.calls or (10_000 if args.quick else 100_000)
    for _ in range(200):  # warm-up (compile, caches)
        tau, state = step(state, meas, cmd)
    tau.block_until_ready()
    lat = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        tau, state = step(state, meas, cmd)
        tau.block_until_ready()
        lat[i] = time.perf_counter() - t0
    us = lat * 1e6
    single = dict(calls=calls, p50_us=float(np.percentile(us, 50)), p99_us=float(np.percentile(us, 99)),
                  max_us=float(us.max()), mean_us=float(us.mean()),
                  within_1ms=float(np.mean(lat < 1e-3)), within_0_3ms=float(np.mean(lat < 3e-4)))
    _say(f"\nsingle-robot jitted step ({robot.name}, {n} joints), {calls} calls after warm-up:")
    _say(_table([("p50 [us]", "p99 [us]", "max [us]", "< 1 ms", "< 0.3 ms"),
                 (f"{single['p50_us']:.1f}", f"{single['p99_us']:.1f}", f"{single['max_us']:.0f}",
                  f"{100 * single['within_1ms']:.3f} %", f"{100 * single['within_0_3ms']:.3f} %")]))

    batches = args.batches or ([1, 64, 1024] if args.quick else [1, 16, 256, 4096, 65536])
    rows, batched = [("batch", "per batch step [us]", "per robot-step [ns]", "robot-steps/s")], []
    vstep = jax.jit(jax.vmap(lambda s, m, c: ix.step(cfg, s, m, c)[:2]))
    for B in batches:
        tile = lambda x: jnp.broadcast_to(x, (B,) + jnp.shape(x))  # noqa: E731
        mb, cb = jax.tree_util.tree_map(tile, meas), jax.tree_util.tree_map(tile, cmd)
        sb = jax.tree_util.tree_map(tile, state)
        tb, sb = vstep(sb, mb, cb)
        tb.block_until_ready()
        reps = max(5, min(2000, int(2e6 // (B * 50))))  # ~ a fixed amount of work per size
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(reps):
                tb, sb = vstep(sb, mb, cb)
            tb.block_until_ready()
            times.append((time.perf_counter() - t0) / reps)
        t = min(times)
        batched.append(dict(batch=B, per_batch_step_us=t * 1e6, per_robot_step_ns=t / B * 1e9,
                            robot_steps_per_s=B / t))
        rows.append((B, f"{t * 1e6:.1f}", f"{t / B * 1e9:.1f}", f"{B / t:,.0f}"))
    _say(f"\nbatched controller step (vmap, {jax.devices()[0].platform}), best of 3 timed loops:")
    _say(_table(rows))
    return dict(robot=robot.name, n_joints=n, single=single, batched=batched)


def bench_closed_loop(args) -> dict:
    import jax
    import mujoco

    from impedax import robots, sim

    robot = robots.load(args.robot)
    env = sim.Env(robot, task=sim.Hold(), backend="mujoco")
    steps = 200 if args.quick else 1000
    batches = args.batches or ([1, 16] if args.quick else [1, 16, 64, 256])
    m = env.model
    act = np.asarray(robot.arm.actuator_ids)
    dadr = np.asarray(robot.arm.dof_adr)
    rows, res = [("batch", "physics alone [env-steps/s]", "physics + impedax [env-steps/s]", "ratio")], []
    for B in batches:
        home = robot.make_data()
        datas = [mujoco.MjData(m) for _ in range(B)]  # the env's model (contacts as the env has them)
        for d in datas:
            d.qpos[:] = home.qpos
        t0 = time.perf_counter()
        for _ in range(steps):
            for d in datas:  # gravity compensation: the same torques the controller adds, arm at rest
                mujoco.mj_step1(m, d)
                d.ctrl[act] = d.qfrc_bias[dadr]
                mujoco.mj_step2(m, d)
        phys = B * steps / (time.perf_counter() - t0)
        state = env.reset(jax.random.PRNGKey(0), B)
        sim.rollout(env, state, n_steps=2, record=())  # compile the batched controller
        t0 = time.perf_counter()
        sim.rollout(env, state, n_steps=steps, record=())
        closed = B * steps / (time.perf_counter() - t0)
        res.append(dict(batch=B, steps=steps, physics_env_steps_per_s=phys, closed_loop_env_steps_per_s=closed,
                        ratio=closed / phys))
        rows.append((B, f"{phys:,.0f}", f"{closed:,.0f}", f"{closed / phys:.3f}"))
    _say(f"\nMuJoCo C closed loop ({robot.name}, {steps} control steps at 1 kHz, physics substeps "
         f"{env.physics_substeps}):")
    _say(_table(rows))
    return dict(robot=robot.name, steps=steps, results=res)


def run(args) -> int:
    return run_bench(args)


def run_bench(args) -> int:
    found = experiments()
    if args.list:
        _say("built in: " + ", ".join(BUILTIN))
        if found:
            _say("experiments: " + ", ".join(f"{k} ({v})" for k, v in found.items()))
        else:
            _say("experiments: none found (they live in experiments/bench_*.py of a source checkout)")
        return 0
    names = list(args.names or ["controller"])
    unknown = [n for n in names if n not in BUILTIN and n not in found]
    if unknown:
        raise UsageError(f"unknown benchmark(s) {unknown}; available: {', '.join(BUILTIN + tuple(found))}")
    _setup_jax(args)
    out = _out_dir(args)
    _say(f"impedax bench on {_device_line()}")
    rc = 0
    for name in names:
        t0 = time.perf_counter()
        if name in BUILTIN:
            res = (bench_controller if name == "controller" else bench_closed_loop)(args)
            res.update(benchmark=name, device=_device_line(), quick=bool(args.quick),
                       wall_s=time.perf_counter() - t0)
            path = write_json(out / f"bench_{name.replace('-', '_')}.json", res)
            _say(f"wrote {path}")
            continue
        cmd = [sys.executable, str(found[name]), "--out", str(out / name)] + (["--quick"] if args.quick else [])
        _say(f"\n$ {' '.join(cmd)}")
        r = subprocess.run(cmd)
        if r.returncode != 0:
            _say(f"impedax bench: {name} exited with {r.returncode}", file=sys.stderr)
            rc = 1
    return rc
