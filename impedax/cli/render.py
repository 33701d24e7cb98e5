"""``impedax render``: rollouts rendered headless to a video (one env or a grid)."""

from __future__ import annotations

import sys
import time

from impedax.cli._common import (_cpu_mjx_warning, _device_line, _out_dir, _resolve_backend, _save_config, _say,
                                 _setup_jax, _throughput_line, gains_dict, make_env, make_gains, metrics_table,
                                 run_rollout, write_json)


def run(args) -> int:
    """``impedax render``: rollouts rendered headless to a video (one env or a grid)."""
    _setup_jax(args)
    out = _out_dir(args)
    t_start = time.perf_counter()
    from impedax import render  # picks a headless GL backend before MuJoCo loads one

    try:
        gl = render.setup_gl()
    except RuntimeError as e:
        _say(f"impedax render: {e}", file=sys.stderr)
        return 1
    import jax

    from impedax import plotting, sim

    backend = _resolve_backend(args.backend)
    B = args.envs or 4
    gains = make_gains(args)
    robot, env = make_env(args, backend)
    _cpu_mjx_warning(backend, B, args.steps)
    _say(f"impedax render: {robot.name}, task {args.task}, {B} envs x {args.steps} steps, backend {backend}, "
         f"GL {gl}")
    state = env.reset(jax.random.PRNGKey(args.seed), B)
    _, traj, per_env, timing = run_rollout(env, state, sim.impedance_policy, gains, args.steps,
                                           ("q", "reference_position", "tracking_error", "tau"), args.progress,
                                           f"simulate {robot.name} x{B}")
    t0 = time.perf_counter()
    path = out / f"rollout.{args.format}"
    frames = render.render_rollout(env, traj, path, envs=range(B), fps=args.fps, width=args.width,
                                   height=args.height, shadows=args.shadows, progress=args.progress)
    t_render = time.perf_counter() - t0
    plotting.plot_rollout(traj, tau_max=robot.tau_max, dt=env.control_dt, path=out / "rollout.png")
    summary = sim.summarize(per_env)
    write_json(out / "metrics.json", dict(command="render", robot=robot.name, task=args.task, backend=backend,
                                          n_envs=B, n_steps=args.steps, gl=gl, video=str(path),
                                          frames=list(frames.shape), render_s=t_render, timing=timing,
                                          summary=summary))
    _save_config(args, out)
    _say(f"wrote {path} ({frames.shape[0]} frames of {frames.shape[2]}x{frames.shape[1]} px, {args.fps} fps, "
         f"rendered in {t_render:.1f} s), {out}/rollout.png, {out}/metrics.json")
    return 0
