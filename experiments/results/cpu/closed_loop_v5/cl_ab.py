"""Before/after C closed loop in ONE process, interleaved: physics alone, impedax on the previous C backend
(``impedax/sim/c_backend.py`` of commit BEFORE, loaded from a file), impedax on the current one.

    python cl_ab.py BEFORE_C_BACKEND_PY REPS BATCHES OUT.json   # e.g. /tmp/before/impedax/sim/c_backend.py 7 1,16,256

Same env settings as ``bench_closed_loop.py --c`` (panda, contacts off, solver 4/8, Hold task, default
controller, 200 control steps, no recording). Per rep and batch: physics, before, after, one after the
other; the JSON has every time, the medians and the per-rep ratios physics / impedax.
"""
import importlib.util
import json
import sys
import time

import jax
import mujoco
import numpy as np

from impedax import robots, sim

spec = importlib.util.spec_from_file_location("c_backend_before", sys.argv[1])
before = importlib.util.module_from_spec(spec)
spec.loader.exec_module(before)
reps, batches, out = int(sys.argv[2]), [int(x) for x in sys.argv[3].split(",")], sys.argv[4]
robot = robots.load("panda")
mk = lambda: sim.Env(robot, backend="mujoco", contacts=False, solver_iterations=4, ls_iterations=8)  # noqa: E731
env_a, env_b = mk(), mk()
env_a.engine = before.CBackend(env_a.layout)
m = env_b.model
act, dadr = np.asarray(robot.arm.actuator_ids), np.asarray(robot.arm.dof_adr)
N = 200
res = {}
for B in batches:
    st = env_b.reset(jax.random.PRNGKey(0), B)
    datas = [mujoco.MjData(m) for _ in range(B)]

    def phys():
        for b, d in enumerate(datas):
            d.qpos[:], d.qvel[:], d.qacc_warmstart[:] = st.physics.qpos[b], 0.0, 0.0
        for _ in range(N):
            for d in datas:
                mujoco.mj_step1(m, d)
                d.ctrl[act] = d.qfrc_bias[dadr]
                mujoco.mj_step2(m, d)

    runs = {"physics": phys,
            "before": lambda: sim.rollout(env_a, st, n_steps=N, record=(), metrics=False)[0].time,
            "after": lambda: sim.rollout(env_b, st, n_steps=N, record=(), metrics=False)[0].time}
    fa = sim.rollout(env_a, st, n_steps=N, record=("q", "tau"), metrics=False)[1]
    fb = sim.rollout(env_b, st, n_steps=N, record=("q", "tau"), metrics=False)[1]
    diff = {k: float(np.max(np.abs(np.asarray(fa[k]) - np.asarray(fb[k])))) for k in fa}
    t = {k: [] for k in runs}
    for _ in range(reps):
        for k, f in runs.items():
            t0 = time.perf_counter()
            f()
            t[k].append(time.perf_counter() - t0)
    med = {k: float(np.median(v)) for k, v in t.items()}
    res[B] = dict(steps=N, times_s=t, median_s=med, min_s={k: float(np.min(v)) for k, v in t.items()},
                  ratio_median={k: med["physics"] / med[k] for k in ("before", "after")},
                  ratio_per_rep={k: [p / x for p, x in zip(t["physics"], t[k])] for k in ("before", "after")},
                  max_abs_diff_before_after=diff)
    print(B, json.dumps(dict(median_s=med, ratio_median=res[B]["ratio_median"], diff=diff)), flush=True)
json.dump(dict(machine="shared 2-core CPU of the dev sessions (loaded)", jax=jax.__version__,
               mujoco=mujoco.__version__, x64=bool(jax.config.jax_enable_x64), rows=res), open(out, "w"), indent=1)
