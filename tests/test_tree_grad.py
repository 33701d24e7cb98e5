"""impedax.sim.tree_grad (MJX's values, the tree's derivatives) against MuJoCo's C engine, float64: the tree's
transition against mj_step (per-env randomized models, joint friction held at MuJoCo's constraint force,
flange wrenches, two arms, substeps), its derivatives against central differences of mj_step, its measurement
against measure_mujoco; and the MJX backend's gradient with dynamics_grad="tree" against central differences
of the C engine's closed loop."""

from __future__ import annotations

import copy

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from impedax.measure import measure_mujoco  # noqa: E402
from impedax.robots import load  # noqa: E402
from impedax.sim.backend import Layout, flange_xfrc  # noqa: E402
from impedax.sim.tree_grad import TreeDynamics, check_model  # noqa: E402

ROBOTS = {"panda": lambda: load("panda"), "iiwa14": lambda: load("iiwa14"), "panda-pair": lambda: load("panda", scene="pair")}


def _layout(robot, substeps=1, frictionless=False):
    m = copy.deepcopy(robot.model)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    if frictionless:
        m.dof_frictionloss[:] = 0.0
    return Layout.of(m, robot.arms, substeps, substeps * m.opt.timestep, False)


def _draw(L, B, rng):
    m = L.model
    A, n = L.actuators.shape
    # near the home keyframe (joint limits inactive), moving
    qpos = m.key_qpos[0] + 0.2 * rng.normal(size=(B, m.nq)) if m.nkey else m.qpos0 + 0.2 * rng.normal(size=(B, m.nq))
    return (qpos, 0.5 * rng.normal(size=(B, m.nv)), 10.0 * rng.normal(size=(B, A, n)), 5.0 * rng.normal(size=(B, A, 6)),
            (m.body_mass * rng.uniform(0.7, 1.3, (B, m.nbody)), m.body_ipos + 0.01 * rng.normal(size=(B, m.nbody, 3)),
             m.body_inertia * rng.uniform(0.7, 1.3, (B, m.nbody, 1))),
            m.dof_damping * rng.uniform(0.5, 1.5, (B, 1)))


def _mj_step(L, qpos, qvel, tau, wrench, inertial, damping, b):
    """MuJoCo C: env b's (qpos', qvel', qfrc_constraint per substep) after one control period."""
    m = copy.deepcopy(L.model)
    m.body_mass[:], m.body_ipos[:], m.body_inertia[:] = (x[b] for x in inertial)
    m.dof_damping[:] = damping[b]
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos[b], qvel[b]
    d.ctrl[L.actuators.ravel()] = tau[b].ravel()
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    d.xfrc_applied[L.flange_bodies] = flange_xfrc(np, wrench[b], d.site_xpos[L.sites], d.xipos[L.flange_bodies],
                                                  d.xmat[L.bases].reshape(-1, 3, 3))
    held = []
    for _ in range(L.substeps):
        mujoco.mj_step(m, d)
        held.append(d.qfrc_constraint.copy())
    return d.qpos.copy(), d.qvel.copy(), np.stack(held)


@pytest.mark.parametrize("name,substeps", [("panda", 1), ("iiwa14", 2), ("panda-pair", 1)])
def test_transition_and_measurement_match_mujoco(name, substeps):
    """One control period of B envs (each its own masses, COMs, inertias and damping; torques beyond the Panda's
    ctrlrange on some joints: clamped) equals mj_step's to float64 rounding, given MuJoCo's constraint forces
    (joint frictionloss: without them the velocities differ by far more than the tolerance); the tree's
    measurement equals measure_mujoco's."""
    robot = ROBOTS[name]()
    L = _layout(robot, substeps)
    td = TreeDynamics(L)
    B = 3
    qpos, qvel, tau, wrench, inertial, damping = _draw(L, B, np.random.default_rng(3))
    tau[0, 0, 0] = 1e3  # beyond every ctrlrange
    ref = [_mj_step(L, qpos, qvel, tau, wrench, inertial, damping, b) for b in range(B)]
    held = np.stack([r[2] for r in ref], 1)  # (substeps, B, nv)
    ctrl = np.zeros((B, L.model.nu))
    step = jax.jit(td.transition)
    qp, qv = step(qpos, qvel, tau, wrench, inertial, damping, held, ctrl)
    np.testing.assert_allclose(qp, np.stack([r[0] for r in ref]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(qv, np.stack([r[1] for r in ref]), rtol=0, atol=1e-10)
    assert np.max(np.abs(held)) > 1e-3  # friction acts...
    _, qv0 = step(qpos, qvel, tau, wrench, inertial, damping, 0 * held, ctrl)
    assert np.max(np.abs(qv0 - qv)) > 1e-6  # ...and holding it is what makes the match

    meas = jax.jit(td.measure)(qpos, qvel, inertial)
    for b in range(B):
        m = copy.deepcopy(L.model)
        m.body_mass[:], m.body_ipos[:], m.body_inertia[:] = (x[b] for x in inertial)
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = qpos[b], qvel[b]
        mujoco.mj_forward(m, d)
        for a, arm in enumerate(L.arms):
            want = measure_mujoco(m, d, arm)
            for field in ("q", "dq", "position", "orientation", "jacobian", "mass_matrix", "bias"):
                np.testing.assert_allclose(getattr(meas, field)[b, a], getattr(want, field), rtol=0, atol=1e-11,
                                           err_msg=field)


def test_transition_derivatives_match_central_differences_of_mj_step():
    """d(qpos', qvel') / d(qpos, qvel, tau, wrench, body masses, damping) of the tree's transition (reverse mode)
    against central differences of MuJoCo's mj_step on a frictionless model (no constraint force acts), two
    substeps."""
    robot = ROBOTS["panda"]()
    L = _layout(robot, substeps=2, frictionless=True)
    td = TreeDynamics(L)
    qpos, qvel, tau, wrench, inertial, damping = _draw(L, 1, np.random.default_rng(5))
    nv, nb = L.model.nv, L.model.nbody
    held = np.zeros((2, 1, nv))
    ctrl = np.zeros((1, L.model.nu))
    x0 = np.concatenate([qpos[0], qvel[0], tau.ravel(), wrench.ravel(), inertial[0][0], damping[0]])
    cuts = np.cumsum([nv, nv, tau.size, wrench.size, nb])

    def split(x):
        q, v, t, w, mass, damp = np.split(x, cuts)
        return q[None], v[None], t.reshape(tau.shape), w.reshape(wrench.shape), (mass[None],) + inertial[1:], damp[None]

    def tree_out(x):
        q, v, t, w, i, damp = split(x)
        qp, qv = td.transition(q, v, t, w, i, damp, held, ctrl)
        return jnp.concatenate([qp[0], qv[0]])

    def mj_out(x):
        q, v, t, w, i, damp = (np.asarray(y) if not isinstance(y, tuple) else y for y in split(x))
        qp, qv, con = _mj_step(L, q, v, t, w, i, damp, 0)
        assert np.max(np.abs(con)) == 0.0
        return np.concatenate([qp, qv])

    np.testing.assert_allclose(jax.jit(tree_out)(jnp.asarray(x0)), mj_out(x0), rtol=0, atol=1e-12)
    jac = np.asarray(jax.jit(jax.jacrev(tree_out))(jnp.asarray(x0)))
    eps = 1e-6
    fd = np.stack([(mj_out(x0 + eps * e) - mj_out(x0 - eps * e)) / (2 * eps) for e in np.eye(x0.size)], 1)
    moving = np.abs(fd) > 0  # world-body mass entries move nothing
    assert moving.sum() > 0.5 * fd.size
    np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-7 * np.max(np.abs(fd)) + 1e-9)


def test_models_the_tree_cannot_step_are_named():
    robot = load("panda")
    m = copy.deepcopy(robot.model)
    with pytest.raises(ValueError, match="contacts"):
        check_model(Layout.of(m, robot.arms, 1, 0.001, True))
    m.opt.integrator = int(mujoco.mjtIntegrator.mjINT_RK4)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    m.jnt_stiffness[0] = 1.0
    with pytest.raises(ValueError, match="RK4.*springs"):
        check_model(Layout.of(m, robot.arms, 1, 0.001, False))


def test_mjx_gradient_with_tree_derivatives_matches_central_differences_of_the_c_engine():
    """The 14-gain tracking loss of a randomized panda_track batch (payloads, damping), 12 control steps, its
    gradient through MJX with ``dynamics_grad="tree"`` (one reverse pass) against central differences of the same
    loss on MuJoCo's C engine (an independent simulator) along the gradient and two random directions; the
    joints' frictionloss set to zero, where these derivatives are exact (no constraint force acts)."""
    from impedax import tuning
    from impedax.sim import Env, rollout, tasks

    e = tasks.get("panda_track")
    robot = e.load_robot()
    robot.model.dof_frictionloss[:] = 0.0
    space, loss = e.gains_space(), e.loss()
    cfg = tuning.make_env(robot, task=e.make_task(), **e.env_kwargs(robot)).default_config(7, nullspace="damped")
    env = tuning.make_env(robot, task=e.make_task(), controller=cfg, **e.env_kwargs(robot))
    env.engine.dynamics_grad = "tree"
    c_env = Env(robot, controller=cfg, task=e.make_task(), backend="mujoco", **e.env_kwargs(robot))
    T, key = 12, jax.random.PRNGKey(4)
    obj = tuning.Objective(env, space, loss, T)
    state, c_state = env.reset(key, 2), c_env.reset(key, 2)
    np.testing.assert_array_equal(np.asarray(state.physics.qpos), c_state.physics.qpos)
    theta = space.init()
    (value, _), grad = obj.value_and_grad(theta, state)
    flat, unravel = jax.flatten_util.ravel_pytree(theta)
    g = np.asarray(jax.flatten_util.ravel_pytree(grad)[0])

    def c_loss(vec):
        params = space.constrain(unravel(jnp.asarray(vec)))
        _, traj, _ = rollout(c_env, c_state, params=params, n_steps=T, record=loss.records, metrics=False)
        return float(loss(traj, tuning.LossContext.of(c_env, c_state))[0])

    x0 = np.asarray(flat)
    assert abs(c_loss(x0) - float(value)) < 1e-9 * abs(float(value))
    rng = np.random.default_rng(0)
    eps = 1e-4
    for d in [g / np.linalg.norm(g)] + [v / np.linalg.norm(v) for v in rng.normal(size=(2, g.size))]:
        fd = (c_loss(x0 + eps * d) - c_loss(x0 - eps * d)) / (2 * eps)
        assert abs(fd - g @ d) < 1e-5 * np.linalg.norm(g), (fd, g @ d)
