"""A wiping tool on the flange: the embedded robot on the ``"table"`` scene with a rigid stick ending in a
compliant spherical pad on the flange axis.

Without a tool, the arm touches the table with its wrist capsule (``link7_c0`` of the Panda), whose lowest
point is ~2-3 cm off the flange axis. Dragged along the table with friction 0.5, that off-axis contact
makes a friction-induced vibration: the friction moment tilts the wrist, the contact point lifts off and
falls back, and the contact force alternates 0 / ~20 N every few milliseconds (the mean is right, each
step is not), with either friction cone, any ``solref`` damping ratio, at 0.5 ms steps, and for any
controller gains tried; it depends on the wiping direction and disappears with zero friction.

A tool whose tip is a sphere on the flange axis gives one contact point below the flange, but with
MuJoCo's default contact softness (solref 0.02 s, solimp 0.9-0.95: ~60 um of penetration at 10 N) the same
vibration remains (5 cm/s: 31 % of the steps without contact). A compliant pad, as a wiping sponge is,
removes it: ``solref`` time constant 0.1 s and ``solimp`` 0.5-0.6 over 5 mm. Measured with
``impedance_policy`` + ``Gains.wiping()``, 10 N, over the last 0.5 s of sliding: per-step spread 0.011 N
(std) at 5 cm/s, 0.003 N at 2 cm/s; the vibration comes back at 10 cm/s. Elliptic cones, impratio,
noslip iterations and a 0.5 ms timestep did not remove it; only the contact softness did.
"""

from __future__ import annotations

import mujoco

from impedax.robots import loader as _loader

#: Default tool: stick length from the flange to the tip sphere's lowest point [m], tip radius [m],
#: tool mass [kg] and the pad's contact softness (MuJoCo ``solref``: time constant [s], damping ratio).
TOOL_LENGTH, TIP_RADIUS, TOOL_MASS = 0.10, 0.015, 0.2
PAD_SOLREF, PAD_SOLIMP = (0.1, 1.0), (0.5, 0.6, 0.005, 0.5, 2.0)


def wiping_robot(name: str = "panda", *, tool_length: float = TOOL_LENGTH, tip_radius: float = TIP_RADIUS,
                 tool_mass: float = TOOL_MASS, pad_solref=PAD_SOLREF, pad_solimp=PAD_SOLIMP,
                 timestep: float = 0.001):
    """The embedded robot ``name`` on the ``"table"`` scene with a wiping tool on its flange.

    The tool is a body fixed to the flange (frame of the ``flange`` site): a visual stick (no collisions)
    and a collision sphere of radius ``tip_radius`` centred ``tool_length - tip_radius`` along the flange
    z axis, so its lowest point is ``tool_length`` below the flange when the tool points down. The tip
    touches only the environment (table, floor), never the arm, and has ``priority`` 1, so its
    ``pad_solref``/``pad_solimp`` and the table's friction set the contact. The tool's mass
    ``tool_mass`` [kg] is part of the flange body's dynamics (gravity-compensated like the rest).

    Returns:
      a :class:`impedax.robots.Robot` with ``scene_info["tool_length"]``, ``["tip_radius"]`` and
      ``["tool_geom"]`` (the tip geom's name) added to the table's info.

    Raises:
      ValueError: unknown robot or non-positive sizes.
    """
    if name not in _loader.ROBOTS:
        raise ValueError(f"unknown robot {name!r}; available robots: {', '.join(_loader.ROBOTS)}")
    if not (tool_length > 0 and 0 < tip_radius <= tool_length / 2 and tool_mass > 0):
        raise ValueError("tool_length > 0, 0 < tip_radius <= tool_length / 2 and tool_mass > 0 are required")
    spec, info, site = _loader.scene_spec(name, "table", timestep=timestep)
    flange = next(s for s in spec.sites if s.name == site)
    body = flange.parent.add_body(name="tool", pos=list(flange.pos), quat=list(flange.quat), mass=float(tool_mass),
                                  ipos=[0.0, 0.0, tool_length / 2],
                                  inertia=[tool_mass * tool_length ** 2 / 12] * 2 + [tool_mass * tip_radius ** 2 / 2])
    body.add_geom(name="tool_stick", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.006, (tool_length - tip_radius) / 2, 0],
                  pos=[0.0, 0.0, (tool_length - tip_radius) / 2], contype=0, conaffinity=0, group=1, density=0,
                  rgba=[0.3, 0.3, 0.35, 1])
    body.add_geom(name="tool_tip", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[tip_radius, 0, 0],
                  pos=[0.0, 0.0, tool_length - tip_radius], contype=0, conaffinity=_loader.ENV_CONTYPE,
                  density=0, priority=1, solref=list(map(float, pad_solref)), solimp=list(map(float, pad_solimp)),
                  friction=list(_loader.TABLE_FRICTION), condim=3, rgba=[0.2, 0.5, 0.9, 1])
    info.update(tool_length=float(tool_length), tip_radius=float(tip_radius), tool_geom="tool_tip")
    return _loader.compile_robot(spec, name, "table", site, info)
