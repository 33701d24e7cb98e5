"""Checks at the Python boundary: a clear error naming the field, never a silent clamp.

Two kinds, both driven by :mod:`impedax.schema`:

- value checks (:func:`validate`, ``Command.create``, ``Measurement.create``): shapes, dtypes, NaN/inf,
  negative gains, zero quaternions, a mass matrix that is not symmetric positive definite. Values are
  only known for concrete arrays; inside ``jax.jit`` :func:`impedax.step` flags invalid values at run time
  instead (``StepInfo.*_fault``, see :mod:`impedax.faults`).
- shape checks (:func:`check_step_inputs`, run by :func:`impedax.step` on every call): every field against
  ``config.n_joints`` and the batch shape. Shapes are static under ``jit``, so this costs nothing in the
  compiled step.

Errors are ``ValueError`` (wrong shape or value) or :class:`InputTypeError` (wrong type; a subclass of both
``TypeError`` and ``ValueError``).
"""

from __future__ import annotations

import jax
import numpy as np

from impedax import schema

#: Squared norm below which a quaternion counts as zero (the same threshold as the run-time fault flag).
QUAT_MIN_NORM2 = 1e-12


class InputTypeError(TypeError, ValueError):
    """A field or setting of the wrong type (a string, a complex number, a non-numeric object)."""


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def to_array(owner: str, name: str, x, dtype):
    """``jnp.asarray(x, dtype)`` with errors naming ``owner.name`` (strings, complex, objects are refused)."""
    import jax.numpy as jnp

    if x is None:
        return None
    if not _concrete(x):
        return jnp.asarray(x, dtype)
    try:
        v = np.asarray(x)
    except (ValueError, TypeError) as e:  # ragged lists
        raise InputTypeError(f"{owner}.{name}: cannot convert {type(x).__name__} to an array ({e})") from e
    if v.dtype.kind not in "biuf":
        what = "complex" if v.dtype.kind == "c" else f"dtype {v.dtype}"
        raise InputTypeError(f"{owner}.{name}: expected real numbers, got {what} ({type(x).__name__})")
    return jnp.asarray(v, dtype)


def _shape_str(shape) -> str:
    return "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def _infer_n(name: str, obj):
    """Number of joints implied by the most specific field (Jacobian, then the (n,) fields), and its source."""
    order = {"Measurement": ("jacobian", "q", "dq", "bias", "mass_matrix"),
             "Command": ("nullspace_q",), "ControllerState": ("nullspace_q", "tau")}.get(name, ())
    for fname in order:
        x = getattr(obj, fname, None)
        f = schema.field(name, fname)
        if x is not None and np.ndim(x) >= f.ndim and f.ndim:
            return int(np.shape(x)[-1]), f"{name}.{fname}"
    return None, None


def _check(obj, n_joints=None, source="ControllerConfig.n_joints"):
    name = type(obj).__name__
    n = n_joints
    if n is None:
        n, source = _infer_n(name, obj)
    batch = batch_from = None
    for f in schema.fields(name):
        x = getattr(obj, f.name)
        if x is None:
            if not f.required:
                continue
            raise ValueError(f"{name}.{f.name} is required")
        shape = tuple(np.shape(x))
        lead, trail = shape[: len(shape) - f.ndim], shape[len(shape) - f.ndim:]
        if len(shape) < f.ndim or any(
                w != g for w, g in zip(f.shape, trail) if w != "n") or (
                "n" in f.shape and n is not None and any(g != n for w, g in zip(f.shape, trail) if w == "n")):
            want = f.shape_for(n) if n is not None else f.shape
            extra = f" (n = {n} from {source})" if "n" in f.shape and n is not None else ""
            raise ValueError(f"{name}.{f.name}: expected shape {_shape_str(want)}{extra}, got {_shape_str(shape)}")
        if lead:
            if batch is None:
                batch, batch_from = lead, f.name
            elif lead != batch:
                raise ValueError(f"{name}.{f.name}: batch shape {lead} differs from {batch} of {name}.{batch_from}")
        if not _concrete(x):
            continue
        v = np.asarray(x)
        if not np.issubdtype(v.dtype, np.floating):
            raise InputTypeError(f"{name}.{f.name}: expected a floating-point array, got dtype {v.dtype}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name}.{f.name} contains NaN or inf")
        if f.non_negative and np.any(v < 0):
            raise ValueError(f"{name}.{f.name} must be >= 0, got min {v.min()}")
        if f.quaternion and np.any(np.sum(v * v, axis=-1) < QUAT_MIN_NORM2):
            raise ValueError(f"{name}.{f.name}: zero quaternion (w, x, y, z order; any non-zero scale is accepted)")
        if f.spd:
            _check_spd(f"{name}.{f.name}", v)
    return n


def _check_spd(what: str, m: np.ndarray) -> None:
    m = m.astype(np.float64)
    scale = np.max(np.abs(m)) if m.size else 1.0
    asym = np.max(np.abs(m - np.swapaxes(m, -1, -2))) if m.size else 0.0
    if asym > 1e-6 * scale:
        raise ValueError(f"{what} is not symmetric (max |M - M^T| = {asym:.3g})")
    try:
        np.linalg.cholesky(m)
    except np.linalg.LinAlgError as e:
        w = np.linalg.eigvalsh(m).min()
        raise ValueError(f"{what} is not positive definite (smallest eigenvalue {w:.3g})") from e


def validate_command(command, n_joints: int | None = None) -> None:
    """Raise ``ValueError`` naming the field if ``command`` is malformed."""
    _check(command, n_joints)


def validate_measurement(measurement, n_joints: int | None = None) -> None:
    """Raise ``ValueError`` naming the field if ``measurement`` is malformed."""
    _check(measurement, n_joints)


def _needs(config, measurement) -> None:
    if config.nullspace == "dynamic" and measurement.mass_matrix is None:
        raise ValueError('Measurement.mass_matrix is required with ControllerConfig(nullspace="dynamic")')
    if config.compensate_bias and measurement.bias is None:
        raise ValueError("Measurement.bias is required with ControllerConfig(compensate_bias=True)")


def validate(config, command=None, measurement=None, state=None) -> None:
    """Check any of ``command``, ``measurement``, ``state`` against ``config`` (shapes, values, required fields)."""
    n = config.n_joints
    for obj in (command, measurement, state):
        if obj is not None:
            _check(obj, n)
    if measurement is not None:
        _needs(config, measurement)


def _check_shapes(obj, n: int, batch: tuple, strict: bool = False) -> None:
    """Shapes of one pytree for :func:`impedax.step`: ``batch + core`` (or just ``core`` unless ``strict``)."""
    name = type(obj).__name__
    for f in schema.fields(name):
        x = getattr(obj, f.name)
        if x is None:
            if f.required:
                raise ValueError(f"{name}.{f.name} is required")
            continue
        dt = getattr(x, "dtype", None)
        if dt is not None and np.dtype(dt).kind not in "biuf":
            raise InputTypeError(f"{name}.{f.name}: expected a real floating-point array, got dtype {dt}")
        shape, core = tuple(np.shape(x)), f.shape_for(n)
        if shape == batch + core or (shape == core and not strict):
            continue
        if strict or not batch:
            want = _shape_str(batch + core)
        else:
            want = f"{_shape_str(core)} or {_shape_str(batch + core)}"
        at = f" and batch shape {batch} (of Measurement.q)" if batch else ""
        raise ValueError(f"{name}.{f.name}: expected shape {want} for ControllerConfig.n_joints = {n}{at}, "
                         f"got {_shape_str(shape)}")


def check_step_inputs(config, state, measurement, command, filters=None) -> tuple:
    """The per-call shape check of :func:`impedax.step`; returns the batch shape (that of ``Measurement.q``).

    Every field of ``measurement`` must have the batch shape; every field of ``state``, ``command`` and
    ``filters`` either the batch shape or none (broadcast). Shapes are static under ``jit``: free there.
    """
    for obj, cls in ((state, "ControllerState"), (measurement, "Measurement"), (command, "Command")):
        if type(obj).__name__ != cls:
            raise InputTypeError(f"impedax.step: expected a {cls}, got {type(obj).__name__}")
    if filters is not None and type(filters).__name__ != "FilterParams":
        raise InputTypeError(f"impedax.step: filters must be a FilterParams, got {type(filters).__name__}")
    n = config.n_joints
    qshape = tuple(np.shape(measurement.q))
    if len(qshape) < 1 or qshape[-1] != n:
        raise ValueError(f"Measurement.q: expected shape ({n},) (or (..., {n}) for a batch) for "
                         f"ControllerConfig.n_joints = {n}, got {_shape_str(qshape)}")
    batch = qshape[:-1]
    _check_shapes(measurement, n, batch, strict=True)
    _needs(config, measurement)
    _check_shapes(state, n, batch)
    _check_shapes(command, n, batch)
    if filters is not None:
        _check_shapes(filters, n, batch)
    return batch
