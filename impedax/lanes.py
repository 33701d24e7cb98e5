"""A jaxpr evaluated entry by entry over "lanes": one value per robot, the robots side by side.

``evaluate(closed_jaxpr, *args)`` runs a traced single-robot function on NumPy object arrays whose entries are
either constants (NumPy scalars) or lane values (arrays of one shape, e.g. ``(128,)``: one entry of the
per-robot array for 128 robots). Every per-robot array op becomes scalar code: a slice, a reshape or a
concatenate rearranges entries (no code), an elementwise op is applied entry by entry, a reduction or a
``dot_general`` is unrolled into sums of products, and ops on constants only are folded. The result is the same
function written as straight-line elementwise code over lanes, which is what a kernel with one thread per robot
needs (:mod:`impedax.fused`: the control law as one GPU kernel), and exactly the traced function's semantics:
the jaxpr is the one :func:`impedax.step` compiles, not a second implementation of the law.

Supported: elementwise arithmetic, comparisons and logic, ``select_n``, casts, ``is_finite``, the
trigonometric and exponential functions, the structural ops (slice, squeeze, reshape, broadcast, concatenate,
split, stack, transpose, copy), reductions (sum, max, min, and, or), ``dot_general``, nested ``jit`` and
``custom_jvp``/``custom_vjp`` calls (their primal), and any op whose inputs are all constants. Anything else
(a loop, a conditional, an SVD, an eigendecomposition) raises ``NotImplementedError`` naming the primitive.
"""

from __future__ import annotations

import functools
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jcore

__all__ = ["evaluate", "is_lane", "lanes_of", "from_lanes", "Unsupported"]


class Unsupported(NotImplementedError):
    """A primitive the lane evaluator does not implement (the message names it)."""


_ELEMENTWISE = {
    "add", "sub", "mul", "div", "neg", "abs", "sign", "floor", "ceil", "round", "sqrt", "rsqrt", "cbrt", "exp",
    "exp2", "log", "log1p", "expm1", "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh",
    "max", "min", "pow", "integer_pow", "square", "is_finite", "not", "and", "or", "xor", "eq", "ne", "lt", "le",
    "gt", "ge", "select_n", "convert_element_type", "rem", "logistic", "erf", "nextafter", "clamp", "reduce_precision",
}
_REDUCTIONS = {"reduce_sum": "add", "reduce_max": "max", "reduce_min": "min", "reduce_and": "and",
               "reduce_or": "or", "reduce_prod": "mul"}
_IDENTITY = {"copy", "copy_p", "optimization_barrier", "pvary", "reshard", "mesh_cast", "sharding_constraint"}


def is_lane(x) -> bool:
    """Whether an entry is a lane value (a JAX array or tracer) rather than a constant."""
    return isinstance(x, (jax.Array, jax.core.Tracer))


def _const(x):
    """A constant entry as a 0-d NumPy value of its dtype."""
    return np.asarray(x)[()]


def _bind_entries(prim, vals, params, lane_shape):
    """``prim`` on one entry of each operand: folded when all are constants, else on lanes (constants splat)."""
    if not any(is_lane(v) for v in vals):
        with jax.ensure_compile_time_eval():
            return _const(prim.bind(*[np.asarray(v) for v in vals], **params))
    if prim.name == "select_n" and not is_lane(vals[0]):  # constant predicate: pick the case
        return _as_lane(vals[1 + int(vals[0])], lane_shape)
    return prim.bind(*[_as_lane(v, lane_shape) for v in vals], **params)


#: constant lanes of the evaluation in progress, one per value and dtype (a constant used many times is splat once)
_SPLATS: list = []


def _as_lane(v, lane_shape):
    if is_lane(v):
        return v
    c = np.asarray(v)
    key = (c.dtype.str, c.tobytes(), tuple(lane_shape))
    cache = _SPLATS[-1] if _SPLATS else {}
    if key not in cache:
        cache[key] = jnp.full(lane_shape, c, dtype=c.dtype)
    return cache[key]


def _elementwise(prim, args, params, lane_shape):
    shape = np.broadcast_shapes(*(a.shape for a in args))
    args = [np.broadcast_to(a, shape) for a in args]
    out = np.empty(shape, dtype=object)
    for idx in np.ndindex(*shape):
        out[idx] = _bind_entries(prim, [a[idx] for a in args], params, lane_shape)
    return out


def _binary(name: str) -> Callable:
    prim = getattr(jax.lax, f"{name}_p")
    return lambda a, b, lane_shape: _bind_entries(prim, [a, b], {}, lane_shape)


def _reduce(x, axes, op, lane_shape):
    combine = _binary(op)
    keep = [d for d in range(x.ndim) if d not in axes]
    moved = np.transpose(x, keep + list(axes))
    flat = moved.reshape(moved.shape[:len(keep)] + (-1,))
    out = np.empty(flat.shape[:-1], dtype=object)
    for idx in np.ndindex(*out.shape):
        terms = list(flat[idx])
        out[idx] = functools.reduce(lambda a, b: combine(a, b, lane_shape), terms)
    return out


def _dot_general(lhs, rhs, dimension_numbers, lane_shape):
    (lc, rc), (lb, rb) = dimension_numbers
    lf = [d for d in range(lhs.ndim) if d not in lc and d not in lb]
    rf = [d for d in range(rhs.ndim) if d not in rc and d not in rb]
    lt = np.transpose(lhs, list(lb) + lf + list(lc))
    rt = np.transpose(rhs, list(rb) + rf + list(rc))
    nb, nlf, nrf = len(lb), len(lf), len(rf)
    bshape, lfs, rfs = lt.shape[:nb], lt.shape[nb:nb + nlf], rt.shape[nb:nb + nrf]
    k = int(np.prod(lt.shape[nb + nlf:], dtype=int))
    lt = lt.reshape(bshape + lfs + (k,))
    rt = rt.reshape(bshape + rfs + (k,))
    mul, add = _binary("mul"), _binary("add")
    out = np.empty(bshape + lfs + rfs, dtype=object)
    for b in np.ndindex(*bshape):
        for i in np.ndindex(*lfs):
            for j in np.ndindex(*rfs):
                terms = [mul(lt[b + i][t], rt[b + j][t], lane_shape) for t in range(k)]
                out[b + i + j] = functools.reduce(lambda x, y: add(x, y, lane_shape), terms)
    return out


def _to_object(x) -> np.ndarray:
    """A jaxpr literal or constant as an object array of 0-d NumPy entries."""
    a = np.asarray(x)
    out = np.empty(a.shape, dtype=object)
    for idx in np.ndindex(*a.shape):
        out[idx] = a[idx]
    return out


def _fold(prim, args, params):
    """``prim`` on all-constant operands, evaluated once (any primitive)."""
    dense = [np.asarray(a.tolist(), dtype=_dtype_of(a)) if a.ndim else np.asarray(a[()]) for a in args]
    with jax.ensure_compile_time_eval():
        res = prim.bind(*dense, **params)
    return [_to_object(r) for r in res] if prim.multiple_results else _to_object(res)


def _dtype_of(a: np.ndarray):
    first = a.flat[0] if a.size else np.float32(0)
    return np.asarray(first).dtype


def _sub_jaxpr(params) -> Optional[jcore.ClosedJaxpr]:
    for key in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        j = params.get(key)
        if j is None:
            continue
        if isinstance(j, jcore.ClosedJaxpr):
            return j
        if isinstance(j, jcore.Jaxpr):
            return jcore.ClosedJaxpr(j, ())
    return None


def _eval_eqn(eqn, args, lane_shape):
    prim, params = eqn.primitive, eqn.params
    name = prim.name
    if all(not any(is_lane(v) for v in a.flat) for a in args) and name not in ("pjit", "jit"):
        try:
            return _fold(prim, args, params)
        except Exception:  # noqa: BLE001 (e.g. a call primitive: evaluated below instead)
            pass
    if name in _ELEMENTWISE:
        return _elementwise(prim, args, params, lane_shape)
    if name in _IDENTITY:
        return list(args) if prim.multiple_results else args[0]
    if name in _REDUCTIONS:
        return _reduce(args[0], tuple(params["axes"]), _REDUCTIONS[name], lane_shape)
    if name == "dot_general":
        return _dot_general(args[0], args[1], params["dimension_numbers"], lane_shape)
    if name == "slice":
        strides = params["strides"] or (1,) * args[0].ndim
        return args[0][tuple(slice(s, e, st) for s, e, st in zip(params["start_indices"], params["limit_indices"],
                                                                   strides))]
    if name == "squeeze":
        return np.squeeze(args[0], axis=tuple(params["dimensions"]))
    if name == "reshape":
        if params.get("dimensions"):
            raise Unsupported("lanes: reshape with dimensions")
        return np.reshape(args[0], params["new_sizes"])
    if name == "broadcast_in_dim":
        shape, dims = tuple(params["shape"]), tuple(params["broadcast_dimensions"])
        x = args[0]
        expanded = x.reshape(tuple(x.shape[dims.index(d)] if d in dims else 1 for d in range(len(shape))))
        return np.broadcast_to(expanded, shape)
    if name == "expand_dims":
        return np.expand_dims(args[0], tuple(params["dimensions"]))
    if name == "concatenate":
        return np.concatenate(args, axis=params["dimension"])
    if name == "split":
        cuts = np.cumsum(params["sizes"])[:-1]
        return np.split(args[0], cuts, axis=params["axis"])
    if name == "unstack":
        moved = np.moveaxis(args[0], params["axis"], 0)
        return [moved[i, ...] for i in range(moved.shape[0])]  # ``...`` keeps 0-d entries arrays
    if name == "stack":
        return np.stack(args, axis=params["axis"])
    if name == "transpose":
        return np.transpose(args[0], params["permutation"])
    if name == "rev":
        return np.flip(args[0], axis=tuple(params["dimensions"]))
    sub = _sub_jaxpr(params)
    if sub is not None and name in ("pjit", "jit", "custom_jvp_call", "custom_vjp_call", "custom_vjp_call_jaxpr",
                                    "closed_call", "core_call", "remat", "checkpoint", "custom_lin"):
        n = len(sub.jaxpr.invars)
        return _eval(sub, args[:n] if name.startswith("custom") else args, lane_shape)
    raise Unsupported(f"lanes: primitive {name!r} is not supported (a single robot's step must be straight-line "
                      f"array code: no loops, conditionals or library decompositions)")


def _eval(closed: jcore.ClosedJaxpr, args, lane_shape):
    env = {}

    def read(v):
        if isinstance(v, jcore.Literal):
            return _to_object(v.val)
        return env[v]

    for v, c in zip(closed.jaxpr.constvars, closed.consts):
        env[v] = _to_object(c)
    for v, a in zip(closed.jaxpr.invars, args):
        env[v] = a
    for eqn in closed.jaxpr.eqns:
        out = _eval_eqn(eqn, [read(v) for v in eqn.invars], lane_shape)
        outs = out if eqn.primitive.multiple_results else [out]
        for o in outs:
            if not isinstance(o, np.ndarray):  # a structural op returned an entry, not an array
                raise AssertionError(f"lanes: {eqn.primitive.name} gave {type(o).__name__}, not an object array")
        for v, o in zip(eqn.outvars, outs):
            if not isinstance(v, jcore.DropVar):
                env[v] = o
    return [read(v) for v in closed.jaxpr.outvars]


def evaluate(closed: jcore.ClosedJaxpr, *args: np.ndarray, lane_shape) -> list:
    """Outputs of ``closed`` (a single robot's traced function) on object-array arguments of lanes.

    ``args``: one object array per input variable, of the variable's shape, each entry a lane value of shape
    ``lane_shape`` or a constant. Returns one object array per output (entries lanes or constants)."""
    for v, a in zip(closed.jaxpr.invars, args):
        if tuple(a.shape) != tuple(v.aval.shape):
            raise ValueError(f"lanes.evaluate: argument of shape {a.shape} for a variable of shape {v.aval.shape}")
    _SPLATS.append({})
    try:
        return _eval(closed, list(args), lane_shape)
    finally:
        _SPLATS.pop()


def lanes_of(x, entry: Callable) -> np.ndarray:
    """An object array of the per-robot shape ``x.shape`` whose entry ``idx`` is ``entry(idx)`` (a lane)."""
    out = np.empty(tuple(x.shape), dtype=object)
    for idx in np.ndindex(*out.shape):
        out[idx] = entry(idx)
    return out


def from_lanes(obj: np.ndarray, lane_shape, dtype) -> list:
    """``(index, lane)`` pairs of an output object array, constants splat to lanes of ``dtype``."""
    return [(idx, _as_lane(obj[idx], lane_shape).astype(dtype)) for idx in np.ndindex(*obj.shape)]
