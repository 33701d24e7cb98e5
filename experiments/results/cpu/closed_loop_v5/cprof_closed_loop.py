import cProfile, pstats, sys, jax
from impedax import robots, sim
robot = robots.load("panda")
env = sim.Env(robot, backend="mujoco", contacts=False, solver_iterations=4, ls_iterations=8)
B=int(sys.argv[1]); st = env.reset(jax.random.PRNGKey(0), B)
sim.rollout(env, st, n_steps=2, record=(), metrics=False)
pr = cProfile.Profile(); pr.enable(); sim.rollout(env, st, n_steps=100, record=(), metrics=False); pr.disable()
pstats.Stats(pr).sort_stats("tottime").print_stats(18)
