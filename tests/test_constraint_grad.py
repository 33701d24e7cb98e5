"""impedax.sim.constraint_grad (the constraint solve's derivatives on its active set, dynamics_grad=
"tree_constraints") against MuJoCo's C engine in contact, float64: the wiping pad pressed on the table and
sliding. MJX's rows rebuilt from the model's solref/solimp reproduce MJX's reference accelerations, the linear
model reproduces the converged solver's forces, and the tree's transition with it has mj_step's derivatives
(central differences, same active set); the closed-loop wiping loss's gradient through MJX matches central
differences of the same loss on the C engine, where holding the constraint forces (dynamics_grad="tree")
points the wrong way."""

from __future__ import annotations

import copy
import functools

import jax

jax.config.update("jax_enable_x64", True)

import jax.flatten_util  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from impedax.sim import constraint_grad  # noqa: E402
from impedax.sim.backend import Layout, flange_xfrc  # noqa: E402


@functools.lru_cache(maxsize=None)
def _wipe():
    """(robot, env kwargs) of the panda_wipe set-up (its start pose settled in contact), nominal model."""
    from impedax.sim import tasks
    from impedax.sim.env import Randomization

    e = tasks.get("panda_wipe")
    robot = e.load_robot()
    return robot, dict(e.env_kwargs(robot), randomization=Randomization())


def _converged(m):
    m.opt.iterations, m.opt.ls_iterations, m.opt.tolerance, m.opt.ls_tolerance = 100, 50, 1e-15, 1e-15
    return m


def _mj_step(m, L, q, v, tau, wrench):
    """(qpos', qvel') and the constraint rows' states after one mj_step; ``tau`` (nu,) or (1, nu), ``wrench``
    (6,) or (1, 6) at the flange."""
    tau, wrench = np.reshape(tau, (1, -1)), np.reshape(wrench, (1, 6))
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q, v
    d.ctrl[L.actuators.ravel()] = tau.ravel()
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    d.xfrc_applied[L.flange_bodies] = flange_xfrc(np, wrench, d.site_xpos[L.sites], d.xipos[L.flange_bodies],
                                                  d.xmat[L.bases].reshape(-1, 3, 3))
    mujoco.mj_step(m, d)
    return np.concatenate([d.qpos, d.qvel]), d.efc_state.copy()


def test_rows_model_and_transition_derivatives_match_mujoco_in_contact():
    from impedax.sim.env import _only_colliding
    from impedax.sim.mjx_backend import MJXBackend, mjx_module
    from impedax.sim.tree_grad import TreeDynamics

    robot, kw = _wipe()
    m = _converged(copy.deepcopy(robot.model))
    _only_colliding(m, robot, "tool")
    L = Layout.of(m, robot.arms, 1, m.opt.timestep, True)
    rng = np.random.default_rng(0)
    q0, v0 = np.asarray(kw["home"].q, float).reshape(-1), 0.05 * rng.normal(size=m.nv)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q0, v0
    mujoco.mj_forward(m, d)
    tau = d.qfrc_bias[L.actuators.ravel()].reshape(1, -1) + 0.5 * rng.normal(size=(1, m.nu))
    wrench = np.array([[0.3, -0.2, -12.0, 0.1, 0.05, 0.0]])  # pressing down, sliding
    be, mjx = MJXBackend(L), mjx_module()

    class Static:
        randomized = False

    def mjx_period(q, v):
        dx = be._sense(mjx.make_data(be.mjx_model).replace(qpos=q, qvel=v), Static)
        _, _, held, first_force = be._actuate(dx, Static, jnp.asarray(tau), jnp.asarray(wrench))
        return dx, held, first_force

    dx, held, force = jax.jit(mjx_period)(jnp.asarray(q0), jnp.asarray(v0))
    rows = constraint_grad.rows_of_mjx(m, dx, force)
    active = np.asarray(rows.active)
    types = np.asarray(dx._impl.efc_type)
    # in contact: the pad's four pyramid edges carry the load; frictionloss rows both saturated and not
    assert np.sum(active & (types == int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL))) == 4
    assert 9.0 < float(np.sum(np.where(active, force, 0.0))) < 15.0
    # the contact rows' Jacobians rebuilt from their directions and the bodies' frames are MJX's
    J0 = constraint_grad.row_jacobian(rows, constraint_grad.Kinematics(m), dx.xpos, dx.xmat, dx.xaxis, dx.xanchor)
    np.testing.assert_allclose(np.asarray(J0), np.asarray(dx._impl.efc_J), rtol=0, atol=1e-12)
    # the rows' parameters (matched at run time) give MJX's reference accelerations
    imp = constraint_grad.impedance(rows.r0, rows.solimp)
    aref = -rows.b * (rows.J @ dx.qvel) - rows.k * imp * rows.r0
    used = np.asarray(dx._impl.efc_D) > 0
    np.testing.assert_allclose(np.asarray(aref)[used], np.asarray(dx._impl.efc_aref)[used], rtol=0, atol=1e-12)

    td = TreeDynamics(L, constraints=True)
    batch = jax.tree_util.tree_map(lambda x: x[None], rows)
    nv, nu = m.nv, m.nu
    cuts = np.cumsum([nv, nv, nu])
    damping, ctrl, hold = jnp.asarray(m.dof_damping)[None], np.zeros((1, nu)), np.asarray(held)[:, None]

    def tree_out(x, rows):
        q, v, t, w = jnp.split(x, cuts)
        out = td.transition(q[None], v[None], t.reshape(1, 1, nu), w.reshape(1, 1, 6), None, damping, hold, ctrl,
                            rows=rows)
        return jnp.concatenate([out[0][0], out[1][0]]), (out[2][0] if rows is not None else None)

    x0 = np.concatenate([q0, v0, tau.ravel(), wrench.ravel()])
    (value, model_force) = jax.jit(lambda x: tree_out(x, batch))(jnp.asarray(x0))
    # the linear model on the active set is the converged solve; the transition is mj_step's
    np.testing.assert_allclose(np.asarray(model_force), np.asarray(force), rtol=0, atol=1e-10)
    want, state0 = _mj_step(m, L, q0, v0, tau, wrench)
    np.testing.assert_allclose(np.asarray(value), want, rtol=0, atol=1e-12)

    jac = np.asarray(jax.jit(jax.jacrev(lambda x: tree_out(x, batch)[0]))(jnp.asarray(x0)))
    eps = 1e-7
    cols = []
    for e in np.eye(x0.size):
        (a, sa), (b, sb) = (_mj_step(m, L, *np.split(x0 + s * eps * e, cuts)) for s in (1, -1))
        assert np.array_equal(sa, state0) and np.array_equal(sb, state0)  # the same active set
        cols.append((a - b) / (2 * eps))
    fd = np.stack(cols, 1)
    vel = slice(nv, 2 * nv)
    # d qvel' / d (qpos, qvel, tau, wrench), each block to its own scale (holding the constraint forces instead:
    # 75 %, 2 %, 35 %, 31 % off; holding the row Jacobians: 7 % off in d/d qpos)
    for block in (slice(0, nv), slice(nv, 2 * nv), slice(2 * nv, 2 * nv + nu), slice(2 * nv + nu, None)):
        np.testing.assert_allclose(jac[vel, block], fd[vel, block], rtol=0, atol=1e-6 * np.max(np.abs(fd[vel, block])))


@pytest.mark.parametrize("dynamics_grad", ["tree_constraints"])
def test_wiping_gradient_matches_central_differences_of_the_c_engine(dynamics_grad):
    """The wiping loss (force error scored from the first step) of two envs pressed on the table and starting
    to slide, 10 control steps, its gradient in the 12 unconstrained gains through MJX (converged solver,
    ``dynamics_grad="tree_constraints"``) against central differences of the same loss on the C engine along
    the gradient and a random direction."""
    from impedax import tuning
    from impedax.sim import Env, rollout, tasks
    from impedax.sim.tasks.wipe import Wipe

    robot, kw = _wipe()
    e = tasks.get("panda_wipe")
    task = Wipe(normal_force=10.0, speed=0.1, length=0.15, move_start=0.0, score_start=0.0)
    space, loss = e.gains_space(), e.loss()
    cfg = Env(robot, task=task, backend="mujoco", **kw).default_config(7, nullspace="damped")
    env = tuning.make_env(robot, task=task, controller=cfg, dynamics_grad=dynamics_grad, solver_iterations=30,
                          ls_iterations=20, **kw)
    c_env = Env(robot, controller=cfg, task=task, backend="mujoco", **kw)
    T, key = 10, jax.random.PRNGKey(4)
    state, c_state = env.reset(key, 2), c_env.reset(key, 2)
    (value, _), grad = tuning.Objective(env, space, loss, T).value_and_grad(space.init(), state)
    flat, unravel = jax.flatten_util.ravel_pytree(space.init())
    g = np.asarray(jax.flatten_util.ravel_pytree(grad)[0])

    def c_loss(vec):
        _, traj, _ = rollout(c_env, c_state, params=space.constrain(unravel(jnp.asarray(vec))), n_steps=T,
                             record=loss.records, metrics=False)
        return float(loss(traj, tuning.LossContext.of(c_env, c_state))[0])

    x0 = np.asarray(flat)
    assert abs(c_loss(x0) - float(value)) < 1e-8 * abs(float(value))  # the same rollout, converged
    eps = 1e-4
    for d in (g / np.linalg.norm(g), np.random.default_rng(0).normal(size=g.size)):
        d = d / np.linalg.norm(d)
        fd = (c_loss(x0 + eps * d) - c_loss(x0 - eps * d)) / (2 * eps)
        assert abs(fd - g @ d) < 2e-4 * np.linalg.norm(g), (fd, g @ d)


def test_models_the_constraint_model_cannot_differentiate_are_named():
    from impedax.sim.tree_grad import check_model

    robot, _ = _wipe()
    m = copy.deepcopy(robot.model)
    check_model(Layout.of(m, robot.arms, 1, 0.001, True), constraints=True)  # the wiping robot: accepted
    with pytest.raises(ValueError, match="contacts"):
        check_model(Layout.of(m, robot.arms, 1, 0.001, True))
    # a converged solver is for the tree's derivatives only: MJX's own need one iteration (no while_loop)
    from impedax import tuning

    with pytest.raises(ValueError, match="solver_iterations=1"):
        tuning.make_env(robot, dynamics_grad="mjx", solver_iterations=3, **_wipe()[1])
    env = tuning.make_env(robot, dynamics_grad="tree_constraints", solver_iterations=3, **_wipe()[1])
    assert env.model.opt.iterations == 3 and env.engine.dynamics_grad == "tree_constraints"
    with pytest.raises(ValueError, match="dynamics_grad must be one of"):
        env.engine.set_dynamics_grad("tree_contacts")
    m.opt.cone = int(mujoco.mjtCone.mjCONE_ELLIPTIC)
    m.opt.noslip_iterations = 2
    with pytest.raises(ValueError, match="tree_constraints.*elliptic.*noslip"):
        check_model(Layout.of(m, robot.arms, 1, 0.001, True), constraints=True)


def test_impedance_is_mujocos():
    """The impedance curve (power 3, midpoint 0.4) at distances on both sides of its midpoint and beyond its
    width against MuJoCo's own (``efc_KBIP``'s third column) in a one-contact model."""
    xml = """<mujoco><option timestep="0.001"/><worldbody><geom type="plane" size="1 1 .1" condim="1"/>
      <body pos="0 0 0.1"><freejoint/><geom type="sphere" size="0.05" mass="1" condim="1"
      solimp="0.3 0.9 0.01 0.4 3"/></body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    for depth in (0.001, 0.003, 0.006, 0.02):
        d.qpos[2] = 0.05 - depth
        mujoco.mj_forward(m, d)
        assert d.nefc == 1
        imp = d.efc_KBIP[0, 2]
        got = constraint_grad.impedance(jnp.asarray(d.efc_pos[0] - d.efc_margin[0]), jnp.asarray(d.contact.solimp[0]))
        np.testing.assert_allclose(float(got), imp, rtol=1e-10)
