"""XLA's CPU code generators side by side: the same impedax programs compiled with XLA's MLIR fusion emitters
(XLA's default) and without them (``xla_cpu_use_fusion_emitters=False``, impedax's CPU default since session
14: :mod:`impedax.codegen`), in one process (per-program ``compiler_options``), timed round-robin.

Cases (each compiled once per code generator; compile seconds, kernels, best and median run time, and the
largest difference of the outputs between the two, which must be roundoff):

- ``step-b1`` / ``step-b256``: ``--steps`` controller steps (``impedax.step``, float32, exact Cholesky
  nullspace) in a ``lax.scan``, 1 and 256 robots (``bench_kernels``' step case);
- ``realtime``: one call of :class:`impedax.realtime.RealtimeController` (the real arm's loop: one robot, float64,
  latency per call, median of ``--calls``);
- ``grad-tree-period``: the reverse pass of one control period under ``dynamics_grad="tree"`` (``bench_kernels``);
- ``mjx-forward`` / ``mjx-grad`` (``--mjx``): the tuning objective's forward rollout and its value_and_grad
  through MJX (Panda Reach, 14 gains, ``--mjx-envs`` x ``--mjx-steps``; ``bench_gradients``' set-up);
- ``mjx-grad-tree`` (``--mjx``): the same gradient with ``dynamics_grad="tree"``.

    python experiments/bench_cpu_codegen.py --mjx --out results/cpu/codegen
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench_common as bc  # noqa: E402

from impedax import codegen  # noqa: E402

#: XLA's default generator, and the options impedax compiles its CPU programs with
GENERATORS = {"fusion-emitters": {"xla_cpu_use_fusion_emitters": True}, "no-fusion-emitters": codegen.CPU_OPTIONS}


def _small_cases(steps: int):
    """The controller step scans and the tree's reverse period (``bench_kernels``' cases): {name: (fn, args, work)}."""
    import bench_kernels as bk

    out = {}
    for name, batch in (("step-b1", 1), ("step-b256", 256)):
        _, args, scan = bk.build_case("step-exact-cholesky", batch)
        out[name] = (scan(steps), args, steps * batch)
    f, args, _ = bk.build_case("grad-tree-period", 64)
    out["grad-tree-period"] = (f, args, 64)
    return out


def _mjx_cases(envs: int, steps: int):
    import jax

    import bench_gradients as bg

    class A:  # bench_gradients' arguments
        task, robot, iterations, ls_iterations = "reach", "panda", 1, 4

    out = {}
    for name, grad in (("mjx-grad", "full"), ("mjx-grad-tree", "tree")):
        env = bg._env(A, grad, "default")
        obj = bg._objective(env, steps, False, "full")
        args = (obj.space.init(), env.reset(jax.random.PRNGKey(0), envs))
        if grad == "full":  # the forward rollout does not depend on the derivatives: once
            out["mjx-forward"] = (lambda th, st, o=obj: o.rollout_loss(th, st)[0], args, envs * steps)
        out[name] = (jax.value_and_grad(lambda th, st, o=obj: o.gradient_loss(th, st)[0]), args, envs * steps)
    return out


def _max_diff(a, b) -> float:
    import jax
    import numpy as np

    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    d = 0.0
    for x, y in zip(la, lb):
        x, y = np.asarray(x, float), np.asarray(y, float)
        d = max(d, float(np.max(np.abs(x - y)) / max(np.max(np.abs(y)), 1e-30)) if x.size else 0.0)
    return d


def _realtime(options):
    """(controller, measurement, compile + first call [s], first torque) of a RealtimeController with ``options``."""
    import numpy as np

    import impedax as ix
    from impedax.realtime import RealtimeController

    cfg = ix.ControllerConfig(n_joints=7, nullspace="exact")
    rng = np.random.default_rng(0)
    m = dict(q=np.zeros(7), dq=np.zeros(7), position=np.array([0.4, 0.01, 0.5]),
             orientation=np.array([1.0, 0.0, 0.0, 0.0]), jacobian=rng.normal(size=(6, 7)))
    cmd = ix.Command.create(np.array([0.4, 0.0, 0.5]), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(7))
    t0 = time.perf_counter()
    rc = RealtimeController(cfg, cmd, dtype=np.float64, compiler_options=options)
    tau = np.array(rc.step(**m))
    return rc, m, time.perf_counter() - t0, tau


def main():
    p = bc.parser(__doc__.split("\n")[0], "results/codegen")
    p.add_argument("--steps", type=int, default=200, help="controller steps per scan (default 200)")
    p.add_argument("--calls", type=int, default=3000, help="RealtimeController calls per round (default 3000)")
    p.add_argument("--rounds", type=int, default=7, help="timing rounds, each runs every variant once (default 7)")
    p.add_argument("--mjx", action="store_true", help="also the MJX tuning objective (compiles ~1-2 min each)")
    p.add_argument("--mjx-envs", type=int, default=4)
    p.add_argument("--mjx-steps", type=int, default=20)
    a = p.parse_args()
    import jax
    import numpy as np

    from bench_kernels import count_kernels

    if a.quick:
        a.steps, a.calls, a.rounds, a.mjx_envs, a.mjx_steps = 20, 200, 2, 2, 3
    info = bc.machine_info()
    cases = _small_cases(a.steps)
    if a.mjx:
        cases.update(_mjx_cases(a.mjx_envs, a.mjx_steps))
    rows, compiled = [], {}
    for case, (fn, args, work) in cases.items():
        outs = {}
        for gen, opts in GENERATORS.items():
            t0 = time.perf_counter()
            c = jax.jit(fn, compiler_options=opts).lower(*args).compile()
            cs = time.perf_counter() - t0
            outs[gen] = jax.block_until_ready(c(*args))
            compiled[(case, gen)] = c
            rows.append(dict(case=case, generator=gen, compile_s=cs, kernels=count_kernels(c.as_text())["kernels"],
                             work=work, times=[]))
            print(f"compiled {case} [{gen}] in {cs:.1f} s", flush=True)
        for r in rows[-2:]:
            r["out_rel_diff"] = _max_diff(outs[r["generator"]], outs["fusion-emitters"])
    for _ in range(a.rounds):  # round-robin: a burst of load hits a whole round, not one variant
        for r in rows:
            c, args = compiled[(r["case"], r["generator"])], cases[r["case"]][1]
            t0 = time.perf_counter()
            jax.block_until_ready(c(*args))
            r["times"].append(time.perf_counter() - t0)
    rt = {}
    for gen, opts in GENERATORS.items():
        rc, m, cs, tau = _realtime(opts)
        rt[gen] = (rc, m, dict(case="realtime", generator=gen, compile_s=cs, work=1, times=[],
                               out_rel_diff=_max_diff(tau, rt["fusion-emitters"][3]) if rt else 0.0), tau)
    for _ in range(a.rounds):
        for rc, m, r, _ in rt.values():  # the median call of a round
            calls = []
            for _ in range(a.calls):
                t0 = time.perf_counter()
                rc.step(**m)
                calls.append(time.perf_counter() - t0)
            r["times"].append(float(np.median(calls)))
    rows += [v[2] for v in rt.values()]
    base = {r["case"]: r for r in rows if r["generator"] == "fusion-emitters"}
    for r in rows:
        t = np.asarray(r.pop("times"))
        r["best_s"], r["median_s"] = float(t.min()), float(np.median(t))
        r["us_per_unit_best"] = 1e6 * r["best_s"] / r["work"]
        r["speedup_vs_fusion_emitters"] = base[r["case"]]["median_s"] / r["median_s"] if r["case"] in base else None
    print(bc.table(rows, ["case", "generator", "compile_s", "kernels", "best_s", "median_s", "us_per_unit_best",
                          "speedup_vs_fusion_emitters", "out_rel_diff"], "XLA CPU code generators"))
    bc.write_json(a.out, "cpu_codegen", dict(machine=info, steps=a.steps, calls=a.calls, rounds=a.rounds,
                                             mjx_envs=a.mjx_envs, mjx_steps=a.mjx_steps, rows=rows))


if __name__ == "__main__":
    main()
