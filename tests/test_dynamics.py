"""impedax.dynamics through SerialChain (mass matrix, bias, gravity, inverse dynamics) against MuJoCo and
Pinocchio on the same URDFs, finite differences, and the URDF reader's robustness (impedax.urdf)."""

import jax

jax.config.update("jax_enable_x64", True)

from functools import lru_cache  # noqa: E402
from pathlib import Path  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import impedax as ix  # noqa: E402
from impedax.kinematics import from_urdf  # noqa: E402
from impedax.urdf import URDFError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "impedax" / "robots" / "assets"
DATA = Path(__file__).resolve().parent / "data"
JUNK = DATA / "junk_arm.urdf"  # third-party style: transmission/gazebo junk, P/continuous/fixed, gripper off-chain

# id -> (urdf, end_link, base_link)
CASES = {
    "panda": (ASSETS / "panda.urdf", "panda_flange", None),
    "iiwa14": (ASSETS / "iiwa14.urdf", "iiwa_link_ee", None),
    "ur5": (DATA / "ur5.urdf", "ee_link", None),
    "prismatic_chain": (DATA / "prismatic_chain.urdf", "tool", None),
    "junk_arm": (JUNK, "tool", None),
    "junk_arm_from_base": (JUNK, "tool", "base"),  # rotated mount: gravity not along the base's -z
    "junk_arm_from_l1": (JUNK, "l6", "l1"),  # a joint above the base (at zero), the tool lumped into l6
    "branched_hand_left_tip": (DATA / "branched_hand.urdf", "left_tip", None),  # the right finger lumped
    "junk_arm_prc": (JUNK, "l5", "l2"),  # prismatic, continuous, revolute: small, cheap to compile
}
MUJOCO_CASES = ["panda", "iiwa14", "ur5", "junk_arm"]
PINOCCHIO_CASES = ["junk_arm", "junk_arm_from_base", "junk_arm_from_l1", "prismatic_chain", "branched_hand_left_tip"]
K = 4  # configurations per case
RTOL = 1e-8


@lru_cache(maxsize=None)
def chain_of(case):
    path, end, base = CASES[case]
    return from_urdf(path, end, base)


def samples(chain, k=K, seed=0):
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(chain.q_min), chain.q_min, -np.pi)
    hi = np.where(np.isfinite(chain.q_max), chain.q_max, np.pi)
    n = chain.n_joints
    return rng.uniform(lo, hi, (k, n)), rng.normal(size=(k, n)) * 1.5, rng.normal(size=(k, n)) * 3.0


@lru_cache(maxsize=None)
def impedax_values(case):
    """(q, dq, ddq, M, bias, gravity, inverse dynamics) on K samples, eager and batched (no compilation)."""
    chain = chain_of(case)
    q, dq, ddq = samples(chain)
    out = (chain.mass_matrix(q), chain.bias(q, dq), chain.gravity(q), chain.inverse_dynamics(q, dq, ddq))
    return (q, dq, ddq) + tuple(np.asarray(x) for x in out)


def assert_rel(x, ref, rtol=RTOL, what=""):
    x, ref = np.asarray(x), np.asarray(ref)
    assert x.shape == ref.shape, (what, x.shape, ref.shape)
    err = np.abs(x - ref).max() / max(np.abs(ref).max(), 1e-300)
    assert err <= rtol, f"{what}: relative error {err:.3g} > {rtol:g}"


# ------------------------------------------------------------------------------------------------------------
# MuJoCo on the same URDF (armature, joint damping and friction loss zeroed)
# ------------------------------------------------------------------------------------------------------------


def mujoco_model(path):
    import mujoco

    text = Path(path).read_text()
    i = text.index(">", text.index("<robot")) + 1
    ext = ('<mujoco><compiler discardvisual="true" fusestatic="false" inertiafromgeom="false" '
           'balanceinertia="false"/></mujoco>')
    m = mujoco.MjModel.from_xml_string(text[:i] + ext + text[i:])
    m.dof_armature[:] = 0.0  # URDF has no armature; MuJoCo adds none by default, made explicit here
    m.dof_damping[:] = 0.0
    m.dof_frictionloss[:] = 0.0
    return m


@pytest.mark.parametrize("case", MUJOCO_CASES)
def test_matches_mujoco(case):
    """mj_fullM, qfrc_bias (at dq and at dq = 0) and mj_inverse; other dofs (fingers) at zero."""
    import mujoco

    chain = chain_of(case)
    q, dq, ddq, mass, bias, grav, tau = impedax_values(case)
    m = mujoco_model(CASES[case][0])
    d = mujoco.MjData(m)
    qadr = [m.joint(nm).qposadr[0] for nm in chain.joint_names]
    vadr = [m.joint(nm).dofadr[0] for nm in chain.joint_names]
    full = np.zeros((m.nv, m.nv))
    for k in range(K):
        d.qpos[:], d.qvel[:], d.qacc[:] = 0.0, 0.0, 0.0
        d.qpos[qadr] = q[k]
        mujoco.mj_forward(m, d)
        assert_rel(grav[k], d.qfrc_bias[vadr], what="gravity")
        d.qvel[vadr] = dq[k]
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, full)
        assert_rel(mass[k], full[np.ix_(vadr, vadr)], what="mass matrix")
        assert_rel(bias[k], d.qfrc_bias[vadr], what="bias")
        d.qacc[:] = 0.0  # mj_forward filled it (the fingers too)
        d.qacc[vadr] = ddq[k]
        mujoco.mj_inverse(m, d)
        assert_rel(tau[k], d.qfrc_inverse[vadr], what="inverse dynamics")
    np.testing.assert_allclose(mass, np.swapaxes(mass, -1, -2), rtol=0, atol=1e-14)
    assert np.linalg.eigvalsh(mass).min() > 0.0


# ------------------------------------------------------------------------------------------------------------
# Pinocchio on the same URDF (continuous joints are (cos, sin) there; other dofs at the neutral configuration)
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", PINOCCHIO_CASES)
def test_matches_pinocchio(case):
    import pinocchio as pin

    chain = chain_of(case)
    q, dq, ddq, mass, bias, grav, tau = impedax_values(case)
    model = pin.buildModelFromXML(Path(CASES[case][0]).read_text())
    data = model.createData()
    np.testing.assert_allclose(model.gravity.linear, [0, 0, -9.81])
    for k in range(K):
        cfg, v, a, vidx = pin.neutral(model), np.zeros(model.nv), np.zeros(model.nv), []
        for i, nm in enumerate(chain.joint_names):
            jid = model.getJointId(nm)
            iq, iv = model.idx_qs[jid], model.idx_vs[jid]
            if model.nqs[jid] == 2:  # continuous: (cos q, sin q)
                cfg[iq:iq + 2] = np.cos(q[k, i]), np.sin(q[k, i])
            else:
                cfg[iq] = q[k, i]
            v[iv], a[iv] = dq[k, i], ddq[k, i]
            vidx.append(iv)
        full = pin.crba(model, data, cfg).copy()
        full = np.triu(full) + np.triu(full, 1).T  # crba fills the upper triangle
        assert_rel(mass[k], full[np.ix_(vidx, vidx)], what="mass matrix")
        assert_rel(bias[k], pin.nonLinearEffects(model, data, cfg, v)[vidx], what="bias")
        assert_rel(grav[k], pin.computeGeneralizedGravity(model, data, cfg)[vidx], what="gravity")
        assert_rel(tau[k], pin.rnea(model, data, cfg, v, a)[vidx], what="inverse dynamics")


# ------------------------------------------------------------------------------------------------------------
# derivatives, transformations, measure
# ------------------------------------------------------------------------------------------------------------


def test_bias_gradients_match_finite_differences():
    """d bias / d q and d bias / d dq (jacfwd) vs central differences, on a prismatic-continuous-revolute chain
    with oblique axes and lumped links; grad of a scalar of the mass matrix vs finite differences."""
    chain = chain_of("junk_arm_prc")
    q, dq, _ = (x[0] for x in samples(chain, 1, seed=5))
    n, h = chain.n_joints, 1e-6
    jq, jdq = jax.jit(jax.jacfwd(chain.bias, argnums=(0, 1)))(q, dq)
    eye = h * np.eye(n)
    fd_q = (chain.bias(q + eye, dq) - chain.bias(q - eye, dq)).T / (2 * h)  # batched over the n steps
    fd_dq = (chain.bias(q, dq + eye) - chain.bias(q, dq - eye)).T / (2 * h)
    assert np.abs(jq).max() > 1.0 and np.abs(jdq).max() > 0.01  # not trivially zero
    assert_rel(jq, fd_q, 1e-7, "d bias / d q")
    assert_rel(jdq, fd_dq, 1e-7, "d bias / d dq")
    w = np.random.default_rng(6).normal(size=(n, n))
    g = jax.grad(lambda q: jnp.sum(w * chain.mass_matrix(q)))(q)
    fd = np.einsum("ij,kij->k", w, chain.mass_matrix(q + eye) - chain.mass_matrix(q - eye)) / (2 * h)
    assert_rel(g, fd, 1e-7, "grad of a scalar of M")


def test_jit_vmap_traced_chain_and_measure():
    chain = chain_of("junk_arm_prc")
    q, dq, ddq = samples(chain, 3, seed=7)
    ref_m, ref_b = chain.mass_matrix(q), chain.bias(q, dq)
    meas = jax.jit(jax.vmap(chain.measure))(q, dq)  # closed over
    np.testing.assert_allclose(meas.mass_matrix, ref_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(meas.bias, ref_b, rtol=0, atol=1e-12)
    traced = jax.jit(lambda c, q, dq, ddq: (c.mass_matrix(q), c.inverse_dynamics(q, dq, ddq)))(chain, q, dq, ddq)
    np.testing.assert_allclose(traced[0], ref_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(traced[1], np.einsum("kij,kj->ki", ref_m, ddq) + ref_b, rtol=0, atol=1e-10)
    nested = chain.bias(q[None].repeat(2, 0), dq[None].repeat(2, 0))
    assert nested.shape == (2, 3, 3)
    np.testing.assert_allclose(nested[1], ref_b, rtol=0, atol=1e-12)
    assert chain.mass_matrix(q[0]).shape == (3, 3) and chain.gravity(q[0]).shape == (3,)


def test_gravity_vector_settable():
    chain = chain_of("junk_arm_from_base")
    q, dq, _ = samples(chain, 2, seed=8)
    np.testing.assert_allclose(np.linalg.norm(chain.gravity_vector), 9.81, rtol=1e-14)
    assert abs(chain.gravity_vector[2]) < 9.81 - 0.1  # the rotated mount tilts it
    free = chain.with_gravity([0.0, 0.0, 0.0])
    np.testing.assert_allclose(free.gravity(q), 0.0, atol=1e-15)
    np.testing.assert_allclose(free.bias(q, dq) + chain.gravity(q), chain.bias(q, dq), rtol=0, atol=1e-12)
    np.testing.assert_allclose(chain.with_gravity(2 * chain.gravity_vector).gravity(q), 2 * chain.gravity(q),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(chain.bias(q, np.zeros_like(dq)), chain.gravity(q), rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="3-vector"):
        chain.with_gravity([0.0, -9.81])


# ------------------------------------------------------------------------------------------------------------
# the URDF reader: junk skipped, what matters checked
# ------------------------------------------------------------------------------------------------------------


def test_junk_urdf_parses_and_exposes_joint_dynamics():
    chain = chain_of("junk_arm")
    assert chain.joint_names == ("j1", "j2", "j3", "j4", "j5", "j6")
    assert chain.joint_types == ("revolute", "revolute", "prismatic", "revolute", "revolute", "revolute")
    assert chain.has_inertials and chain.base_link == "world"
    np.testing.assert_allclose(chain.damping, [0.5, 0.4, 20.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(chain.friction, [0.2, 0.0, 3.0, 0.0, 0.0, 0.0])
    assert np.isinf(chain.q_min[3]) and chain.tau_max[3] == 20.0  # continuous
    # body masses: camera lumped into l3's body, tool + both fingers (off the chain) into l6's
    np.testing.assert_allclose(chain.mass, [2.3, 3.1, 1.4 + 0.3, 1.1, 0.8, 0.3 + 0.6 + 0.05 + 0.05], rtol=1e-14)
    # the mimic follower as an end link: an independent joint of the chain
    assert from_urdf(JUNK, "finger_right").joint_names[-1] == "finger_right_joint"


def _arm(joint_body="", link_body=""):
    return ("<robot name='r'><link name='a'/>"
            f"<link name='b'><inertial><mass value='1'/>{link_body or DEFAULT_INERTIA}</inertial></link>"
            f"<joint name='j' type='revolute'><parent link='a'/><child link='b'/>{joint_body}"
            "<limit lower='-1' upper='1' effort='1' velocity='1'/></joint></robot>")


DEFAULT_INERTIA = "<inertia ixx='1' ixy='0' ixz='0' iyy='1' iyz='0' izz='1'/>"


@pytest.mark.parametrize("joint_body,link_body,match", [
    ("<origin xyz='1 2'/>", "", r"joint 'j'.*<origin xyz='1 2'>.*3 finite"),
    ("<origin rpy='0 0 pi'/>", "", r"joint 'j'.*<origin rpy='0 0 pi'>"),
    ("<axis xyz='a b c'/>", "", r"joint 'j'.*<axis xyz='a b c'>"),
    ("<axis/>", "", r"joint 'j'.*<axis> needs the attribute 'xyz'"),
    ("<dynamics damping='high'/>", "", r"joint 'j'.*<dynamics damping='high'>"),
    ("", "<inertia ixx='1' ixy='0' ixz='0' iyy='1' iyz='0'/>", r"link 'b' <inertial>.*'izz'"),
    ("", "<inertia ixx='heavy' ixy='0' ixz='0' iyy='1' iyz='0' izz='1'/>", r"link 'b' <inertial>.*ixx='heavy'"),
])
def test_malformed_critical_elements_are_clear_errors(joint_body, link_body, match):
    assert from_urdf(_arm(), "b").n_joints == 1  # the template itself is fine
    with pytest.raises(URDFError, match=match):
        from_urdf(_arm(joint_body, link_body), "b")


def test_malformed_limit_mass_and_structure():
    bad_limit = _arm().replace("effort='1'", "effort='lots'")
    with pytest.raises(URDFError, match=r"joint 'j'.*<limit effort='lots'>"):
        from_urdf(bad_limit, "b")
    with pytest.raises(URDFError, match=r"joint 'j'.*<limit> needs the attribute 'velocity'"):
        from_urdf(_arm().replace(" velocity='1'", ""), "b")
    with pytest.raises(URDFError, match=r"link 'b' <inertial>.*the mass must be >= 0"):
        from_urdf(_arm().replace("<mass value='1'/>", "<mass value='-2'/>"), "b")
    with pytest.raises(URDFError, match=r"link 'b' <inertial>.*<mass value="):
        from_urdf(_arm().replace("<mass value='1'/>", ""), "b")
    with pytest.raises(URDFError, match=r"joint 'j'.*<parent link=...>"):
        from_urdf(_arm().replace("<parent link='a'/>", ""), "b")
    with pytest.raises(URDFError, match=r"link 'b'.*defined twice"):
        from_urdf(_arm().replace("<link name='a'/>", "<link name='a'/><link name='b'/>"), "b")
    # junk where it does not matter: skipped unread
    junk = _arm("<calibration rising='soon'/><safety_controller k_velocity='x'/>").replace(
        "</robot>", "<transmission name='t'><mechanicalReduction>reduction</mechanicalReduction></transmission>"
                    "<gazebo reference='b'><mu1>slippery</mu1></gazebo><link_extras weight='?'/></robot>")
    junk = junk.replace("<inertial>", "<visual><origin xyz='bad'/><geometry><box size='?'/></geometry></visual>"
                                      "<inertial>")
    assert from_urdf(junk, "b").has_inertials
    assert from_urdf(_arm().replace("<robot name='r'>", "<robot name='r' xmlns='http://example.org/urdf'>"),
                     "b").has_inertials


def test_chain_without_inertials():
    urdf = ("<robot name='r'><link name='a'/><link name='b'/><joint name='j' type='continuous'>"
            "<parent link='a'/><child link='b'/><axis xyz='0 0 1'/></joint></robot>")
    chain = from_urdf(urdf, "b")
    assert not chain.has_inertials
    m = chain.measure(jnp.zeros(1), jnp.zeros(1))
    assert m.mass_matrix is None and m.bias is None and m.jacobian.shape == (6, 1)
    for f in (lambda: chain.mass_matrix(jnp.zeros(1)), lambda: chain.bias(jnp.zeros(1), jnp.zeros(1)),
              lambda: chain.measure(jnp.zeros(1), jnp.zeros(1), dynamics=True)):
        with pytest.raises(ValueError, match="has no inertials"):
            f()
    from impedax.realtime import RealtimeController

    cfg = ix.ControllerConfig(n_joints=1, nullspace="dynamic")
    cmd = ix.Command.create(np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(1))
    with pytest.raises(ValueError, match="has_inertials"):
        RealtimeController.from_chain(chain, cfg, cmd)


def test_massless_tip_warns():
    tip = ("<robot name='r'><link name='a'/><link name='b'><inertial><mass value='1'/>" + DEFAULT_INERTIA +
           "</inertial></link><link name='c'/><joint name='j1' type='revolute'><parent link='a'/><child link='b'/>"
           "<axis xyz='0 0 1'/></joint><joint name='j2' type='revolute'><parent link='b'/><child link='c'/>"
           "<axis xyz='0 1 0'/></joint></robot>")
    with pytest.warns(RuntimeWarning, match="after joint 'j2'.*singular"):
        chain = from_urdf(tip, "c")
    assert chain.has_inertials and np.linalg.matrix_rank(np.asarray(chain.mass_matrix(np.zeros(2)))) == 1


# ------------------------------------------------------------------------------------------------------------
# the 1 kHz path: RealtimeController.from_chain with the dynamic nullspace and gravity compensation
# ------------------------------------------------------------------------------------------------------------


def test_realtime_from_chain_dynamic_nullspace_and_bias():
    from impedax.realtime import RealtimeController

    chain = chain_of("ur5")
    config = ix.ControllerConfig(n_joints=6, nullspace="dynamic", compensate_bias=True)
    rng = np.random.default_rng(9)
    q0 = rng.uniform(-1, 1, 6)
    m0 = chain.measure(q0, np.zeros(6))
    cmd = ix.Command.create(np.asarray(m0.position) + [0.05, 0.0, -0.02], m0.orientation, q0,
                            nullspace_stiffness=10.0)
    rc = RealtimeController.from_chain(chain, config, cmd)
    step = jax.jit(ix.step, static_argnums=0)
    state = ix.init(config, cmd)
    for _ in range(3):
        q, dq = q0 + 0.1 * rng.normal(size=6), rng.normal(size=6)
        tau_ref, state, info = step(config, state, chain.measure(q, dq), cmd)
        np.testing.assert_allclose(rc.step_joints(q, dq), np.asarray(tau_ref), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(info.tau_bias, chain.bias(q, dq), rtol=0, atol=1e-12)  # gravity compensated
    assert np.abs(np.asarray(info.tau_bias)).max() > 1.0
