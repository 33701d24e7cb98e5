"""Shared helpers of the CLI subcommands: output, JAX set-up, the env from the flags, timed rollouts, tables."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple, Sequence

from impedax.cli._args import DEFAULT_ENVS, UsageError  # noqa: F401 (re-exported for the subcommands)
from impedax.cli._gains import gains_dict, make_gains, make_policy  # noqa: F401


def _say(*a, **k) -> None:
    print(*a, **k, flush=True)


def _out_dir(args) -> Path:
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out {out}: cannot create the folder: {e}") from None
    return out


def _jsonable(x):
    import numpy as np

    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic)) or type(x).__module__.startswith("jax"):
        a = np.asarray(x)
        return a.tolist() if a.ndim else a.item()
    if isinstance(x, float) and x != x:
        return None
    return x


def write_json(path: Path, obj) -> Path:
    path.write_text(json.dumps(_jsonable(obj), indent=2) + "\n")
    return path


def _save_config(args, out: Path) -> None:
    cfg = {k: v for k, v in vars(args).items() if not k.startswith("_") and k not in ("func", "config", "debug")}
    write_json(out / "config.json", cfg)


def _setup_jax(args) -> None:
    if args.x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    from impedax import compile_cache

    if getattr(args, "compile_cache", None):
        compile_cache.enable(args.compile_cache)
    else:
        compile_cache.enable_from_env()


def _resolve_backend(name: str) -> str:
    if name != "auto":
        return name
    import jax

    return "mjx" if any(d.platform == "gpu" for d in jax.devices()) else "mujoco"


def _gpu_present() -> bool:
    import jax

    return any(d.platform == "gpu" for d in jax.devices())


def make_setup(args):
    """``(robot, task, controller_config, randomization)`` from the simulation/controller flags: the task from
    the registry (:mod:`impedax.sim.tasks`) on its scene, the controller from :meth:`impedax.sim.Env.default_config`."""
    from impedax import sim
    from impedax.sim import tasks

    entry = tasks.get(args.task)
    if args.force is not None and not entry.task_class.accepts_force:
        raise UsageError(f"--force applies to the hold and teach tasks, not {args.task!r}")
    robot = entry.load_robot(args.robot)
    task = entry.make_task(force=args.force, normal_force=args.normal_force)
    p = args.filter
    cfg = sim.Env.default_config(robot.n_joints, filter_pose=p, filter_stiffness=p, filter_nullspace=p,
                                 filter_wrench=p, nullspace=args.nullspace, delta_tau_max=args.delta_tau_max)
    rnd = sim.Randomization.robust() if args.randomize == "robust" else sim.Randomization()
    return robot, task, cfg, rnd


def controller_kernel(args, cfg) -> str:
    """``--controller-kernel``, checked against the controller config (``UsageError`` where it cannot be fused)."""
    from impedax import fused

    kernel = getattr(args, "controller_kernel", "xla")
    if kernel == "fused" and not fused.supported(cfg):
        raise UsageError(f"--controller-kernel fused needs --nullspace damped or exact, not {args.nullspace!r} "
                         "(its projector has no one-kernel form)")
    return kernel


def make_env(args, backend: str):
    """Robot and :class:`impedax.sim.Env` from the simulation/controller flags."""
    from impedax import sim

    robot, task, cfg, rnd = make_setup(args)
    return robot, sim.Env(robot, cfg, task=task, backend=backend, randomization=rnd,
                          controller_kernel=controller_kernel(args, cfg))


def _pieces(n_steps: int) -> int:
    """Rollout pieces for progress on compiled backends: the most (<= 10) that divide n_steps into >= 50 steps."""
    for k in range(10, 1, -1):
        if n_steps % k == 0 and n_steps // k >= 50:
            return k
    return 1


def run_rollout(env, state, policy, params, n_steps: int, record: Sequence[str], progress: bool, desc: str):
    """A timed batched rollout with progress.

    The compile/warm-up time is measured apart from the run, so ``env_steps_per_s`` is the steady
    throughput: on a host loop (C engine) a 2-step rollout first compiles the batched controller; where the
    backend compiles the whole rollout (MJX) it runs in equal pieces (:func:`impedax.sim.rollout_pieces`, one
    compilation), the first timed as compile + run, the throughput from the others (from the single piece,
    compile included, when the rollout is too short to split).

    Returns ``(final_state, trajectories, per_env_metrics (numpy), timing)``.
    """
    import numpy as np

    from impedax import sim

    B = int(state.time.shape[0])
    record = tuple(record)
    if not env.engine.traceable:
        t0 = time.perf_counter()
        sim.rollout(env, state, policy, params, n_steps=2, record=record, metrics=True)
        warm = time.perf_counter() - t0
        t0 = time.perf_counter()
        final, traj, metrics = sim.rollout(env, state, policy, params, n_steps=n_steps, record=record,
                                           metrics=True, progress=progress)
        run = time.perf_counter() - t0
        metrics = {k: np.asarray(v) for k, v in metrics.items()}
        return final, traj, metrics, dict(backend=env.backend, compile_s=warm, run_s=run, timed_steps=n_steps,
                                          env_steps_per_s=B * n_steps / run, includes_compile=False)
    k = _pieces(n_steps)
    piece = n_steps // k
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_steps, desc=desc, unit="step")
        bar.set_postfix_str("compiling" if k > 1 else "compiling + running")

    def tick(i, seconds):
        if bar is not None:
            bar.update(piece)
            bar.set_postfix_str(f"{B * piece / seconds:.3g} env-steps/s" if i else "compiled")

    st, traj, metrics, times = sim.rollout_pieces(env, state, policy, params, n_steps, k, record, tick)
    if bar is not None:
        bar.close()
    metrics = {k_: np.asarray(v) for k_, v in metrics.items()}
    if k > 1:
        run = sum(times[1:])
        timing = dict(backend=env.backend, compile_s=times[0] - run / (k - 1), run_s=run, timed_steps=piece * (k - 1),
                      env_steps_per_s=B * piece * (k - 1) / run, includes_compile=False)
    else:
        timing = dict(backend=env.backend, compile_s=None, run_s=times[0], timed_steps=n_steps,
                      env_steps_per_s=B * n_steps / times[0], includes_compile=True)
    return st, traj, metrics, timing


_TABLE = (
    ("rms_position_error", "RMS position error", "mm", 1e3),
    ("final_position_error", "final position error", "mm", 1e3),
    ("rms_orientation_error", "RMS orientation error", "mrad", 1e3),
    ("final_orientation_error", "final orientation error", "mrad", 1e3),
    ("force_error", "contact force error", "N", 1.0),
    ("peak_torque_ratio", "peak |tau| / tau_max", "%", 100.0),
    ("torque_rate_violations", "torque-rate violations", "count", 1.0),
    ("energy", "mechanical energy", "J", 1.0),
    ("final_displacement", "final flange displacement", "mm", 1e3),
    ("success", "success", "%", 100.0),
    ("nan", "NaN torques", "%", 100.0),
)


#: metrics a task reports only when it names them (``Task.metrics``)
_TASK_ONLY = ("force_error", "final_displacement")


def metrics_table(summary: dict, task: str) -> str:
    """A plain-text table of a :func:`impedax.sim.summarize` summary with units (``task``: a registry name)."""
    from impedax.sim import tasks

    skip = set(_TASK_ONLY) - set(tasks.get(task).task_class.metrics)
    rows = [("metric", "unit", "mean", "median", "p95", "max")]
    for key, label, unit, scale in _TABLE:
        if key in skip or key not in summary:
            continue
        s = summary[key]
        if key in ("success", "nan"):
            rows.append((label, unit, f"{100 * s['mean']:.1f}", "", "", ""))
            continue
        rows.append((label, unit) + tuple(f"{scale * s[c]:.4g}" for c in ("mean", "median", "p95", "max")))
    w = [max(len(r[i]) for r in rows) for i in range(6)]
    line = lambda r: "  ".join(c.ljust(w[i]) if i < 2 else c.rjust(w[i]) for i, c in enumerate(r))  # noqa: E731
    return "\n".join([line(rows[0]), "  ".join("-" * x for x in w)] + [line(r) for r in rows[1:]])


def _throughput_line(timing: dict, B: int) -> str:
    s = (f"throughput: {timing['env_steps_per_s']:,.0f} env-steps/s ({B} envs x {timing['timed_steps']} steps in "
         f"{timing['run_s']:.2f} s, {timing['backend']} backend")
    if timing["includes_compile"]:
        s += ", compile included"
    elif timing["compile_s"] is not None:
        s += f"; compile/warm-up {timing['compile_s']:.1f} s apart"
    return s + ")"


def _hooke_line(env, gains, force, per_env) -> str:
    """Hooke's law check of ``--task hold --force``: expected steady-state displacement F/K vs measured."""
    import mujoco
    import numpy as np

    d = mujoco.MjData(env.model)
    mujoco.mj_kinematics(env.model, d)
    rot = d.xmat[env.arms[0].base_body_id].reshape(3, 3)  # world -> root frame of the arm
    f_root = rot.T @ np.asarray(force, float)
    k = np.asarray(gains.stiffness, float)[:3]
    with np.errstate(divide="ignore"):
        expected = np.linalg.norm(np.where(f_root != 0, f_root / k, 0.0))
    got = float(np.mean(per_env["final_displacement"]))
    return (f"Hooke's law: |F / K| = {1e3 * expected:.3f} mm expected at steady state; final flange displacement "
            f"{1e3 * got:.3f} mm (mean over envs; run longer if it has not settled)")


def _device_line() -> str:
    import jax

    d = jax.devices()[0]
    return f"{d.platform} ({getattr(d, 'device_kind', '') or d.platform}), {os.cpu_count()} CPU cores"


def _cpu_mjx_warning(backend: str, B: int, steps: int) -> None:
    if backend == "mjx" and not _gpu_present() and B * steps > 20_000:
        _say(f"note: MJX on a CPU runs ~70 env-steps/s: {B} envs x {steps} steps may take "
             f"{B * steps / 70 / 60:.0f}+ min; use --backend mujoco, or e.g. --envs 2 --steps 100", file=sys.stderr)


class RolloutSetup(NamedTuple):
    """What :func:`rollout_setup` returns."""

    out: Path
    t_start: float
    backend: str
    B: int
    policy: Any
    gains: Any
    robot: Any
    env: Any


def rollout_setup(args, default_envs: dict) -> RolloutSetup:
    """The prologue of ``demo`` and ``evaluate``: JAX set up, the output folder, the start time, the backend, the
    batch size (``--envs`` or ``default_envs[backend]``), the policy and gains (a ``--gains`` file may name a
    schedule or MLP policy), the robot and its env, and the note on a slow MJX-on-CPU run."""
    _setup_jax(args)
    out = _out_dir(args)
    t_start = time.perf_counter()
    backend = _resolve_backend(args.backend)
    B = args.envs or default_envs[backend]
    policy, gains = make_policy(args)
    robot, env = make_env(args, backend)
    _cpu_mjx_warning(backend, B, args.steps)
    return RolloutSetup(out, t_start, backend, B, policy, gains, robot, env)
