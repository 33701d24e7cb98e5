"""A URDF reader for rigid-body kinematics and dynamics (``xml.etree`` only: no torch, no ROS).

:func:`parse` reads the parts of a URDF that carry kinematics or inertia: every ``<link>``'s ``<inertial>``
and every ``<joint>``'s type, parent, child, ``<origin>``, ``<axis>``, ``<limit>``, ``<dynamics>`` (and the
name of a ``<mimic>`` leader, recorded but not used). Everything else is skipped *without being parsed*:
``<visual>``, ``<collision>``, ``<material>``, ``<transmission>``, ``<gazebo>``, ``<ros2_control>``,
``<mujoco>``, ``<calibration>``, ``<safety_controller>`` and any unknown tag, so a vendor file whose
``<transmission>`` holds ``<mechanicalReduction>reduction</mechanicalReduction>`` loads. A malformed element
that matters (a number that does not parse, a vector of the wrong length, a required attribute missing, a
negative mass) is a :class:`URDFError` (a ``ValueError``) naming the source, the element and the attribute.

Conventions (the URDF specification's): lengths in m, angles in rad, mass in kg, inertia in kg m^2 about the
centre of mass in the ``<inertial><origin>`` frame; ``rpy`` is fixed-axis roll-pitch-yaw,
``R = Rz(yaw) Ry(pitch) Rx(roll)``; an omitted ``<origin>`` (or attribute of it) is zero, an omitted
``<axis>`` is (1, 0, 0).
"""

from __future__ import annotations

import dataclasses
import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Optional

import numpy as np

__all__ = ["URDFError", "Inertial", "Link", "Joint", "Robot", "parse", "read_source", "rpy_matrix"]


class URDFError(ValueError):
    """A URDF that cannot be read: the message names the source, the element and the attribute."""


@dataclasses.dataclass(frozen=True)
class Inertial:
    """A link's ``<inertial>``: ``mass`` [kg], centre of mass ``xyz`` [m] and inertia frame rotation ``rot``
    (3x3) in the link frame, ``inertia`` (3x3) [kg m^2] about the centre of mass in the inertia frame."""

    mass: float
    xyz: np.ndarray
    rot: np.ndarray
    inertia: np.ndarray


@dataclasses.dataclass(frozen=True)
class Link:
    name: str
    inertial: Optional[Inertial]


@dataclasses.dataclass(frozen=True)
class Joint:
    """A ``<joint>``: ``xyz``/``rot`` the child frame in the parent link frame at zero joint position; ``axis``
    (unit-free, as written; (1, 0, 0) when omitted); limits ``None`` when absent; ``damping`` [Nm s/rad or
    N s/m] and ``friction`` [Nm or N] from ``<dynamics>`` (0 when absent); ``mimic`` the leader's name or None."""

    name: str
    type: str
    parent: str
    child: str
    xyz: np.ndarray
    rot: np.ndarray
    axis: np.ndarray
    lower: Optional[float] = None
    upper: Optional[float] = None
    effort: Optional[float] = None
    velocity: Optional[float] = None
    damping: float = 0.0
    friction: float = 0.0
    mimic: Optional[str] = None


@dataclasses.dataclass(frozen=True)
class Robot:
    name: str
    links: dict  # name -> Link, in file order
    joints: tuple  # Joint, in file order
    source: str


def rpy_matrix(rpy) -> np.ndarray:
    """URDF ``rpy``: fixed-axis x-y-z rotations, ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def read_source(src) -> tuple[bytes, str]:
    """``(bytes, source name)`` of a path (str or PathLike) or of the URDF XML text (str or bytes)."""
    if isinstance(src, bytes):
        return src, "<string>"
    if isinstance(src, os.PathLike) or (isinstance(src, str) and not src.lstrip().startswith("<")):
        path = Path(src)
        if not path.is_file():
            raise URDFError(f"URDF file {str(src)!r} not found (pass a file path or the URDF XML text)")
        return path.read_bytes(), str(path)
    if isinstance(src, str):
        return src.encode("utf-8"), "<string>"
    raise TypeError(f"expected a URDF path or the URDF text, got {type(src).__name__}")


class _Reader:
    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, msg: str):
        raise URDFError(f"cannot parse URDF {self.source}: {where}: {msg}")

    def attr(self, el, name: str, where: str, required: bool = True) -> Optional[str]:
        v = el.get(name)
        if v is None and required:
            self.fail(where, f"<{el.tag}> needs the attribute {name!r}")
        return v

    def floats(self, el, name: str, where: str, count: int, default=None, finite: bool = True) -> np.ndarray:
        text = el.get(name)
        if text is None:
            if default is None:
                self.fail(where, f"<{el.tag}> needs the attribute {name!r}")
            return np.asarray(default, dtype=np.float64)
        try:
            vals = [float(t) for t in text.split()]
        except ValueError:
            self.fail(where, f"<{el.tag} {name}={text!r}>: expected {count} number(s)")
        if len(vals) != count or any(math.isnan(v) for v in vals) or (finite and not all(map(math.isfinite, vals))):
            self.fail(where, f"<{el.tag} {name}={text!r}>: expected {count} finite number(s)")
        return np.asarray(vals, dtype=np.float64)

    def one(self, parent, tag: str, where: str):
        found = parent.findall(tag)
        if len(found) > 1:
            self.fail(where, f"{len(found)} <{tag}> elements (at most one)")
        return found[0] if found else None

    def origin(self, parent, where: str) -> tuple[np.ndarray, np.ndarray]:
        o = self.one(parent, "origin", where)
        if o is None:
            return np.zeros(3), np.eye(3)
        xyz = self.floats(o, "xyz", where, 3, default=np.zeros(3))
        rpy = self.floats(o, "rpy", where, 3, default=np.zeros(3))
        return xyz, rpy_matrix(rpy)

    def inertial(self, link, where: str) -> Optional[Inertial]:
        el = self.one(link, "inertial", where)
        if el is None:
            return None
        where = f"{where} <inertial>"
        xyz, rot = self.origin(el, where)
        m = self.one(el, "mass", where)
        if m is None:
            self.fail(where, "needs a <mass value=...> element")
        mass = float(self.floats(m, "value", where, 1)[0])
        if mass < 0.0:
            self.fail(where, f"<mass value={m.get('value')!r}>: the mass must be >= 0")
        i = self.one(el, "inertia", where)
        if i is None:
            self.fail(where, "needs an <inertia ixx=... ixy=... ixz=... iyy=... iyz=... izz=...> element")
        v = {k: float(self.floats(i, k, where, 1)[0]) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
        inertia = np.array([[v["ixx"], v["ixy"], v["ixz"]], [v["ixy"], v["iyy"], v["iyz"]],
                            [v["ixz"], v["iyz"], v["izz"]]])
        return Inertial(mass=mass, xyz=xyz, rot=rot, inertia=inertia)

    def joint(self, el) -> Joint:
        name = self.attr(el, "name", "a <joint>")
        where = f"joint {name!r}"
        jtype = self.attr(el, "type", where)
        links = {}
        for tag in ("parent", "child"):
            sub = self.one(el, tag, where)
            if sub is None:
                self.fail(where, f"needs a <{tag} link=...> element")
            links[tag] = self.attr(sub, "link", where)
        xyz, rot = self.origin(el, where)
        axis_el = self.one(el, "axis", where)
        axis = np.array([1.0, 0.0, 0.0]) if axis_el is None else self.floats(axis_el, "xyz", where, 3)
        kw = {}
        lim = self.one(el, "limit", where)
        if lim is not None:
            for key in ("lower", "upper"):
                if lim.get(key) is not None:
                    kw[key] = float(self.floats(lim, key, where, 1, finite=False)[0])
            for key in ("effort", "velocity"):
                kw[key] = float(self.floats(lim, key, where, 1, finite=False)[0])  # required by the spec
        dyn = self.one(el, "dynamics", where)
        if dyn is not None:
            for key in ("damping", "friction"):
                if dyn.get(key) is not None:
                    kw[key] = float(self.floats(dyn, key, where, 1)[0])
        mimic = self.one(el, "mimic", where)
        if mimic is not None:
            kw["mimic"] = mimic.get("joint")
        return Joint(name=name, type=jtype, parent=links["parent"], child=links["child"], xyz=xyz, rot=rot,
                     axis=axis, **kw)


def parse(src) -> Robot:
    """Read a URDF (a path or the XML text): its links' inertials and its joints (see the module docstring).

    Raises:
      URDFError: not XML, the root is not ``<robot>``, a duplicate link or joint name, or a malformed element
        that carries kinematics or inertia (the message names it).
    """
    data, source = read_source(src)
    try:
        root = ET.fromstring(data)
    except ET.ParseError as e:
        raise URDFError(f"cannot parse URDF {source}: invalid XML: {e}") from e
    for el in root.iter():  # a default namespace (<robot xmlns="...">) does not change what the tags mean
        if isinstance(el.tag, str) and el.tag.startswith("{"):
            el.tag = el.tag.split("}", 1)[1]
    if root.tag != "robot":
        raise URDFError(f"cannot parse URDF {source}: the root element is <{root.tag}>, not <robot>")
    r = _Reader(source)
    links, joints, jnames = {}, [], set()
    for el in root:
        if el.tag == "link":
            name = r.attr(el, "name", "a <link>")
            if name in links:
                r.fail(f"link {name!r}", "defined twice")
            links[name] = Link(name=name, inertial=r.inertial(el, f"link {name!r}"))
        elif el.tag == "joint":
            j = r.joint(el)
            if j.name in jnames:
                r.fail(f"joint {j.name!r}", "defined twice")
            jnames.add(j.name)
            joints.append(j)
        # anything else (transmission, gazebo, material, unknown tags): not read
    return Robot(name=root.get("name", ""), links=links, joints=tuple(joints), source=source)
