"""impedax.tree (frames, bias forces and mass matrix from qpos/qvel in JAX) against MuJoCo's own mj_forward and
mj_fullM, float64; and the C backend's threaded stepping (gather="state") against its per-env MjData loop."""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from impedax import tree  # noqa: E402
from impedax.robots import load  # noqa: E402

# off-centre hinge anchors, slides, two joints in one body, a welded side branch, a static body, tilted gravity,
# inertial frames rotated away from the body frames, armature
SYNTHETIC = """<mujoco><option gravity="0.3 -1 -9"/><worldbody>
<body pos="0.1 0.2 0.3" quat="0.9 0.1 0.3 0.2">
  <joint type="hinge" axis="0.3 1 0.2" pos="0.05 -0.1 0.2"/><joint type="slide" axis="1 0.2 0"/>
  <geom size="0.1" mass="1.3"/>
  <body pos="0.3 0 0.1" euler="10 20 30">
    <joint type="slide" axis="0 0.4 1" pos="0.2 0 0"/>
    <geom type="box" size="0.1 0.2 0.05" pos="0.1 0 0" euler="5 5 40" mass="0.7"/>
    <body pos="0 0.3 0"><joint axis="1 0 0" pos="0 0 0.1" armature="0.2"/>
      <geom type="capsule" size="0.02 0.2" pos="0.1 0.1 0" mass="0.4"/><site name="s" pos="0.1 0.2 0.3"/></body>
    <body pos="0.1 -0.3 0"><geom size="0.05" mass="0.3"/>
      <body pos="0 0 0.2"><joint axis="0 1 0"/><geom size="0.05" mass="0.2" pos="0.1 0 0"/></body></body>
  </body>
</body>
<body pos="1 1 0"><geom size="0.1"/></body></worldbody></mujoco>"""

MODELS = {"iiwa14": lambda: load("iiwa14").model, "panda-pair": lambda: load("panda", scene="pair").model,
          "synthetic": lambda: mujoco.MjModel.from_xml_string(SYNTHETIC)}
KINEMATICS = tree.KINEMATIC_FIELDS


@pytest.mark.parametrize("name", list(MODELS))
def test_fields_match_mujoco_with_per_env_inertials(name):
    """Every field at random states, with per-env masses, centres of mass and inertias (MuJoCo: a copy of the
    model per env with those fields set; bodies whose inertial frame is their body frame ignore body_ipos there,
    as here); the synthetic model with its own inertials (the constants' path). 1e-12: float64 rounding."""
    make = MODELS[name]
    m = make()
    t = tree.from_mjmodel(m)
    rng = np.random.default_rng(7)
    B = 4
    qpos = m.qpos0 + rng.normal(size=(B, m.nq))
    qvel = 2.0 * rng.normal(size=(B, m.nv))
    mass = m.body_mass * rng.uniform(0.5, 1.5, (B, m.nbody))
    ipos = m.body_ipos + 0.02 * rng.normal(size=(B, m.nbody, 3))
    inertia = m.body_inertia * rng.uniform(0.5, 1.5, (B, m.nbody, 1))
    if name == "synthetic":
        mass, ipos, inertia = (np.broadcast_to(x, (B,) + x.shape) for x in (m.body_mass, m.body_ipos, m.body_inertia))
        got = jax.jit(lambda q, v: tree.fields(t, q, v, None, mass=True))(qpos, qvel)
    else:
        got = jax.jit(lambda q, v, i: tree.fields(t, q, v, i, mass=True))(qpos, qvel, (mass, ipos, inertia))
    for b in range(B):
        mb = make()
        mb.body_mass[:], mb.body_ipos[:], mb.body_inertia[:] = mass[b], ipos[b], inertia[b]
        d = mujoco.MjData(mb)
        d.qpos[:], d.qvel[:] = qpos[b], qvel[b]
        mujoco.mj_forward(mb, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(mb, d, full)
        for k in KINEMATICS + ("qfrc_bias",):
            np.testing.assert_allclose(np.asarray(got[k][b]), getattr(d, k), rtol=0, atol=1e-12, err_msg=k)
        np.testing.assert_allclose(np.asarray(got["mass"][b]), full, rtol=0, atol=1e-12)
        assert np.abs(d.qfrc_bias).max() > 1.0  # gravity and velocity terms are there to be matched


def test_unsupported_models_raise():
    for xml, what in (("<mujoco><worldbody><body><freejoint/><geom size='1'/></body></worldbody></mujoco>", "joints"),
                      ("<mujoco><worldbody><body mocap='true'><geom size='1'/></body></worldbody></mujoco>", "mocap")):
        with pytest.raises(ValueError, match=what):
            tree.from_mjmodel(mujoco.MjModel.from_xml_string(xml))


def test_c_backend_state_stepping_matches_mjdata_loop():
    """The C backend's threaded stepping (gather="state": mujoco.rollout threads, measurements from impedax.tree)
    gives the closed loop of its per-env MjData loop (gather="block"): two arms, per-env randomized models, the
    a flange wrench (xfrc_applied), two threads. Both solve the same constraint problem (joint friction) to the
    solver's tolerance; the rollout starts it cold every period (no warmstart out of mujoco.rollout)."""
    from impedax.sim import Env, Hold, Randomization, rollout
    from impedax.sim.c_backend import CBackend

    robot = load("panda", scene="pair")
    task = Hold(force=(5.0, -3.0, 4.0), torque=(0.3, 0.2, -0.4))  # a flange wrench: xfrc_applied every period
    for randomization in (Randomization.robust(),):
        env = Env(robot, task=task, randomization=randomization)
        env.engine = CBackend(env.layout, gather="state", threads=2)
        state = env.reset(jax.random.PRNGKey(0), 3)
        assert state.model.randomized == randomization.draws_model
        _, tr, _ = rollout(env, state, n_steps=100, record=("tau", "q", "position"))
        ref = Env(robot, task=task, randomization=randomization)
        ref.engine = CBackend(ref.layout, gather="block")
        _, tr_ref, _ = rollout(ref, state, n_steps=100, record=("tau", "q", "position"))
        assert np.abs(tr["q"][-1] - tr["q"][0]).max() > 0.01  # it moved
        np.testing.assert_allclose(tr["q"], tr_ref["q"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(tr["tau"], tr_ref["tau"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(tr["position"], tr_ref["position"], rtol=0, atol=1e-9)


def test_c_backend_auto_gather_picks_threads_for_large_batches():
    from impedax.sim import Env
    from impedax.sim.c_backend import STATE_MIN_BATCH, _Batch
    from impedax.sim.c_threads import StateBatch

    env = Env(load("panda"))
    model = env.reset(jax.random.PRNGKey(0), 1).model
    big = env.reset(jax.random.PRNGKey(0), STATE_MIN_BATCH).model
    assert env.engine.gather == "auto" and not env.engine.steps_state(1)
    assert isinstance(env.engine.batch(1, model), _Batch)
    assert isinstance(env.engine.batch(STATE_MIN_BATCH, big), StateBatch)
    table = Env(load("panda", scene="table"))  # the contact readout needs MjData: never threaded
    assert table.engine.tree is None and not table.engine.steps_state(STATE_MIN_BATCH)


def test_tree_program_computes_each_joint_sine_once():
    """The tree's chains are materialised (impedax.linalg.materialize): in its optimised CPU program the joint
    angles' sin/cos are evaluated in ~1 kernel, not fused into every consumer (27 kernels with
    jax.lax.optimization_barrier, which XLA's CPU pipeline removes before fusion; ~2x the program's time)."""
    import jax.numpy as jnp

    t = tree.from_mjmodel(load("panda").model)
    q = jnp.zeros((64, t.qpos0.size), jnp.float32)
    text = jax.jit(lambda q, v: tree.fields(t, q, v, None, mass=True)).lower(q, q).compile().as_text()
    assert text.count(" sine(") <= 2 and text.count(" cosine(") <= 2, (text.count(" sine("), text.count(" cosine("))
