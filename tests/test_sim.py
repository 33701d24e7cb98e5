"""Closed-loop simulation: tasks on the MuJoCo C backend in full, MJX shortened, long randomized runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import impedax as ix  # noqa: E402
from impedax.robots import load  # noqa: E402
from impedax.sim import (Circle, Env, ForceGains, Gains, Hold, JointTrajectory, Randomization, Reach,  # noqa: E402
                         Teach, Wipe, evaluate, force_feedback_policy, impedance_policy, rollout, step,
                         summarize, tracking_policy, wiping_robot)

KEY = jax.random.PRNGKey(0)


@pytest.fixture(scope="module")
def panda():
    return load("panda")


@pytest.fixture(scope="module")
def reach_env(panda):
    """One Reach env shared by the tests (batch 4 everywhere: one compile of reset and of the control step)."""
    return Env(panda, task=Reach())


B = 4


def _err(tr, sl=slice(None)):
    te = tr["tracking_error"][sl]
    return np.linalg.norm(te[..., :3], axis=-1), np.linalg.norm(te[..., 3:], axis=-1)


def test_reach_random_targets_steady_state(reach_env):
    env = reach_env
    state = env.reset(KEY, B)
    targets = np.asarray(state.task["position"][:, 0])
    assert np.min(np.linalg.norm(targets - env.home.position[0], axis=-1)) > 0.02  # real moves
    _, tr, m = rollout(env, state, n_steps=3000)
    pos, rot = _err(tr, slice(-500, None))
    assert pos.max() < 1e-3 and rot.max() < 0.01, (pos.max(), rot.max())
    assert np.all(np.asarray(m["success"]) == 1.0)


def test_circle_moving_reference_steady_state(panda):
    """A 5 cm circle in 8 s, unfiltered reference, damping + inertia feed-forward (tracking_policy)."""
    env = Env(panda, controller=Env.default_config(7, filter_pose=1.0), task=Circle(radius=0.05, period=8.0))
    state = env.reset(KEY, 1)
    _, tr, _ = rollout(env, state, tracking_policy, Gains.default(translational=2000.0), n_steps=12000)
    pos, rot = _err(tr, slice(-8000, None))  # the last full period
    assert pos.max() < 1e-3 and rot.max() < 0.01, (pos.max(), rot.max())
    moved = np.ptp(tr["position"][-8000:, 0, 0, :2], axis=0)
    assert np.all(moved > 0.09)  # it really went round (diameter 0.1 m)


def test_hookes_law_per_axis(panda):
    """External wrench at the flange site: displacement F/K (trans.) and tau/K (rot.) within 5 % per axis."""
    env = Env(panda, task=Hold())
    state = env.reset(KEY, 12)
    mag = np.array([20.0] * 3 + [3.0] * 3)
    w = np.zeros((12, 1, 6))
    for i in range(6):
        w[2 * i, 0, i], w[2 * i + 1, 0, i] = mag[i], -mag[i]
    state = state.replace(task=dict(state.task, wrench=jnp.asarray(w)))
    _, tr, _ = rollout(env, state, n_steps=3000, record=("pose_error",))
    k = np.asarray(Gains.default().stiffness)
    e = tr["pose_error"][-1, :, 0]  # current minus reference: +F/K along a push F
    for b in range(12):
        i = b // 2
        expected = w[b, 0, i] / k[i]
        assert abs(e[b, i] / expected - 1.0) < 0.05, (b, e[b, i], expected)
        others = np.delete(e[b], i)
        assert np.all(np.abs(others[:2 if i < 3 else 3]) < 0.05 * abs(expected) + 1e-3)


def test_joint_trajectory_ends_at_final_waypoint(panda):
    q0 = np.asarray(panda.q_home)
    q1 = q0 + np.array([0.3, -0.2, 0.2, 0.3, -0.2, 0.3, 0.4])
    q2 = q0 + np.array([-0.2, 0.1, -0.1, -0.2, 0.2, -0.2, -0.3])
    task = JointTrajectory([0.0, 1.0, 2.0], [q0, q1, q2])
    env = Env(panda, controller=Env.default_config(7, filter_pose=1.0), task=task)
    ref_end = env.task.poses[-1, 0]
    # the reference poses are the waypoints' forward kinematics
    import mujoco
    d = mujoco.MjData(env.model)
    d.qpos[env.arms[0].qpos_adr] = q2
    mujoco.mj_kinematics(env.model, d)
    np.testing.assert_allclose(ref_end[:3], d.site_xpos[env.arms[0].site_id], atol=1e-12)
    # smooth: min-jerk joint target has zero velocity at the waypoints, the grid twist too
    assert np.abs(env.task.poses[1000, 0, 7:13]).max() < 1e-6
    assert np.abs(env.task.poses[500, 0, 7:10]).max() > 0.05
    state = env.reset(KEY, 1)
    _, tr, m = rollout(env, state, tracking_policy, n_steps=4500, record=("tracking_error", "position"))
    pos, rot = _err(tr, slice(-1, None))
    assert pos.max() < 1e-3 and rot.max() < 0.01, (pos.max(), rot.max())
    assert np.linalg.norm(tr["position"][-1, 0, 0] - ref_end[:3]) < 1e-3
    assert pos.max() < 1e-3


def test_kinesthetic_teaching_push_and_stay(panda):
    env = Env(panda, task=Teach(force=(0.0, 10.0, 0.0), start=0.1, stop=0.6))
    state = env.reset(KEY, 1)
    _, tr, m = rollout(env, state, params=Gains.teaching(), n_steps=2500, record=("position",))
    p = tr["position"][:, 0, 0]
    assert p[600, 1] - p[0, 1] > 0.03  # the push moved it along +y
    assert np.linalg.norm(p[-1] - p[1500]) < 1e-3  # released: it stays where it was left
    assert float(m["success"][0]) == 1.0
    # the same push against the default stiffness barely moves it: 10 N / 500 N/m = 2 cm at most
    _, tr2, _ = rollout(env, state, params=Gains.default(), n_steps=1500, record=("position",))
    assert np.linalg.norm(tr2["position"][-1, 0, 0] - p[0]) < 2e-3


def test_two_arms_own_frames_batched():
    import mujoco
    robot = load("panda", scene="pair")
    env = Env(robot, task=Reach())
    state = env.reset(jax.random.PRNGKey(1), 3)
    assert state.controller.stiffness.shape == (3, 2, 6) and state.controller.nullspace_q.shape == (3, 2, 7)
    final, tr, m = rollout(env, state, n_steps=2500, record=("tracking_error", "position"))
    pos, rot = _err(tr, slice(-1, None))
    assert pos.max() < 1e-3 and rot.max() < 0.01
    # each arm's position is measured in its own base frame: rebuild it from the world frame
    d = mujoco.MjData(env.model)
    d.qpos[:] = final.physics.qpos[0]
    mujoco.mj_kinematics(env.model, d)
    # the last recorded position is from the state before the final step: compare one step earlier
    d.qpos[:] = final.physics.qpos[0] - final.physics.qvel[0] * env.control_dt
    mujoco.mj_kinematics(env.model, d)
    for i, arm in enumerate(env.arms):
        rb = d.xmat[arm.base_body_id].reshape(3, 3)
        local = rb.T @ (d.site_xpos[arm.site_id] - d.xpos[arm.base_body_id])
        np.testing.assert_allclose(tr["position"][-1, 0, i], local, atol=1e-5)
    # the two roots differ: the same local pose is far apart in the world
    assert np.linalg.norm(d.xpos[env.arms[0].base_body_id] - d.xpos[env.arms[1].base_body_id]) > 0.9


def test_reset_randomization_draws(panda, reach_env):
    rnd = Randomization(payload_mass=(0.2, 1.5), joint_damping_scale=(0.5, 1.5), friction_scale=(0.5, 1.5),
                        q_noise=0.1)
    env = reach_env
    try:
        _randomization_checks(panda, env, rnd)
    finally:
        env.randomization = Randomization()  # the shared env is nominal again


def _randomization_checks(panda, env, rnd):
    a = env.reset(KEY, B, randomization=rnd)
    b = env.reset(KEY, B, randomization=rnd)
    c = env.reset(jax.random.PRNGKey(7), B, randomization=rnd)
    fb = int(env._flange_body[0])
    m0 = float(env.model.body_mass[fb])
    for s1, s2, same in ((a, b, True), (a, c, False)):
        for x, y in ((s1.physics.qpos, s2.physics.qpos), (s1.model.body_mass, s2.model.body_mass),
                     (s1.model.dof_damping, s2.model.dof_damping),
                     (s1.model.dof_frictionloss, s2.model.dof_frictionloss),
                     (s1.task["position"], s2.task["position"])):
            assert np.array_equal(np.asarray(x), np.asarray(y)) == same
    payload = np.asarray(a.model.body_mass)[:, fb] - m0
    assert np.all((payload >= 0.2) & (payload <= 1.5)) and np.ptp(payload) > 0
    assert np.ptp(np.asarray(a.physics.qpos[:, 0])) > 0  # envs differ from each other
    assert np.all(np.abs(a.physics.qpos[:, env.arms[0].qpos_adr] - panda.q_home) <= 0.1 + 1e-12)
    # randomized models are really used: a 1.5 kg payload with gravity compensation still holds its pose
    _, tr, _ = rollout(env, a, n_steps=2500)
    pos, rot = _err(tr, slice(-1, None))
    assert pos.max() < 1e-3 and rot.max() < 0.01


def test_evaluate_metrics_sanity(reach_env):
    env = reach_env
    good = evaluate(env, policy_params=Gains.default(), n_envs=4, n_steps=2000, key=KEY)
    zero = evaluate(env, policy_params=Gains(jnp.zeros(6), jnp.ones(6), jnp.asarray(0.0), jnp.asarray(1.0)),
                    n_envs=4, n_steps=2000, key=KEY)
    g, z = good["per_env"], zero["per_env"]
    for k in ("rms_position_error", "final_position_error", "final_orientation_error", "peak_torque_ratio",
              "torque_rate_violations", "energy", "success", "force_error", "nan"):
        assert g[k].shape == (4,)
    assert np.all(g["success"] == 1) and np.all(z["success"] == 0)
    assert np.all(g["final_position_error"] < 1e-3) and np.all(z["final_position_error"] > 0.01)
    assert np.all(g["rms_position_error"] > g["final_position_error"])
    assert np.all(g["energy"] > 0) and np.all(np.isfinite(z["energy"]))
    assert np.all(g["peak_torque_ratio"] < 1.0) and np.all(g["torque_rate_violations"] == 0)
    assert np.all(g["nan"] == 0)
    s = good["summary"]["final_position_error"]
    assert s["max"] >= s["p95"] >= s["median"] > 0
    assert good["env_steps_per_s"] > 0
    assert summarize({"x": np.array([1.0, 3.0])})["x"]["mean"] == 2.0


def test_step_with_explicit_command(panda):
    env = Env(panda, task=Hold())
    state = env.reset(KEY, 2)
    home = env.home
    cmd = ix.Command.create(jnp.asarray(home.position)[None].repeat(2, 0) + jnp.array([0.0, 0.0, 0.02]),
                            jnp.asarray(home.orientation)[None].repeat(2, 0),
                            jnp.asarray(home.q)[None].repeat(2, 0), nullspace_stiffness=10.0)
    for _ in range(3):
        state, out = step(env, state, cmd)
    assert out["tau"].shape == (2, 1, 7) and np.all(np.isfinite(out["tau"]))
    assert float(state.time[0]) == pytest.approx(3 * env.control_dt)


# ------------------------------------------------------------------------------------------------ contact


def _wipe_force(policy, params, speed, length):
    """Wipe 10 N along +y with the tool (compliant pad); contact force (T,) and the sliding window."""
    robot = wiping_robot()
    task = Wipe(normal_force=10.0, speed=speed, length=length, move_start=2.0, score_start=2.5)
    env = Env(robot, task=task)
    end = int(round((task.move_start + length / speed) / env.control_dt))  # the reference stops here
    _, tr, m = rollout(env, env.reset(KEY, 1), policy, params, n_steps=end,
                       record=("contact_force", "position", "commanded_force"))
    return tr["contact_force"][:, 0, 0], tr["position"][:, 0, 0], tr["commanded_force"][:, 0, 0], m, end


@pytest.mark.slow
@pytest.mark.parametrize("feedback", [False, True])
def test_wiping_contact_force_matches_command(feedback):
    """Steady state = the last 0.5 s of sliding: the mean AND every step within 5 % (feedback: 2 %) of 10 N.

    Open loop (impedance + feed-forward wrench) at 2 cm/s; with contact-force feedback at 5 cm/s (the
    joint damping/friction deficit, ~5 % at 5 cm/s open loop, is divided by 1 + k_f = 5).
    """
    if feedback:
        cf, p, cmd, m, end = _wipe_force(force_feedback_policy, ForceGains.wiping(4.0), 0.05, 0.10)
        tol = 0.02  # measured 1.06 % low (0.52 N deficit / 5)
    else:
        cf, p, cmd, m, end = _wipe_force(impedance_policy, Gains.wiping(), 0.02, 0.06)
        tol = 0.05  # measured 2.6 % low, per-step std 0.003 N
    assert np.all(cmd[2500:] == 10.0)
    assert p[-1, 1] - p[2000, 1] > (0.07 if feedback else 0.04)  # it wiped along the line
    assert np.all(cf[2500:] > 0.5)  # in contact at every step, no chatter
    w = cf[-500:]
    assert abs(w.mean() / 10.0 - 1.0) < tol, w.mean()
    assert np.all(np.abs(w / 10.0 - 1.0) < tol), (w.min(), w.max())
    assert float(m["force_error_rel"][0]) < tol


def test_tool_only_contacts_are_the_same_wipe_as_all_contacts():
    """``contacts="tool"`` (the panda_wipe set-up's: only the pad collides, 2 collision pairs for MJX instead of
    66) gives exactly the trajectory of all contacts over most of the set-up's wipe (randomized envs, C engine:
    no other contact occurs), and a geom left out collides with nothing (keep only a link: the pad sinks)."""
    import mujoco

    from impedax.sim import tasks

    e = tasks.get("panda_wipe")
    robot = e.load_robot()
    kw = e.env_kwargs(robot)  # settles the start pose on the table (C engine, 2.5 s): once
    assert kw["contacts"] == "tool"
    runs = {}
    for contacts in (True, "tool", ("link7_c0",)):
        env = Env(robot, task=e.make_task(), backend="mujoco", **dict(kw, contacts=contacts))
        n = 600 if contacts != ("link7_c0",) else 100  # 0.5 s of sliding at 0.1 m/s
        _, tr, _ = rollout(env, env.reset(KEY, 2), params=env.task.default_gains(), n_steps=n,
                           record=("q", "contact_force", "tau"), metrics=False)
        runs[contacts] = (env, tr)
    (env_all, all_), (env_tool, tool), (_, link) = runs.values()
    assert env_all.contact_geoms is None and env_tool.contact_geoms == ("tool_tip",)
    m, pad = env_tool.model, mujoco.mj_name2id(env_tool.model, mujoco.mjtObj.mjOBJ_GEOM, "tool_tip")
    others = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0 and g != pad]  # the arm's own geoms
    assert not m.geom_contype[others].any() and not m.geom_conaffinity[others].any()
    assert m.geom_conaffinity[pad] == robot.model.geom_conaffinity[pad] != 0
    from mujoco.mjx._src.collision_driver import geom_pairs  # the candidate pairs MJX evaluates every step
    assert (len(list(geom_pairs(env_all.model))), len(list(geom_pairs(m)))) == (66, 2)  # as docs/GUIDE.md says
    assert np.all(all_["contact_force"][100:].mean(0) > 5.0)  # pressing on the table while it wipes (10 N asked)
    for k in ("q", "contact_force", "tau"):
        np.testing.assert_array_equal(tool[k], all_[k])
    assert np.all(link["contact_force"][-50:] == 0.0)  # the pad no longer touches the table
    # the loss's tip depth (LossContext.of: the task's plane, the robot's tool) is MuJoCo's pad penetration
    from impedax.tuning.losses import LossContext, tip_depth

    ctx = LossContext.of(env_tool, env_tool.reset(KEY, 1))
    L, d = env_tool.engine.layout, mujoco.MjData(m)
    site, base = int(L.sites[0]), int(L.bases[0])
    seen = set()
    for dq in (0.0, 0.3, -0.3):  # settled; joint 6 turned +-0.3 rad
        d.qpos[:] = env_tool.home.q[0]
        d.qpos[int(L.dof_adr[0][5])] += dq  # joint 6 tilts the tool: the tip sphere's centre leaves the axis
        mujoco.mj_forward(m, d)
        R0, p0 = d.xmat[base].reshape(3, 3), d.xpos[base]  # the flange pose in the arm's root frame
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, (R0.T @ d.site_xmat[site].reshape(3, 3)).ravel())
        pose = dict(position=(R0.T @ (d.site_xpos[site] - p0))[None, None, None], orientation=quat[None, None, None])
        depth = float(np.asarray(tip_depth(pose, ctx))[0, 0, 0])
        dist = [d.contact[i].dist for i in range(d.ncon) if pad in (d.contact[i].geom1, d.contact[i].geom2)]
        if dist:  # in contact: MuJoCo's penetration
            assert abs(depth + min(dist)) < 1e-6, (dq, depth, dist)
        else:  # above the table: the tip sphere's lowest point (MuJoCo's geom pose) below the table top
            top = robot.scene_info["table_top_z"]
            assert abs(depth - (top - (d.geom_xpos[pad][2] - m.geom_size[pad][0]))) < 1e-9, (dq, depth)
        assert (depth > 0) == bool(dist)
        seen.add(bool(dist))
    assert seen == {True, False}  # a pose in contact and one above the table
    with pytest.raises(ValueError, match="unknown geom"):
        Env(robot, task=Wipe(), contacts=("no_such_geom",))
    with pytest.raises(ValueError, match="needs a robot with a tool"):
        Env(load("panda"), task=Wipe(), contacts="tool")


def test_contact_force_readout_matches_constraint_forces():
    """``contact_force`` = the normal force from mj_contactForce (pyramidal and elliptic cones), checked
    against the constraint rows (efc_force: sum of the pyramid edges / the elliptic normal row) and the
    joint-space force balance of the flange wrench (J^+T of J_c^T f)."""
    import mujoco
    for cone in (mujoco.mjtCone.mjCONE_PYRAMIDAL, mujoco.mjtCone.mjCONE_ELLIPTIC):
        env = Env(wiping_robot(), task=Wipe())
        env.model.opt.cone = cone
        state = env.reset(KEY, 1)
        g = Gains.wiping()
        for _ in range(1800):
            state, out = env.step(state, g)
        batch = env.engine.batch(1, state.model)  # the MjData the last step left
        m, d = env.model, batch.datas[0]
        assert d.ncon == 1
        c = d.contact[0]
        adr, dim = int(c.efc_address), int(c.dim)
        if cone == mujoco.mjtCone.mjCONE_PYRAMIDAL:
            normal = float(np.sum(d.efc_force[adr:adr + 2 * (dim - 1)]))
        else:
            normal = float(d.efc_force[adr])
        cf = float(out["contact_force"][0, 0])
        assert 5.0 < cf < 15.0
        assert abs(cf - normal) < 1e-9 * max(1.0, normal)
        # world force on the tool from mj_contactForce, through the contact Jacobian, as a flange wrench
        f = np.zeros(6)
        mujoco.mj_contactForce(m, d, 0, f)
        fw = c.frame.reshape(3, 3).T @ f[:3]
        tool_body = m.geom_bodyid[c.geom2 if c.geom1 in env.table_geoms else c.geom1]
        sign = 1.0 if c.geom1 in env.table_geoms else -1.0
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jp, jr, c.pos, tool_body)
        js, jrs = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, js, jrs, env.arms[0].site_id)
        pinv_t = np.linalg.pinv(np.vstack([js, jrs])).T
        wrench = pinv_t @ (sign * jp.T @ fw)
        np.testing.assert_allclose(wrench[:3], sign * fw, atol=1e-9)
        assert abs(wrench[2] - cf) < 1e-6 * cf  # the table pushes the tool up


# ------------------------------------------------------------------------------------------------ long runs


def _random_controller_scan(n_envs, n_steps, seed=0, chunk=1000):
    """The controller alone in a jitted lax.scan over randomized measurements and commands."""
    from experiments.long_run import controller_long_run

    return controller_long_run(n_envs, n_steps, seed=seed, chunk=chunk)


def test_long_run_controller_only_randomized():
    res = _random_controller_scan(256, 2000, chunk=1000)
    assert res["nan"] == 0 and res["max_torque_ratio"] <= 1.0 + 1e-12
    assert res["max_rate_excess"] <= 1e-9
    assert res["max_torque_ratio"] > 0.5  # the limits were actually exercised
    assert res["rate_saturated_fraction"] > 0.01


def test_long_run_c_backend_randomized(panda):
    """Closed loop, randomized gains/targets/wrenches jumping every 100 ms, randomized models."""
    from experiments.long_run import random_command_policy, random_params

    env = Env(panda, task=Reach(), randomization=Randomization.robust())
    state = env.reset(KEY, B)
    _, tr, m = rollout(env, state, random_command_policy, random_params(), n_steps=3000, record=("tau",))
    tau = tr["tau"]
    tc = None
    assert np.all(np.isfinite(tau))
    assert np.all(np.abs(tau) <= np.asarray(panda.tau_max) + 1e-9)
    assert np.all(np.asarray(m["torque_rate_violations"]) == 0) and np.all(np.asarray(m["nan"]) == 0)
    assert float(np.max(m["peak_torque_ratio"])) > 0.3
    del tc


def test_c_backend_gathers_mass_matrix_only_when_read(panda, reach_env):
    """The C loop calls ``mj_fullM`` only where the jitted control function reads the mass matrix: not for
    the default (exact projector) controller; for the dynamic projector the buffer it sees is MuJoCo's M."""
    import mujoco

    rollout(reach_env, reach_env.reset(KEY, B), n_steps=1)
    assert reach_env.engine._jitted[reach_env.control_fn(impedance_policy)][1] is False
    env = Env(panda, controller=Env.default_config(7, nullspace="dynamic"), task=Hold())
    _, tr, _ = rollout(env, env.reset(KEY, 2), n_steps=3, record=("tau",))
    reads = env.engine._jitted[env.control_fn(impedance_policy)][1]
    batch = env.engine.batch(2, env.reset(KEY, 2).model)
    full = np.zeros((2, env.model.nv, env.model.nv))
    for b, d in enumerate(batch.datas):  # M at the last sensed state (mj_step1 ran before mj_step2)
        mujoco.mj_fullM(env.model, d, full[b])
    assert reads and np.all(np.isfinite(tr["tau"]))
    np.testing.assert_allclose(batch.mass, full, rtol=0, atol=1e-12)


@pytest.mark.parametrize("scene", ["default", "pair"])
def test_c_backend_block_gather_matches_mujoco_and_field_gather(scene):
    """The C loop's default gather (one copy of MuJoCo's kinematics span per env, Jacobians from the joint axes
    and anchors) gives the measurements of ``impedax.measure.measure_mujoco`` (MuJoCo's ``mj_jacSite``, site
    frames; the independent oracle) and the same closed loop as the field-by-field gather."""
    import mujoco

    from impedax.measure import measure_mujoco
    from impedax.sim.c_backend import CBackend

    robot = load("panda") if scene == "default" else load("panda", scene="pair")
    env = Env(robot, task=Reach(), randomization=Randomization.robust())
    fields = CBackend(env.layout, gather="fields")
    assert env.engine.block is not None and fields.block is None
    rng = np.random.default_rng(3)
    m = env.model
    qpos = m.qpos0 + rng.uniform(-1.0, 1.0, (3, m.nq))
    state = env.reset(KEY, 3)
    got, ref = env.engine.measure_at(qpos, state.model), fields.measure_at(qpos, state.model)
    for b in range(3):
        d = mujoco.MjData(m)
        d.qpos[:] = qpos[b]
        mujoco.mj_forward(m, d)
        for a, arm in enumerate(env.arms):
            want = measure_mujoco(m, d, arm)
            for name in ("q", "position", "orientation", "jacobian"):
                np.testing.assert_allclose(np.asarray(getattr(got, name))[b, a], getattr(want, name), rtol=0,
                                           atol=1e-12, err_msg=name)
    for name in ("q", "dq", "position", "orientation", "jacobian", "mass_matrix", "bias"):
        np.testing.assert_allclose(np.asarray(getattr(got, name)), np.asarray(getattr(ref, name)), rtol=0, atol=1e-12)
    # the same closed loop (per-env randomized models; a wrench disturbance from the task's default)
    _, tr, _ = rollout(env, state, n_steps=200, record=("tau", "q"))
    env_f = Env(robot, task=Reach(), randomization=Randomization.robust())
    env_f.engine = fields
    _, tr_f, _ = rollout(env_f, state, n_steps=200, record=("tau", "q"))
    np.testing.assert_allclose(tr["q"], tr_f["q"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(tr["tau"], tr_f["tau"], rtol=0, atol=1e-6)


# ------------------------------------------------------------------------------------------------ MJX


@pytest.mark.slow
def test_mjx_matches_c_backend_closed_loop(panda):
    """Same closed loop (hold + an external flange wrench) on MJX and on MuJoCo C, float64: 1e-4 on the
    pose, joint positions AND torques. Both engines solve the same constraint problem (Newton solver, joint
    dry friction) to convergence: 100 iterations / 50 line-search iterations, the model's tolerance (MJX's
    default 4 / 8 iterations leave the friction solve unconverged: 2.2e-3 Nm torque gap)."""
    task = Hold(force=(5.0, -3.0, 4.0), torque=(0.3, 0.2, -0.4))
    cfg = Env.default_config(7)
    c = Env(panda, controller=cfg, task=task, backend="mujoco", solver_iterations=100, ls_iterations=50)
    x = Env(panda, controller=cfg, task=task, backend="mjx", solver_iterations=100, ls_iterations=50)
    assert c.model.opt.solver == x.model.opt.solver and c.model.opt.tolerance == x.model.opt.tolerance
    n = 40
    rec = ("position", "orientation", "tau", "q")
    _, tc, mc = rollout(c, c.reset(KEY, 2), n_steps=n, record=rec)
    _, tx, mx = rollout(x, x.reset(KEY, 2), n_steps=n, record=rec)
    assert np.abs(tc["position"][-1] - tc["position"][0]).max() > 1e-4  # the wrench moved it
    for k in rec:
        np.testing.assert_allclose(np.asarray(tx[k]), tc[k], atol=1e-4, rtol=0, err_msg=k)
    np.testing.assert_allclose(np.asarray(mx["energy"]), np.asarray(mc["energy"]), rtol=1e-3)


@pytest.mark.slow
def test_mjx_matches_c_backend_in_contact():
    """Wiping in contact (the tool pad pressed on the table with 10 N, sliding at 0.1 m/s) on MJX and on
    MuJoCo C from the same state, float64, both solvers converged (100 / 50 iterations): contact force within
    5e-3 N of C's, pose and joints within 1e-6. The C run first settles the arm on the table (2.5 s); its
    state at that instant (physics, controller, task, time, keys) is handed to MJX."""
    import jax.numpy as jnp

    robot = wiping_robot()
    task = Wipe(normal_force=10.0, speed=0.1, length=0.15, move_start=2.5, score_start=2.5)
    kw = dict(task=task, solver_iterations=100, ls_iterations=50, contacts="tool")  # the pad's contacts only
    c, x = Env(robot, backend="mujoco", **kw), Env(robot, backend="mjx", **kw)
    g = Gains.wiping()
    settled, _, _ = rollout(c, c.reset(KEY, 1), params=g, n_steps=2500, record=(), metrics=False)
    sx = x.reset(KEY, 1)
    ph = settled.physics
    dx = sx.physics.replace(qpos=jnp.asarray(ph.qpos), qvel=jnp.asarray(ph.qvel),
                            qacc_warmstart=jnp.asarray(ph.qacc_warmstart), time=jnp.asarray(ph.time))
    to_jnp = lambda t: jax.tree_util.tree_map(jnp.asarray, t)  # noqa: E731
    sx = sx.replace(physics=dx, controller=to_jnp(settled.controller), task=to_jnp(settled.task),
                    time=jnp.asarray(settled.time), contact_force=jnp.asarray(settled.contact_force),
                    key=jnp.asarray(settled.key))
    n, rec = 150, ("position", "orientation", "q", "tau", "contact_force")
    _, tc, _ = rollout(c, settled, params=g, n_steps=n, record=rec, metrics=False)
    _, tx, _ = rollout(x, sx, params=g, n_steps=n, record=rec, metrics=False)
    f = tc["contact_force"][:, 0, 0]
    assert np.all(f > 5.0) and np.all(f < 15.0), (f.min(), f.max())  # in contact at every step
    assert tc["position"][-1, 0, 0, 1] - tc["position"][0, 0, 0, 1] > 2e-4  # it slides along y (filtered start)
    np.testing.assert_allclose(np.asarray(tx["contact_force"]), tc["contact_force"], atol=5e-3, rtol=0)
    for k in ("position", "orientation", "q"):
        np.testing.assert_allclose(np.asarray(tx[k]), tc[k], atol=1e-6, rtol=0, err_msg=k)
    np.testing.assert_allclose(np.asarray(tx["tau"]), tc["tau"], atol=1e-3, rtol=0)


def test_nan_metric_counts_any_step():
    """``nan`` flags an env with a non-finite torque (or q, dq, flange position) at ANY step, also when the
    last step is finite again; the other envs stay clean."""
    from impedax.sim import metrics as M

    B, A, n, T = 3, 1, 7, 5
    acc = M.init(B, jnp.float64)
    rng = np.random.default_rng(0)
    for k in range(T):
        out = {key: jnp.asarray(rng.normal(size=(B, A) + s) * 0.01) for key, s in
               (("tracking_error", (6,)), ("tau", (n,)), ("tau_controller", (n,)), ("dq", (n,)), ("q", (n,)),
                ("position", (3,)), ("jacobian", (6, n)))}
        out.update(active=jnp.zeros((B, A)), contact_force=jnp.zeros((B, A)), commanded_force=jnp.zeros((B, A)))
        if k == 2:
            out["tau"] = out["tau"].at[0, 0, 3].set(jnp.nan)  # env 0: one NaN torque mid-rollout
            out["dq"] = out["dq"].at[1, 0, 0].set(jnp.inf)  # env 1: one infinite joint velocity
        acc = M.update(acc, out, out["tau_controller"], 1e-3, jnp.ones((A, n)) * 80.0, 1.0, jnp.zeros((A, 3)))
    m = M.finish(acc, lambda mm: mm["final_position_error"] < 1.0)
    np.testing.assert_array_equal(np.asarray(m["nan"]), [1.0, 1.0, 0.0])
    assert np.all(np.isfinite(np.asarray(m["final_position_error"])))  # the last step is finite


def test_task_registry():
    """Names map to tasks that own their scene, gains and loss; the tuning set-ups build complete envs."""
    from impedax.sim import tasks

    assert {"hold", "reach", "circle", "teach", "wipe", "panda_track", "iiwa_track", "panda_wipe"} <= set(tasks.names())
    with pytest.raises(ValueError, match="unknown task 'nosuch'; registered: hold"):
        tasks.get("nosuch")
    with pytest.raises(ValueError, match="already registered"):
        tasks.register("reach", Reach)
    assert tasks.get("wipe").task_class.scene == "table" and tasks.get("wipe").make_task().contacts
    assert float(tasks.get("wipe").default_gains().stiffness[2]) == 0.0
    assert tasks.get("hold").make_task(force=(1.0, 2.0, 3.0)).force == (1.0, 2.0, 3.0)
    assert tasks.get("wipe").make_task(normal_force=7.0).normal_force == 7.0
    e = tasks.get("panda_track")
    env = e.make_env(backend="mujoco")
    assert env.robot.name == "panda" and env.randomization == Randomization.robust()
    state = env.reset(KEY, 2)
    assert state.model.randomized and np.ptp(np.asarray(state.task["radius"])) > 0
    w = tasks.get("panda_wipe")
    assert w.load_robot().scene_info["tool_geom"] == "tool_tip" and w.make_task().speed == 0.1
    assert w.gains_space().size > 0 and set(w.loss().weights) >= {"force", "tracking"}


@pytest.mark.parametrize("backend", ["mujoco", "mjx"])
def test_reset_follows_a_replaced_home_and_task(panda, backend):
    """reset caches its traced part per task/config/home: replacing ``env.home`` (or changing it in place) or
    ``env.task`` must give exactly what a fresh env built with them gives."""
    from impedax.sim.tasks import HomePose

    def leaves(st):
        return [np.asarray(x) for x in jax.tree_util.tree_leaves(st)]

    def same(a, b):
        return all(x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
                   for x, y in zip(leaves(a), leaves(b)))

    rnd = Randomization(q_noise=0.05)
    env = Env(panda, task=Reach(), backend=backend, randomization=rnd)
    key = jax.random.PRNGKey(3)
    before = env.reset(key, 3)
    h = env.home
    home = HomePose(q=h.q + 0.1, position=h.position + 0.02, orientation=h.orientation[:, [0, 2, 1, 3]])
    env.home = home
    moved = env.reset(key, 3)
    assert not same(before, moved)
    assert same(moved, Env(panda, task=Reach(), backend=backend, randomization=rnd, home=home).reset(key, 3))
    env.home.position[:] += 0.01  # in place
    assert same(env.reset(key, 3), Env(panda, task=Reach(), backend=backend, randomization=rnd,
                                       home=home).reset(key, 3))
    env.task = Reach(offset=(0.2, 0.0, 0.0)).bind(env)
    assert same(env.reset(key, 3), Env(panda, task=Reach(offset=(0.2, 0.0, 0.0)), backend=backend,
                                       randomization=rnd, home=home).reset(key, 3))


def test_policy_key_is_fresh_per_step_unless_the_policy_reads_none():
    """A policy gets a fresh PRNG key per env and step (the envs' keys are split); one with ``uses_key = False``
    (every built-in policy) leaves the keys as they are and runs the same closed loop."""
    env = Env(load("panda"), task=Reach(), backend="mujoco")
    st = env.reset(jax.random.PRNGKey(0), 2)

    def noisy(obs, gains, key):  # a stochastic policy: the commanded position jitters by the key
        cmd = impedance_policy(obs, gains)
        return cmd.replace(position=cmd.position + 1e-3 * jax.random.normal(key, cmd.position.shape))

    s1, o1 = env.step(st, policy=noisy)
    s2, o2 = env.step(s1, policy=noisy)
    assert not np.array_equal(s1.key, st.key) and not np.array_equal(s2.key, s1.key)
    assert not np.array_equal(s1.key[0], s1.key[1])  # one key per env
    jitter = [np.asarray(o["tau"]) for o in (o1, o2)]
    assert impedance_policy.uses_key is False
    d1, p1 = env.step(st)  # the default policy: no key read, none split
    np.testing.assert_array_equal(np.asarray(d1.key), np.asarray(st.key))
    assert not np.allclose(jitter[0], np.asarray(p1["tau"]), atol=1e-6)  # the noise reached the torque
    w1, q1 = env.step(st, policy=lambda o, g, k: impedance_policy(o, g, k))  # no attribute: keys split
    assert not np.array_equal(np.asarray(w1.key), np.asarray(st.key))
    np.testing.assert_array_equal(np.asarray(q1["tau"]), np.asarray(p1["tau"]))  # the same loop either way
