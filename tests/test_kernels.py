"""The launch floor in CI: kernel counts of one compiled control step (optimised CPU HLO, float32, batch 64)
stay at or below committed ceilings (experiments/bench_kernels.py; GPU counts come from its GPU part).

Ceilings: the counts measured when they were set, plus a small margin for XLA version drift. A change that
adds a library call (dot, LAPACK custom call), a loop or many unfused kernels to the step fails here; lower
the ceiling when a change brings a count down.
"""

import pytest

from experiments import bench_kernels as bk

# case: {count: ceiling}; measured (jax 0.10.2 CPU, batch 64): projector 24 kernels / 0 library calls, step 56 / 0,
# reverse pass of the projector 33 / 0 (922ba4b's linear algebra: 23-24 / 3, 66-67 / 6, 94-123 / 7). Library calls
# include the CPU's YNNPACK fusions: a jnp.sum over a small axis (before session 8) was 1 of them here, 6-10 at
# batch 256-1024 (bench_kernels --impl reduce), and doubled the step's CPU time.
CEILINGS = {
    "projector-damped": dict(kernels=27, library_calls=0, while_loops=0, other_unfused=0),
    "projector-exact-cholesky": dict(kernels=27, library_calls=0, while_loops=0, other_unfused=0),
    "step-exact-cholesky": dict(kernels=74, library_calls=0, while_loops=0, other_unfused=2),
    "grad-projector-exact-cholesky": dict(kernels=40, library_calls=0, while_loops=0, other_unfused=0),
    # the tree's share of one period's reverse pass with dynamics_grad="tree" (session 12): 507 kernels / 7 library
    # calls (6 YNNPACK reduces from transposed broadcasts, 1 batched dot of flange_xfrc); 761 kernels when the
    # measurement and the transition differentiated the tree's fields each (the version before the shared node)
    "grad-tree-period": dict(kernels=530, library_calls=7, while_loops=0, other_unfused=8),
}


@pytest.mark.parametrize("case", sorted(CEILINGS))
def test_kernel_counts_within_ceilings(case):
    row = bk.measure(case, batch=64)
    over = {k: (row[k], c) for k, c in CEILINGS[case].items() if row[k] > c}
    assert not over, f"{case}: counts above their ceilings (got, ceiling): {over}; full row: {row}"


def test_counter_sees_library_calls_and_loops():
    """The counter itself: the 922ba4b projector (dots) and an SVD (LAPACK custom call) exceed the ceilings."""
    import jax
    import jax.numpy as jnp

    legacy = bk.measure("projector-damped", batch=64, impl="legacy")
    assert legacy["library_calls"] == 3 and legacy["library_calls"] > CEILINGS["projector-damped"]["library_calls"]

    def f(x):
        return jax.lax.fori_loop(0, 3, lambda i, y: jnp.linalg.svd(y, compute_uv=False)[..., None] * y, x)
    c = bk.count_kernels(jax.jit(f).lower(jnp.ones((4, 6, 6))).compile().as_text())
    assert c["while_loops"] == 1 and c["library_calls"] >= 1, c


def test_kernels_by_source_attributes_forward_and_reverse_kernels():
    """Every counted kernel gets one source part; the projector's reverse pass is 'controller', 'reverse'."""
    import jax
    import jax.numpy as jnp

    from impedax import nullspace

    def f(jac, tau):
        return jnp.sum(nullspace.project_exact_cholesky(jac, tau, 1e-6) ** 2)

    j, t = jnp.ones((6, 7)) + jnp.eye(6, 7), jnp.arange(7.0)
    fwd = jax.jit(f).lower(j, t).compile().as_text()
    rev = jax.jit(jax.grad(f)).lower(j, t).compile().as_text()
    for text in (fwd, rev):
        parts = bk.kernels_by_source(text)
        assert sum(v["forward"] + v["reverse"] for v in parts.values()) == bk.count_kernels(text)["kernels"]
    assert bk.kernels_by_source(fwd)["controller"]["reverse"] == 0
    assert bk.kernels_by_source(rev)["controller"]["reverse"] > 0


def test_unrolled_scan_runs_the_same_steps():
    """--unroll times the same computation: a scan of 6 steps, 4 per loop iteration (a remainder of 2), gives the
    rolled scan's result, and its loop runs fewer iterations (one while loop either way, more kernels inside)."""
    import jax
    import numpy as np

    f, args, scan = bk.build_case("projector-exact-cholesky", 2)
    rolled, unrolled = (jax.jit(scan(6, u)) for u in (1, 4))
    np.testing.assert_allclose(np.asarray(unrolled(*args)), np.asarray(rolled(*args)), rtol=1e-6, atol=1e-7)
    counts = [bk.count_kernels(g.lower(*args).compile().as_text()) for g in (rolled, unrolled)]
    assert counts[1]["kernels"] > counts[0]["kernels"], counts
    row = bk.measure("projector-exact-cholesky", batch=2, time_steps=8, unroll=4)
    assert row["unroll"] == 4 and row["scan_steps"] == 8 and row["scan_us_per_step"] > 0


def test_loop_body_kernels_counts_one_iteration():
    """--per-step: the kernels of the outermost loop's body only (what one scan step launches), not the entry's
    work around the loop; a module without a loop has none."""
    import jax
    import jax.numpy as jnp

    w = jnp.ones((8, 8))

    def body(x, _):
        return jnp.sin(x @ w), None  # a dot (a library call on the CPU) and an elementwise kernel

    def run(x):
        y = jax.lax.scan(body, jnp.cos(x) @ w @ w, None, length=3)[0]  # two dots before the loop
        return y @ w  # and one after it
    text = jax.jit(run).lower(jnp.ones((4, 8))).compile().as_text()
    whole, step = bk.count_kernels(text), bk.loop_body_kernels(text)
    assert whole["while_loops"] == 1 and whole["library_calls"] == 4, whole
    assert step["step_library_calls"] == 1 and 1 <= step["step_kernels"] < whole["kernels"], (step, whole)
    assert bk.loop_body_kernels(jax.jit(lambda x: x @ w).lower(jnp.ones((4, 8))).compile().as_text()) == {}


def test_kernel_sass_reads_control_bits():
    """kernel_sass.py's reading of ``cuobjdump -sass`` (no GPU, no Triton): one instruction per pair of encoding
    words, predicates stripped from the opcode, the stall count from bits 41-44 and a scoreboard wait from bits
    52-57 of the second word; a ``ptxas -v`` report's registers and spills."""
    from experiments import kernel_sass as ks

    def instr(addr, text, stall, wait):
        high = (stall << 41) | (wait << 52) | 0x000FE20000000000 & ~(0xF << 41) & ~(0x3F << 52)
        return (f"        /*{addr:04x}*/                   {text} ;   /* 0x00000a00ff017b82 */\n"
                f"                                                  /* 0x{high:016x} */\n")
    sass = ("        code for sm_90a\n" + instr(0, "LDG.E.128 R4, desc[UR4][R2.64]", 1, 0)
            + instr(0x10, "@!P0 FFMA R5, R4, R4, R5", 4, 1) + instr(0x20, "MUFU.RSQ R6, R5", 2, 0)
            + instr(0x30, "BAR.SYNC.DEFER_BLOCKING 0x0", 13, 2) + "        .L_x_0:\n")
    out = ks.parse_sass(sass)
    assert out["sass_instructions"] == 4 and out["stall_cycles"] == 20 and out["scoreboard_waits"] == 2, out
    assert out["global_loads"] == 1 and out["special_function"] == 1 and out["barriers"] == 1, out
    assert out["top_ops"]["FFMA"] == 1, out
    report = ("ptxas info    : Function properties for k\n    0 bytes stack frame, 8 bytes spill stores, "
              "4 bytes spill loads\nptxas info    : Used 226 registers, used 1 barriers\n")
    assert ks.parse_ptxas(report) == dict(registers=226, spill_bytes=12, stack_bytes=0)
