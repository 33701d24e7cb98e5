"""Best-of-N C closed loop vs physics alone, batch 1/16/256, 200 steps (same as bench_closed_loop's rows)."""
import json, sys, time
import jax, mujoco, numpy as np
from impedax import robots, sim
robot = robots.load("panda")
env = sim.Env(robot, backend="mujoco", contacts=False, solver_iterations=4, ls_iterations=8)
m = env.model
act, dadr = np.asarray(robot.arm.actuator_ids), np.asarray(robot.arm.dof_adr)
res = {}
for B in tuple(int(x) for x in sys.argv[3].split(",")):
    datas = [mujoco.MjData(m) for _ in range(B)]
    home = robot.make_data().qpos
    def phys():
        for d in datas:
            d.qpos[:] = home; d.qvel[:] = 0
        for _ in range(200):
            for d in datas:
                mujoco.mj_step1(m, d); d.ctrl[act] = d.qfrc_bias[dadr]; mujoco.mj_step2(m, d)
    st = env.reset(jax.random.PRNGKey(0), B)
    sim.rollout(env, st, n_steps=2, record=(), metrics=False)
    tp, ti = [], []
    for _ in range(int(sys.argv[2])):
        t0 = time.perf_counter(); phys(); tp.append(time.perf_counter() - t0)
        t0 = time.perf_counter(); sim.rollout(env, st, n_steps=200, record=(), metrics=False); ti.append(time.perf_counter() - t0)
    res[B] = dict(physics_s=min(tp), impedax_s=min(ti), ratio=min(tp) / min(ti))
print(json.dumps(dict(tree=sys.argv[1], rows=res)))
