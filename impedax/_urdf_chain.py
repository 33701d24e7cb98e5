"""The constant arrays of a :class:`impedax.kinematics.SerialChain` from a parsed URDF (:mod:`impedax.urdf`).

Kinematics: every joint's motion is re-expressed about its local z axis (see :mod:`impedax.kinematics`).
Dynamics: body ``i`` lumps, in the joint frame ``F_i``, the inertials of joint i's child link and of every
link below it up to (not including) the next moving joint of the chain: links fixed to it, and subtrees that
leave the chain (a gripper's fingers, the rest of an arm beyond ``end_link``) taken at zero joint positions.
Links before the first moving joint sit on the fixed base and do not count.
"""

from __future__ import annotations

import warnings

import numpy as np

from impedax import urdf

SNAP = 1e-13
SUPPORTED = ("revolute", "continuous", "prismatic", "fixed")
GRAVITY = (0.0, 0.0, -9.81)


def z_to(axis: np.ndarray) -> np.ndarray:
    """A rotation ``A`` with ``A @ e_z == axis`` (unit); exact for the coordinate axes."""
    flip = axis[2] < 0.0
    b = -axis if flip else axis  # b_z >= 0: the minimal rotation z -> b is well conditioned
    v = np.array([-b[1], b[0], 0.0])  # e_z x b
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    a = np.eye(3) + vx + vx @ vx / (1.0 + b[2])
    return a @ np.diag([1.0, -1.0, -1.0]) if flip else a


def snap(x: np.ndarray, ones: bool) -> np.ndarray:
    x = np.where(np.abs(x) < SNAP, 0.0, x)
    if ones:
        x = np.where(np.abs(x - 1.0) < SNAP, 1.0, x)
        x = np.where(np.abs(x + 1.0) < SNAP, -1.0, x)
    return x


def _path(robot: urdf.Robot, end_link: str, base_link):
    links, source = robot.links, robot.source
    for role, name in (("end_link", end_link), ("base_link", base_link)):
        if name is not None and name not in links:
            known = ", ".join(repr(n) for n in list(links)[:40])
            raise ValueError(f"{role} {name!r} is not a link of the URDF {source} (links: {known})")
    parent_joint = {}
    for j in robot.joints:
        for ln in (j.parent, j.child):
            if ln not in links:
                raise ValueError(f"URDF {source}: joint {j.name!r} refers to link {ln!r}, which is not defined")
        if j.child in parent_joint:
            raise ValueError(f"URDF {source}: link {j.child!r} is the child of two joints "
                             f"({parent_joint[j.child].name!r} and {j.name!r}); a URDF must be a tree")
        parent_joint[j.child] = j
    path, link, seen = [], end_link, set()
    while link != base_link:
        if link in seen:
            raise ValueError(f"URDF {source}: the joints above link {link!r} form a cycle")
        seen.add(link)
        j = parent_joint.get(link)
        if j is None:
            if base_link is None:
                break
            raise ValueError(f"base_link {base_link!r} is not an ancestor of end_link {end_link!r} in the URDF "
                             f"{source} (going up from {end_link!r} reaches the root {link!r})")
        path.append(j)
        link = j.parent
    path.reverse()
    return path, link, parent_joint


def _root_rotation(base: str, parent_joint: dict) -> np.ndarray:
    """Rotation of the base link in the URDF root's frame (joints above the base at zero position)."""
    r, link, seen = np.eye(3), base, set()
    while link in parent_joint and link not in seen:
        seen.add(link)
        j = parent_joint[link]
        r = j.rot @ r
        link = j.parent
    return r


def _lump(robot: urdf.Robot, start: str, stop, children: dict):
    """``(mass, first moment, inertia about the origin, any inertial)`` of the links below ``start`` (included)
    up to ``stop`` (excluded), in ``start``'s link frame, other joints at zero position."""
    mass, h, ibar, found = 0.0, np.zeros(3), np.zeros((3, 3)), False
    stack, seen = [(start, np.eye(3), np.zeros(3))], set()
    while stack:
        name, r, t = stack.pop()
        if name in seen:  # pragma: no cover (the tree check rules out cycles below the path)
            continue
        seen.add(name)
        ine = robot.links[name].inertial
        if ine is not None:
            found = True
            c = t + r @ ine.xyz
            rr = r @ ine.rot
            mass += ine.mass
            h = h + ine.mass * c
            ibar = ibar + rr @ ine.inertia @ rr.T + ine.mass * (c @ c * np.eye(3) - np.outer(c, c))
        for j in children.get(name, ()):
            if j.child != stop:
                stack.append((j.child, r @ j.rot, t + r @ j.xyz))
    return mass, h, ibar, found


def build(robot: urdf.Robot, end_link: str, base_link=None) -> dict:
    """The :class:`SerialChain` fields (float64 numpy) of the path ``base_link -> end_link``."""
    path, base, parent_joint = _path(robot, end_link, base_link)
    children = {}
    for j in robot.joints:
        children.setdefault(j.parent, []).append(j)

    rots, transs, link_rots, moving = [], [], [], []
    q_min, q_max, dq_max, tau_max, damping, friction = [], [], [], [], [], []
    r_acc, t_acc = np.eye(3), np.zeros(3)
    for j in path:
        jt = j.type
        if jt not in SUPPORTED:
            raise ValueError(f"joint {j.name!r} (link {j.parent!r} -> link {j.child!r}) has type {jt!r}, which is "
                             f"not supported (supported: {', '.join(SUPPORTED)})")
        t_acc = t_acc + r_acc @ j.xyz
        r_acc = r_acc @ j.rot
        if jt == "fixed":
            continue
        norm = np.linalg.norm(j.axis)
        if not np.isfinite(norm) or norm < 1e-12:
            raise ValueError(f"joint {j.name!r} (link {j.parent!r} -> link {j.child!r}) has a zero axis "
                             f"{j.axis.tolist()}")
        a = z_to(j.axis / norm)
        rots.append(r_acc @ a)
        transs.append(t_acc)
        link_rots.append(a.T)
        r_acc, t_acc = a.T, np.zeros(3)
        moving.append(j)
        if jt == "continuous":
            lo, hi = -np.inf, np.inf
        else:
            lo = -np.inf if j.lower is None else j.lower
            hi = np.inf if j.upper is None else j.upper
        q_min.append(lo)
        q_max.append(hi)
        dq_max.append(np.inf if j.velocity is None else j.velocity)
        tau_max.append(np.inf if j.effort is None else j.effort)
        damping.append(j.damping)
        friction.append(j.friction)
    rots.append(r_acc)
    transs.append(t_acc)

    n = len(moving)
    mass, com, inertia, any_inertial = np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3, 3)), False
    for i, j in enumerate(moving):
        stop = moving[i + 1].child if i + 1 < n else None
        m, h, ibar, found = _lump(robot, j.child, stop, children)
        any_inertial |= found
        lr = link_rots[i]  # link coordinates -> F_i coordinates
        h, ibar = lr @ h, lr @ ibar @ lr.T
        c = h / m if m > 0.0 else np.zeros(3)
        mass[i], com[i] = m, c
        ic = ibar - m * (c @ c * np.eye(3) - np.outer(c, c))
        inertia[i] = 0.5 * (ic + ic.T)
    if any_inertial:
        for i, j in enumerate(moving):
            if not mass[i:].any() and not inertia[i:].any():
                warnings.warn(f"URDF {robot.source}: nothing after joint {j.name!r} has an <inertial>: the joints from "
                              f"there on move no mass, so the mass matrix is singular (nullspace='dynamic' fails)",
                              RuntimeWarning, stacklevel=3)
                break
    gravity = _root_rotation(base, parent_joint).T @ np.asarray(GRAVITY)
    return dict(
        rot=snap(np.stack(rots), ones=True).reshape(n + 1, 3, 3),
        trans=snap(np.stack(transs), ones=False).reshape(n + 1, 3),
        link_rot=(snap(np.array(link_rots), ones=True) if n else np.zeros((0, 3, 3))).reshape(n, 3, 3),
        q_min=np.asarray(q_min, np.float64).reshape(n),
        q_max=np.asarray(q_max, np.float64).reshape(n),
        dq_max=np.asarray(dq_max, np.float64).reshape(n),
        tau_max=np.asarray(tau_max, np.float64).reshape(n),
        mass=mass, com=com, inertia=inertia,
        damping=np.asarray(damping, np.float64).reshape(n),
        friction=np.asarray(friction, np.float64).reshape(n),
        gravity_vector=snap(gravity, ones=False),
        joint_types=tuple("prismatic" if j.type == "prismatic" else "revolute" for j in moving),
        joint_names=tuple(j.name for j in moving),
        link_names=tuple(j.child for j in moving) + (end_link,),
        base_link=base,
        end_link=end_link,
        has_inertials=bool(any_inertial),
    )
