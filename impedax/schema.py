"""The one table of the controller's fields: shape, unit, meaning, and the checks each field gets.

Everything that needs to know what a field looks like reads it here: the class docstrings of
:mod:`impedax.types`, the checks of :mod:`impedax.validation` (at the Python boundary and in
:func:`impedax.step`'s per-call shape check), the batching of :func:`impedax.step` (which axes are batch
axes), the runtime fault flags (which fields are non-negative gains or quaternions) and the packed vector
layouts of :mod:`impedax.realtime`. A shape entry ``"n"`` is the number of joints
(``ControllerConfig.n_joints``).

Conventions: root frame (the robot's base), SI units, quaternions (w, x, y, z) of any non-zero scale,
6-vectors (translation, rotation).
"""

from __future__ import annotations

import dataclasses
from typing import Tuple, Union

Dim = Union[int, str]


@dataclasses.dataclass(frozen=True)
class Field:
    """One field of a controller pytree.

    Attributes:
      name: attribute name.
      shape: shape of one robot's value; ``"n"`` stands for the number of joints.
      unit: SI unit(s) ("-" for none).
      doc: one-line meaning (frame included).
      required: ``False`` for optional fields (``None`` = absent).
      non_negative: a gain: negative values are invalid.
      quaternion: a (w, x, y, z) quaternion: zero or non-finite is invalid.
      spd: a symmetric positive-definite matrix (checked at the Python boundary).
      boolean: a flag (packed as 0.0 / 1.0 in the realtime vectors).
    """

    name: str
    shape: Tuple[Dim, ...]
    unit: str
    doc: str
    required: bool = True
    non_negative: bool = False
    quaternion: bool = False
    spd: bool = False
    boolean: bool = False

    @property
    def ndim(self) -> int:
        """Rank of one robot's value (more leading axes are batch axes)."""
        return len(self.shape)

    def shape_for(self, n: int) -> Tuple[int, ...]:
        """The concrete shape for ``n`` joints."""
        return tuple(n if d == "n" else d for d in self.shape)


F = Field
_Q = "quaternion (w, x, y, z), any non-zero scale"

COMMAND = (
    F("position", (3,), "m", "reference position of the end-effector, root frame"),
    F("orientation", (4,), "-", f"reference orientation, {_Q}, root frame", quaternion=True),
    F("stiffness", (6,), "N/m x3, Nm/rad x3",
      "Cartesian stiffness diagonal K, root axes (end-effector axes with stiffness_frame='end_effector')",
      non_negative=True),
    F("nullspace_stiffness", (), "Nm/rad", "joint stiffness k_ns of the nullspace task", non_negative=True),
    F("damping_factors", (6,), "-", "damping ratios zeta: D_i = zeta_i 2 sqrt(K_i)", non_negative=True),
    F("nullspace_damping_factor", (), "-", "d_ns = zeta_ns 2 sqrt(k_ns)", non_negative=True),
    F("nullspace_q", ("n",), "rad (m for prismatic)", "nullspace joint target"),
    F("wrench", (6,), "N x3, Nm x3",
      "commanded wrench at the end-effector, root frame (end-effector frame with wrench_frame='end_effector')"),
    F("damping", (6,), "Ns/m x3, Nms/rad x3", "explicit Cartesian damping D; replaces the factor rule",
      required=False, non_negative=True),
    F("nullspace_damping", (), "Nms/rad", "explicit nullspace damping d_ns; replaces the factor rule",
      required=False, non_negative=True),
)

MEASUREMENT = (
    F("q", ("n",), "rad (m for prismatic)", "joint positions"),
    F("dq", ("n",), "rad/s (m/s)", "joint velocities"),
    F("position", (3,), "m", "end-effector position, root frame"),
    F("orientation", (4,), "-", f"end-effector orientation, {_Q}, root frame", quaternion=True),
    F("jacobian", (6, "n"), "m/rad, -",
      "geometric Jacobian at the end-effector origin, root frame, translation rows first"),
    F("mass_matrix", ("n", "n"), "kg m^2", "joint-space inertia M (for nullspace='dynamic')",
      required=False, spd=True),
    F("bias", ("n",), "Nm", "gravity + Coriolis torques (MuJoCo's qfrc_bias), for compensate_bias",
      required=False),
)

STATE = (
    F("position", (3,), "m", "filtered reference position, root frame"),
    F("orientation", (4,), "-", "filtered reference orientation, unit quaternion (w, x, y, z)", quaternion=True),
    F("stiffness", (6,), "N/m x3, Nm/rad x3", "filtered, saturated K", non_negative=True),
    F("damping", (6,), "Ns/m x3, Nms/rad x3", "filtered, saturated D", non_negative=True),
    F("nullspace_stiffness", (), "Nm/rad", "filtered, saturated k_ns", non_negative=True),
    F("nullspace_damping", (), "Nms/rad", "filtered, saturated d_ns", non_negative=True),
    F("nullspace_q", ("n",), "rad", "filtered nullspace target"),
    F("wrench", (6,), "N x3, Nm x3", "filtered, saturated wrench"),
    F("tau", ("n",), "Nm", "last rate-limited torque before bias compensation (the rate limiter's memory)"),
)

INFO = (
    F("pose_error", (6,), "m x3, rad x3",
      "current minus reference: position error and rotation vector of R R_d^T, root frame"),
    F("tau_task", ("n",), "Nm", "Cartesian impedance torque J^T (-K e - D J dq)"),
    F("tau_nullspace", ("n",), "Nm", "projected joint impedance torque"),
    F("tau_wrench", ("n",), "Nm", "J^T F"),
    F("tau_desired", ("n",), "Nm", "their sum, before the rate limiter (zeros while the torque is held)"),
    F("tau_bias", ("n",), "Nm", "bias compensation added after the rate limiter (zeros when off)"),
    F("measurement_fault", (), "-", "the measurement was invalid: non-finite q, dq, pose, Jacobian (or the "
      "mass matrix / bias the config uses), or a zero quaternion", boolean=True),
    F("command_fault", (), "-", "the command was invalid: non-finite field, negative gain or zero quaternion",
      boolean=True),
    F("state_fault", (), "-", "the state passed in had a non-finite value (it was restarted)", boolean=True),
    F("numeric_fault", (), "-", "the torque computed from valid inputs was non-finite (e.g. an indefinite "
      "mass matrix, an overflow)", boolean=True),
    F("fault", (), "-", "any of the four: the torque was not the control law's (stop the robot if it persists)",
      boolean=True),
)

FILTERS = (
    F("nullspace", (), "-", "filter parameter p in (0, 1] of the nullspace target"),
    F("stiffness", (), "-", "filter parameter p of K, D, k_ns, d_ns"),
    F("pose", (), "-", "filter parameter p of the reference pose"),
    F("wrench", (), "-", "filter parameter p of the wrench"),
)

#: Fields of each pytree class, by class name (no import of :mod:`impedax.types` here: no import circle).
SCHEMA = {"Command": COMMAND, "Measurement": MEASUREMENT, "ControllerState": STATE, "StepInfo": INFO,
          "FilterParams": FILTERS}


def fields(cls) -> Tuple[Field, ...]:
    """The fields of a pytree class (or its name)."""
    return SCHEMA[cls if isinstance(cls, str) else cls.__name__]


def field(cls, name: str) -> Field:
    for f in fields(cls):
        if f.name == name:
            return f
    raise KeyError(f"{cls if isinstance(cls, str) else cls.__name__} has no field {name!r}")


def core_ndim(cls) -> dict:
    """``{field: rank of one robot's value}``: any further leading axes are batch axes."""
    return {f.name: f.ndim for f in fields(cls)}


def attributes_doc(cls, indent: str = "      ") -> str:
    """The ``Attributes:`` section of a class docstring, generated from the schema."""
    lines = []
    for f in fields(cls):
        shape = "(" + ", ".join(str(d) for d in f.shape) + ("," if len(f.shape) == 1 else "") + ")"
        opt = "optional " if not f.required else ""
        unit = "" if f.unit == "-" else f" [{f.unit}]"
        lines.append(f"{indent}{f.name}: {opt}{shape} {f.doc}{unit}.")
    return "\n    Attributes:\n" + "\n".join(lines) + "\n"
