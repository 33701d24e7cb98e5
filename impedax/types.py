"""The controller's pytrees: what the user commands, what the robot measures, what the controller carries.

Conventions (everywhere in impedax):
- root frame: the robot's base frame; positions in m, orientations as quaternions **(w, x, y, z)**
  (MuJoCo's order; any non-zero scale, the sign does not matter);
- 6-vectors are (translation, rotation): stiffness (N/m x3, Nm/rad x3), wrench (N x3, Nm x3);
- Jacobians are 6 x n, translation rows first, at the end-effector origin, in the root frame.

Every field is an array leaf; an optional field is ``None`` when absent. A leading batch shape (any
number of axes) on the leaves is allowed: :func:`impedax.step` maps over it.
"""

from __future__ import annotations

from typing import Any, Optional

import jax.numpy as jnp
import numpy as np

from impedax import schema
from impedax._struct import pytree_dataclass
from impedax.validation import to_array, validate_command, validate_measurement

Array = Any

#: Default Cartesian stiffness of :meth:`Command.create` (N/m x3, Nm/rad x3), as the reference library uses.
DEFAULT_STIFFNESS = (500.0, 500.0, 500.0, 50.0, 50.0, 50.0)


def _documented(cls):
    """Append the schema's ``Attributes:`` section to the class docstring (one source for shapes and units)."""
    cls.__doc__ = (cls.__doc__ or "").rstrip() + "\n" + schema.attributes_doc(cls)
    return cls


@_documented
@pytree_dataclass
class Command:
    """What the user asks for; the controller low-pass filters every target in it.

    (The Attributes section below is generated from :data:`impedax.schema.COMMAND`.)
    """

    position: Array
    orientation: Array
    stiffness: Array
    nullspace_stiffness: Array
    damping_factors: Array
    nullspace_damping_factor: Array
    nullspace_q: Array
    wrench: Array
    damping: Optional[Array] = None
    nullspace_damping: Optional[Array] = None

    @classmethod
    def create(
        cls,
        position,
        orientation,
        nullspace_q,
        stiffness=DEFAULT_STIFFNESS,
        nullspace_stiffness=0.0,
        damping_factors=1.0,
        nullspace_damping_factor=1.0,
        wrench=None,
        damping=None,
        nullspace_damping=None,
        dtype=None,
    ) -> "Command":
        """Build a validated command from array-likes; scalars broadcast (``damping_factors=1.0``).

        Raises ``ValueError`` naming the field for wrong shapes, NaN/inf, negative gains or a zero quaternion,
        :class:`impedax.validation.InputTypeError` for strings, complex numbers and other non-numbers.
        """
        dtype = dtype or jnp.result_type(float)
        arr = lambda name, x: to_array("Command", name, x, dtype)  # noqa: E731
        position, orientation, nullspace_q = (arr(k, x) for k, x in (
            ("position", position), ("orientation", orientation), ("nullspace_q", nullspace_q)))
        n = np.shape(nullspace_q)[-1] if np.ndim(nullspace_q) else None
        batch = np.shape(position)[:-1]

        def full(name, x, shape):
            x = arr(name, x)
            if x is None:
                return None
            try:
                return jnp.broadcast_to(x, shape)
            except (ValueError, TypeError) as e:
                raise ValueError(f"Command.{name}: cannot broadcast shape {np.shape(x)} to {shape}") from e

        cmd = cls(
            position=position,
            orientation=orientation,
            stiffness=full("stiffness", stiffness, batch + (6,)),
            nullspace_stiffness=full("nullspace_stiffness", nullspace_stiffness, batch),
            damping_factors=full("damping_factors", damping_factors, batch + (6,)),
            nullspace_damping_factor=full("nullspace_damping_factor", nullspace_damping_factor, batch),
            nullspace_q=nullspace_q,
            wrench=full("wrench", 0.0 if wrench is None else wrench, batch + (6,)),
            damping=full("damping", damping, batch + (6,)),
            nullspace_damping=full("nullspace_damping", nullspace_damping, batch),
        )
        validate_command(cmd, n_joints=n)
        return cmd

    @classmethod
    def hold(cls, measurement: "Measurement", **kwargs) -> "Command":
        """A command that holds the measured pose and joint configuration (``kwargs`` go to :meth:`create`)."""
        return cls.create(measurement.position, measurement.orientation, measurement.q, **kwargs)


@_documented
@pytree_dataclass
class Measurement:
    """The robot's state as the controller needs it, all in the root frame.

    (Attributes: from :data:`impedax.schema.MEASUREMENT`.)
    """

    q: Array
    dq: Array
    position: Array
    orientation: Array
    jacobian: Array
    mass_matrix: Optional[Array] = None
    bias: Optional[Array] = None

    @classmethod
    def create(cls, q, dq, position, orientation, jacobian, mass_matrix=None, bias=None, dtype=None) -> "Measurement":
        """Build a validated measurement from array-likes (``ValueError`` naming the field on bad input).

        Also checks that ``mass_matrix`` is symmetric positive definite.
        """
        dtype = dtype or jnp.result_type(float)
        vals = dict(q=q, dq=dq, position=position, orientation=orientation, jacobian=jacobian,
                    mass_matrix=mass_matrix, bias=bias)
        m = cls(**{k: to_array("Measurement", k, x, dtype) for k, x in vals.items()})
        validate_measurement(m)
        return m


@_documented
@pytree_dataclass
class ControllerState:
    """Everything the controller carries between steps (the filtered targets and the rate limiter's memory).

    :func:`impedax.step` never stores a non-finite value in it. (Attributes: from :data:`impedax.schema.STATE`.)
    """

    position: Array
    orientation: Array
    stiffness: Array
    damping: Array
    nullspace_stiffness: Array
    nullspace_damping: Array
    nullspace_q: Array
    wrench: Array
    tau: Array


@_documented
@pytree_dataclass
class StepInfo:
    """Diagnostics of one control step (root frame, Nm for torques), with the step's fault flags.

    The flags are booleans with the batch shape (``()`` for one robot). ``fault`` (any flag; ``ok`` is its
    negation) means the torque was not the control law's: it was ramped towards zero (measurement or numeric
    fault) or computed from the last valid targets (command fault). See ``docs/GUIDE.md`` ("Bad input and
    faults"). (Attributes: from :data:`impedax.schema.INFO`; the flags default to ``None`` only so that code
    building a ``StepInfo`` by hand keeps working.)
    """

    pose_error: Array
    tau_task: Array
    tau_nullspace: Array
    tau_wrench: Array
    tau_desired: Array
    tau_bias: Array
    measurement_fault: Array = None
    command_fault: Array = None
    state_fault: Array = None
    numeric_fault: Array = None
    fault: Array = None

    @property
    def ok(self):
        """``True`` where the step had no fault (the torque is the control law's): ``~fault``."""
        return ~self.fault


#: Rank of each field of a single robot's pytree (anything more is a batch axis), from :mod:`impedax.schema`.
CORE_NDIM = {cls: schema.core_ndim(cls) for cls in (Command, Measurement, ControllerState, StepInfo)}
