"""Single-robot control latency on the CPU (the real-robot 1 kHz case), side by side in one run.

Rows, each timed per call (``perf_counter_ns`` around one call, torque back as a host array):

- ``numpy``: the same law in plain NumPy (``experiments/_numpy_law.py``), the baseline;
- ``pytree-jit``: ``jax.jit(impedax.step)`` on a ``Measurement`` built from NumPy arrays each call;
- ``realtime``: ``impedax.realtime.RealtimeController.step`` (AOT-compiled over packed vectors);
- ``urdf-pytree-jit``: ``jax.jit`` of ``chain.measure`` + ``impedax.step`` from ``q, dq`` (Panda URDF);
- ``urdf-realtime``: ``RealtimeController.from_chain(...).step_joints(q, dq)`` (kinematics only: the
  robot's firmware compensates gravity, ``nullspace="damped"``);
- ``urdf-dyn-pytree-jit``, ``urdf-dyn-realtime``: the same two with the chain's dynamics compiled in
  (``nullspace="dynamic"`` on the CRBA mass matrix, ``compensate_bias=True`` on the RNEA bias), the case of a
  robot without firmware gravity compensation; ``realtime-dyn``: the same law from full measurements (mass
  matrix and bias given, as from a robot's own model), which separates the cost of the law from that of the
  dynamics; ``--no-dynamics`` leaves these out.

Each row is measured twice, in two child processes: with JAX's asynchronous CPU dispatch (the default)
and without it (``jax_cpu_enable_async_dispatch=False``, a process-global flag). Reported: p50/p99/p99.9/max
[us] over ``--calls`` calls after warm-up (GC off while timing), ratios to the NumPy row, and p99 as a
fraction of the 1 ms (Franka FCI / KUKA FRI) and 0.3 ms budgets. Goal: p99 < 50 us.

    python experiments/bench_latency.py --out results/           # 100 000 calls per row
    python experiments/bench_latency.py --quick --out /tmp/lat   # 5 000 calls per row
    python experiments/bench_latency.py --no-dynamics           # without the urdf-dyn-* rows
"""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
import tempfile
import time

import _bench_common as bc

GOAL_P99_US = 50.0
BUDGETS_US = (1000.0, 300.0)


def _timed(fn, calls: int, warmup: int = 2000):
    import numpy as np

    for _ in range(warmup):
        fn()
    ts = np.empty(calls, np.int64)
    clock = time.perf_counter_ns
    gc.collect()
    gc.disable()
    try:
        for i in range(calls):
            t0 = clock()
            fn()
            ts[i] = clock() - t0
    finally:
        gc.enable()
    us = ts / 1e3
    return dict(p50=float(np.percentile(us, 50)), p99=float(np.percentile(us, 99)),
                p999=float(np.percentile(us, 99.9)), max=float(us.max()), mean=float(us.mean()), calls=calls)


def child(mode: str, calls: int, x64: bool, dynamics: bool = True) -> dict:
    import jax

    from impedax.realtime import configure_cpu_for_latency

    if mode == "sync":
        assert configure_cpu_for_latency(), "the CPU backend already exists"
    if x64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import impedax as ix
    from impedax.realtime import RealtimeController
    from _numpy_law import NumpyController

    n = 7
    dtype = np.dtype(jax.numpy.result_type(float))
    cfg = ix.ControllerConfig(n_joints=n)
    rng = np.random.default_rng(0)
    chain = None
    try:
        from impedax.kinematics import from_urdf

        chain = from_urdf(bc.REPO / "impedax" / "robots" / "assets" / "panda.urdf", "panda_flange")
    except Exception as e:  # noqa: BLE001 (pytorch-kinematics missing: Measurement rows only)
        print(f"[latency] URDF rows skipped: {e}", file=sys.stderr)
    # 64 realistic measurements (Panda kinematics at random configurations) cycled through
    K = 64
    qs = rng.uniform(-1.0, 1.0, (K, n)) * 0.8
    dqs = rng.normal(size=(K, n)) * 0.2
    if chain is not None:
        fk = jax.jit(chain.fk_jacobian)
        pje = [tuple(np.asarray(x, dtype) for x in fk(q)) for q in qs]
    else:
        pje = [(rng.normal(size=3) * 0.3, np.array([1.0, 0, 0, 0]), rng.normal(size=(6, n))) for _ in range(K)]
    meas = [(qs[i].astype(dtype), dqs[i].astype(dtype)) + pje[i] for i in range(K)]
    q0 = qs[0]
    cmd_np = dict(position=pje[0][0] + np.array([0.05, 0.0, -0.03]), orientation=pje[0][1], nullspace_q=q0,
                  stiffness=np.array([500.0, 500, 500, 50, 50, 50]), nullspace_stiffness=10.0,
                  damping_factors=np.ones(6), nullspace_damping_factor=1.0, wrench=np.array([0, 0, -2.0, 0, 0, 0]))
    cmd = ix.Command.create(**cmd_np, dtype=dtype)
    rows = []

    # --- numpy baseline
    npc = NumpyController(n, cmd_np)
    it = [0]

    def f_numpy():
        m = meas[it[0] & (K - 1)]
        it[0] += 1
        return npc.step(*m)

    rows.append(dict(name="numpy", **_timed(f_numpy, calls)))

    # --- pytree jit
    step = jax.jit(ix.step, static_argnums=0)
    st = [ix.init(cfg, cmd)]

    def f_pytree():
        q, dq, p, o, J = meas[it[0] & (K - 1)]
        it[0] += 1
        tau, st[0], _ = step(cfg, st[0], ix.Measurement(q=q, dq=dq, position=p, orientation=o, jacobian=J), cmd)
        return np.asarray(tau)

    rows.append(dict(name="pytree-jit", **_timed(f_pytree, calls)))

    # --- realtime
    rc = RealtimeController(cfg, cmd)

    def f_rt():
        m = meas[it[0] & (K - 1)]
        it[0] += 1
        return rc.step(*m)

    rows.append(dict(name="realtime", **_timed(f_rt, calls)))

    # --- agreement on one sequence (same inputs from the same initial state)
    rc.reset()
    npc2, s = NumpyController(n, cmd_np), ix.init(cfg, cmd)
    diff_np, diff_rt = 0.0, 0.0
    for k in range(200):
        q, dq, p, o, J = meas[k % K]
        t_ix, s, _ = step(cfg, s, ix.Measurement(q=q, dq=dq, position=p, orientation=o, jacobian=J), cmd)
        t_ix = np.asarray(t_ix, float)
        diff_np = max(diff_np, float(np.max(np.abs(npc2.step(q, dq, p, o, J) - t_ix))))
        diff_rt = max(diff_rt, float(np.max(np.abs(rc.step(q, dq, p, o, J) - t_ix))))

    def urdf_rows(tag: str, c):
        """Rows ``urdf{tag}-pytree-jit`` (jit of ``chain.measure`` + ``impedax.step`` from ``q, dq``) and
        ``urdf{tag}-realtime`` (``RealtimeController.from_chain``) for the config ``c``; returns both steppers."""
        chain_step = jax.jit(lambda s, q, dq, cc: ix.step(c, s, chain.measure(q, dq), cc))
        st = [ix.init(c, cmd)]

        def f_upytree():
            m = meas[it[0] & (K - 1)]
            it[0] += 1
            tau, st[0], _ = chain_step(st[0], m[0], m[1], cmd)
            return np.asarray(tau)

        rows.append(dict(name=f"urdf{tag}-pytree-jit", **_timed(f_upytree, calls)))
        rcc = RealtimeController.from_chain(chain, c, cmd)

        def f_urt():
            m = meas[it[0] & (K - 1)]
            it[0] += 1
            return rcc.step_joints(m[0], m[1])

        rows.append(dict(name=f"urdf{tag}-realtime", **_timed(f_urt, calls)))
        return chain_step, rcc

    if chain is not None:
        urdf_rows("", cfg)
    diff_dyn = None
    if chain is not None and dynamics and chain.has_inertials:
        cfg_dyn = cfg.replace(nullspace="dynamic", compensate_bias=True)
        dyn_step, rcd = urdf_rows("-dyn", cfg_dyn)
        mb = jax.jit(lambda q, dq: (lambda m: (m.mass_matrix, m.bias))(chain.measure(q, dq)))
        full = [meas[i] + tuple(np.asarray(x, dtype) for x in mb(meas[i][0], meas[i][1])) for i in range(K)]
        rcf = RealtimeController(cfg_dyn, cmd)

        def f_frt():
            m = full[it[0] & (K - 1)]
            it[0] += 1
            return rcf.step(*m)

        rows.append(dict(name="realtime-dyn", **_timed(f_frt, calls)))
        # agreement: the AOT executable vs jit(chain.measure + impedax.step) from the same state
        rcd.reset()
        s, diff_dyn = ix.init(cfg_dyn, cmd), 0.0
        for k in range(200):
            q, dq = meas[k % K][:2]
            t_ref, s, _ = dyn_step(s, q, dq, cmd)
            diff_dyn = max(diff_dyn, float(np.max(np.abs(rcd.step_joints(q, dq) - np.asarray(t_ref, float)))))
    for r in rows:
        r["dispatch"] = mode
    return dict(rows=rows, max_abs_diff_numpy_vs_impedax=diff_np, max_abs_diff_realtime_vs_impedax=diff_rt,
                max_abs_diff_dyn_realtime_vs_impedax=diff_dyn, dtype=str(dtype))


def main():
    p = bc.parser(__doc__.split("\n")[0], "results/latency")
    p.add_argument("--calls", type=int, default=None, help="timed calls per row (default 100000; --quick 5000)")
    p.add_argument("--x64", action="store_true", help="float64 (jax_enable_x64); default: JAX's float32")
    p.add_argument("--no-dynamics", action="store_true",
                   help="leave out the urdf-dyn-* rows (dynamic nullspace + bias compensation from the URDF)")
    p.add_argument("--child", choices=("async", "sync"), help=argparse_suppress())
    p.add_argument("--child-out", help=argparse_suppress())
    a = p.parse_args()
    calls = a.calls or (5000 if a.quick else 100_000)
    if a.child:
        res = child(a.child, calls, a.x64, not a.no_dynamics)
        with open(a.child_out, "w") as f:
            json.dump(res, f)
        return
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("async", "sync"):
            out = os.path.join(tmp, mode + ".json")
            cmd = [sys.executable, __file__, "--child", mode, "--child-out", out, "--calls", str(calls)]
            if a.x64:
                cmd.append("--x64")
            if a.no_dynamics:
                cmd.append("--no-dynamics")
            subprocess.run(cmd, check=True)
            with open(out) as f:
                results[mode] = json.load(f)
    rows = results["async"]["rows"] + results["sync"]["rows"]
    base = {r["dispatch"]: r for r in rows if r["name"] == "numpy"}
    for r in rows:
        b = base[r["dispatch"]]
        r["vs_numpy_p50"] = r["p50"] / b["p50"]
        r["vs_numpy_p99"] = r["p99"] / b["p99"]
        r["p99_of_1ms"] = r["p99"] / BUDGETS_US[0]
        r["p99_of_0.3ms"] = r["p99"] / BUDGETS_US[1]
        r["goal_p99<50us"] = "yes" if r["p99"] < GOAL_P99_US else "no"
    info = bc.machine_info()
    title = (f"single-robot latency [us], {calls} calls/row, {results['async']['dtype']}, {info['cpu']} "
             f"({info['cpu_count']} cores), jax {info['jax']}")
    print(bc.table(rows, ["name", "dispatch", "p50", "p99", "p999", "max", "vs_numpy_p50", "vs_numpy_p99",
                          "p99_of_1ms", "p99_of_0.3ms", "goal_p99<50us"], title))
    for mode in ("async", "sync"):
        print(f"[{mode}] max |tau| difference to impedax.step over 200 steps: numpy "
              f"{results[mode]['max_abs_diff_numpy_vs_impedax']:.3g}, realtime "
              f"{results[mode]['max_abs_diff_realtime_vs_impedax']:.3g} Nm"
              + ("" if results[mode].get("max_abs_diff_dyn_realtime_vs_impedax") is None else
                 f", urdf-dyn-realtime {results[mode]['max_abs_diff_dyn_realtime_vs_impedax']:.3g} Nm"))
    bc.write_json(a.out, "latency", dict(machine=info, calls=calls, x64=a.x64, goal_p99_us=GOAL_P99_US,
                                         budgets_us=BUDGETS_US, rows=rows,
                                         agreement={m: {k: v for k, v in r.items() if k.startswith("max_abs")}
                                                    for m, r in results.items()}))


def argparse_suppress():
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    main()
