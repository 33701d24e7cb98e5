"""Kernel count of one compiled control step (the launch floor), read from XLA's optimised HLO.

For each case the function is compiled with ``jax.jit(f).lower(...).compile()`` and ``as_text()`` is
parsed: every instruction of the entry computation and of the computations it runs (while bodies and
conditions, conditional branches, calls) that is not a parameter/constant/tuple/bitcast counts as one
kernel (a GPU launch; a thunk on the CPU); fusions count once, whatever they contain. Reported per case:
``kernels`` (the total), ``fusions``, ``library_calls`` (custom calls: LAPACK/cuSOLVER/cuBLAS..., unfused
``dot``/``convolution``, which XLA runs through Eigen/cuBLAS, and the CPU's library fusions: YNNPACK takes
``reduce`` s, ~0.4 ms each at batch 256 under ``vmap``), ``while_loops``, ``conditionals``,
``other_unfused`` (copies, transposes, ... by opcode) and the custom-call targets.

The CPU's HLO differs from a GPU's (XLA fuses differently), but library calls and unfused ops show up on
both: the counts here track regressions in CI (``tests/test_kernels.py``), the GPU part measures both.

Cases (float32, batch ``--batch``):

- ``projector-damped`` / ``projector-exact-cholesky``: the nullspace projection alone (vmapped);
- ``step-damped`` / ``step-exact-cholesky``: one batched ``impedax.step`` (``ControllerConfig(n_joints=7)``);
- ``grad-projector-damped`` / ``grad-projector-exact-cholesky``: the reverse pass of the projection
  (``jax.grad`` of the summed projected torque w.r.t. J and tau0);
- ``grad-tree-period``: the tree's share of the reverse pass of one control period under
  ``dynamics_grad="tree"`` (``impedax.sim.tree_grad``: ``TreeDynamics.sense`` then ``advance``, as the MJX
  backend composes them; the Panda, a Cartesian spring on the measurement as the controller; the values the
  backend takes from MJX are inputs);
- ``mjx-step`` (``--mjx``): one closed-loop control step of the Panda Reach env on MJX
  (``impedax.sim.rollout`` with ``n_steps=1``; solver 1 / 4 line-search iterations, contacts off);
- ``physics-step`` (``--mjx``): the physics alone of the same env (``vmap(mjx.step)`` with gravity compensation,
  ``bench_closed_loop.py``'s baseline): the two side by side give the kernels impedax adds to a step.

``--per-step`` also compiles each case's ``lax.scan`` of 4 steps and counts the kernels of its loop body (one
iteration: what a step launches inside a rollout; an inner loop's body, such as MJX's solver iterations, once):
``step_kernels``, ``step_fusions``, ``step_copies`` (loop-carried copies), ``step_library_calls``.

``--target h100`` / ``h200`` compiles for that GPU without one (XLA's deviceless ahead-of-time compilation: the
CUDA plugin's compiler, given the device's properties, :data:`GPU_TARGETS`): the GPU's own optimised HLO on any
machine, so the launch floor of a change can be counted before a GPU is had. Needs ``jax-cuda12-plugin`` of the
installed jax's version (``pip install "jax-cuda12-plugin==$(python -c 'import jax; print(jax.__version__)')"``,
Python >= 3.12 for jax >= 0.11), no GPU, driver or CUDA libraries; counts only (no ``--time``). Checked against
counts measured on an H200 (session 12, commit 45b0a05, ``results/gpu/2026-12-17-s12/call4``): the controller
step 16 kernels and the projector's reverse pass 6 / 6 / 7 at 1 / 1 024 / 4 096 robots, the same
numbers from ``--target h200`` (PERFORMANCE.md, session 23).

``--impl legacy`` runs the same cases with the linear algebra of commit 922ba4b (``J @ J.T`` and matrix-vector
``dot`` s around the unrolled Cholesky, autodiff through the factorization; the controller's ``jac @ dq``),
patched into ``impedax.nullspace`` and ``impedax.controller`` for the run: before/after side by side. ``--time`` also times each case in a
``lax.scan`` of ``--steps`` steps (us per step; meaningful on a GPU); ``--unroll 1,8`` times it again with 8 steps
per loop iteration (``lax.scan(unroll=8)``), which separates the loop's own per-iteration launch cost from the step's.

    python experiments/bench_kernels.py --out results/kernels
    python experiments/bench_kernels.py --impl current,legacy --time --batches 1,1024,4096 --out ...   # GPU
    python experiments/bench_kernels.py --target h100 --mjx --per-step --batches 4096 --out ...      # no GPU
"""

from __future__ import annotations

import os
import re
import sys
import time
from collections import Counter

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench_common as bc  # noqa: E402

CASES = ("projector-damped", "projector-exact-cholesky", "step-damped", "step-exact-cholesky",
         "grad-projector-damped", "grad-projector-exact-cholesky", "grad-tree-period")
_TRIVIAL = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "partition-id",
            "replica-id", "opt-barrier"}
_LIBRARY = {"custom-call", "dot", "convolution", "fft", "triangular-solve", "cholesky"}
#: fusions run by a library on the CPU (backend_config ``"kind":"__ynn_fusion"`` and the like)
_LIBRARY_FUSION = re.compile(r'"kind":"(__(?:ynn|xnn|onednn)\w*)"')
_HEADER = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_OP = re.compile(r"^\s*(?:ROOT\s+)?%?[\w.\-]+\s*=\s*.*?\s([a-z][\w\-]*)\((.*)$")


def _computations(text: str):
    comps, entry, cur = {}, None, None
    for line in text.splitlines():
        if not line.startswith((" ", "\t")):
            m = _HEADER.match(line)
            if m:
                cur = m.group(2)
                comps[cur] = []
                if m.group(1):
                    entry = cur
                continue
            if line.startswith("}"):
                cur = None
                continue
        if cur is not None:
            m = _OP.match(line)
            if m:
                comps[cur].append((m.group(1), line))
    return comps, entry


def _kernels(hlo_text: str, root: str | None = None):
    """``(opcode, line)`` of every non-trivial instruction of the entry computation (or of ``root``) and of the
    computations it runs (while bodies and conditions, conditional branches, calls), each computation once; the
    control-flow instructions themselves (while, conditional, call) are yielded too."""
    comps, entry = _computations(hlo_text)
    seen = set()

    def visit(name):
        if name in seen or name not in comps:
            return
        seen.add(name)
        for op, line in comps[name]:
            if op in _TRIVIAL:
                continue
            yield op, line
            if op == "while":
                for key in ("body", "condition"):
                    m = re.search(key + r"=%?([\w.\-]+)", line)
                    if m:
                        yield from visit(m.group(1))
            elif op == "conditional":
                for m in re.finditer(r"(?:branch_computations=\{([^}]*)\}|(?:true|false)_computation=%?([\w.\-]+))",
                                     line):
                    for n in (m.group(1) or m.group(2)).split(","):
                        yield from visit(n.strip().lstrip("%"))
            elif op == "call":
                m = re.search(r"to_apply=%?([\w.\-]+)", line)
                if m:
                    yield from visit(m.group(1))

    yield from visit(root or entry)


#: Where a kernel comes from, by the innermost source file of its stack that names a part (first match wins;
#: generic helpers such as mjx's math/scan/support or jax's own files are skipped on the way up).
_SOURCES = (("mjx solver", ("mjx/_src/solver.py",)), ("mjx constraints", ("mjx/_src/constraint.py",)),
            ("mjx collision", ("mjx/_src/collision",)),
            ("mjx dynamics", ("mjx/_src/smooth.py", "mjx/_src/passive.py", "mjx/_src/forward.py",
                              "mjx/_src/derivative.py", "mjx/_src/sensor.py")),
            ("tree dynamics", ("impedax/tree.py", "impedax/sim/tree_grad.py")),
            ("measurement", ("impedax/measure.py",)),
            ("controller", ("impedax/controller.py", "impedax/nullspace.py", "impedax/linalg.py", "impedax/filters.py",
                            "impedax/faults.py", "impedax/orientation.py", "impedax/validation.py")),
            ("policy and task", ("impedax/sim/policies.py", "impedax/sim/tasks/")),
            ("loss and parameters", ("impedax/tuning/",)),
            ("actuation and glue", ("impedax/sim/mjx_backend.py", "impedax/sim/backend.py", "impedax/sim/env.py",
                                    "impedax/sim/rollout.py", "impedax/sim/windows.py", "impedax/sim/metrics.py")))


def _stack_tables(hlo_text: str):
    """The module's FileNames / FileLocations / StackFrames tables: ``frame id -> (file, parent id)``."""
    files, locs, frames, part = {}, {}, {}, None
    for line in hlo_text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            part = line
            continue
        if not line or not line[0].isdigit():
            if line and not line[0].isdigit():
                part = None
            continue
        k, _, rest = line.partition(" ")
        if part == "FileNames":
            files[int(k)] = rest.strip().strip('"')
        elif part == "FileLocations":
            m = re.search(r"file_name_id=(\d+)", rest)
            locs[int(k)] = int(m.group(1)) if m else 0
        elif part == "StackFrames":
            m = re.search(r"file_location_id=(\d+) parent_frame_id=(\d+)", rest)
            if m:  # parent_frame_id is 1-based (0: none)
                frames[int(k)] = (files.get(locs.get(int(m.group(1)), 0), ""), int(m.group(2)) - 1)
    return frames


def kernels_by_source(hlo_text: str) -> dict:
    """Kernels of the module by where they come from (:data:`_SOURCES`) and by direction: ``{part:
    {"forward": n, "reverse": n}}``; "reverse" are the kernels of transposed (VJP) ops (``transpose(`` in
    their op name). Needs the stack-frame tables XLA prints with ``as_text()`` (jax >= 0.5); kernels
    without source are "other"."""
    frames = _stack_tables(hlo_text)
    out = {}
    for op, line in _kernels(hlo_text):
        if op in ("while", "conditional", "call"):
            continue
        part = "other"
        m = re.search(r"stack_frame_id=(\d+)", line)
        fid, hops = (int(m.group(1)) if m else 0), 0
        while fid in frames and hops < 200 and part == "other":
            f, fid = frames[fid]
            hops += 1
            for name, keys in _SOURCES:
                if any(key in f for key in keys):
                    part = name
                    break
        d = "reverse" if "transpose(" in (re.search(r'op_name="([^"]*)"', line) or [None, ""])[1] else "forward"
        out.setdefault(part, {"forward": 0, "reverse": 0})[d] += 1
    return out


def loop_body_kernels(hlo_text: str) -> dict:
    """Counts of the kernels one iteration of the module's outermost loop launches (the body of the entry's
    first ``while``; loops inside it count their body once): ``step_kernels``, ``step_fusions``, ``step_copies``,
    ``step_library_calls``. Empty when the entry runs no loop."""
    comps, entry = _computations(hlo_text)
    body = next((m for op, line in comps.get(entry, []) if op == "while"
                 for m in [re.search(r"body=%?([\w.\-]+)", line)] if m), None)
    if body is None:
        return {}
    c = count_kernels(hlo_text, root=body.group(1))
    return dict(step_kernels=c["kernels"], step_fusions=c["fusions"], step_copies=c["other_ops"].get("copy", 0),
                step_library_calls=c["library_calls"])


def count_kernels(hlo_text: str, root: str | None = None) -> dict:
    """Kernel counts of an optimised HLO module (``compiled.as_text()``); see the module docstring. ``root``:
    count from that computation instead of the entry."""
    c = Counter()
    other, targets, kinds = Counter(), Counter(), Counter()
    for op, line in _kernels(hlo_text, root):
        c["kernels"] += 1
        lib = _LIBRARY_FUSION.search(line) if op == "fusion" else None
        if lib:  # a fusion XLA's CPU backend hands to a library (YNNPACK, XNNPACK, oneDNN): a library call
            c["library_calls"] += 1
            targets[lib.group(1)] += 1
        elif op == "fusion":
            c["fusions"] += 1
            k = re.search(r"kind=(k\w+)", line)
            kinds[k.group(1) if k else "?"] += 1
        elif op in _LIBRARY:
            c["library_calls"] += 1
            t = re.search(r'custom_call_target="([^"]+)"', line)
            targets[t.group(1) if t else op] += 1
        elif op == "while":
            c["while_loops"] += 1
        elif op == "conditional":
            c["conditionals"] += 1
        elif op != "call":
            c["other_unfused"] += 1
            other[op] += 1
    out = {k: int(c[k]) for k in ("kernels", "fusions", "library_calls", "while_loops", "conditionals",
                                  "other_unfused")}
    out["library_targets"] = dict(targets)
    out["other_ops"] = dict(other)
    out["fusion_kinds"] = dict(kinds)
    return out


# ------------------------------------------------------------------------------------------- legacy (922ba4b)

def _legacy_cholesky_solve(a, b):
    """The unrolled Cholesky solve of commit 922ba4b (sqrt + divide per pivot, stacked in and out)."""
    import jax.numpy as jnp

    m = a.shape[-1]
    tiny = jnp.finfo(a.dtype).tiny ** 0.5
    vec = b.ndim == 1
    cols = b[:, None] if vec else b
    L = [[None] * m for _ in range(m)]
    inv_diag = [None] * m
    for j in range(m):
        s = a[j, j] - sum(L[j][k] * L[j][k] for k in range(j)) if j else a[j, j]
        d = jnp.sqrt(jnp.maximum(s, tiny))
        L[j][j] = d
        inv_diag[j] = 1.0 / d
        for i in range(j + 1, m):
            s = a[i, j] - sum(L[i][k] * L[j][k] for k in range(j)) if j else a[i, j]
            L[i][j] = s * inv_diag[j]
    y = [None] * m
    for i in range(m):
        s = cols[i] - sum(L[i][k] * y[k] for k in range(i)) if i else cols[i]
        y[i] = s * inv_diag[i]
    x = [None] * m
    for i in reversed(range(m)):
        s = y[i] - sum(L[k][i] * x[k] for k in range(i + 1, m)) if i < m - 1 else y[i]
        x[i] = s * inv_diag[i]
    out = jnp.stack(x, axis=0)
    return out[:, 0] if vec else out


def _legacy_project_damped(jacobian, tau0, damping):
    import jax.numpy as jnp

    m = jacobian.shape[0]
    a = jacobian @ jacobian.T + (damping * damping) * jnp.eye(m, dtype=jacobian.dtype)
    return tau0 - jacobian.T @ _legacy_cholesky_solve(a, jacobian @ tau0)


def _legacy_project_exact_cholesky(jacobian, tau0, rcond):
    import jax.numpy as jnp

    m = jacobian.shape[0]
    jjt = jacobian @ jacobian.T
    eps = max(float(rcond) ** 2, 10.0 * float(jnp.finfo(jacobian.dtype).eps))
    mu = eps * jnp.trace(jjt) / m + jnp.finfo(jacobian.dtype).tiny ** 0.5
    a = jjt + mu * jnp.eye(m, dtype=jacobian.dtype)
    return tau0 - jacobian.T @ _legacy_cholesky_solve(a, jacobian @ tau0)


class _LegacyLinalg:
    """The controller's matrix-vector products as in 922ba4b (``jac @ dq``, ``jac.T @ force``)."""

    @staticmethod
    def matvec(a, x):
        return a @ x

    @staticmethod
    def rmatvec(a, y):
        return a.T @ y


def _reduce_sum(x, axis, keepdims=False):
    """``small_sum`` as the ``reduce`` it replaced (session 8): ``--impl reduce``."""
    import jax.numpy as jnp

    return jnp.sum(x, axis=axis, keepdims=keepdims)


_SMALL_SUM_USERS = ("impedax.linalg", "impedax.orientation", "impedax.faults")


class use_impl:
    """Context manager: ``"legacy"`` patches the 922ba4b projectors into ``impedax.nullspace`` and the
    922ba4b matrix-vector products into ``impedax.controller``; ``"reduce"`` the sums over small axes as
    ``jnp.sum`` (XLA ``reduce``; the CPU hands them to YNNPACK) instead of ``impedax.linalg.small_sum``;
    ``"fused"`` / ``"lanes"`` ``impedax.fused.step`` for ``impedax.step`` (``"fused@32"``: 32 robots per kernel
    program instead of ``fused.BLOCK``)."""

    def __init__(self, impl: str):
        name, _, block = impl.partition("@")
        if block and name != "fused":
            raise ValueError(f"impl {impl!r}: '@block' only for 'fused'")
        self.impl, self.block = name, int(block) if block else None

    def __enter__(self):
        from impedax import controller as ctl
        from impedax import nullspace as ns

        import importlib

        import jax

        if self.impl != "current":  # impedax.step's jit would reuse a trace of another impl
            jax.clear_caches()
        self.saved = (ns.project_damped, ns.project_exact_cholesky, getattr(ctl, "la", None))
        self.sums = {m: importlib.import_module(m).small_sum for m in _SMALL_SUM_USERS}
        if self.impl == "reduce":
            for m in _SMALL_SUM_USERS:
                importlib.import_module(m).small_sum = _reduce_sum
        elif self.impl == "legacy":
            ns.project_damped, ns.project_exact_cholesky = _legacy_project_damped, _legacy_project_exact_cholesky
            if hasattr(ctl, "la"):
                ctl.la = _LegacyLinalg
        elif self.impl in ("fused", "lanes"):
            import functools

            import impedax
            from impedax import fused

            self.saved_step = impedax.step
            impedax.step = functools.partial(fused.step, impl="pallas" if self.impl == "fused" else "lanes",
                                             block=self.block or fused.BLOCK)
        elif self.impl != "current":
            raise ValueError(f"unknown impl {self.impl!r}")
        return self

    def __exit__(self, *exc):
        from impedax import controller as ctl
        from impedax import nullspace as ns

        import importlib

        ns.project_damped, ns.project_exact_cholesky, la = self.saved
        if self.impl in ("fused", "lanes"):
            import impedax

            impedax.step = self.saved_step
        if la is not None:
            ctl.la = la
        for m, fn in self.sums.items():
            importlib.import_module(m).small_sum = fn
        if self.impl != "current":
            import jax

            jax.clear_caches()
        return False


# ------------------------------------------------------------------------------------------------ cases

def _config(mode: str):
    import impedax as ix

    ns_mode, _, solver = mode.partition("-")
    return ix.ControllerConfig(n_joints=7, nullspace=ns_mode, exact_solver=solver or "svd")


def build_case(case: str, batch: int):
    """``(fn, args, scan_fn)``: the jittable function of a case, its arguments, and a ``steps -> fn`` that
    runs it ``steps`` times in a ``lax.scan`` (for ``--time``; the inputs change per step)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import impedax as ix
    from impedax import nullspace as ns

    if case == "mjx-step":
        return _mjx_case(batch)
    if case == "physics-step":
        return _physics_case(batch)
    if case == "grad-tree-period":
        return _tree_period_case(batch)
    kind, _, mode = case.partition("-")
    if kind == "grad":
        kind, _, mode = mode.partition("-")
        kind = "grad-" + kind
    config = _config(mode)
    if kind == "step":
        from bench_batched import make_inputs

        s, m, c = make_inputs(config, batch)

        def f(s, m, c):
            tau, s, _ = ix.step(config, s, m, c)
            return tau, s

        def scan(steps, unroll=1):
            def run(s, m, c):
                def body(carry, k):
                    s, dq = carry
                    tau, s, _ = ix.step(config, s, m.replace(dq=dq, jacobian=m.jacobian * (1.0 + 1e-6 * k)), c)
                    return (s, 0.999 * dq + 1e-4 * tau), None
                return jax.lax.scan(body, (s, m.dq), jnp.arange(steps, dtype=jnp.float32), unroll=unroll)[0]
            return run
        return f, (s, m, c), scan
    rng = np.random.default_rng(0)
    J = jnp.asarray(rng.normal(size=(batch, 6, 7)), jnp.float32)
    t0 = jnp.asarray(rng.normal(size=(batch, 7)), jnp.float32)

    def proj(J, t0):
        return jax.vmap(lambda j, t: ns.project(config.nullspace, j, t, damping=config.pinv_damping,
                                                rcond=config.rcond, exact_solver=config.exact_solver))(J, t0)

    f = proj if kind == "projector" else jax.grad(lambda J, t0: jnp.sum(proj(J, t0) ** 2), argnums=(0, 1))

    def scan(steps, unroll=1):
        def run(J, t0):
            def body(t, k):
                out = f(J * (1.0 + 1e-6 * k), t)
                return 0.999 * t + 1e-4 * (out if kind == "projector" else out[1]), None
            return jax.lax.scan(body, t0, jnp.arange(steps, dtype=jnp.float32), unroll=unroll)[0]
        return run
    return f, (J, t0), scan


def _tree_period_case(batch: int):
    import copy

    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    import impedax.robots as robots
    from impedax.linalg import small_sum
    from impedax.sim.backend import Layout
    from impedax.sim.tree_grad import TreeDynamics

    robot = robots.load("panda")
    m = copy.deepcopy(robot.model)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    layout = Layout.of(m, robot.arms, 1, m.opt.timestep, False)
    td = TreeDynamics(layout)
    A, n = layout.actuators.shape
    rng = np.random.default_rng(0)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    q, v = f32(m.key_qpos[0] + 0.1 * rng.normal(size=(batch, m.nq))), f32(0.1 * rng.normal(size=(batch, m.nv)))
    damping, wrench = f32(np.tile(m.dof_damping, (batch, 1))), jnp.zeros((batch, A, 6), jnp.float32)
    held, ctrl = jnp.zeros((1, batch, m.nv), jnp.float32), jnp.zeros((batch, m.nu), jnp.float32)

    # the values the backend takes from MJX, as inputs (their computation is MJX's, not counted here)
    def values(q, v):
        raw_v = td.fields(q, v)
        tau0 = jnp.zeros((batch, A, n), jnp.float32)
        return raw_v, td.measure_from(raw_v, q, v), td.transition(q, v, tau0, wrench, None, damping, held, ctrl)
    raw_v, meas_v, next_v = jax.jit(values)(q, v)

    def loss(k, q, v, raw_v, meas_v, next_v):
        raw, meas = td.sense(q, v, None, raw_v, meas_v)
        # a Cartesian spring and joint damping: tau = -k J_p^T p - k dq (elementwise: no dot)
        tau = -k * (small_sum(meas.jacobian[..., :3, :] * meas.position[..., :, None], -2) + meas.dq)
        qp, qv = td.advance(raw, q, v, tau, wrench, None, damping, held, ctrl, next_v)
        return small_sum(small_sum(qp ** 2, -1) + small_sum(qv ** 2, -1), 0)

    f = jax.grad(loss, argnums=(0, 1, 2))

    def scan(steps, unroll=1):
        def run(k, q, v, *values):
            def body(carry, _):
                q, v = carry
                _, gq, gv = f(k, q, v, *values)
                return (q - 1e-6 * gq, v - 1e-6 * gv), None
            return jax.lax.scan(body, (q, v), None, length=steps, unroll=unroll)[0]
        return run
    return f, (jnp.float32(50.0), q, v, raw_v, meas_v, next_v), scan


def _mjx_env(batch: int):
    import jax

    import impedax.robots as robots
    import impedax.sim as sim

    env = sim.Env(robots.load("panda"), task=sim.Reach(), backend="mjx", contacts=False, solver_iterations=1,
                  ls_iterations=4)
    return env, env.reset(jax.random.PRNGKey(0), batch)


def _physics_case(batch: int):
    """``bench_closed_loop.py``'s ``physics`` row (:func:`bench_closed_loop.physics_step`: gravity compensation
    through the motors), the same env and settings as ``mjx-step``."""
    import jax

    from bench_closed_loop import physics_step

    env, state = _mjx_env(batch)
    one = physics_step(env)

    def f(dx):
        return jax.vmap(lambda d: one(d, None))(dx)

    def scan(steps, unroll=1):
        return lambda dx: jax.lax.scan(lambda d, _: (f(d), None), dx, None, length=steps, unroll=unroll)[0]
    return f, (state.physics,), scan


def _mjx_case(batch: int):
    import impedax.sim as sim

    env, state = _mjx_env(batch)

    def f(st):
        return sim.rollout(env, st, n_steps=1, record=(), metrics=False, jit=False)[0]

    def scan(steps, unroll=1):
        if unroll != 1:
            raise ValueError("mjx-step: sim.rollout's scan is not unrolled (--unroll 1 only)")
        return lambda st: sim.rollout(env, st, n_steps=steps, record=(), metrics=False, jit=False)[0]
    return f, (state,), scan


#: XLA's default CPU pipeline (LLVM -O3, the MLIR fusion emitters): what the counts and times are of, whatever
#: ``XLA_FLAGS`` say (the test suite compiles with other options to compile faster: tests/conftest.py)
CPU_DEFAULT_OPTIONS = {"xla_backend_optimization_level": 3, "xla_cpu_use_fusion_emitters": True}


#: Device properties XLA's GPU compiler plans kernels for (``--target``): the CUDA runtime's device query on an
#: H100 SXM5 80 GB / H200 SXM 141 GB (compute capability 9.0, 132 SMs). Fusion decisions depend on few of them.
GPU_TARGETS = {
    "h100": dict(description="NVIDIA H100 80GB HBM3", memory=84_929_347_584, bandwidth=3_352_320_000_000),
    "h200": dict(description="NVIDIA H200", memory=150_110_011_392, bandwidth=4_800_000_000_000),
}


def gpu_target_config(name: str) -> str:
    """The ``GpuTargetConfig`` text proto of a :data:`GPU_TARGETS` entry (deviceless compilation)."""
    t = GPU_TARGETS[name]
    return f"""gpu_device_info {{
  threads_per_block_limit: 1024 threads_per_warp: 32 shared_memory_per_block: 49152
  shared_memory_per_core: 233472 threads_per_core_limit: 2048 core_count: 132 fpus_per_core: 128
  block_dim_limit_x: 2147483647 block_dim_limit_y: 65535 block_dim_limit_z: 65535
  memory_bandwidth: {t["bandwidth"]} l2_cache_size: 52428800 clock_rate_ghz: 1.98
  device_memory_size: {t["memory"]} shared_memory_per_block_optin: 232448
  cuda_compute_capability {{ major: 9 minor: 0 }}
  registers_per_core_limit: 65536 registers_per_block_limit: 65536
}}
platform_name: "CUDA"
dnn_version_info {{ major: 9 minor: 7 }}
runtime_version {{ major: 12 minor: 8 }}
device_description_str: "{t["description"]}"
"""


_TARGET_SHARDING = {}


def target_compile(fn, args, target: str | None, options=None):
    """``jax.jit(fn)`` compiled for ``args``: for this machine's default device (``target=None``) or, without
    one, for a :data:`GPU_TARGETS` GPU (the arguments become abstract shapes on that device)."""
    import jax

    if target is None:
        return jax.jit(fn).lower(*args).compile(options)
    return target_lower(fn, args, target).compile()


def target_lower(fn, args, target: str):
    """``jax.jit(fn)`` lowered (not compiled) for a :data:`GPU_TARGETS` GPU without one: the arguments as abstract
    shapes on that device, Pallas kernels lowered for its kind (``kernel_sass.py`` reads their Triton IR)."""
    import jax

    if target not in _TARGET_SHARDING:
        from jax.experimental import topologies

        try:
            topo = topologies.get_topology_desc(platform="cuda", target_config=gpu_target_config(target),
                                                topology="1x1x1")
        except Exception as e:  # noqa: BLE001 (the message names what is missing)
            raise SystemExit(f"--target {target}: deviceless GPU compilation needs jax-cuda12-plugin=={jax.__version__} "
                             f"(pip install it; no GPU needed): {type(e).__name__}: {e}") from e
        mesh = topologies.make_mesh(topo, (1,), ("x",))
        _TARGET_SHARDING[target] = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    sh = _TARGET_SHARDING[target]
    abstract = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sh), args)
    with jax.sharding.use_abstract_mesh(_abstract_target_mesh(target)):  # the device kind Pallas lowers for
        return jax.jit(fn).lower(*abstract)


def _abstract_target_mesh(target: str):
    """A one-device abstract mesh of the target GPU: Pallas' Triton lowering reads the device kind from it."""
    import jax
    from jax._src import mesh as mesh_lib

    device = mesh_lib.AbstractDevice(device_kind=GPU_TARGETS[target]["description"], num_cores=132, platform="gpu")
    return mesh_lib.AbstractMesh((1,), ("x",), axis_types=(jax.sharding.AxisType.Auto,), abstract_device=device)


def measure(case: str, batch: int, impl: str = "current", time_steps: int = 0, unroll: int = 1,
            per_step: bool = False, target: str | None = None) -> dict:
    """Counts (and, with ``time_steps``, us per step in a scan of ``unroll`` steps per loop iteration; with
    ``per_step``, the kernels of one iteration of a scan of 4 steps) of one case; ``target``: a
    :data:`GPU_TARGETS` GPU to compile for without one (counts only)."""
    import jax

    if target is not None and time_steps:
        raise ValueError("target: counts only (a deviceless compile does not run)")
    options = CPU_DEFAULT_OPTIONS if target is None and jax.default_backend() == "cpu" else None
    with use_impl(impl):
        f, args, scan = build_case(case, batch)
        t0 = time.perf_counter()
        compiled = target_compile(f, args, target, options)
        compile_s = time.perf_counter() - t0
        row = dict(case=case, impl=impl, batch=batch, **count_kernels(compiled.as_text()), compile_s=compile_s)
        if target is not None:
            row["target"] = target
        if per_step:
            row.update(loop_body_kernels(target_compile(scan(4), args, target, options).as_text()))
        if time_steps:
            run = jax.jit(scan(time_steps, unroll)).lower(*args).compile(options)
            t = bc.timeit(lambda: run(*args), repeat=5, min_time=0.3, sync=bc.block)
            row.update(scan_steps=time_steps, unroll=unroll, scan_us_per_step=t * 1e6 / time_steps)
    return row


def main():
    p = bc.parser(__doc__.split("\n")[0], "results/kernels")
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated (default: %(default)s)")
    p.add_argument("--mjx", action="store_true",
                   help="add the mjx-step and physics-step cases (compiles an MJX step each)")
    p.add_argument("--impl", default="current",
                   help="current,legacy,reduce,fused (legacy: the 922ba4b projectors; reduce: jnp.sum for small sums; fused: "
                        "impedax.fused.step for impedax.step, the controller as one Pallas kernel, fused@32: 32 robots per "
                        "program; lanes: its "
                        "lane program as XLA code)")
    p.add_argument("--batches", default="64", help="comma-separated batch sizes (default 64)")
    p.add_argument("--time", action="store_true", help="also time each case in a lax.scan")
    p.add_argument("--steps", type=int, default=None, help="scan length for --time (default 1000; mjx 100)")
    p.add_argument("--unroll", default="1",
                   help="--time: comma-separated scan unroll factors (steps per loop iteration), e.g. 1,8: how much "
                        "of the per-step time is the loop's own per-iteration overhead")
    p.add_argument("--per-step", action="store_true",
                   help="also count the kernels of one iteration of each case's scan (step_kernels, step_copies)")
    p.add_argument("--target", choices=sorted(GPU_TARGETS), default=None,
                   help="compile for this GPU without one (deviceless; needs jax-cuda12-plugin; counts only)")
    a = p.parse_args()
    if a.target and a.time:
        p.error("--target counts kernels without a GPU: no --time")
    if a.target:  # the plugin's check of the CUDA libraries is for running, not for compiling
        os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")
    unrolls = [int(u) for u in a.unroll.split(",") if u]
    if not unrolls or any(u < 1 for u in unrolls) or (unrolls != [1] and not a.time):
        p.error(f"--unroll: factors >= 1, and other than 1 only with --time; got {a.unroll!r}")
    cases = [c for c in a.cases.split(",") if c] + (["physics-step", "mjx-step"] if a.mjx else [])
    info = bc.machine_info()
    if a.target:
        info.update(target=a.target, target_device=GPU_TARGETS[a.target]["description"])
    rows = []
    cols = ["case", "impl", "batch", "kernels", "fusions", "library_calls", "while_loops", "conditionals",
            "other_unfused"] + (["unroll", "scan_us_per_step"] if a.time else []) + \
        (["step_kernels", "step_fusions", "step_copies", "step_library_calls"] if a.per_step else [])
    for case in cases:
        for B in (int(x) for x in a.batches.split(",")):
            for impl in a.impl.split(","):
                steps = (a.steps or (100 if case in ("mjx-step", "physics-step") else 1000)) if a.time else 0
                for u in unrolls if case != "mjx-step" else [1]:
                    row = measure(case, B, impl, steps, u, per_step=a.per_step, target=a.target)
                    rows.append(row)
                    print(bc.table([row], cols), flush=True)
                    bc.write_json(a.out, "kernels_partial", dict(machine=info, rows=rows, partial=True), quiet=True)
    where = f"{GPU_TARGETS[a.target]['description']} (deviceless compile on {info['cpu']})" if a.target else \
        f"{info['device_kind']} ({info['backend']})"
    title = f"kernels of one compiled step, float32, {where}, jax {info['jax']}"
    print(bc.table(rows, cols, title))
    bc.write_json(a.out, "kernels", dict(machine=info, rows=rows))


if __name__ == "__main__":
    main()
