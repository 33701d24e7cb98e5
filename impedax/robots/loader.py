"""Embedded robot models (KUKA LBR iiwa 14, Franka Emika Panda with/without hand) and their scenes.

``load(name, scene)`` compiles one of the MJCF files in ``assets/`` into a :class:`Robot`: the
``mujoco.MjModel`` plus, for every arm in it, an :class:`Arm` with the static indices (site, base body,
joint qpos/dof addresses, actuators) and limits the measurement functions and the controller need.
``load_mjcf`` does the same for a user's own MJCF arm.

Scenes (every one: ``timestep`` (default 1 ms), integrator ``implicitfast``):

* ``None``: the bare arm, base at the world origin.
* ``"floor"``: the arm on a floor plane (z = 0) with a light. The floor only touches the arm's links from
  the upper arm on (classes ``env``/``distal`` of the MJCF files); base/shoulder-floor pairs are never
  generated, which keeps the number of MJX collision pairs small.
* ``"table"``: ``"floor"`` plus a table box in front of the arm (+x). Its top surface is at
  ``Robot.scene_info["table_top_z"]`` (0.2 m), centred at ``scene_info["table_center"]`` with half sizes
  ``scene_info["table_half_size"]`` and a site ``table_top`` at the centre of the top face; sliding
  friction 0.5 (MuJoCo uses the larger coefficient of a geom pair; the arm geoms have 0.5 too).
* ``"pair"``: two arms on a floor, bases 1.0 m apart along y: ``left/`` at (0, +0.5, 0) yawed -30 deg,
  ``right/`` at (0, -0.5, 0) yawed +30 deg (both turned toward the shared workspace in front, x > 0).
  Every name of an arm gets its prefix. The arms can collide with each other only through their distal
  links (forearm/wrist/hand), again to keep MJX fast.

The root frame of an arm is its base body's frame (``Arm.base_body``); for the second arm of a pair it is
displaced and rotated w.r.t. the world.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import mujoco
import numpy as np

ASSETS = Path(__file__).resolve().parent / "assets"

#: Embedded robots: name -> (MJCF file, default end-effector site).
_FILES = {
    "panda": ("panda.xml", "flange"),
    "panda_hand": ("panda_hand.xml", "flange"),
    "iiwa14": ("iiwa14.xml", "flange"),
}
ROBOTS = tuple(_FILES)
SCENES = (None, "floor", "table", "pair")

#: Table of the ``"table"`` scene per robot: centre x of the box and its top height [m].
_TABLE = {"panda": (0.5, 0.2), "panda_hand": (0.5, 0.2), "iiwa14": (0.6, 0.2)}
_TABLE_HALF_XY = (0.3, 0.4)
_TABLE_FRICTION = (0.5, 0.005, 0.0001)

#: Pair layout: (prefix, base position, yaw [deg]).
_PAIR = (("left/", (0.0, 0.5, 0.0), -30.0), ("right/", (0.0, -0.5, 0.0), 30.0))

# Collision bits (see the MJCF files): 1 objects, 2 environment, 4/8 own arm, 16 other arms.
_ENV_CONTYPE, _ENV_CONAFFINITY = 2, 1
_OWN_BIT, _SECOND_OWN_BIT = 4, 8
_ONE_DOF = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))


@dataclasses.dataclass(frozen=True, eq=False)
class Arm:
    """One arm inside a model: static indices and limits (numpy arrays, ``n`` joints).

    ``eq=False``: compared and hashed by identity, so an ``Arm`` can be a static argument of ``jax.jit``.

    Attributes:
      name: the arm's name (the robot name, or ``"left"``/``"right"`` in a pair).
      site, site_id: the end-effector site.
      base_body, base_body_id: the body whose frame is the arm's root frame.
      joint_names: the arm's joints, base to tip.
      qpos_adr, dof_adr: their addresses in ``qpos`` and in ``qvel``/dof arrays (int, (n,)).
      actuator_ids: the actuator driving each joint, ``-1`` where none (int, (n,)).
      q_min, q_max: joint ranges [rad or m] (``-inf``/``inf`` for unlimited joints).
      dq_max: velocity limits [rad/s] (``inf`` where unknown).
      tau_max: torque limits [Nm] (actuator ctrlrange/forcerange, or joint actuatorfrcrange; ``inf``).
      q_home: the home configuration (keyframe ``home`` where the model has one, else ``qpos0``).
    """

    name: str
    site: str
    site_id: int
    base_body: str
    base_body_id: int
    joint_names: tuple
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    actuator_ids: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray
    dq_max: np.ndarray
    tau_max: np.ndarray
    q_home: np.ndarray

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """A compiled model and the arms in it (properties delegate to ``arms[0]``).

    Attributes:
      name: robot name (``"panda"``, ``"iiwa14"``, ... or the user model's name).
      scene: the scene it was built in (``None``: bare arm).
      model: the ``mujoco.MjModel``.
      arms: one :class:`Arm` per arm (two in the ``"pair"`` scene).
      scene_info: scene metadata (e.g. the table's ``table_top_z``, ``table_center``, ``table_half_size``).
    """

    name: str
    scene: Optional[str]
    model: mujoco.MjModel
    arms: tuple
    scene_info: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def arm(self) -> Arm:
        return self.arms[0]

    site = property(lambda self: self.arms[0].site)
    site_id = property(lambda self: self.arms[0].site_id)
    base_body = property(lambda self: self.arms[0].base_body)
    base_body_id = property(lambda self: self.arms[0].base_body_id)
    joint_names = property(lambda self: self.arms[0].joint_names)
    n_joints = property(lambda self: self.arms[0].n_joints)
    q_min = property(lambda self: self.arms[0].q_min)
    q_max = property(lambda self: self.arms[0].q_max)
    dq_max = property(lambda self: self.arms[0].dq_max)
    tau_max = property(lambda self: self.arms[0].tau_max)
    q_home = property(lambda self: self.arms[0].q_home)

    def make_data(self) -> mujoco.MjData:
        """A fresh ``MjData`` with every arm at its home configuration, ``mj_forward`` done."""
        m = self.model
        d = mujoco.MjData(m)
        key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
        if key >= 0:
            mujoco.mj_resetDataKeyframe(m, d, key)
        for arm in self.arms:
            d.qpos[arm.qpos_adr] = arm.q_home
            d.qvel[arm.dof_adr] = 0.0
        mujoco.mj_forward(m, d)
        return d


# ----------------------------------------------------------------------------------------------- helpers


def _names(m: mujoco.MjModel, obj, count: int) -> list:
    return [mujoco.mj_id2name(m, obj, i) for i in range(count)]


def _lookup(m: mujoco.MjModel, obj, name: str, what: str, count: int) -> int:
    i = mujoco.mj_name2id(m, obj, name)
    if i < 0:
        avail = [n for n in _names(m, obj, count) if n]
        raise ValueError(f"unknown {what} {name!r}; available {what}s: {', '.join(avail) or '(none)'}")
    return i


def _chain_joints(m: mujoco.MjModel, site_body: int, base_body: Optional[int]) -> list:
    """Hinge/slide joints on the path from ``base_body`` (exclusive; world if None) to ``site_body``, base first."""
    path = []
    b = site_body
    while b != 0 and b != base_body:
        path.append(b)
        b = int(m.body_parentid[b])
    if base_body is not None and b != base_body:
        raise ValueError(
            f"body {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, base_body)!r} is not an ancestor of the site's body "
            f"{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, site_body)!r}")
    joints = []
    for body in reversed(path):
        for j in range(m.body_jntadr[body], m.body_jntadr[body] + m.body_jntnum[body]):
            if int(m.jnt_type[j]) in _ONE_DOF:
                joints.append(j)
    return joints


def _make_arm(m: mujoco.MjModel, name: str, site: str, base_body: Optional[str] = None,
              joint_names: Optional[Sequence[str]] = None, prefix: str = "",
              dq_max_default: Optional[np.ndarray] = None) -> Arm:
    site_id = _lookup(m, mujoco.mjtObj.mjOBJ_SITE, prefix + site, "site", m.nsite)
    site_body = int(m.site_bodyid[site_id])
    base_id = None if base_body is None else _lookup(m, mujoco.mjtObj.mjOBJ_BODY, prefix + base_body, "body", m.nbody)

    if joint_names is None:
        joints = _chain_joints(m, site_body, base_id)
        if not joints:
            raise ValueError(f"no hinge/slide joint between the base and site {prefix + site!r}")
    else:
        joints = [_lookup(m, mujoco.mjtObj.mjOBJ_JOINT, prefix + j, "joint", m.njnt) for j in joint_names]
        for j in joints:
            if int(m.jnt_type[j]) not in _ONE_DOF:
                raise ValueError(f"joint {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)!r} is not a hinge or "
                                 "slide joint (only 1-dof joints can be arm joints)")
        if len(set(joints)) != len(joints):
            raise ValueError(f"duplicate joint names in {list(joint_names)}")
    if base_id is None:
        # the parent of the body that carries the first (root-most) arm joint
        base_id = int(m.body_parentid[m.jnt_bodyid[joints[0]]])

    joints = np.asarray(joints, dtype=np.int64)
    qpos_adr = m.jnt_qposadr[joints].astype(np.int64)
    dof_adr = m.jnt_dofadr[joints].astype(np.int64)

    limited = m.jnt_limited[joints].astype(bool)
    q_min = np.where(limited, m.jnt_range[joints, 0], -np.inf)
    q_max = np.where(limited, m.jnt_range[joints, 1], np.inf)

    act_ids = np.full(len(joints), -1, dtype=np.int64)
    tau_max = np.full(len(joints), np.inf)
    for a in range(m.nu):
        if int(m.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT) and m.actuator_trnid[a, 0] in joints:
            k = int(np.flatnonzero(joints == m.actuator_trnid[a, 0])[0])
            if act_ids[k] >= 0:
                continue  # keep the first actuator of a joint
            act_ids[k] = a
            gear = abs(m.actuator_gear[a, 0])
            if m.actuator_ctrllimited[a]:
                tau_max[k] = min(tau_max[k], gear * np.max(np.abs(m.actuator_ctrlrange[a])))
            if m.actuator_forcelimited[a]:
                tau_max[k] = min(tau_max[k], np.max(np.abs(m.actuator_forcerange[a])))
    for k, j in enumerate(joints):
        if m.jnt_actfrclimited[j]:
            tau_max[k] = min(tau_max[k], np.max(np.abs(m.jnt_actfrcrange[j])))

    dq_max = np.full(len(joints), np.inf)
    nid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, prefix + "dq_max")
    if nid >= 0 and m.numeric_size[nid] == len(joints):
        adr = m.numeric_adr[nid]
        dq_max = np.array(m.numeric_data[adr:adr + len(joints)], dtype=float)
    elif dq_max_default is not None:
        dq_max = np.asarray(dq_max_default, dtype=float)

    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
    q_home = np.array(m.key_qpos[key][qpos_adr] if key >= 0 else m.qpos0[qpos_adr], dtype=float)

    ro = lambda x: _readonly(np.asarray(x))  # noqa: E731
    return Arm(
        name=name,
        site=mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, site_id),
        site_id=site_id,
        base_body=mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, base_id) or "world",
        base_body_id=base_id,
        joint_names=tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, int(j)) for j in joints),
        qpos_adr=ro(qpos_adr), dof_adr=ro(dof_adr), actuator_ids=ro(act_ids),
        q_min=ro(q_min.astype(float)), q_max=ro(q_max.astype(float)), dq_max=ro(dq_max), tau_max=ro(tau_max),
        q_home=ro(q_home),
    )


def _readonly(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a.flags.writeable = False
    return a


def _yaw_quat(deg: float) -> list:
    h = math.radians(deg) / 2
    return [math.cos(h), 0.0, 0.0, math.sin(h)]


def _set_options(spec: mujoco.MjSpec, timestep: float) -> None:
    spec.option.timestep = float(timestep)
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def _add_floor(spec: mujoco.MjSpec) -> None:
    spec.worldbody.add_light(name="top_light", pos=[0, 0, 3], dir=[0, 0, -1], diffuse=[0.8, 0.8, 0.8])
    spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], rgba=[0.82, 0.84, 0.86, 1],
        contype=_ENV_CONTYPE, conaffinity=_ENV_CONAFFINITY)


def _add_table(spec: mujoco.MjSpec, center_x: float, top: float) -> dict:
    hx, hy = _TABLE_HALF_XY
    center = (center_x, 0.0, top / 2)
    half = (hx, hy, top / 2)
    spec.worldbody.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(center), size=list(half),
        rgba=[0.6, 0.45, 0.3, 1], friction=list(_TABLE_FRICTION),
        contype=_ENV_CONTYPE, conaffinity=_ENV_CONAFFINITY)
    spec.worldbody.add_site(name="table_top", pos=[center_x, 0.0, top], size=[0.01, 0.01, 0.01], group=4)
    return {"table_top_z": top, "table_center": center, "table_half_size": half,
            "table_friction": _TABLE_FRICTION}


def _retag_own_bit(spec: mujoco.MjSpec, prefix: str, bit: int) -> None:
    """Move the own-arm collision bit (4) of the geoms named ``prefix...`` to ``bit``."""
    for g in spec.geoms:
        if g.name.startswith(prefix):
            if g.contype & _OWN_BIT:
                g.contype = (g.contype & ~_OWN_BIT) | bit
            if g.conaffinity & _OWN_BIT:
                g.conaffinity = (g.conaffinity & ~_OWN_BIT) | bit


# ----------------------------------------------------------------------------------------------- public API

#: Collision bits of environment geoms (``contype``) and the friction of the ``"table"`` scene's table.
ENV_CONTYPE, TABLE_FRICTION = _ENV_CONTYPE, _TABLE_FRICTION


def scene_spec(name: str, scene: Optional[str] = "floor", *, timestep: float = 0.001):
    """The uncompiled ``mujoco.MjSpec`` of an embedded single-arm robot in ``scene`` (None, "floor" or
    "table"), for adding bodies before compiling (e.g. a tool: :func:`impedax.sim.wiping_robot`).

    Returns ``(spec, scene_info, default_site)``; compile with :func:`compile_robot`."""
    if name not in _FILES:
        raise ValueError(f"unknown robot {name!r}; available robots: {', '.join(ROBOTS)}")
    if scene not in (None, "floor", "table"):
        raise ValueError(f"scene_spec builds the single-arm scenes None, 'floor', 'table', not {scene!r}")
    file, default_site = _FILES[name]
    spec = mujoco.MjSpec.from_file(str(ASSETS / file))
    _set_options(spec, timestep)
    info: dict = {}
    if scene in ("floor", "table"):
        _add_floor(spec)
    if scene == "table":
        info.update(_add_table(spec, *_TABLE[name]))
    return spec, info, default_site


def compile_robot(spec: mujoco.MjSpec, name: str, scene: Optional[str], site: str, scene_info: dict) -> "Robot":
    """Compile ``spec`` (from :func:`scene_spec`) into a single-arm :class:`Robot` with end-effector ``site``."""
    m = spec.compile()
    return Robot(name=name, scene=scene, model=m, arms=(_make_arm(m, name, site),), scene_info=dict(scene_info))



def load(name: str, scene: Optional[str] = "floor", *, timestep: float = 0.001, site: Optional[str] = None) -> Robot:
    """Compile an embedded robot in a scene.

    Args:
      name: one of :data:`ROBOTS` (``"panda"``, ``"panda_hand"``, ``"iiwa14"``).
      scene: ``None`` (bare arm), ``"floor"``, ``"table"`` or ``"pair"`` (see the module docstring).
      timestep: simulation step [s] (integrator ``implicitfast`` in every scene).
      site: end-effector site (default ``"flange"``; ``panda_hand`` also has ``"tcp"``).

    Raises:
      ValueError: unknown robot, scene or site (the message lists the available ones).
    """
    if name not in _FILES:
        raise ValueError(f"unknown robot {name!r}; available robots: {', '.join(ROBOTS)}")
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; available scenes: None, 'floor', 'table', 'pair'")
    if not (isinstance(timestep, (int, float)) and timestep > 0):
        raise ValueError(f"timestep must be a positive number, got {timestep!r}")
    file, default_site = _FILES[name]
    site = default_site if site is None else site
    path = str(ASSETS / file)
    info: dict = {}

    if scene != "pair":
        spec, info, _ = scene_spec(name, scene, timestep=timestep)
        return compile_robot(spec, name, scene, site, info)

    spec = mujoco.MjSpec()
    spec.modelname = f"{name}_pair"
    _set_options(spec, timestep)
    _add_floor(spec)
    homes = []
    for prefix, pos, yaw in _PAIR:
        child = mujoco.MjSpec.from_file(path)
        _set_options(child, timestep)
        homes.append(np.array(child.key("home").qpos, dtype=float))
        child.delete(child.key("home"))
        frame = spec.worldbody.add_frame(pos=list(pos), quat=_yaw_quat(yaw))
        spec.attach(child, prefix=prefix, frame=frame)
    _retag_own_bit(spec, _PAIR[1][0], _SECOND_OWN_BIT)
    m = spec.compile()
    qpos = m.qpos0.copy()
    for (prefix, _, _), home in zip(_PAIR, homes):
        arm = _make_arm(m, prefix.rstrip("/"), site, prefix=prefix)
        qpos[arm.qpos_adr] = home
    spec.add_key(name="home", qpos=qpos.tolist())
    m = spec.compile()
    arms = tuple(_make_arm(m, prefix.rstrip("/"), site, prefix=prefix) for prefix, _, _ in _PAIR)
    info["bases"] = {prefix.rstrip("/"): {"pos": pos, "yaw_deg": yaw} for prefix, pos, yaw in _PAIR}
    return Robot(name=name, scene=scene, model=m, arms=arms, scene_info=info)


def load_mjcf(path_or_xml: str, site: str, *, base_body: Optional[str] = None,
              joint_names: Optional[Sequence[str]] = None) -> Robot:
    """Wrap a user's own MJCF arm (a file path or an XML string) as a :class:`Robot` (scene ``None``).

    Args:
      path_or_xml: path to an MJCF file, or the XML text itself (starts with ``<``).
      site: the end-effector site.
      base_body: the body whose frame is the root frame; default: the parent of the body carrying the
        first arm joint.
      joint_names: the arm joints; default: the hinge/slide joints on the path from the base (or the
        world) to the site's body, base first.

    Velocity limits come from a custom ``<numeric name="dq_max">`` with one entry per arm joint if the
    model has one (else ``inf``), torque limits from the joints' actuators (ctrlrange x gear, forcerange)
    or ``actuatorfrcrange`` (else ``inf``), ``q_home`` from a keyframe ``home`` (else ``qpos0``).

    Raises:
      ValueError: unknown site/body/joint names (listing the available ones), or no arm joint found.
    """
    text = str(path_or_xml)
    if text.lstrip().startswith("<"):
        m = mujoco.MjModel.from_xml_string(text)
    else:
        if not Path(text).is_file():
            raise ValueError(f"MJCF file not found: {text!r}")
        m = mujoco.MjModel.from_xml_path(text)
    name = bytes(m.names).split(b"\0", 1)[0].decode() or "robot"
    arm = _make_arm(m, name, site, base_body=base_body, joint_names=joint_names)
    return Robot(name=name, scene=None, model=m, arms=(arm,))

