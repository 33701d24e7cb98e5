"""``impedax evaluate``: per-env metrics of gains on randomized envs (optionally against the defaults)."""

from __future__ import annotations

import argparse
import json
import time

from impedax.cli._common import (_device_line, _save_config, _say, _throughput_line, gains_dict, make_gains,
                                 metrics_table, rollout_setup, run_rollout, write_json)


def run(args) -> int:
    """``impedax evaluate``: per-env metrics of gains on randomized envs (optionally against the defaults)."""
    out, t_start, backend, B, policy, gains, robot, env = rollout_setup(args, {"mujoco": 256, "mjx": 4096})
    import jax

    from impedax import plotting, sim

    _say(f"impedax evaluate: {robot.name}, task {args.task}, {B} envs x {args.steps} steps, randomization "
         f"{args.randomize}, backend {backend}, on {_device_line()}")
    runs = [("gains", policy, gains)]
    if args.baseline:
        args_default = argparse.Namespace(**{**vars(args), "gains": None, "stiffness": None, "damping_factor": None,
                                             "nullspace_stiffness": None})
        runs.append(("default", sim.impedance_policy, make_gains(args_default)))
    state = env.reset(jax.random.PRNGKey(args.seed), B)  # the same envs for every run
    results, per_envs = {}, []
    for name, pol, g in runs:
        _, _, per_env, timing = run_rollout(env, state, pol, g, args.steps, (), args.progress,
                                            f"{name}: {robot.name} x{B}")
        summary = sim.summarize(per_env)
        results[name] = dict(gains=gains_dict(g), summary=summary, per_env=per_env, timing=timing)
        per_envs.append(per_env)
        _say(f"\n[{name}] {json.dumps(gains_dict(g))}")
        _say(metrics_table(summary, args.task))
        _say(_throughput_line(timing, B))
    keys = ["rms_position_error", "final_position_error", "rms_orientation_error", "peak_torque_ratio"]
    if "force_error" in env.task.metrics:
        keys[2] = "force_error"
    plotting.plot_metric_distributions(per_envs, keys=keys, labels=[n for n, _, _ in runs], path=out / "metrics.png",
                                       title=f"{robot.name}, {args.task}: {B} randomized envs")
    write_json(out / "metrics.json", dict(command="evaluate", robot=robot.name, task=args.task, backend=backend,
                                          n_envs=B, n_steps=args.steps, randomize=args.randomize,
                                          device=_device_line(), runs=results,
                                          wall_s=time.perf_counter() - t_start))
    _save_config(args, out)
    _say(f"\nwrote {out}/metrics.json, {out}/metrics.png ({time.perf_counter() - t_start:.1f} s)")
    bad = any(r["summary"]["nan"]["max"] > 0 for r in results.values())
    return 1 if bad else 0
