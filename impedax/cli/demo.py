"""``impedax demo``: a batch of closed-loop rollouts: metrics table, throughput, plots."""

from __future__ import annotations

import time

from impedax.cli._common import (DEFAULT_ENVS, _device_line, _hooke_line, _save_config, _say, _throughput_line,
                                 gains_dict, metrics_table, rollout_setup, run_rollout, write_json)


def run(args) -> int:
    """``impedax demo``: rollouts, metrics table, throughput, plots."""
    out, t_start, backend, B, policy, gains, robot, env = rollout_setup(args, DEFAULT_ENVS)
    import jax

    from impedax import plotting, sim

    _say(f"impedax demo: {robot.name} ({robot.n_joints} joints), task {args.task}, {B} envs x {args.steps} steps "
         f"({args.steps * env.control_dt:.2f} s at {1 / env.control_dt:.0f} Hz), backend {backend}, on {_device_line()}")
    state = env.reset(jax.random.PRNGKey(args.seed), B)
    force = "force_error" in env.task.metrics  # a force-control task: record and plot the contact force
    record = ("tracking_error", "tau") + (("contact_force", "commanded_force", "active") if force else ())
    _, traj, per_env, timing = run_rollout(env, state, policy, gains, args.steps, record,
                                           args.progress, f"{robot.name} x{B} ({backend})")
    summary = sim.summarize(per_env)
    _say()
    _say(metrics_table(summary, args.task))
    if args.task == "hold" and args.force:
        _say("\n" + _hooke_line(env, gains, args.force, per_env))
    _say()
    _say(_throughput_line(timing, B))
    plots = [plotting.plot_rollout(traj, tau_max=robot.tau_max, dt=env.control_dt, path=out / "rollout.png",
                                   title=f"{robot.name}, {args.task}: {B} envs ({backend})"),
             plotting.plot_tracking_error(traj, dt=env.control_dt, path=out / "tracking_error.png", log=True),
             plotting.plot_torques(traj, tau_max=robot.tau_max, dt=env.control_dt, path=out / "torques.png",
                                   joint_names=list(robot.joint_names))]
    names = ["rollout.png", "tracking_error.png", "torques.png"]
    if force:
        plots.append(plotting.plot_contact_force(traj, dt=env.control_dt, path=out / "contact_force.png"))
        names.append("contact_force.png")
    write_json(out / "metrics.json", dict(
        command="demo", robot=robot.name, task=args.task, backend=backend, n_envs=B, n_steps=args.steps,
        control_dt=env.control_dt, device=_device_line(), gains=gains_dict(gains), timing=timing,
        summary=summary, per_env=per_env, wall_s=time.perf_counter() - t_start))
    _save_config(args, out)
    _say(f"wrote {out}/metrics.json, " + ", ".join(f"{out}/{n}" for n in names) + f" ({time.perf_counter() - t_start:.1f} s)")
    return 0 if summary["nan"]["max"] == 0 else 1
