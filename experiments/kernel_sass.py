"""The machine code of the fused control step (:mod:`impedax.fused`) for a GPU, without a GPU.

``impedax.fused.step`` is one Triton kernel, one robot per GPU thread. At the sizes of a simulation (4 096 robots:
32 programs of 128 threads on the card's 132 SMs) each SM scheduler runs one warp, so nothing hides the
latencies of the kernel's ~3 000 dependent scalar operations: its time is the length of one thread's
instruction stream, not its arithmetic throughput. This script lowers the kernel for the card (Pallas' Triton
lowering for an abstract device of its kind, as ``bench_kernels.py --target``), compiles the Triton IR with the
official Triton compiler for ``sm_90a`` (its bundled ``ptxas``), and reads the result:

- ``registers``, ``spill_bytes`` (``ptxas -v``), ``shared_bytes`` (Triton's layout conversions);
- ``sass_instructions`` per thread and their kinds (``cuobjdump -sass``): global loads/stores, shared-memory
  traffic and barriers (the tiles' splits and joins), special-function ops (``MUFU``: sqrt, rsqrt, rcp);
- ``stall_cycles``: the sum of the stall counts ``ptxas`` wrote into the instructions' control bits (bits
  105-108 of each 128-bit Volta-Hopper instruction: cycles the warp waits before issuing the next one), a
  lower bound on one warp's issue time, and ``issue_us`` = that at ``--clock-ghz``. Not included: the
  variable latencies that the scoreboards wait for (global loads, ``MUFU``, shared memory;
  ``scoreboard_waits`` counts the instructions that wait on one) and the launch itself.

A static estimate, not a measurement: the GPU part ``kernels_fused`` of ``gpu_session.sh`` times the kernel.
The Triton here (``pip install triton``; 3.9.0 when this was written) is not XLA's embedded one, which compiles
the same IR on a GPU machine; counts may differ a little between the two.

    pip install "jax-cuda12-plugin==<jax's version>" triton   # no GPU needed (Python >= 3.12 for jax >= 0.11)
    python experiments/kernel_sass.py --blocks 32,64,128,256 --out experiments/results/cpu/kernel_sass
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench_common as bc  # noqa: E402

#: SASS opcode families reported apart (the rest is arithmetic, logic, moves and predicates)
FAMILIES = {"global_loads": ("LDG",), "global_stores": ("STG",), "shared_memory": ("LDS", "STS", "LDSM", "STSM"),
            "barriers": ("BAR",), "special_function": ("MUFU",), "branches": ("BRA",)}

_INSTR = re.compile(r"^\s+/\*([0-9a-f]{4,})\*/\s+(.*?);?\s*/\* (0x[0-9a-f]{16}) \*/")
_HIGH = re.compile(r"^\s+/\* (0x[0-9a-f]{16}) \*/")


def parse_sass(text: str) -> dict:
    """Counts of ``cuobjdump -sass`` output (one kernel): instructions, opcode families, and the control bits'
    stall cycles and scoreboard waits (Volta-Hopper encoding: of the instruction's second 64-bit word, bits 41-44
    the stall count, 52-57 the wait-barrier mask)."""
    lines = text.splitlines()
    ops, stall, waits, n = {}, 0, 0, 0
    for k, line in enumerate(lines[:-1]):
        m = _INSTR.match(line)
        if not m:
            continue
        high = _HIGH.match(lines[k + 1])
        if not high:
            continue
        n += 1
        words = re.sub(r"^@!?U?P\w+\s+", "", m.group(2).strip()).split()
        op = words[0].split(".")[0] if words else "?"
        ops[op] = ops.get(op, 0) + 1
        hi = int(high.group(1), 16)
        stall += (hi >> 41) & 0xF
        waits += bool((hi >> 52) & 0x3F)
    out = dict(sass_instructions=n, stall_cycles=stall, scoreboard_waits=waits)
    for name, prefixes in FAMILIES.items():
        out[name] = sum(c for op, c in ops.items() if op.startswith(prefixes))
    out["top_ops"] = dict(sorted(ops.items(), key=lambda x: -x[1])[:10])
    return out


def parse_ptxas(text: str) -> dict:
    """Registers, spills and stack of ``ptxas -v`` output."""
    regs = re.search(r"Used (\d+) registers", text)
    spill_st = re.search(r"(\d+) bytes spill stores", text)
    spill_ld = re.search(r"(\d+) bytes spill loads", text)
    stack = re.search(r"(\d+) bytes stack frame", text)
    return dict(registers=int(regs.group(1)) if regs else None,
                spill_bytes=(int(spill_st.group(1)) + int(spill_ld.group(1))) if spill_st and spill_ld else None,
                stack_bytes=int(stack.group(1)) if stack else None)


def capture_ttir(case: str, batch: int, block: int, target: str) -> str:
    """The Triton IR of ``impedax.fused.step``'s kernel for a ``bench_kernels`` step case, lowered for ``target``
    without a GPU (the lowering's module captured as it is handed to XLA)."""
    from jax._src.pallas.triton import pallas_call_registration as reg

    import bench_kernels as bk
    from bench_batched import make_inputs
    from impedax import fused

    config = bk._config(case.partition("-")[2])
    s, m, c = make_inputs(config, batch)
    captured = []
    lower = reg.lowering.lower_jaxpr_to_triton_module

    def spy(*args, **kwargs):
        result = lower(*args, **kwargs)
        captured.append(result.module.operation.get_asm(enable_debug_info=False))
        return result

    reg.lowering.lower_jaxpr_to_triton_module = spy
    try:
        fn = lambda s, m, c: fused.step(config, s, m, c, impl="pallas", block=block)[:2]  # noqa: E731
        bk.target_lower(fn, (s, m, c), target)
    finally:
        reg.lowering.lower_jaxpr_to_triton_module = lower
    if len(captured) != 1:
        raise RuntimeError(f"expected one Pallas kernel, lowered {len(captured)}")
    return captured[0]


def compile_ttir(ttir: str, block: int, workdir: str) -> dict:
    """Compile Triton IR for sm_90a with the installed Triton; ptxas and cuobjdump read the result."""
    import triton
    from triton.backends.compiler import GPUTarget

    os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")  # Triton 3.9's default, stated (and its warning off)
    path = os.path.join(workdir, f"kernel_b{block}.ttir")
    with open(path, "w") as f:
        f.write(ttir)
    t0 = time.perf_counter()
    kernel = triton.compile(path, target=GPUTarget("cuda", 90, 32),
                            options=dict(num_warps=max(1, block // 32), num_stages=1))
    compile_s = time.perf_counter() - t0
    bindir = os.path.join(os.path.dirname(triton.backends.nvidia.__file__), "bin")
    with open(path + ".ptx", "w") as f:
        f.write(kernel.asm["ptx"])
    with open(path + ".cubin", "wb") as f:
        f.write(kernel.asm["cubin"])
    ptxas = next((os.path.join(bindir, p) for p in ("ptxas-blackwell", "ptxas")  # the one that reads Triton's PTX
                  if os.path.exists(os.path.join(bindir, p))), "ptxas")
    v = subprocess.run([ptxas, "-v", "--gpu-name", "sm_90a", path + ".ptx", "-o", os.devnull],
                       capture_output=True, text=True)
    sass = subprocess.run([os.path.join(bindir, "cuobjdump"), "-sass", path + ".cubin"],
                          capture_output=True, text=True, check=True).stdout
    return dict(triton=triton.__version__, triton_compile_s=compile_s, shared_bytes=kernel.metadata.shared,
                **parse_ptxas(v.stdout + v.stderr), **parse_sass(sass))


def main():
    p = bc.parser(__doc__.split("\n")[0], "results/kernel_sass")
    p.add_argument("--case", default="step-exact-cholesky", choices=["step-exact-cholesky", "step-damped"])
    p.add_argument("--batch", type=int, default=4096, help="robots (the grid; the kernel is the same for any)")
    p.add_argument("--blocks", default="128", help="comma-separated robots per program (powers of two; 128: default)")
    p.add_argument("--target", default="h200", choices=["h100", "h200"])
    p.add_argument("--clock-ghz", type=float, default=1.98, help="SM clock for issue_us (H100/H200 SXM boost: 1.98)")
    a = p.parse_args()
    os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")
    try:
        import triton  # noqa: F401
    except ImportError:
        raise SystemExit("kernel_sass.py compiles the kernel with the official Triton compiler: pip install triton "
                         "(with jax-cuda12-plugin of jax's version; no GPU needed)") from None
    info = bc.machine_info()
    rows = []
    cols = ["case", "block", "registers", "spill_bytes", "shared_bytes", "sass_instructions", "global_loads",
            "global_stores", "shared_memory", "barriers", "special_function", "stall_cycles", "scoreboard_waits",
            "issue_us"]
    with tempfile.TemporaryDirectory() as work:
        for block in (int(b) for b in a.blocks.split(",") if b):
            ttir = capture_ttir(a.case, a.batch, block, a.target)
            row = dict(case=a.case, batch=a.batch, block=block, target=a.target, ttir_lines=ttir.count("\n"),
                       **compile_ttir(ttir, block, work))
            row["issue_us"] = row["stall_cycles"] / (a.clock_ghz * 1e3)
            rows.append(row)
            print(bc.table([row], cols), flush=True)
    info.update(target=a.target, clock_ghz=a.clock_ghz)
    print(bc.table(rows, cols, f"fused step's kernel for sm_90a ({a.target}, static), one thread = one robot"))
    bc.write_json(a.out, "kernel_sass", dict(machine=info, rows=rows))


if __name__ == "__main__":
    main()
