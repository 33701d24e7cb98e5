"""Static controller settings: hashable, so a config is a static argument of ``jax.jit``."""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Optional, Tuple, Union

from impedax.validation import InputTypeError

Limit = Optional[Union[float, Tuple[float, ...]]]

NULLSPACE_MODES = ("damped", "exact", "dynamic")
FRAMES = ("root", "end_effector")


def _real(name: str, v) -> float:
    """``float(v)`` for a real number (numpy scalars included); strings, bools, complex are type errors."""
    if isinstance(v, (bool, str, bytes)) or not isinstance(v, numbers.Real):
        if not (hasattr(v, "dtype") and getattr(v, "ndim", 1) == 0 and v.dtype.kind in "iuf"):
            raise InputTypeError(f"ControllerConfig.{name}: expected a real number, got {type(v).__name__} {v!r}")
    return float(v)


def _as_limit(name: str, value, size: int) -> Limit:
    """Normalise a saturation limit to ``None`` or a tuple of ``size`` floats."""
    if value is None:
        return None
    if isinstance(value, (str, bytes)):
        raise InputTypeError(f"ControllerConfig.{name}: expected a number or {size} numbers, got {value!r}")
    vals = tuple(_real(name, v) for v in (value if hasattr(value, "__len__") else [value] * size))
    if len(vals) != size:
        raise ValueError(f"ControllerConfig.{name}: expected a scalar or {size} values, got {len(vals)}")
    if any(math.isnan(v) for v in vals):
        raise ValueError(f"ControllerConfig.{name}: NaN in limit")
    if name.endswith("_min") and any(v == math.inf for v in vals):
        raise ValueError(f"ControllerConfig.{name}: a lower limit of +inf clamps everything to inf")
    if (name.endswith("_max") or name == "torque_limit") and any(v == -math.inf for v in vals):
        raise ValueError(f"ControllerConfig.{name}: an upper limit of -inf clamps everything to -inf")
    return vals


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Settings that do not change while the controller runs.

    Attributes:
      n_joints: number of joints n (any; the reference library hard-codes 7).
      update_frequency: control rate f [Hz]; the filters are defined per step at this rate.
      filter_nullspace, filter_stiffness, filter_pose, filter_wrench: filter parameters p in (0, 1]: the
        fraction of a step change reached after one second (the reference's definition); 1 = no filtering.
      delta_tau_max: rate limit per joint [Nm per control step]; ``inf`` disables it.
      pinv_damping: lambda of the damped pseudo-inverse ``(J J^T + lambda^2 I)^-1 J`` ("damped" nullspace).
      nullspace: "damped" (the reference's projector), "exact" (``I - J^+ J`` from an SVD with singular
        values below ``rcond * s_max`` dropped) or "dynamic" (dynamically consistent, needs ``mass_matrix``).
      rcond: relative singular-value cut-off of the "exact" and "dynamic" projectors.
      exact_solver: numerics of the "exact" projector: "svd" (exact to rounding, an SVD per step) or
        "cholesky" (``I - J^T (J J^T + mu I)^-1 J`` with ``mu ~ max(rcond^2, 10 eps) trace(J J^T) / 6``: no SVD,
        the damped law's cost, smooth; leaks ``~mu / s_min^2`` of the torque into the task space).
      stiffness_min/max, damping_min/max: saturation of the filtered K and D (scalar or 6 values).
      nullspace_stiffness_min/max, nullspace_damping_min/max: saturation of k_ns, d_ns (scalars).
      wrench_min/max: saturation of the filtered wrench (scalar or 6 values) [N, Nm].
      stiffness_frame, wrench_frame: "root" (default) or "end_effector" (the axes of K, D and of the wrench
        rotate with the measured end-effector orientation at every step).
      compensate_bias: add the measured ``bias`` (gravity + Coriolis) after the rate limiter, as a robot's
        firmware does; off by default (Franka and KUKA compensate gravity themselves).
      torque_limit: optional per-joint limit (scalar or n values) on the final torque [Nm].
    """

    n_joints: int
    update_frequency: float = 1000.0
    filter_nullspace: float = 0.1
    filter_stiffness: float = 0.1
    filter_pose: float = 0.1
    filter_wrench: float = 0.1
    delta_tau_max: float = 1.0
    pinv_damping: float = 0.2
    nullspace: str = "damped"
    rcond: float = 1e-6
    exact_solver: str = "svd"
    stiffness_min: Limit = None
    stiffness_max: Limit = None
    damping_min: Limit = None
    damping_max: Limit = None
    nullspace_stiffness_min: Optional[float] = None
    nullspace_stiffness_max: Optional[float] = None
    nullspace_damping_min: Optional[float] = None
    nullspace_damping_max: Optional[float] = None
    wrench_min: Limit = None
    wrench_max: Limit = None
    stiffness_frame: str = "root"
    wrench_frame: str = "root"
    compensate_bias: bool = False
    torque_limit: Limit = None

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen: normalise once here)
        nj = self.n_joints
        if isinstance(nj, bool) or not isinstance(nj, numbers.Integral):
            raise InputTypeError(f"ControllerConfig.n_joints must be a positive int, got {nj!r}")
        if nj < 1:
            raise ValueError(f"ControllerConfig.n_joints must be a positive int, got {nj!r}")
        set_("n_joints", int(nj))  # numpy integers accepted, stored as int (hash/eq as the int)
        for name in ("update_frequency", "delta_tau_max", "pinv_damping", "rcond"):
            v = _real(name, getattr(self, name))
            set_(name, v)
            if math.isnan(v) or v < 0 or (name != "delta_tau_max" and math.isinf(v)) or (
                    name == "update_frequency" and v == 0):
                raise ValueError(f"ControllerConfig.{name} must be positive and finite, got {v}" if
                                 name != "delta_tau_max" else f"ControllerConfig.{name} must be positive, got {v}")
        if self.delta_tau_max == 0:
            raise ValueError("ControllerConfig.delta_tau_max must be > 0 (use inf to disable the rate limiter)")
        for name in ("filter_nullspace", "filter_stiffness", "filter_pose", "filter_wrench"):
            v = _real(name, getattr(self, name))
            set_(name, v)
            if not 0.0 < v <= 1.0:
                raise ValueError(f"ControllerConfig.{name} must be in (0, 1], got {v}")
        if self.nullspace not in NULLSPACE_MODES:
            raise ValueError(f"ControllerConfig.nullspace must be one of {NULLSPACE_MODES}, got {self.nullspace!r}")
        if self.exact_solver not in ("svd", "cholesky"):
            raise ValueError(f"ControllerConfig.exact_solver must be 'svd' or 'cholesky', got {self.exact_solver!r}")
        for name in ("stiffness_frame", "wrench_frame"):
            if getattr(self, name) not in FRAMES:
                raise ValueError(f"ControllerConfig.{name} must be one of {FRAMES}, got {getattr(self, name)!r}")
        for name, size in (("stiffness", 6), ("damping", 6), ("wrench", 6), ("nullspace_stiffness", 1),
                           ("nullspace_damping", 1)):
            lo = _as_limit(name + "_min", getattr(self, name + "_min"), size)
            hi = _as_limit(name + "_max", getattr(self, name + "_max"), size)
            if size == 1:
                lo, hi = (None if lo is None else lo[0]), (None if hi is None else hi[0])
            set_(name + "_min", lo)
            set_(name + "_max", hi)
            if lo is not None and hi is not None and any(a > b for a, b in zip(*(
                    (x if isinstance(x, tuple) else (x,)) for x in (lo, hi)))):
                raise ValueError(f"ControllerConfig.{name}_min exceeds {name}_max")
            if name != "wrench" and lo is not None and min(lo if isinstance(lo, tuple) else (lo,)) < 0:
                raise ValueError(f"ControllerConfig.{name}_min must be >= 0")
        tl = _as_limit("torque_limit", self.torque_limit, self.n_joints)
        if tl is not None and min(tl) <= 0:
            raise ValueError("ControllerConfig.torque_limit must be > 0")
        set_("torque_limit", tl)
        cb = self.compensate_bias
        if not isinstance(cb, bool) and not (hasattr(cb, "dtype") and getattr(cb, "ndim", 1) == 0
                                             and cb.dtype.kind == "b"):
            raise InputTypeError(f"ControllerConfig.compensate_bias must be True or False, got {cb!r}")
        set_("compensate_bias", bool(cb))

    def replace(self, **changes) -> "ControllerConfig":
        return dataclasses.replace(self, **changes)
