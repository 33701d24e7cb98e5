"""Embedded robot models and the loader: kinematics vs the reference data, limits, scenes, stability."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from impedax.measure import measure_mujoco
from impedax.robots import ROBOTS, Arm, Robot, load, load_mjcf
from impedax.robots.loader import ASSETS

REF_DIR = Path(__file__).resolve().parent / "data" / "reference_models"  # vendored: tests/data/reference_models/README.md
SCENES = (None, "floor", "table", "pair")

# published limits (see the MJCF comments for the sources)
DEG = np.pi / 180
LIMITS = {
    "iiwa14": dict(
        q_max=np.array([170, 120, 170, 120, 170, 120, 175]) * DEG,
        q_min=-np.array([170, 120, 170, 120, 170, 120, 175]) * DEG,
        dq_max=np.array([85, 85, 100, 75, 130, 135, 135]) * DEG,
        tau_max=np.array([320, 320, 176, 176, 110, 40, 40.0]),
    ),
    "panda": dict(
        q_max=np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]),
        q_min=np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]),
        dq_max=np.array([2.175] * 4 + [2.61] * 3),
        tau_max=np.array([87.0] * 4 + [12.0] * 3),
    ),
}
LIMITS["panda_hand"] = LIMITS["panda"]


@pytest.fixture(scope="module")
def reference():
    path = REF_DIR / "kinematics_reference.json"
    if not path.is_file():
        pytest.skip(f"reference data not found at {path}")
    return json.loads(path.read_text())["robots"]


def _rot_angle(r1, r2):
    """Angle [rad] of the rotation between two rotation matrices (robust near 0)."""
    d = r1.T @ r2
    s = np.linalg.norm([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]]) / 2
    return float(np.arctan2(s, (np.trace(d) - 1) / 2))


# ------------------------------------------------------------------------------------ kinematics vs reference


@pytest.mark.parametrize("name, ref_key", [("iiwa14", "iiwa14"), ("panda", "panda_nohand"), ("panda_hand", "panda_nohand")])
def test_flange_kinematics_match_reference(reference, name, ref_key):
    robot = load(name, scene=None)
    m, d = robot.model, mujoco.MjData(robot.model)
    arm = robot.arms[0]
    assert arm.site == "flange"
    samples = reference[ref_key]["samples"]
    assert len(samples) == 50
    worst_p = worst_r = worst_j = 0.0
    for s in samples:
        d.qpos[arm.qpos_adr] = s["qpos"][:7]
        mujoco.mj_forward(m, d)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, arm.site_id)
        jac = np.vstack([jp, jr])[:, arm.dof_adr]
        worst_p = max(worst_p, np.abs(d.site_xpos[arm.site_id] - s["ee"]["pos"]).max())
        worst_r = max(worst_r, _rot_angle(d.site_xmat[arm.site_id].reshape(3, 3), np.array(s["ee"]["rot"])))
        worst_j = max(worst_j, np.abs(jac - np.array(s["ee"]["jac"])[:, :7]).max())
        # the measurement (root frame = world here) agrees too
        meas = measure_mujoco(m, d, arm)
        np.testing.assert_allclose(meas.position, s["ee"]["pos"], atol=1e-6)
        np.testing.assert_allclose(meas.jacobian, np.array(s["ee"]["jac"])[:, :7], atol=1e-6)
    assert worst_p < 1e-6 and worst_r < 1e-6 and worst_j < 1e-6, (worst_p, worst_r, worst_j)


def test_panda_hand_frame_matches_reference(reference):
    robot = load("panda_hand", scene=None)
    m, d = robot.model, mujoco.MjData(robot.model)
    hand = m.body("hand").id
    for s in reference["panda_hand"]["samples"]:
        d.qpos[:] = s["qpos"][:7]  # the reference's two finger slides have no counterpart (rigid hand)
        mujoco.mj_forward(m, d)
        jp, jr = np.zeros((3, 7)), np.zeros((3, 7))
        mujoco.mj_jacBody(m, d, jp, jr, hand)
        np.testing.assert_allclose(d.xpos[hand], s["ee"]["pos"], atol=1e-6)
        assert _rot_angle(d.xmat[hand].reshape(3, 3), np.array(s["ee"]["rot"])) < 1e-6
        np.testing.assert_allclose(np.vstack([jp, jr]), np.array(s["ee"]["jac"])[:, :7], atol=1e-6)
    # tcp site: 0.1034 m along the hand z axis
    d.qpos[:] = robot.q_home
    mujoco.mj_forward(m, d)
    tcp = m.site("tcp").id
    np.testing.assert_allclose(d.site_xpos[tcp], d.xpos[hand] + 0.1034 * d.xmat[hand].reshape(3, 3)[:, 2], atol=1e-12)
    assert load("panda_hand", None, site="tcp").site == "tcp"
    assert m.body_subtreemass[hand] == pytest.approx(0.73 + 2 * 0.015)


@pytest.mark.parametrize("name, ref_key", [("iiwa14", "iiwa14"), ("panda", "panda_nohand")])
def test_inertias_match_reference(reference, name, ref_key):
    """Masses/CoMs/inertias are the published ones: M (up to our armature) and qfrc_bias agree."""
    robot = load(name, scene=None)
    m, d = robot.model, mujoco.MjData(robot.model)
    ref = reference[ref_key]
    arm_diff = np.diag(m.dof_armature - np.array(ref["dof_armature"]))
    for s in ref["samples"][:20]:
        d.qpos[:], d.qvel[:] = s["qpos"], 0.0
        mujoco.mj_forward(m, d)
        full = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, full)
        np.testing.assert_allclose(full - arm_diff, s["M"], atol=1e-9)
        np.testing.assert_allclose(d.qfrc_bias, s["qfrc_bias_zero_vel"], atol=1e-8)
        d.qvel[:] = s["qvel_random"]
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(d.qfrc_bias, s["qfrc_bias_random_vel"], atol=1e-8)


# ---------------------------------------------------------------------------------------- limits, actuators


@pytest.mark.parametrize("name", ROBOTS)
def test_limits_and_motor_actuators(name):
    robot = load(name, scene=None)
    m, arm, lim = robot.model, robot.arms[0], LIMITS[name]
    assert robot.n_joints == arm.n_joints == 7 and m.nq == m.nv == m.nu == 7
    np.testing.assert_allclose(robot.q_min, lim["q_min"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(robot.q_max, lim["q_max"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.jnt_range[:, 0], lim["q_min"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.jnt_range[:, 1], lim["q_max"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(robot.dq_max, lim["dq_max"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(robot.tau_max, lim["tau_max"])
    np.testing.assert_array_equal(arm.actuator_ids, np.arange(7))
    # plain torque motors: gain 1 (gear 1), no bias, no dynamics, ctrlrange = +- torque limit
    assert np.all(m.actuator_trntype == mujoco.mjtTrn.mjTRN_JOINT)
    np.testing.assert_array_equal(m.actuator_trnid[:, 0], np.arange(7))
    assert np.all(m.actuator_dyntype == mujoco.mjtDyn.mjDYN_NONE)
    assert np.all(m.actuator_gaintype == mujoco.mjtGain.mjGAIN_FIXED)
    assert np.all(m.actuator_biastype == mujoco.mjtBias.mjBIAS_NONE)
    np.testing.assert_array_equal(m.actuator_gainprm[:, 0], 1.0)
    np.testing.assert_array_equal(m.actuator_gear[:, 0], 1.0)
    np.testing.assert_array_equal(m.actuator_gear[:, 1:], 0.0)
    assert np.all(m.actuator_ctrllimited == 1)
    np.testing.assert_array_equal(m.actuator_ctrlrange, np.stack([-lim["tau_max"], lim["tau_max"]], 1))
    # realistic joint dynamics: armature, damping and friction on every joint
    assert np.all(m.dof_armature >= 0.05) and np.all(m.dof_damping > 0) and np.all(m.dof_frictionloss > 0)
    # only primitive collision geometry
    primitives = {int(t) for t in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_BOX)}
    assert {int(t) for t in m.geom_type} <= primitives


@pytest.mark.parametrize("name", ROBOTS)
def test_home_pose_is_well_conditioned(name):
    robot = load(name, scene=None)
    m, d, arm = robot.model, robot.make_data(), robot.arms[0]
    np.testing.assert_array_equal(d.qpos[arm.qpos_adr], robot.q_home)
    margin = np.minimum(robot.q_home - robot.q_min, robot.q_max - robot.q_home)
    assert margin.min() > 0.3, margin
    jac = measure_mujoco(m, d, arm).jacobian
    assert np.linalg.svd(jac, compute_uv=False).min() > 0.1
    # flange above the base, pointing down
    pos = d.site_xpos[arm.site_id]
    assert pos[2] > 0.3 and pos[0] > 0.25
    assert d.site_xmat[arm.site_id].reshape(3, 3)[2, 2] < -0.99


# ------------------------------------------------------------------------------------------------ scenes


@pytest.mark.parametrize("scene", SCENES)
@pytest.mark.parametrize("name", ROBOTS)
def test_scenes_load_without_contacts_at_home(name, scene):
    robot = load(name, scene)
    m = robot.model
    assert isinstance(robot, Robot) and robot.scene == scene and robot.name == name
    assert m.opt.timestep == 0.001 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    d = robot.make_data()
    assert d.ncon == 0
    for arm in robot.arms:
        assert isinstance(arm, Arm)
        np.testing.assert_array_equal(d.qpos[arm.qpos_adr], arm.q_home)
        assert m.body_parentid[arm.base_body_id] == 0  # the base is a world child
    if scene in ("floor", "table", "pair"):
        assert m.geom("floor").type == mujoco.mjtGeom.mjGEOM_PLANE


@pytest.mark.parametrize("name", ROBOTS)
def test_table_scene(name):
    robot = load(name, "table")
    m, d, info = robot.model, robot.make_data(), robot.scene_info
    g = m.geom("table")
    top = info["table_top_z"]
    assert g.pos[2] + g.size[2] == pytest.approx(top)
    np.testing.assert_allclose(g.pos, info["table_center"])
    np.testing.assert_allclose(g.size, info["table_half_size"])
    assert g.friction[0] == pytest.approx(0.5)
    np.testing.assert_allclose(d.site_xpos[m.site("table_top").id], [g.pos[0], 0, top])
    # in front of the arm, below the home flange, and its centre within reach of the flange
    flange = d.site_xpos[robot.site_id]
    assert g.pos[0] - g.size[0] > 0.15 and flange[2] - top > 0.15
    shoulder = d.xpos[robot.arms[0].base_body_id] + [0, 0, 0.34]
    assert np.linalg.norm(np.array([g.pos[0], 0, top]) - shoulder) < 0.7
    # the table touches the arm's distal links: drive the flange into it and see contacts
    arm = robot.arms[0]
    hits = 0
    for q6_offset in np.linspace(0, 1.0, 6):
        d.qpos[arm.qpos_adr] = robot.q_home + np.array([0, 1.2, 0, 0.0, 0, q6_offset, 0])
        mujoco.mj_forward(m, d)
        hits += sum(m.geom_bodyid[c.geom1] == 0 or m.geom_bodyid[c.geom2] == 0 for c in d.contact[: d.ncon])
    assert hits > 0


@pytest.mark.parametrize("name", ROBOTS)
def test_pair_scene(name):
    robot = load(name, "pair")
    m, d = robot.model, robot.make_data()
    left, right = robot.arms
    assert (left.name, right.name) == ("left", "right")
    assert left.site == "left/flange" and right.site == "right/flange"
    assert left.site_id != right.site_id and left.base_body_id != right.base_body_id
    assert set(left.qpos_adr).isdisjoint(right.qpos_adr) and set(left.dof_adr).isdisjoint(right.dof_adr)
    assert set(left.actuator_ids).isdisjoint(right.actuator_ids) and -1 not in set(left.actuator_ids)
    assert all(j.startswith("left/") for j in left.joint_names) and all(j.startswith("right/") for j in right.joint_names)
    assert m.nu == 14 and m.nq == 14
    np.testing.assert_allclose(d.xpos[left.base_body_id], [0, 0.5, 0])
    np.testing.assert_allclose(d.xpos[right.base_body_id], [0, -0.5, 0])
    assert abs(d.xquat[right.base_body_id][0]) < 0.99  # rotated base
    np.testing.assert_allclose(right.tau_max, LIMITS[name]["tau_max"])
    np.testing.assert_allclose(right.dq_max, LIMITS[name]["dq_max"])
    # both arms in the same relative pose at home
    ml, mr = measure_mujoco(m, d, left), measure_mujoco(m, d, right)
    np.testing.assert_allclose(ml.position, mr.position, atol=1e-12)
    np.testing.assert_allclose(ml.jacobian, mr.jacobian, atol=1e-12)
    # inter-arm collisions only between distal links
    def can_collide(g1, g2):
        return bool(m.geom_contype[g1] & m.geom_conaffinity[g2] or m.geom_contype[g2] & m.geom_conaffinity[g1])
    lg = [g for g in range(m.ngeom) if m.geom(g).name.startswith("left/")]
    rg = [g for g in range(m.ngeom) if m.geom(g).name.startswith("right/")]
    pairs = [(a, b) for a in lg for b in rg if can_collide(a, b)]
    assert 0 < len(pairs) < len(lg) * len(rg) / 3
    assert any(can_collide(a, b) for a in lg for b in lg if a != b)  # self-collision still on
    assert any(can_collide(a, b) for a in rg for b in rg if a != b)


def test_timestep_option():
    assert load("panda", "floor", timestep=0.002).model.opt.timestep == 0.002
    assert load("iiwa14", "pair", timestep=0.0005).model.opt.timestep == 0.0005


# ------------------------------------------------------------------------------------------------ user models

TWO_LINK = """
<mujoco model="two_link">
  <compiler angle="radian"/>
  <worldbody>
    <body name="pedestal" pos="0 0 0.5">
      <geom type="box" size="0.1 0.1 0.1"/>
      <body name="l1" pos="0 0 0.1">
        <joint name="j1" axis="0 0 1" range="-1 1"/>
        <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.03"/>
        <body name="l2" pos="0.5 0 0">
          <joint name="j2" axis="0 1 0"/>
          <joint name="slide" type="slide" axis="1 0 0" range="0 0.1"/>
          <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.03"/>
          <site name="tip" pos="0.4 0 0"/>
        </body>
      </body>
    </body>
    <body name="other"><joint name="free" type="free"/><geom size="0.05"/></body>
  </worldbody>
  <actuator><motor joint="j1" ctrllimited="true" ctrlrange="-5 5" gear="2"/><motor joint="slide" forcelimited="true" forcerange="-3 3"/></actuator>
  <custom><numeric name="dq_max" data="1 2 3"/></custom>
</mujoco>
"""


def test_load_mjcf_user_model(tmp_path):
    robot = load_mjcf(TWO_LINK, "tip")
    assert robot.name == "two_link" and robot.scene is None
    assert robot.joint_names == ("j1", "j2", "slide") and robot.base_body == "pedestal"
    np.testing.assert_array_equal(robot.arms[0].actuator_ids, [0, -1, 1])
    np.testing.assert_array_equal(robot.tau_max, [10.0, np.inf, 3.0])
    np.testing.assert_array_equal(robot.dq_max, [1, 2, 3])
    np.testing.assert_array_equal(robot.q_min, [-1, -np.inf, 0])
    d = robot.make_data()
    meas = measure_mujoco(robot.model, d, robot.arms[0])
    np.testing.assert_allclose(meas.position, [0.9, 0, 0.1], atol=1e-12)  # root frame = pedestal
    np.testing.assert_allclose(meas.jacobian[:, 2], [1, 0, 0, 0, 0, 0], atol=1e-12)  # slide column
    # explicit joints/base, and a file path
    r2 = load_mjcf(TWO_LINK, "tip", base_body="l1", joint_names=["j2"])
    assert r2.joint_names == ("j2",) and r2.base_body == "l1" and np.isinf(r2.dq_max).all()
    f = tmp_path / "arm.xml"
    f.write_text(TWO_LINK)
    assert load_mjcf(str(f), "tip").joint_names == ("j1", "j2", "slide")
    # the embedded files load the same way
    r3 = load_mjcf(str(ASSETS / "iiwa14.xml"), "flange")
    ref = load("iiwa14", None)
    assert r3.joint_names == ref.joint_names and r3.base_body == "base"
    np.testing.assert_array_equal(r3.dq_max, ref.dq_max)
    np.testing.assert_array_equal(r3.q_home, ref.q_home)


def test_bad_names_raise():
    with pytest.raises(ValueError, match=r"unknown robot 'ur5'.*panda, panda_hand, iiwa14"):
        load("ur5")
    with pytest.raises(ValueError, match=r"unknown scene 'kitchen'.*'table'"):
        load("panda", "kitchen")
    with pytest.raises(ValueError, match=r"unknown site 'nope'.*flange"):
        load("panda", None, site="nope")
    with pytest.raises(ValueError, match=r"unknown site 'nope'.*tip"):
        load_mjcf(TWO_LINK, "nope")
    with pytest.raises(ValueError, match=r"unknown body 'nope'.*pedestal"):
        load_mjcf(TWO_LINK, "tip", base_body="nope")
    with pytest.raises(ValueError, match=r"unknown joint 'nope'.*j1"):
        load_mjcf(TWO_LINK, "tip", joint_names=["j1", "nope"])
    with pytest.raises(ValueError, match=r"not a hinge or slide"):
        load_mjcf(TWO_LINK, "tip", joint_names=["free"])
    with pytest.raises(ValueError, match=r"not an ancestor"):
        load_mjcf(TWO_LINK, "tip", base_body="other")
    with pytest.raises(ValueError, match=r"not found"):
        load_mjcf("/nonexistent/arm.xml", "tip")
    with pytest.raises(ValueError, match=r"timestep"):
        load("panda", timestep=0.0)


# -------------------------------------------------------------------------------------------------- stability

K = np.array([500.0] * 3 + [50.0] * 3)
D = 2 * np.sqrt(K)  # unit damping factor


def _rotvec_error(q, q_ref):
    """Rotation vector of R R_ref^T from (w, x, y, z) quaternions."""
    e = np.empty(4)
    mujoco.mju_mulQuat(e, q, q_ref * np.array([1, -1, -1, -1.0]))
    e = e if e[0] >= 0 else -e
    n = np.linalg.norm(e[1:])
    return np.zeros(3) if n < 1e-12 else 2 * np.arctan2(n, e[0]) * e[1:] / n


def _impedance_sim(robot, seed, seconds=3.0, armature=None):
    """C-engine sim of tau = J^T(-K e - D J dq) + qfrc_bias from 5 cm / 0.1 rad off the target."""
    m = robot.model
    if armature is not None:
        m.dof_armature[:] = armature
    d, arm = robot.make_data(), robot.arms[0]
    rng = np.random.default_rng(seed)
    start = measure_mujoco(m, d, arm)
    u, w = rng.normal(size=3), rng.normal(size=3)
    p_ref = start.position + 0.05 * u / np.linalg.norm(u)
    dq = np.empty(4)
    mujoco.mju_axisAngle2Quat(dq, w / np.linalg.norm(w), 0.1)
    q_ref = np.empty(4)
    mujoco.mju_mulQuat(q_ref, dq, start.orientation)
    vmax = 0.0
    for _ in range(int(round(seconds / m.opt.timestep))):
        meas = measure_mujoco(m, d, arm)
        e = np.r_[meas.position - p_ref, _rotvec_error(meas.orientation, q_ref)]
        d.ctrl[arm.actuator_ids] = meas.jacobian.T @ (-K * e - D * (meas.jacobian @ meas.dq)) + meas.bias
        mujoco.mj_step(m, d)
        vmax = max(vmax, float(np.abs(d.qvel).max()))
        if not np.isfinite(vmax) or vmax > 20:
            break
    mujoco.mj_forward(m, d)
    meas = measure_mujoco(m, d, arm)
    return (np.linalg.norm(meas.position - p_ref), np.linalg.norm(_rotvec_error(meas.orientation, q_ref)), vmax)


@pytest.mark.parametrize("name", ROBOTS)
def test_impedance_law_is_stable_at_1khz(name):
    for seed in (0, 1):
        pos_err, rot_err, vmax = _impedance_sim(load(name, "floor"), seed)
        assert np.isfinite(vmax) and vmax < 2.0, vmax
        assert pos_err < 1e-3, pos_err
        assert rot_err < 5e-3, rot_err


def test_stability_check_detects_missing_armature():
    """The same check fails for the Menagerie-like iiwa without reflected inertia (the test can fail)."""
    pos_err, rot_err, vmax = _impedance_sim(load("iiwa14", "floor"), 0, seconds=0.5, armature=0.0)
    assert vmax > 2.0 or pos_err > 1e-3
