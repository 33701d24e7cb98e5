"""Gradients: one tuning iteration (reverse mode through an MJX closed-loop rollout) vs the forward rollout.

For each horizon T and batch B, with and without ``jax.checkpoint`` (per control step):

- ``forward``: jitted loss of an ``impedax.sim.rollout`` (Reach task, random targets);
- ``grad``: jitted ``jax.value_and_grad`` of the same loss with respect to the impedance gains
  (``impedax.sim.Gains``: stiffness, damping factors, nullspace stiffness and damping), i.e. one tuning step.

Reported: wall time of each (best of ``--repeat`` after compiling), ``grad / forward`` (goal < 4), the
compiled programs' memory (``compiled.memory_analysis()``: temporaries + arguments + outputs) and, on a GPU,
the device's peak bytes in use after each run (a process-wide running maximum).

    python experiments/bench_gradients.py --out results/
    python experiments/bench_gradients.py --quick --out /tmp/grad   # 2 envs x 3 steps, no checkpoint

The loss is the tuning's (``impedax.tuning.tracking_loss`` of the recorded trajectories, through
``impedax.tuning.Objective`` over the 14 gains of ``impedax.tuning.gains_space``): ``grad`` is exactly one
tuning iteration's ``value_and_grad``.

Gradient options side by side (``--variants``, each ``REMAT/SOLVER_GRAD/PHYSICS[/GRADIENT]``, comma-separated;
the first is the baseline): GRADIENT is ``full`` (default: backpropagation through all T steps),
``truncate:W`` (sequential truncated backpropagation, ``stop_gradient`` every W steps) or ``windows:W``
(the same truncated gradient with the T/W windows side by side, :mod:`impedax.sim.windows`: a reverse pass W
steps long; its forward pass is simulated twice, 2 x B x T env-steps); ``grad_cos_baseline`` is the cosine
of each gradient with the baseline's; REMAT is ``rollout(checkpoint=...)``: ``off``, ``step``, ``dots``, ``solver``, ``every:K``
(:mod:`impedax.sim.remat`); SOLVER_GRAD is ``MJXBackend.solver_grad``: ``full`` or ``straight_through`` (the
constraint solver's value, the unconstrained ``qacc_smooth``'s derivative), or ``tree``
(``MJXBackend.dynamics_grad = "tree"``: MJX's values, the derivatives of :mod:`impedax.tree`'s measurement and
transition, constraint forces held: :mod:`impedax.sim.tree_grad`; free space only) or ``tree_constraints`` (the
same plus the constraint solve's derivatives on its active set, :mod:`impedax.sim.constraint_grad`: contacts,
for ``--task wipe``); PHYSICS is ``default``,
``no-limits`` (``mjDSBL_LIMIT``: the same physics while no joint limit is reached) or ``no-constraints``
(``mjDSBL_CONSTRAINT``: no solver at all, but also no joint frictionloss); with ``--task wipe`` (the
``panda_wipe`` tuning set-up: the Panda with its pad pressed on the table, 12 gains, the wiping loss) the
default is the set-up's own ``contacts="tool"`` (only the pad collides: 2 MJX collision pairs) and
``all-contacts`` every collision of the scene (66 pairs: arm links with the table, floor and each other), the
same physics in this task. Each row also gives the loss and
the largest relative gradient difference to the baseline (``loss_rel_diff``, ``grad_rel_diff``: "same
results"), and the kernel counts of the compiled forward and value_and_grad programs (``experiments/
bench_kernels.py``'s counter: the reverse pass's op counts), also by where they come from
(``*_kernels_by_source``: MJX solver / constraints / dynamics, measurement, controller, loss, the rollout's
own glue and unattributed copies; forward vs transposed ops).

    python experiments/bench_gradients.py --horizons 50 --batches 8 --variants off/full/default,step/full/default,\
        step/straight_through/default,solver/straight_through/default,every:10/full/default,off/full/no-limits

MJX's constraint solver is a ``while_loop`` (no reverse mode) unless ``--iterations 1`` (the default here);
the line search is a fixed-length scan. On the 2-core CPU, XLA needs minutes to compile the reverse pass
(seen: 216 s), so even ``--quick`` takes several minutes there; the figures that matter come from a GPU.
``--target h100`` / ``h200`` compiles the same programs for that GPU without one (as ``bench_kernels.py
--target``): compile times (of this machine's CPU), kernel counts and memory (``*_temp_MB``: the reverse
pass's temporaries on the card), nothing run.
"""

from __future__ import annotations

import time

import _bench_common as bc
from bench_kernels import count_kernels, kernels_by_source, target_compile

GOAL_RATIO = 4.0


def _mem(compiled) -> dict:
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 (not every backend reports it)
        return {}
    if m is None:
        return {}
    out = {}
    for k in ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes", "generated_code_size_in_bytes"):
        v = getattr(m, k, None)
        if v is not None:
            out[k.replace("_size_in_bytes", "_MB")] = v / 2**20
    return out


def _peak_mb():
    import jax

    try:
        s = jax.devices()[0].memory_stats()
        return s.get("peak_bytes_in_use", 0) / 2**20 if s else None
    except Exception:  # noqa: BLE001
        return None


def _variants(a):
    if a.variants:
        out = []
        for v in a.variants.split(","):
            parts = v.split("/")
            if len(parts) == 3:
                parts.append("full")
            if len(parts) != 4 or not (parts[3] == "full" or parts[3].split(":")[0] in ("truncate", "windows")):
                raise SystemExit(f"--variants: {v!r} is not REMAT/SOLVER_GRAD/PHYSICS[/full|truncate:W|windows:W]")
            if parts[1] not in ("full", "straight_through", "tree", "tree_constraints"):
                raise SystemExit(f"--variants: SOLVER_GRAD of {v!r} is not full, straight_through, tree or "
                                 "tree_constraints")
            out.append(tuple(parts))
        return out
    cks = {"both": ("off", "step"), "off": ("off",), "on": ("step",)}[a.checkpoint or ("off" if a.quick else "both")]
    return [(ck, "full", "default", "full") for ck in cks]


def _objective(env, T, ck, gradient, task="reach"):
    """The tuning objective of one variant, T steps: the 14 gains and the tracking loss (``reach``) or the
    ``panda_wipe`` set-up's gains space and wiping loss (``wipe``)."""
    import impedax.sim as sim
    from impedax import tuning

    kind, _, w = gradient.partition(":")
    truncate = int(w) if kind in ("truncate", "windows") else None
    if task == "wipe":
        e = sim.tasks.get("panda_wipe")
        space, loss = e.gains_space(), e.loss()
    else:
        space, loss = tuning.gains_space(sim.Gains.default()), tuning.tracking_loss()
    return tuning.Objective(env, space, loss, T, truncate=truncate, checkpoint=ck, parallel=kind == "windows")


_WIPE = {}  # the panda_wipe robot and its Env arguments (the start pose is settled on the C engine: once)


def _env(a, solver_grad: str, physics: str):
    import mujoco

    import impedax.robots as robots
    import impedax.sim as sim

    flags = {"default": 0, "no-limits": mujoco.mjtDisableBit.mjDSBL_LIMIT,
             "no-constraints": mujoco.mjtDisableBit.mjDSBL_CONSTRAINT}
    if a.task == "wipe":
        flags["all-contacts"] = 0
    if physics not in flags:
        raise SystemExit(f"unknown physics variant {physics!r}; choose from {sorted(flags)}")
    kw = dict(backend="mjx", solver_iterations=a.iterations, ls_iterations=a.ls_iterations)
    if a.task == "wipe":
        if not _WIPE:
            e = sim.tasks.get("panda_wipe")
            robot = e.load_robot()
            _WIPE.update(entry=e, robot=robot, kw=e.env_kwargs(robot))
        e = _WIPE["entry"]
        env_kw = dict(_WIPE["kw"], **({"contacts": True} if physics == "all-contacts" else {}))
        env = sim.Env(_WIPE["robot"], task=e.make_task(), **env_kw, **kw)
    else:
        env = sim.Env(robots.load(a.robot), task=sim.Reach(), contacts=False, **kw)
    env.model.opt.disableflags |= int(flags[physics])  # before the MJX model is put (first use)
    if solver_grad in ("tree", "tree_constraints"):
        env.engine.set_dynamics_grad(solver_grad)
    else:
        env.engine.solver_grad = solver_grad
    return env


def main():
    p = bc.parser(__doc__.split("\n")[0], "results/gradients")
    p.add_argument("--robot", default="panda", choices=("panda", "iiwa14"))
    p.add_argument("--task", default="reach", choices=("reach", "wipe"),
                   help="reach: free-space Reach, 14 gains, tracking loss (default); wipe: the panda_wipe set-up "
                        "(in contact; physics variant all-contacts: every collision of the scene)")
    p.add_argument("--horizons", default=None, help="control steps per rollout (default 50,200,1000)")
    p.add_argument("--batches", default=None, help="envs (default 256,1024 on a GPU, 4 on a CPU)")
    p.add_argument("--repeat", type=int, default=None)
    p.add_argument("--checkpoint", choices=("both", "off", "on"), default=None,
                   help="with/without jax.checkpoint per step (default both; --quick: off)")
    p.add_argument("--iterations", type=int, default=1,
                   help="constraint solver iterations; MJX's solver is a while_loop (not reverse-differentiable) "
                        "unless this is 1 (default 1)")
    p.add_argument("--ls-iterations", type=int, default=4, help="line-search iterations (a scan; default 4)")
    p.add_argument("--variants", default=None,
                   help="REMAT/SOLVER_GRAD/PHYSICS,... (see the module docstring); overrides --checkpoint")
    p.add_argument("--no-kernels", action="store_true", help="skip the kernel counts of the compiled programs")
    p.add_argument("--target", choices=("h100", "h200"), default=None,
                   help="compile for this GPU without one (bench_kernels.py --target; needs jax-cuda12-plugin): "
                        "compile times, kernel counts and the programs' memory only, nothing run")
    a = p.parse_args()
    if a.target:  # the plugin's check of the CUDA libraries is for running, not for compiling
        import os

        os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")
    import jax
    import numpy as np

    info = bc.machine_info()
    gpu = info["backend"] == "gpu"
    horizons = [int(x) for x in (a.horizons or ("3" if a.quick else "50,200,1000")).split(",")]
    batches = [int(x) for x in (a.batches or ("2" if a.quick else ("256,1024" if gpu else "4"))).split(",")]
    repeat = a.repeat or (1 if a.quick else 3)
    variants = _variants(a)
    envs = {}
    rows = []
    for B in batches:
        for T in horizons:
            forward_done, base = {}, None
            for remat, solver_grad, physics, gradient in variants:
                key = (solver_grad, physics)
                if key not in envs:
                    envs[key] = _env(a, solver_grad, physics)
                env = envs[key]
                state = env.reset(jax.random.PRNGKey(0), B)
                ck = False if remat == "off" else remat
                obj = _objective(env, T, ck, gradient, a.task)
                theta0 = obj.space.init()
                row = dict(batch=B, horizon=T, checkpoint=remat, solver_grad=solver_grad, physics=physics,
                           gradient=gradient, grad_env_steps=obj.gradient_env_steps(B))
                todo = [("forward", jax.jit(lambda th, st, o=obj: o.rollout_loss(th, st)[0])),
                        ("grad", jax.jit(jax.value_and_grad(lambda th, st, o=obj: o.gradient_loss(th, st)[0])))]
                if physics in forward_done:  # remat and solver_grad change only reverse mode
                    row.update(forward_done[physics])
                    todo = todo[1:]
                for name, f in todo:
                    t0 = time.perf_counter()
                    compiled = target_compile(f, (theta0, state), a.target) if a.target else \
                        f.lower(theta0, state).compile()
                    row[f"{name}_compile_s"] = time.perf_counter() - t0
                    if not a.no_kernels:
                        kc = count_kernels(compiled.as_text())
                        row[f"{name}_kernels"] = kc["kernels"]
                        row[f"{name}_library_calls"] = kc["library_calls"]
                        row[f"{name}_while_loops"] = kc["while_loops"]
                        row[f"{name}_kernels_by_source"] = kernels_by_source(compiled.as_text())
                    if a.target:  # compiled for a GPU that is not here: nothing runs
                        row.update({f"{name}_{k}": v for k, v in _mem(compiled).items()})
                        if name == "forward":
                            forward_done[physics] = {k: v for k, v in row.items() if k.startswith("forward_")}
                        continue
                    out = jax.block_until_ready(compiled(theta0, state))
                    best = float("inf")
                    for _ in range(repeat):
                        t0 = time.perf_counter()
                        out = jax.block_until_ready(compiled(theta0, state))
                        best = min(best, time.perf_counter() - t0)
                    row[f"{name}_s"] = best
                    for k, v in _mem(compiled).items():
                        row[f"{name}_{k}"] = v
                    pk = _peak_mb()
                    if pk is not None:
                        row[f"{name}_device_peak_MB"] = pk
                    if name == "forward":
                        row["forward_loss"] = float(out)
                        forward_done[physics] = {k: v for k, v in row.items() if k.startswith("forward_")}
                    else:
                        leaves = [np.asarray(x, float).ravel() for x in jax.tree_util.tree_leaves(out[1])]
                        gvec = np.concatenate(leaves)
                        row["loss"] = float(out[0])
                        row["grad_finite"] = bool(np.all(np.isfinite(gvec)))
                        row["grad_norm"] = float(np.linalg.norm(gvec))
                        if base is None:
                            base = (row["loss"], gvec)
                        row["loss_rel_diff"] = abs(row["loss"] - base[0]) / max(abs(base[0]), 1e-30)
                        row["grad_rel_diff"] = float(np.max(np.abs(gvec - base[1])) / max(np.max(np.abs(base[1])),
                                                                                             1e-30))
                        row["grad_cos_baseline"] = float(gvec @ base[1] / max(np.linalg.norm(gvec)
                                                                                * np.linalg.norm(base[1]), 1e-30))
                if a.target:
                    row["target"] = a.target
                else:
                    row["grad_over_forward"] = row["grad_s"] / row["forward_s"]
                    row["goal<4x"] = "yes" if row["grad_over_forward"] < GOAL_RATIO else "no"
                    row["env_steps_per_s_forward"] = B * T / row["forward_s"]
                rows.append(row)
                print(bc.table([row], [k for k, v in row.items() if not isinstance(v, dict)]), flush=True)
                for k in [k for k, v in row.items() if isinstance(v, dict)]:
                    print(f"  {k}: {row[k]}", flush=True)
                bc.write_json(a.out, "gradients_partial", dict(machine=info, rows=rows, partial=True), quiet=True)
    what = "panda_wipe" if a.task == "wipe" else f"{a.robot} Reach"
    where = f"{a.target} (deviceless compile on {info['cpu']})" if a.target else f"{info['device_kind']} ({info['backend']})"
    if a.target:
        info["target"] = a.target
    title = (f"one tuning iteration vs forward rollout, {what}, solver {a.iterations}/{a.ls_iterations} "
             f"iterations, {where}")
    print(bc.table(rows, ["batch", "horizon", "checkpoint", "solver_grad", "physics", "gradient", "forward_s", "grad_s",
                          "grad_over_forward", "goal<4x", "forward_temp_MB", "grad_temp_MB", "grad_device_peak_MB",
                          "forward_compile_s", "grad_compile_s", "forward_kernels", "grad_kernels", "loss_rel_diff",
                          "grad_rel_diff", "grad_cos_baseline", "grad_finite"], title))
    bc.write_json(a.out, "gradients", dict(machine=info, robot=a.robot, task=a.task, goal_ratio=GOAL_RATIO, rows=rows,
                                           iterations=a.iterations, ls_iterations=a.ls_iterations))


if __name__ == "__main__":
    main()
