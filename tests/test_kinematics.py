"""impedax.kinematics: URDF serial chains in pure JAX, against pytorch-kinematics, MuJoCo and the Menagerie
reference data."""

import jax

jax.config.update("jax_enable_x64", True)

import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from functools import lru_cache  # noqa: E402
from pathlib import Path  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from impedax.kinematics import SerialChain, _matrix_to_quat, from_urdf  # noqa: E402
from impedax.types import Measurement  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "impedax" / "robots" / "assets"
DATA = Path(__file__).resolve().parent / "data"
REFERENCE = Path(__file__).resolve().parent / "data" / "reference_models"  # vendored: tests/data/reference_models/README.md

# id -> (urdf, end_link, base_link)
CASES = {
    "ur5": (DATA / "ur5.urdf", "ee_link", None),  # 6 DoF, y-axis joints, root "world" with an offset
    "ur5_from_base_link": (DATA / "ur5.urdf", "ee_link", "base_link"),
    "panda": (ASSETS / "panda.urdf", "panda_flange", None),
    "iiwa14": (ASSETS / "iiwa14.urdf", "iiwa_link_ee", None),
    "prismatic_fixed_tool": (DATA / "prismatic_chain.urdf", "tool", None),
    "branched_left_tip": (DATA / "branched_hand.urdf", "left_tip", None),
    "branched_right_tip_from_link2": (DATA / "branched_hand.urdf", "right_tip", "link2"),
}
IDS = list(CASES)


@lru_cache(maxsize=None)
def chain_of(case, dtype=None):
    path, end, base = CASES[case]
    return from_urdf(str(path), end, base, dtype=dtype)


def sample_q(chain, n, seed=0):
    lo = np.where(np.isfinite(chain.q_min), chain.q_min, -np.pi)
    hi = np.where(np.isfinite(chain.q_max), chain.q_max, np.pi)
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, chain.n_joints))


N = 16  # configurations per batched evaluation: one compiled executable per (chain, path) serves every test


@lru_cache(maxsize=None)
def _closed_over(case, dtype=None):
    return jax.jit(chain_of(case, dtype).fk_jacobian)


_as_argument = jax.jit(lambda c, q: c.fk_jacobian(q))


def evaluate(case, q, traced=False, dtype=None):
    """(position, rotation matrix (from the quaternion), quaternion, jacobian) of a batch of ``N`` configurations,
    jitted with the chain closed over (constants folded) or passed as a jit argument (traced)."""
    chain = chain_of(case, dtype) if isinstance(case, str) else case
    q = np.asarray(q)
    k = len(q)
    q = jnp.asarray(np.concatenate([q, np.repeat(q[:1], N - k, 0)]), dtype=dtype or jnp.float64)
    if traced:
        out = _as_argument(chain, q)
    elif isinstance(case, str):
        out = _closed_over(case, dtype)(q)
    else:
        out = jax.jit(chain.fk_jacobian)(q)
    p, quat, jac = (np.asarray(x)[:k] for x in out)
    return p, quat_to_matrix(quat), quat, jac


def quat_to_matrix(q):
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rpy_matrix(r, p, y):
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def matrix_to_quat_np(m):
    """Reference (w, x, y, z), w >= 0, via the eigenvector method (independent of impedax)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = m
    k = np.array([
        [r00 - r11 - r22, r10 + r01, r20 + r02, r21 - r12],
        [r10 + r01, r11 - r00 - r22, r21 + r12, r02 - r20],
        [r20 + r02, r21 + r12, r22 - r00 - r11, r10 - r01],
        [r21 - r12, r02 - r20, r10 - r01, r00 + r11 + r22],
    ]) / 3.0
    vals, vecs = np.linalg.eigh(k)
    x, y, z, w = vecs[:, np.argmax(vals)]
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def assert_quat_close(a, b, atol):
    a, b = np.asarray(a), np.asarray(b)
    err = np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1))
    assert err.max() < atol, err.max()


# ------------------------------------------------------------------------------------------------------------
# pytorch-kinematics (its URDF loader rounds rpy and axes to float32: patched to float64 for the 1e-10 check)
# ------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pk_chain():
    import torch  # the test extra installs it: a missing install must fail, not skip
    import pytorch_kinematics as pk
    import pytorch_kinematics.chain as pkc
    import pytorch_kinematics.frame as pkf
    import pytorch_kinematics.transforms as tf
    import pytorch_kinematics.urdf as pku

    def convert_transform(origin):
        if origin is None:
            return tf.Transform3d(dtype=torch.float64)
        rpy = torch.tensor(origin.rpy, dtype=torch.float64)
        return tf.Transform3d(rot=tf.quaternion_from_euler(rpy, "sxyz"),
                              pos=torch.tensor(origin.xyz, dtype=torch.float64), dtype=torch.float64)

    class Joint64(pkf.Joint):
        def __init__(self, *args, dtype=torch.float64, **kwargs):
            super().__init__(*args, dtype=dtype, **kwargs)

    class Chain64(pkc.Chain):
        def __init__(self, root_frame, dtype=torch.float64, device="cpu"):
            super().__init__(root_frame, dtype=dtype, device=device)

    mp = pytest.MonkeyPatch()
    mp.setattr(pku, "_convert_transform", convert_transform)
    mp.setattr(pku.frame, "Joint", Joint64)
    mp.setattr(pkc, "Chain", Chain64)

    def build(case):
        path, end, base = CASES[case]
        return pk.SerialChain(pk.build_chain_from_urdf(Path(path).read_bytes()), end, base or "",
                              dtype=torch.float64)

    def run(case, q):
        c = build(case)
        tq = torch.tensor(np.asarray(q, dtype=np.float64))
        m = c.forward_kinematics(tq).get_matrix().numpy()
        return m[:, :3, 3], m[:, :3, :3], c.jacobian(tq).numpy(), c.get_joint_parameter_names()

    yield run
    mp.undo()


# the traced path is structure-generic (one matmul per joint): three structures cover it (R-only, P/R with fixed
# joints, a branch from a mid link), each compile costing ~1 s of CI
TRACED_IDS = ["ur5", "prismatic_fixed_tool", "branched_right_tip_from_link2"]


@pytest.mark.parametrize("case,traced", [(c, False) for c in IDS] + [(c, True) for c in TRACED_IDS],
                         ids=[f"{c}-closed_over" for c in IDS] + [f"{c}-chain_as_jit_argument" for c in TRACED_IDS])
def test_matches_pytorch_kinematics_float64(pk_chain, case, traced):
    chain = chain_of(case)
    q = sample_q(chain, N, seed=1)
    p_ref, r_ref, j_ref, names = pk_chain(case, q)
    assert tuple(names) == chain.joint_names
    p, r, quat, jac = evaluate(case, q, traced=traced)
    assert p.dtype == np.float64 and jac.shape == (N, 6, chain.n_joints)
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(r, r_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(jac, j_ref, rtol=0, atol=1e-10)
    assert np.all(quat[:, 0] >= 0) and np.allclose(np.linalg.norm(quat, axis=-1), 1.0, atol=1e-12)
    if not traced:  # the rotation matrix itself (eager)
        np.testing.assert_allclose(chain.fk_matrix(jnp.asarray(q[:4]))[1], r_ref[:4], rtol=0, atol=1e-10)


@pytest.mark.parametrize("case", ["ur5", "panda", "iiwa14", "prismatic_fixed_tool", "branched_left_tip"])
def test_matches_pytorch_kinematics_float32(pk_chain, case):
    chain = chain_of(case, jnp.float32)
    assert chain.rot.dtype == np.float32 and chain.dtype == jnp.float32
    q32 = np.asarray(sample_q(chain, N, seed=2), np.float32)
    p_ref, r_ref, j_ref, _ = pk_chain(case, q32.astype(np.float64))
    for traced in (False, True) if case == "panda" else (False,):
        p, r, quat, jac = evaluate(case, q32, traced=traced, dtype=jnp.float32)
        assert p.dtype == quat.dtype == jac.dtype == np.float32
        np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-6)
        np.testing.assert_allclose(r, r_ref, rtol=0, atol=1e-6)
        np.testing.assert_allclose(jac, j_ref, rtol=0, atol=1e-6)


# ------------------------------------------------------------------------------------------------------------
# MuJoCo compiles the same URDF
# ------------------------------------------------------------------------------------------------------------


def mujoco_model(path):
    import mujoco
    text = Path(path).read_text()
    i = text.index(">", text.index("<robot")) + 1
    ext = '<mujoco><compiler discardvisual="true" fusestatic="false"/></mujoco>'
    return mujoco.MjModel.from_xml_string(text[:i] + ext + text[i:])


def _mujoco_reference(case, qs):
    """MuJoCo (float64) on the same URDF: end-body pose and Jacobian in the base link's frame."""
    import mujoco

    path, end, _ = CASES[case]
    chain = chain_of(case)
    m = mujoco_model(path)
    d = mujoco.MjData(m)
    base_body, end_body = m.body(chain.base_link).id, m.body(end).id
    qadr = [m.joint(n).qposadr[0] for n in chain.joint_names]
    vadr = [m.joint(n).dofadr[0] for n in chain.joint_names]
    out = []
    for q in np.asarray(qs, dtype=np.float64):
        d.qpos[:] = 0.0
        d.qpos[qadr] = q
        mujoco.mj_forward(m, d)
        rb, pb = d.xmat[base_body].reshape(3, 3), d.xpos[base_body]
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacBody(m, d, jp, jr, end_body)
        out.append((rb.T @ (d.xpos[end_body] - pb), rb.T @ d.xmat[end_body].reshape(3, 3),
                    np.concatenate([rb.T @ jp[:, vadr], rb.T @ jr[:, vadr]])))
    return [np.stack(x) for x in zip(*out)]


@pytest.mark.parametrize("case", IDS)
def test_matches_mujoco(case):
    qs = sample_q(chain_of(case), 8, seed=3)
    p, r, quat, jac = evaluate(case, qs)
    p_ref, r_ref, j_ref = _mujoco_reference(case, qs)
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(r, r_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(jac, j_ref, rtol=0, atol=1e-10)
    assert_quat_close(quat, np.stack([matrix_to_quat_np(x) for x in r_ref]), 1e-10)


@pytest.mark.parametrize("case", ["ur5", "panda", "iiwa14", "prismatic_fixed_tool"])
def test_matches_mujoco_float32(case):
    """float32 chain and inputs vs MuJoCo (float64) at the same (float32-rounded) configurations: 1e-6."""
    q32 = np.asarray(sample_q(chain_of(case, jnp.float32), N, seed=13), np.float32)
    p, r, quat, jac = evaluate(case, q32, dtype=jnp.float32)
    assert p.dtype == quat.dtype == jac.dtype == np.float32
    p_ref, r_ref, j_ref = _mujoco_reference(case, q32)
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-6)
    np.testing.assert_allclose(r, r_ref, rtol=0, atol=1e-6)
    np.testing.assert_allclose(jac, j_ref, rtol=0, atol=1e-6)
    assert_quat_close(quat, np.stack([matrix_to_quat_np(x) for x in r_ref]), 1e-6)


# ------------------------------------------------------------------------------------------------------------
# the shipped URDFs describe the shipped MJCF arms (no reference data needed)
# ------------------------------------------------------------------------------------------------------------


def _hand_tcp_offset():
    """The Franka hand's TCP as a tool offset on panda_link8: -45 deg about z, then 0.1034 m along z."""
    return (0.0, 0.0, 0.1034), (math.cos(-np.pi / 8), 0.0, 0.0, math.sin(-np.pi / 8))


@pytest.mark.parametrize("robot,site,urdf,end", [
    ("panda", "flange", "panda.urdf", "panda_flange"),
    ("iiwa14", "flange", "iiwa14.urdf", "iiwa_link_ee"),
    ("panda_hand", "tcp", "panda.urdf", "panda_link8"),
])
def test_urdf_matches_embedded_mjcf(robot, site, urdf, end):
    """from_urdf on the shipped URDF == impedax.measure on the shipped MJCF (site, root frame): pose and Jacobian
    to 1e-10 at random configurations, same joint order, same limits."""
    import mujoco

    from impedax.measure import measure_mujoco
    from impedax.robots import load

    rb = load(robot, scene=None, site=site)
    m, arm = rb.model, rb.arms[0]
    chain = from_urdf(ASSETS / urdf, end)
    if site == "tcp":
        chain = chain.with_end_offset(*_hand_tcp_offset())
    assert [n[-1] for n in chain.joint_names] == [n[-1] for n in arm.joint_names]  # joint1..7, same order
    for a, b in ((chain.q_min, arm.q_min), (chain.q_max, arm.q_max), (chain.dq_max, arm.dq_max),
                 (chain.tau_max, arm.tau_max)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    qs = np.random.default_rng(14).uniform(arm.q_min, arm.q_max, size=(8, 7))
    qs[0] = arm.q_home
    d = mujoco.MjData(m)
    p, quat, jac = jax.jit(chain.fk_jacobian)(jnp.asarray(qs))
    for k, q in enumerate(qs):
        d.qpos[arm.qpos_adr] = q
        mujoco.mj_forward(m, d)
        ref = measure_mujoco(m, d, arm)
        np.testing.assert_allclose(p[k], ref.position, rtol=0, atol=1e-10)
        assert_quat_close(quat[k], ref.orientation, 1e-10)
        np.testing.assert_allclose(jac[k], ref.jacobian, rtol=0, atol=1e-10)


# ------------------------------------------------------------------------------------------------------------
# MuJoCo Menagerie reference data (/work/shared/reference_models)
# ------------------------------------------------------------------------------------------------------------

needs_reference = pytest.mark.skipif(not (REFERENCE / "kinematics_reference.json").is_file(),
                                     reason=f"{REFERENCE} not available")


@lru_cache(maxsize=None)
def reference():
    return json.loads((REFERENCE / "kinematics_reference.json").read_text())["robots"]


@needs_reference
@pytest.mark.parametrize("key,urdf,ee,link7", [
    ("panda_nohand", "panda.urdf", "panda_flange", "panda_link7"),
    ("iiwa14", "iiwa14.urdf", "iiwa_link_ee", "iiwa_link_7"),
])
def test_matches_menagerie_reference(key, urdf, ee, link7):
    ref = reference()[key]
    samples = ref["samples"] + [ref["home_keyframe"]]
    q = jnp.asarray([s["qpos"] for s in samples])
    chain = from_urdf(ASSETS / urdf, ee)
    p, r = chain.fk_matrix(q)  # eager: no compilation
    _, quat, jac = chain.fk_jacobian(q)
    np.testing.assert_allclose(p, [s["ee"]["pos"] for s in samples], rtol=0, atol=1e-6)
    np.testing.assert_allclose(r, [s["ee"]["rot"] for s in samples], rtol=0, atol=1e-6)
    assert_quat_close(quat, [s["ee"]["quat_wxyz"] for s in samples], 1e-6)
    np.testing.assert_allclose(jac, [s["ee"]["jac"] for s in samples], rtol=0, atol=1e-6)
    # and the link7 body frame
    pos7, quat7 = from_urdf(ASSETS / urdf, link7).fk(q[:-1])
    np.testing.assert_allclose(pos7, [s["link7"]["pos"] for s in samples[:-1]], rtol=0, atol=1e-6)
    assert_quat_close(quat7, [s["link7"]["quat_wxyz"] for s in samples[:-1]], 1e-6)
    # limits as published
    if key == "panda_nohand":
        np.testing.assert_allclose(np.stack([chain.q_min, chain.q_max], -1), ref["joint_range"], atol=1e-12)
        np.testing.assert_allclose(chain.dq_max, [2.175] * 4 + [2.61] * 3)
        np.testing.assert_allclose(chain.tau_max, [87] * 4 + [12] * 3)
    else:
        np.testing.assert_allclose(np.stack([chain.q_min, chain.q_max], -1), ref["joint_range"], atol=1e-5)
        np.testing.assert_allclose(chain.q_max, np.radians([170, 120, 170, 120, 170, 120, 175]), atol=1e-12)
        np.testing.assert_allclose(chain.dq_max, np.radians([85, 85, 100, 75, 130, 135, 135]), atol=1e-12)
        np.testing.assert_allclose(chain.tau_max, [320, 320, 176, 176, 110, 40, 40])


def _eager(chain):
    return chain.fk_matrix, chain.jacobian


@needs_reference
def test_panda_link8_is_franka_flange():
    """panda_link8: the Franka flange (link7 + 0.107 z, no rotation); panda_flange: +135 deg about z."""
    q = jnp.asarray([s["qpos"] for s in reference()["panda_nohand"]["samples"][:10]])
    (p8, r8), j8 = (f(q) for f in _eager(from_urdf(ASSETS / "panda.urdf", "panda_link8")))
    (p7, r7), _ = (f(q) for f in _eager(from_urdf(ASSETS / "panda.urdf", "panda_link7")))
    (pf, rf), jf = (f(q) for f in _eager(from_urdf(ASSETS / "panda.urdf", "panda_flange")))
    np.testing.assert_allclose(r8, r7, atol=1e-12)
    np.testing.assert_allclose(p8, p7 + 0.107 * r7[..., :, 2], atol=1e-12)
    np.testing.assert_allclose(pf, p8, atol=1e-12)
    np.testing.assert_allclose(j8, jf, atol=1e-12)
    np.testing.assert_allclose(rf, r8 @ rpy_matrix(0, 0, 0.75 * np.pi), atol=1e-12)


@needs_reference
@pytest.mark.parametrize("key,urdf,armature", [("panda_nohand", "panda.urdf", 0.1), ("iiwa14", "iiwa14.urdf", 0.0)])
def test_urdf_inertials_match_menagerie(key, urdf, armature):
    """The embedded URDFs carry Menagerie's inertials: MuJoCo on the URDF gives the reference M and g(q)."""
    import mujoco

    m = mujoco_model(ASSETS / urdf)
    d = mujoco.MjData(m)
    for s in reference()[key]["samples"][:10]:
        d.qpos[:] = s["qpos"]
        mujoco.mj_forward(m, d)
        mass = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, mass)
        np.testing.assert_allclose(mass + armature * np.eye(m.nv), s["M"], rtol=0, atol=1e-10)
        np.testing.assert_allclose(d.qfrc_bias, s["qfrc_bias_zero_vel"], rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------------------------------------
# derivatives
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["ur5", "panda", "prismatic_fixed_tool", "branched_right_tip_from_link2"])
def test_jacobian_matches_finite_differences(case):
    chain = chain_of(case)
    n, h = chain.n_joints, 1e-5
    q0 = sample_q(chain, 3, seed=4)
    steps = h * np.eye(n)
    qp = (q0[:, None, :] + steps).reshape(-1, n)
    qm = (q0[:, None, :] - steps).reshape(-1, n)
    fkm = chain.fk_matrix  # eager (batched): no compilation
    pp, rp = (np.asarray(x).reshape((3, n) + x.shape[1:]) for x in fkm(jnp.asarray(qp)))
    pm, rm = (np.asarray(x).reshape((3, n) + x.shape[1:]) for x in fkm(jnp.asarray(qm)))
    jac = evaluate(case, q0)[3]
    jv = np.swapaxes((pp - pm) / (2 * h), -1, -2)  # (3, 3, n)
    dr = rp @ np.swapaxes(rm, -1, -2)  # R(q+h) R(q-h)^T: rotation vector ~ 2h * omega
    skew = 0.5 * (dr - np.swapaxes(dr, -1, -2))
    jw = np.swapaxes(np.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1) / (2 * h), -1, -2)
    np.testing.assert_allclose(jac[:, :3], jv, rtol=0, atol=1e-8)
    np.testing.assert_allclose(jac[:, 3:], jw, rtol=0, atol=1e-8)


AXES_URDF = """<robot name="axes">
  <link name="base"/>
  <joint name="jx" type="revolute"><parent link="base"/><child link="a"/><axis xyz="1 0 0"/>
    <limit lower="-4" upper="4" effort="1" velocity="1"/></joint>
  <link name="a"/>
  <joint name="jy" type="revolute"><parent link="a"/><child link="b"/><origin xyz="0 0 0.1"/><axis xyz="0 1 0"/>
    <limit lower="-4" upper="4" effort="1" velocity="1"/></joint>
  <link name="b"/>
  <joint name="jz" type="revolute"><parent link="b"/><child link="c"/><origin xyz="0.1 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-4" upper="4" effort="1" velocity="1"/></joint>
  <link name="c"/>
  <joint name="jd" type="revolute"><parent link="c"/><child link="d"/><origin xyz="0 0.1 0"/><axis xyz="1 1 0"/>
    <limit lower="-4" upper="4" effort="1" velocity="1"/></joint>
  <link name="d"/>
  <joint name="tip" type="fixed"><parent link="d"/><child link="e"/><origin xyz="0.05 0.02 0.03"/></joint>
  <link name="e"/>
</robot>"""

PI = np.pi


@pytest.mark.parametrize("q", [
    (0, 0, 0, 0), (PI, 0, 0, 0), (0, PI, 0, 0), (0, 0, PI, 0), (0, 0, 0, PI), (PI, PI, 0, 0), (PI / 2, PI, 0, 0),
    (0.3, -0.7, 1.1, 2.0),
], ids=["zero", "180x", "180y", "180z", "180diag", "180x180y", "90x180y", "generic"])
def test_grad_is_finite_and_correct_at_half_turns(q):
    f, grad = _axes_scalar()
    q = jnp.asarray(q, dtype=jnp.float64)
    g = np.asarray(grad(q))
    assert np.all(np.isfinite(g))
    h = 1e-6
    fd = (np.asarray(f(q + h * jnp.eye(4))) - np.asarray(f(q - h * jnp.eye(4)))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=0, atol=1e-6)
    chain = from_urdf(AXES_URDF, "e")
    np.testing.assert_allclose(quat_to_matrix(chain.fk(q)[1]), chain.fk_matrix(q)[1], atol=1e-12)


@lru_cache(maxsize=None)
def _axes_scalar():
    chain = from_urdf(AXES_URDF, "e")
    u = jnp.asarray([0.3, -0.5, 0.7, 0.2])
    a = jnp.asarray([1.0, -2.0, 0.5])

    def f(q):  # sign-invariant in the quaternion; batched over leading axes
        p, quat, jac = chain.fk_jacobian(q)
        return p @ a + (quat @ u) ** 2 + 0.1 * jnp.sum(jac ** 2, axis=(-1, -2))

    return jax.jit(f), jax.jit(jax.grad(f))


def test_grad_finite_on_real_arm():
    chain = chain_of("panda")
    f = jax.jit(jax.grad(lambda q: jnp.sum(chain.fk(q)[1] * jnp.asarray([0.1, 0.2, 0.3, 0.4]))
                         + jnp.sum(chain.fk(q)[0])))
    for q in (np.zeros(7), sample_q(chain, 1, seed=5)[0]):
        assert np.all(np.isfinite(f(jnp.asarray(q))))


def test_matrix_to_quat_all_branches():
    rng = np.random.default_rng(6)
    mats = [np.eye(3), rpy_matrix(PI, 0, 0), rpy_matrix(0, PI, 0), rpy_matrix(0, 0, PI),
            quat_to_matrix(np.array([0.0, 1.0, 1.0, 0.0]) / np.sqrt(2)),  # 180 deg about (1, 1, 0)
            np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]]),  # 120 deg about (1, 1, 1): all four branches tie
            rpy_matrix(3.0, 0.1, -0.2), rpy_matrix(0.1, 3.0, 0.2), rpy_matrix(0.2, -0.1, 3.1)]
    mats = np.stack(mats + [quat_to_matrix(x / np.linalg.norm(x)) for x in rng.normal(size=(23, 4))])
    quat = np.asarray(jax.jit(_matrix_to_quat)(jnp.asarray(mats)))  # batched
    np.testing.assert_allclose(quat, [matrix_to_quat_np(m) for m in mats], atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(quat), mats, atol=1e-12)
    jac = np.asarray(jax.jit(jax.vmap(jax.jacfwd(_matrix_to_quat)))(jnp.asarray(mats)))
    assert jac.shape == (len(mats), 4, 3, 3) and np.all(np.isfinite(jac))


# ------------------------------------------------------------------------------------------------------------
# transformations of the function: jit, vmap, batching, pytree
# ------------------------------------------------------------------------------------------------------------


def test_measure_vmap_and_batch():
    chain = chain_of("panda")
    q = jnp.asarray(sample_q(chain, 6, seed=7))
    dq = jnp.asarray(np.random.default_rng(8).normal(size=(6, 7)))
    kin = lambda q, dq: chain.measure(q, dq, dynamics=False)  # noqa: E731 (eager: cheap without the dynamics)
    single = [kin(q[i], dq[i]) for i in range(3)]
    assert isinstance(single[0], Measurement)
    assert single[0].mass_matrix is None and single[0].bias is None
    assert single[0].jacobian.shape == (6, 7) and single[0].orientation.shape == (4,)
    full = chain.measure(q[:2], dq[:2])  # with the dynamics by default: the URDF has inertials
    assert full.mass_matrix.shape == (2, 7, 7) and full.bias.shape == (2, 7)
    np.testing.assert_allclose(full.mass_matrix, chain.mass_matrix(q[:2]), atol=1e-12)
    np.testing.assert_allclose(full.bias, chain.bias(q[:2], dq[:2]), atol=1e-12)
    vm = jax.jit(jax.vmap(kin))(q, dq)  # (vmap of the dynamics: tests/test_dynamics.py)
    batched = kin(q, dq)
    nested = kin(q.reshape(2, 3, 7), dq.reshape(2, 3, 7))
    assert nested.jacobian.shape == (2, 3, 6, 7)
    for name in ("q", "dq", "position", "orientation", "jacobian"):
        for i in range(3):
            np.testing.assert_allclose(getattr(vm, name)[i], getattr(single[i], name), atol=1e-13)
        np.testing.assert_allclose(getattr(batched, name), getattr(vm, name), atol=1e-13)
        np.testing.assert_allclose(getattr(nested, name).reshape(getattr(vm, name).shape), getattr(vm, name),
                                   atol=1e-13)


def test_vmap_chain_as_argument():
    chain = from_urdf(AXES_URDF, "e")
    q = jnp.asarray(sample_q(chain, 5, seed=12))
    vt = jax.jit(jax.vmap(lambda c, q: c.fk_jacobian(q), in_axes=(None, 0)))(chain, q)
    for x, y in zip(vt, chain.fk_jacobian(q)):
        np.testing.assert_allclose(x, y, atol=1e-13)
    # a batch of chains (different tool offsets), same structure
    chains = jax.tree_util.tree_map(lambda *x: np.stack(x), *[chain.with_end_offset((0, 0, d)) for d in (0.1, 0.2)])
    p = jax.vmap(lambda c: c.fk(q[0])[0])(chains)
    np.testing.assert_allclose(p[1], chain.with_end_offset((0, 0, 0.2)).fk(q[0])[0], atol=1e-13)


def test_pytree():
    chain = chain_of("panda")
    leaves, treedef = jax.tree_util.tree_flatten(chain)
    assert len(leaves) == 13 and all(isinstance(x, np.ndarray) for x in leaves)
    back = jax.tree_util.tree_unflatten(treedef, leaves)
    assert isinstance(back, SerialChain) and back.joint_names == chain.joint_names
    # same structure, different numbers: no recompilation needed, results follow the numbers
    f = jax.jit(lambda c, q: c.fk(q)[0])
    moved = chain.with_end_offset((0.0, 0.0, 0.1))
    q = jnp.zeros(7)
    assert not np.allclose(f(chain, q), f(moved, q))
    assert f._cache_size() == 1


def test_fk_all():
    """fk_all: the child link of every joint and the end link, equal to the chains to those links; closed over
    and traced alike."""
    chain = chain_of("prismatic_fixed_tool")
    assert chain.link_names == ("l1", "l2", "l3", "l4", "l5", "l6", "tool")
    q = jnp.asarray(sample_q(chain, 2, seed=10))
    pos, quat = jax.jit(chain.fk_all)(q)
    assert pos.shape == (2, 7, 3) and quat.shape == (2, 7, 4)
    for x, y in zip((pos, quat), jax.jit(lambda c, q: c.fk_all(q))(chain, q)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12)
    for i, link in enumerate(chain.link_names):
        sub = from_urdf(CASES["prismatic_fixed_tool"][0], link)
        p, qt = sub.fk(q[:, :sub.n_joints])
        np.testing.assert_allclose(pos[:, i], p, atol=1e-12)
        assert_quat_close(quat[:, i], qt, 1e-12)


def test_with_end_offset_equals_fixed_joint():
    path = CASES["prismatic_fixed_tool"][0]
    full = from_urdf(path, "tool")
    rot = rpy_matrix(0.4, 0.5, -0.6)
    tool = from_urdf(path, "flange").with_end_offset((0.02, 0.03, 0.15), matrix_to_quat_np(rot))
    q = jnp.asarray(sample_q(full, 5, seed=11))
    for x, y in zip(full.fk_jacobian(q), tool.fk_jacobian(q)):
        np.testing.assert_allclose(x, y, atol=1e-12)
    # and when the chain is traced
    f = jax.jit(lambda c, xyz: c.with_end_offset(xyz).fk(q)[0])
    np.testing.assert_allclose(f(full, jnp.zeros(3)), full.fk(q)[0], atol=1e-12)
    np.testing.assert_allclose(f(chain_of("prismatic_fixed_tool"), jnp.asarray([0.0, 0.0, 0.1])),
                               full.with_end_offset((0, 0, 0.1)).fk(q)[0], atol=1e-12)
    with pytest.raises(ValueError, match="quat"):
        full.with_end_offset((0, 0, 0), (0, 0, 0, 0))


def test_chain_metadata():
    ur5 = chain_of("ur5")
    assert ur5.base_link == "world" and ur5.end_link == "ee_link" and ur5.n_joints == 6
    assert chain_of("ur5_from_base_link").base_link == "base_link"
    assert ur5.joint_names[0] == "shoulder_pan_joint"
    pc = chain_of("prismatic_fixed_tool")
    assert pc.joint_types == ("revolute", "prismatic", "revolute", "revolute", "prismatic", "revolute")
    assert np.isinf(pc.q_min[3]) and np.isinf(pc.q_max[3]) and pc.dq_max[3] == 4 and pc.tau_max[3] == 10
    assert pc.q_min[1] == 0 and pc.q_max[1] == 0.5
    hand = chain_of("branched_right_tip_from_link2")
    assert hand.joint_names == ("j3", "right_finger_joint")
    assert "panda_link0" in repr(chain_of("panda"))
    # prismatic joints move the end along their (world) axis, one for one
    q = jnp.zeros(6)
    dp = pc.fk(q.at[1].set(0.1))[0] - pc.fk(q)[0]
    np.testing.assert_allclose(dp, 0.1 * pc.jacobian(q)[:3, 1], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(dp), 0.1, atol=1e-12)


def test_default_axis_and_zero_joint_chain():
    urdf = """<robot name="r"><link name="a"/><link name="b"><inertial><mass value="1"/>
      <inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial></link><link name="c"/>
      <joint name="j" type="revolute"><parent link="a"/><child link="b"/>
        <limit effort="1" velocity="1" lower="-1" upper="1"/></joint>
      <joint name="f" type="fixed"><parent link="b"/><child link="c"/><origin xyz="0 0 0.5" rpy="0 0 1"/></joint>
    </robot>"""
    chain = from_urdf(urdf, "c")
    np.testing.assert_allclose(chain.jacobian(jnp.zeros(1))[3:, 0], [1, 0, 0], atol=1e-15)  # URDF default axis x
    import mujoco
    m = mujoco.MjModel.from_xml_string(urdf)
    np.testing.assert_allclose(m.jnt_axis[0], [1, 0, 0])
    static = from_urdf(urdf, "c", base_link="b")
    assert static.n_joints == 0
    p, quat = static.fk(jnp.zeros(0))
    np.testing.assert_allclose(p, [0, 0, 0.5], atol=1e-15)
    np.testing.assert_allclose(quat, [math.cos(0.5), 0, 0, math.sin(0.5)], atol=1e-15)
    assert static.jacobian(jnp.zeros((3, 0))).shape == (3, 6, 0)


def test_int_and_float32_inputs():
    chain = chain_of("panda")
    assert chain.fk(jnp.zeros(7, jnp.int32))[0].dtype == jnp.float64
    c32 = chain_of("panda", jnp.float32)
    z32 = jnp.zeros(7, jnp.float32)
    m = jax.jit(lambda q, dq: c32.measure(q, dq, dynamics=False))(z32, z32)
    assert all(x.dtype == jnp.float32 for x in (m.q, m.dq, m.position, m.orientation, m.jacobian))
    with pytest.raises(ValueError, match=r"\(\.\.\., 7\)"):
        chain.fk(jnp.zeros(6))


# ------------------------------------------------------------------------------------------------------------
# errors
# ------------------------------------------------------------------------------------------------------------

FLOATING_URDF = """<robot name="r">
  <link name="world"/><link name="body"/><link name="arm"/><link name="other"/><link name="x"/>
  <joint name="free" type="floating"><parent link="world"/><child link="body"/></joint>
  <joint name="j" type="revolute"><parent link="body"/><child link="arm"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="slider" type="planar"><parent link="world"/><child link="other"/></joint>
  <joint name="zero" type="revolute"><parent link="arm"/><child link="x"/><axis xyz="0 0 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>"""


def test_errors():
    path = CASES["branched_left_tip"][0]
    with pytest.raises(ValueError, match="'no_such_link'"):
        from_urdf(path, "no_such_link")
    with pytest.raises(ValueError, match="'nope'"):
        from_urdf(path, "left_tip", base_link="nope")
    with pytest.raises(ValueError, match="'camera' is not an ancestor of end_link 'left_tip'"):
        from_urdf(path, "left_tip", base_link="camera")
    with pytest.raises(ValueError, match="'right_tip' is not an ancestor"):
        from_urdf(path, "left_tip", base_link="right_tip")
    with pytest.raises(ValueError, match="'floating'.*not supported"):
        from_urdf(FLOATING_URDF, "arm")
    with pytest.raises(ValueError, match="'body'"):
        from_urdf(FLOATING_URDF, "arm")
    with pytest.raises(ValueError, match="'planar'"):
        from_urdf(FLOATING_URDF, "other")
    with pytest.raises(ValueError, match="zero axis"):
        from_urdf(FLOATING_URDF, "x", base_link="body")
    assert from_urdf(FLOATING_URDF, "arm", base_link="body").n_joints == 1  # floating joint off the path: fine
    with pytest.raises(ValueError, match="cannot parse URDF"):
        from_urdf("<robot name='r'><link name='a'/>", "a")
    with pytest.raises(ValueError, match="cannot parse URDF"):
        from_urdf("<robot name='r'><link name='a'/><link name='b'/><joint name='j' type='revolute'>"
                  "<parent link='a'/><child link='b'/><limit lower='0'/></joint></robot>", "b")
    with pytest.raises(ValueError, match="not <robot>"):
        from_urdf("<mujoco model='m'><worldbody/></mujoco>", "a")
    with pytest.raises(ValueError, match="not found"):
        from_urdf(str(DATA / "missing.urdf"), "a")


def _urdf(*joints):
    links = sorted({ln for _, parent, child in joints for ln in (parent, child)} - {"zz"})
    return ("<robot name='r'>" + "".join(f"<link name='{ln}'/>" for ln in links) + "".join(
        f"<joint name='{n}' type='revolute'><parent link='{a}'/><child link='{b}'/>"
        "<limit lower='-1' upper='1' effort='1' velocity='1'/></joint>" for n, a, b in joints) + "</robot>")


def test_errors_not_a_tree():
    with pytest.raises(ValueError, match="link 'c' is the child of two joints \\('j1' and 'j2'\\)"):
        from_urdf(_urdf(("j1", "a", "c"), ("j2", "b", "c")), "c")
    with pytest.raises(ValueError, match="above link 'b' form a cycle"):
        from_urdf(_urdf(("j1", "a", "b"), ("j2", "b", "a")), "b")
    with pytest.raises(ValueError, match="joint 'j1' refers to link 'zz'"):
        from_urdf(_urdf(("j1", "a", "zz")), "a")


@pytest.mark.parametrize("dynamics,max_flops", [(False, 2000), (True, 6000)])
def test_measure_compiles_to_straight_line_code(dynamics, max_flops):
    """The 1 kHz path: measure jitted is loop-free straight-line code of a few hundred flops (kinematics) or a
    few thousand (with the mass matrix and the bias)."""
    chain = chain_of("panda", jnp.float32)
    f = jax.jit(lambda q, dq: chain.measure(q, dq, dynamics=dynamics))
    q = jnp.zeros(7, jnp.float32)
    compiled = f.lower(q, q).compile()
    hlo = compiled.as_text()
    assert " while(" not in hlo and " call(" not in hlo and "custom-call" not in hlo
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    assert 0 < cost["flops"] < max_flops, cost["flops"]
    m = compiled(q, q + 0.5)
    assert all(x.dtype == jnp.float32 for x in (m.position, m.jacobian) + ((m.mass_matrix, m.bias) if dynamics else ()))
    if dynamics:  # float32 dynamics agree with float64 to float32 precision
        q64, dq64 = np.zeros(7), np.full(7, 0.5)
        np.testing.assert_allclose(m.mass_matrix, chain_of("panda").mass_matrix(q64), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(m.bias, chain_of("panda").bias(q64, dq64), rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------------------------
# torch stays out of the import path
# ------------------------------------------------------------------------------------------------------------


def test_import_does_not_import_torch():
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    code = ("import impedax, impedax.sim, impedax.robots, impedax.measure, impedax.kinematics, sys; "
            "assert 'torch' not in sys.modules and 'pytorch_kinematics' not in sys.modules, 'torch was imported'")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
