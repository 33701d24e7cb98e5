"""Trajectories of the C backend (x64, randomized envs, Reach and Wipe, disturbance-free + force feedback) -> npz."""
import sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from impedax.robots import load
from impedax.sim import Env, Reach, Wipe, Randomization, rollout, wiping_robot, force_feedback_policy, ForceGains
rnd = Randomization(payload_mass=(0.0, 1.0), joint_damping_scale=(0.5, 2.0), friction_scale=(0.5, 2.0), q_noise=0.1)
out = {}
env = Env(load("panda"), task=Reach())
st = env.reset(jax.random.PRNGKey(3), 5, randomization=rnd)
fin, tr, _ = rollout(env, st, n_steps=300, record=("q", "dq", "tau", "contact_force"))
for k, v in tr.items(): out["reach_" + k] = np.asarray(v)
out["reach_final_qpos"] = np.asarray(fin.physics.qpos)
env = Env(wiping_robot(), task=Wipe())
st = env.reset(jax.random.PRNGKey(4), 3, randomization=rnd)
fin, tr, _ = rollout(env, st, n_steps=600, record=("q", "dq", "tau", "contact_force"))
for k, v in tr.items(): out["wipe_" + k] = np.asarray(v)
out["wipe_final_qpos"] = np.asarray(fin.physics.qpos)
np.savez(sys.argv[1], **out)
print({k: float(np.abs(v).max()) for k, v in out.items()})
