"""The control step as one GPU kernel per call: :func:`impedax.step`'s law, one thread per robot (Pallas).

On a GPU a batched control step's cost is its kernel launches, not its arithmetic: XLA compiles
:func:`impedax.step` for 4 096 robots into ~14 kernels (``experiments/bench_kernels.py --target h200``), each
~1.5 us, for a few hundred floating-point operations per robot. :func:`step` here computes the same step in one
kernel: the single robot's step is traced (the same jaxpr :func:`impedax.step` maps over the batch) and written
out as straight-line scalar code over lanes of robots (:mod:`impedax.lanes`), and a Pallas kernel runs it with
one lane per robot, ``block`` robots per program. Same inputs, outputs and fault handling as
:func:`impedax.step` (tested against it, bad input included); float32 to rounding (the kernel's ``sqrt``,
``sin`` and divisions are the GPU's, not XLA's).

Derivatives (``jax.grad``, ``jax.jvp``) are :func:`impedax.step`'s: the fused step is a ``custom_jvp`` whose
rule differentiates the reference, so a differentiated rollout runs the ``jnp`` step and a forward one (policy
evaluation, black-box tuning, a rollout under ``jax.lax.stop_gradient``) the kernel.

Platforms: the kernel is compiled by Pallas' Triton backend for NVIDIA (and AMD) GPUs. Elsewhere the default is
:func:`impedax.step` itself (on a CPU, XLA's code for it is faster than the lane program: measured 2.8x / 27x at
1 / 1 024 robots, ``experiments/results/cpu/kernels_lanes_s24``); ``impl="lanes"`` evaluates the lane program with
``jnp`` over the whole batch and ``impl="interpret"`` runs the kernel in Pallas' interpreter (both for tests).
Compilation: the step is ~3 000 scalar operations per robot. Triton's compile time grows with (memory
operations) x (kernel length) (its coalescing pass), so the kernel reads and writes whole tiles, not entries:
one per packed operand and output, one masked tile per ``(n, k)`` state field (measured deviceless on a 2-core
CPU: the step 49 s with one memory operation per entry, 11.6 s with tiles). JAX's persistent compilation cache
(:mod:`impedax.compile_cache`, the CLI's ``--compile-cache``) keeps the compiled kernel between runs.

Machine code (read without a GPU by ``experiments/kernel_sass.py``: the kernel's Triton IR compiled for sm_90a):
226 registers, no spills, ~3 800 instructions per thread; at simulation sizes (one warp per SM scheduler) the
kernel's time is that instruction stream's latency, ~4 us of issue time at 1.98 GHz by the stall counts ptxas
writes, not yet timed on a GPU. Pallas' Triton backend is deprecated as of jax 0.11 (a ``jax-pallas-triton``
DeprecationWarning at lowering; Mosaic GPU is its successor): the lane program is plain ``jnp`` over lanes, so a
port concerns :func:`_kernel_body`'s loads and stores only.

Supported configs: the projectors without a decomposition (``nullspace="damped"``, or ``"exact"`` with
``exact_solver="cholesky"``); the SVD and the eigendecomposition of the others have no scalar form here
(``ValueError``).
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from impedax import controller as _ctl
from impedax import lanes
from impedax.config import ControllerConfig
from impedax.types import CORE_NDIM
from impedax.validation import check_step_inputs

__all__ = ["step", "supported", "BLOCK", "IMPLS"]

#: Robots per kernel program (one lane each; a power of two, as Triton's blocks).
BLOCK = 128
#: Ways to run the fused step (:func:`step`'s ``impl``).
IMPLS = ("pallas", "interpret", "lanes", "xla")


def supported(config: ControllerConfig) -> bool:
    """Whether :func:`step` can fuse ``config``'s law (no SVD or eigendecomposition in it)."""
    return config.nullspace == "damped" or (config.nullspace == "exact" and config.exact_solver == "cholesky")


def _leaf_core(obj, name):
    core = CORE_NDIM.get(type(obj))
    return core[name] if core else 0


def _split_inputs(state, measurement, command, filters):
    """Flat input leaves: (array, per-robot shape, batched) for arrays; Python scalars stay static."""
    nbatch = jnp.ndim(measurement.q) - 1
    leaves, static = [], []
    for obj in (state, measurement, command, filters):
        if obj is None:
            static.append(None)
            continue
        fields = {}
        for name in obj.__dataclass_fields__:
            x = getattr(obj, name)
            if x is None or isinstance(x, (int, float)):
                fields[name] = ("static", x)
                continue
            core = _leaf_core(obj, name)
            batched = jnp.ndim(x) - core == nbatch and nbatch > 0
            shape = tuple(jnp.shape(x)[nbatch:]) if batched else tuple(jnp.shape(x))
            fields[name] = ("input", len(leaves))
            leaves.append((jnp.asarray(x), shape, batched))
        static.append((type(obj), tuple(fields.items())))
    return leaves, tuple(static)


def _rebuild(static, values):
    """The four step arguments from the static layout and one value per input leaf."""
    out = []
    for entry in static:
        if entry is None:
            out.append(None)
            continue
        cls, fields = entry
        out.append(cls(**{n: (values[v] if kind == "input" else v) for n, (kind, v) in fields}))
    return out


@functools.lru_cache(maxsize=64)
def _traced(config, static, avals):
    """The single robot's step as a closed jaxpr over the input leaves (per-robot shapes), and its output tree."""
    def single(*xs):
        s, m, c, f = _rebuild(static, xs)
        return _ctl._step_single(config, s, m, c, f)

    closed, out_shape = jax.make_jaxpr(single, return_shape=True)(*[jax.ShapeDtypeStruct(s, d) for s, d in avals])
    return closed, jax.tree_util.tree_structure(out_shape), jax.tree_util.tree_leaves(out_shape)


def _state_aliases(static, leaves_meta, out_meta):
    """``(input, output)`` leaf pairs of the state: each batched state field is written in place of the old one
    (a ``lax.scan`` carry then needs no copy per field and step). The outputs are ``(tau, state, info)``'s leaves:
    the state's fields follow ``tau``, in the state's field order."""
    _, fields = static[0]
    pairs = []
    for k, (name, (kind, idx)) in enumerate(fields):
        if kind != "input":
            continue
        shape, batched, dtype = leaves_meta[idx]
        out_shape, out_dtype = out_meta[1 + k]
        if batched and shape == out_shape and dtype == out_dtype:
            pairs.append((idx, 1 + k))
    return tuple(pairs)


def _store_dtype(dtype):
    return jnp.int8 if dtype == jnp.bool_ else dtype


def _size(shape) -> int:
    """Entries of an array of ``shape`` (1 for a scalar)."""
    return int(np.prod(shape, dtype=int))


def _pow2(k: int) -> int:
    return 1 << max(0, (k - 1).bit_length())


def _plan(items):
    """Operands for entries ``(shape, dtype, own)``: each ``own`` entry an operand of its own, the others column
    ranges of one packed ``(n_robots, K)`` operand per dtype (K a power of two, zero-padded), numbered after the
    own ones. Returns ``(plan, packed)``: ``plan[i] = (operand, column offset or None)``; ``packed``: per packed
    operand, its dtype, its ``(entry, offset)`` members and its width K."""
    plan, groups, operand = [None] * len(items), {}, 0
    for i, (shape, dtype, own) in enumerate(items):
        if own:
            plan[i] = (operand, None)
            operand += 1
        else:
            members = groups.setdefault(jnp.dtype(dtype), [])
            offset = sum(_size(items[j][0]) for j, _ in members)
            members.append((i, offset))
    packed = []
    for dtype, members in groups.items():
        for i, offset in members:
            plan[i] = (operand, offset)
        last, last_offset = members[-1]
        packed.append((dtype, members, _pow2(last_offset + _size(items[last][0]))))
        operand += 1
    return tuple(plan), tuple(packed)


def _input_plan(leaves_meta, aliases):
    """How the kernel receives each input leaf (:func:`_plan`): the state fields written in place are operands of
    their own; every other leaf (the measurement, the command, the filter parameters) is a column range of one
    packed operand per dtype, which XLA computes in one concatenating kernel instead of one kernel per field, and
    which the kernel reads as one tile. An unbatched leaf (shared by every robot, e.g. constant gains) is repeated
    on every row of it: as an operand of its own, XLA would materialise each broadcast constant with a kernel of its
    own every step (2 per closed-loop step, session 25)."""
    aliased = {i for i, _ in aliases}
    return _plan([(shape, dtype, i in aliased) for i, (shape, batched, dtype) in enumerate(leaves_meta)])


def _output_plan(out_meta, aliases):
    """The kernel's outputs (:func:`_plan`): the state fields written in place are outputs of their own, every other
    output a column range of one packed output per stored dtype."""
    own = {o for _, o in aliases}
    return _plan([(shape, _store_dtype(dtype), i in own) for i, (shape, dtype) in enumerate(out_meta)])


def _columns(tile, width):
    """The ``width`` columns (each ``(block,)``) of a ``(block, width)`` tile, width a power of two (a split the
    Triton lowering keeps in registers; Triton has no slicing of a value)."""
    return [jnp.squeeze(c, 1) for c in jnp.split(tile, width, axis=1)] if width > 1 else [tile[:, 0]]


def _tile(columns):
    """The ``(block, K)`` tile of K (a power of two) ``(block,)`` columns: pairs joined on a new last axis and
    transposed into place (the Triton lowering supports two-way joins only), the inverse of :func:`_columns`."""
    parts = [c[:, None] for c in columns]
    while len(parts) > 1:
        parts = [jnp.transpose(jnp.stack([a, b], axis=-1), (0, 2, 1)).reshape(a.shape[0], 2 * a.shape[1])
                 for a, b in zip(parts[0::2], parts[1::2])]
    return parts[0]


def _load_rows(plt, pl, ref, rows, mask, block, k):
    """The k columns of a ``(n, k)`` operand's rows ``rows``: one load of a ``(block, 2^j >= k)`` tile, the rows
    past the batch and the columns past k masked."""
    width = _pow2(k)
    tile_mask = mask[:, None] & (jnp.arange(width) < k)[None, :]
    tile = plt.load(ref.at[rows, pl.ds(jnp.int32(0), width)], mask=tile_mask, other=0)
    return _columns(tile, width)[:k]


def _store_rows(plt, pl, ref, rows, mask, block, lanes_k):
    """Store k ``(block,)`` columns into a ``(n, k)`` output's rows ``rows`` as one masked tile."""
    k = len(lanes_k)
    width = _pow2(k)
    cols = list(lanes_k) + [jnp.zeros_like(lanes_k[0])] * (width - k)
    tile_mask = mask[:, None] & (jnp.arange(width) < k)[None, :]
    plt.store(ref.at[rows, pl.ds(jnp.int32(0), width)], _tile(cols), mask=tile_mask)


def _kernel_body(closed, leaves_meta, plan, packed, n_operands, out_meta, out_plan, out_packed, n_robots, block):
    """The kernel: per program, ``block`` robots' inputs read (a packed operand as one tile, a state field as one
    masked tile or, of one entry per robot, as one load), the lane program, the outputs written (packed outputs as
    one tile each)."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    first_packed = n_operands - len(packed)
    first_out_packed = sum(1 for _, offset in out_plan if offset is None)

    def kernel(*refs):
        in_refs, out_refs = refs[:n_operands], refs[n_operands:]
        start = pl.program_id(0) * block
        rows = pl.ds(start, block)
        mask = start + jnp.arange(block) < n_robots
        lane_shape = (block,)
        tiles = {}
        for g, (_, _, width) in enumerate(packed):
            tile = plt.load(in_refs[first_packed + g].at[rows, pl.ds(jnp.int32(0), width)],
                            mask=jnp.broadcast_to(mask[:, None], (block, width)), other=0)
            tiles[first_packed + g] = _columns(tile, width)
        args = []
        for (shape, batched, dtype), (operand, offset) in zip(leaves_meta, plan):
            ref = in_refs[operand]
            if offset is not None:  # a column range of a packed operand
                cols = tiles[operand]
                entry = lambda idx, cols=cols, offset=offset, shape=shape: cols[  # noqa: E731
                    offset + (int(np.ravel_multi_index(idx, shape)) if idx else 0)]
            elif batched and len(shape) == 1 and shape[0] > 1:  # a row of k entries: one masked tile of 2^j >= k
                cols = _load_rows(plt, pl, ref, rows, mask, block, shape[0])
                entry = lambda idx, cols=cols: cols[idx[0]]  # noqa: E731
            else:  # a batched state field of one entry per robot, or of more dimensions: entry by entry
                entry = lambda idx, ref=ref: plt.load(ref.at[(rows,) + tuple(jnp.int32(i) for i in idx)], mask=mask,  # noqa: E731
                                                      other=0)
            args.append(lanes.lanes_of(np.empty(shape), entry))
        outs = lanes.evaluate(closed, *args, lane_shape=lane_shape)
        columns = {g: {} for g in range(len(out_packed))}
        for obj, (shape, dtype), (operand, offset) in zip(outs, out_meta, out_plan):
            entries = lanes.from_lanes(obj, lane_shape, _store_dtype(dtype))
            if offset is None and len(shape) == 1 and shape[0] > 1:
                _store_rows(plt, pl, out_refs[operand], rows, mask, block, [lane for _, lane in entries])
                continue
            for idx, lane in entries:
                if offset is None:
                    plt.store(out_refs[operand].at[(rows,) + tuple(jnp.int32(i) for i in idx)], lane, mask=mask)
                else:
                    k = offset + (int(np.ravel_multi_index(idx, shape)) if idx else 0)
                    columns[operand - first_out_packed][k] = lane
        for g, (dtype, _, width) in enumerate(out_packed):
            cols = [columns[g].get(k, jnp.zeros(lane_shape, dtype)) for k in range(width)]
            plt.store(out_refs[first_out_packed + g].at[rows, pl.ds(jnp.int32(0), width)], _tile(cols),
                      mask=jnp.broadcast_to(mask[:, None], (block, width)))

    return kernel


def _triton_params(block: int):
    """One robot per GPU thread: ``block / 32`` warps (at least one)."""
    from jax.experimental.pallas import triton as plt

    return plt.CompilerParams(num_warps=max(1, block // 32), num_stages=1)


def _pallas_forward(closed, leaves_meta, out_meta, n_robots, block, interpret, aliases, values):
    from jax.experimental import pallas as pl

    plan, packed = _input_plan(leaves_meta, aliases)
    operands = [None] * (len(plan) - sum(len(m) for _, m, _ in packed) + len(packed))
    for i, (operand, offset) in enumerate(plan):
        if offset is None:
            operands[operand] = values[i]
    first_packed = len(operands) - len(packed)
    for g, (dtype, members, width) in enumerate(packed):
        cols = [(values[i].reshape(n_robots, -1) if leaves_meta[i][1] else
                 jnp.broadcast_to(jnp.reshape(values[i], (1, -1)), (n_robots, _size(leaves_meta[i][0])))).astype(dtype)
                for i, _ in members]
        used = sum(c.shape[1] for c in cols)
        if width > used:
            cols.append(jnp.zeros((n_robots, width - used), dtype))
        operands[first_packed + g] = jnp.concatenate(cols, axis=1)
    out_plan, out_packed = _output_plan(out_meta, aliases)
    n_own = sum(1 for _, off in out_plan if off is None)
    out_shape = [None] * (n_own + len(out_packed))
    for i, ((shape, dtype), (operand, offset)) in enumerate(zip(out_meta, out_plan)):
        if offset is None:
            out_shape[operand] = jax.ShapeDtypeStruct((n_robots,) + shape, _store_dtype(dtype))
    for g, (dtype, _, width) in enumerate(out_packed):
        out_shape[n_own + g] = jax.ShapeDtypeStruct((n_robots, width), dtype)
    operand_aliases = {plan[i][0]: out_plan[o][0] for i, o in aliases}
    call = pl.pallas_call(_kernel_body(closed, leaves_meta, plan, packed, len(operands), out_meta, out_plan,
                                       out_packed, n_robots, block),
                          out_shape=out_shape, grid=(pl.cdiv(n_robots, block),),
                          in_specs=[pl.no_block_spec] * len(operands), out_specs=[pl.no_block_spec] * len(out_shape),
                          interpret=interpret, input_output_aliases=operand_aliases, name="impedax_fused_step",
                          compiler_params=None if interpret else _triton_params(block))
    raw = call(*operands)
    outs = []
    for (shape, dtype), (operand, offset) in zip(out_meta, out_plan):
        if offset is None:
            o = raw[operand]
        else:
            o = raw[operand][:, offset:offset + _size(shape)].reshape((n_robots,) + shape)
        outs.append(o.astype(jnp.bool_) if dtype == jnp.bool_ else o)
    return outs


def _forward(closed, leaves_meta, out_meta, n_robots, block, impl, static):
    """The fused program on the flat input leaves (``(n_robots, *shape)`` or unbatched): a ``custom_vmap``
    function, so that under ``jax.vmap`` (the envs of a simulation, each with its arms) the mapped axis joins the
    robot axis and one kernel runs for all of them (Pallas' own batching rule would launch a program per mapped
    element instead)."""
    @jax.custom_batching.custom_vmap
    def call(*vals):
        if impl == "lanes":
            return _lanes_forward(closed, leaves_meta, out_meta, n_robots, vals)
        return _pallas_forward(closed, leaves_meta, out_meta, n_robots, block, impl == "interpret",
                               _state_aliases(static, leaves_meta, out_meta), vals)

    @call.def_vmap
    def _rule(axis_size, in_batched, *vals):
        total = axis_size * n_robots
        new_vals, new_meta = [], []
        for v, mapped, (shape, batched, dtype) in zip(vals, in_batched, leaves_meta):
            if not (mapped or batched):
                new_vals.append(v)
                new_meta.append((shape, False, dtype))
                continue
            if batched and not mapped and n_robots == 1:  # one robot per mapped call: shared by all (no copy)
                new_vals.append(v.reshape(shape))
                new_meta.append((shape, False, dtype))
                continue
            if mapped and not batched:
                v = jnp.broadcast_to(v[:, None], (axis_size, n_robots) + shape)
            elif batched and not mapped:
                v = jnp.broadcast_to(v[None], (axis_size, n_robots) + shape)
            new_vals.append(v.reshape((total,) + shape))
            new_meta.append((shape, True, dtype))
        outs = _forward(closed, tuple(new_meta), out_meta, total, block, impl, static)(*new_vals)
        return [o.reshape((axis_size, n_robots) + shape) for o, (shape, _) in zip(outs, out_meta)], [True] * len(outs)

    return call


def _lanes_forward(closed, leaves_meta, out_meta, n_robots, values):
    """The lane program over the whole batch with ``jnp`` (no Pallas): each lane a (B,) array."""
    lane_shape = (n_robots,)
    args = []
    for x, (shape, batched, dtype) in zip(values, leaves_meta):
        if batched:
            entry = lambda idx, x=x: x[(slice(None),) + idx]  # noqa: E731
        else:
            entry = lambda idx, x=x: jnp.broadcast_to(x[idx], lane_shape)  # noqa: E731
        args.append(lanes.lanes_of(np.empty(shape), entry))
    outs = lanes.evaluate(closed, *args, lane_shape=lane_shape)
    res = []
    for obj, (shape, dtype) in zip(outs, out_meta):
        ls = [lane for _, lane in lanes.from_lanes(obj, lane_shape, dtype)]
        res.append(jnp.stack(ls, axis=-1).reshape((n_robots,) + shape) if shape else ls[0])
    return res


def step(config: ControllerConfig, state, measurement, command, filters=None, *, block: int = BLOCK,
         impl: Optional[str] = None):
    """:func:`impedax.step` fused into one kernel per call on a GPU: ``(tau, new_state, info)``, the same values.

    Args as :func:`impedax.step` (the same checks: shapes on every call, values inside). ``block``: robots per
    kernel program (a power of two). ``impl``: ``"pallas"`` (the kernel; GPUs), ``"lanes"`` (the same lane
    program with ``jnp`` over the whole batch, for tests: on a CPU 2.8x / 27x slower than :func:`impedax.step`
    at 1 / 1 024 robots), ``"interpret"`` (the kernel in Pallas' interpreter: any platform, slow, for tests),
    ``"xla"`` (:func:`impedax.step` itself), ``None`` (default): ``"pallas"`` on a GPU, ``"xla"`` elsewhere.
    Derivatives are :func:`impedax.step`'s (see the module docstring).
    """
    if not supported(config):
        raise ValueError(f"impedax.fused.step: nullspace={config.nullspace!r}, exact_solver={config.exact_solver!r} "
                         "has no fused form (it needs an SVD or eigendecomposition); use nullspace='damped' or "
                         "nullspace='exact' with exact_solver='cholesky', or impedax.step")
    if block < 1 or block & (block - 1):
        raise ValueError(f"impedax.fused.step: block must be a power of two, got {block}")
    if impl is None:
        impl = "pallas" if jax.default_backend() in ("gpu", "cuda", "rocm") else "xla"
    if impl not in IMPLS:
        raise ValueError(f"impedax.fused.step: impl must be one of {IMPLS} or None, got {impl!r}")
    batch = check_step_inputs(config, state, measurement, command, filters)
    if impl == "xla":  # no lane program: neither the split inputs nor the traced jaxpr are needed
        return _ctl._step_compiled(config, state, measurement, command, filters)
    leaves, static = _split_inputs(state, measurement, command, filters)
    avals = tuple((shape, jnp.dtype(x.dtype)) for x, shape, _ in leaves)
    closed, out_tree, out_avals = _traced(config, static, avals)
    n = _size(batch)
    leaves_meta = tuple((shape, batched, jnp.dtype(x.dtype)) for x, shape, batched in leaves)
    out_meta = tuple((tuple(a.shape), jnp.dtype(a.dtype)) for a in out_avals)
    flat_values = [x.reshape((n,) + shape) if batched else x for x, shape, batched in leaves]

    def reference(*vals):
        s, m, c, f = _rebuild(static, [v.reshape(batch + meta[0]) if meta[1] else v
                                       for v, meta in zip(vals, leaves_meta)])
        out = _ctl._step_compiled(config, s, m, c, f)
        return [o.reshape((n,) + meta[0]) for o, meta in zip(jax.tree_util.tree_leaves(out), out_meta)]

    forward = _forward(closed, leaves_meta, out_meta, n, block, impl, static)

    @jax.custom_jvp
    def fused(*vals):
        return forward(*vals)

    @fused.defjvp
    def _fused_jvp(primals, tangents):
        return jax.jvp(reference, primals, tangents)

    outs = fused(*flat_values)
    outs = [o.reshape(batch + meta[0]) for o, meta in zip(outs, out_meta)]
    return jax.tree_util.tree_unflatten(out_tree, outs)
