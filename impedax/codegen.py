"""XLA compile options of impedax's own programs on the CPU.

XLA's CPU backend emits its fusions with MLIR "fusion emitters" by default. For impedax's programs, which are
loops (``lax.scan``/``while``) over many small fusions, that code generator is slow to compile and, for MJX,
very slow to run: measured side by side in one process (``experiments/bench_cpu_codegen.py``, 2-core AMD EPYC
development CPU, jax 0.10.2), an MJX closed-loop rollout (Panda Reach, 4 envs x 20 steps) runs in 4.5 ms
instead of 1.05 s (212x) and its ``value_and_grad`` in 22 ms instead of 0.73 s (36x), with compile times
25 -> 13 s and 92 -> 72 s; the controller step and the tree's reverse pass 1.1-1.4x; the outputs agree to
float32 roundoff. impedax therefore compiles the programs it builds itself (MJX and MuJoCo C rollouts, the
C loop's control program, the tuning objective) with XLA's other CPU code generator
(``xla_cpu_use_fusion_emitters=False``) when they are compiled for the CPU. GPU programs are unchanged.

Programs you jit yourself get XLA's default; pass ``compiler_options=impedax.codegen.options()`` to
``jax.jit`` (or set ``XLA_FLAGS=--xla_cpu_use_fusion_emitters=false``) for the same. XLA's own pipeline
everywhere: ``IMPEDAX_XLA_DEFAULTS=1``, or name ``xla_cpu_use_fusion_emitters`` in ``XLA_FLAGS`` yourself (your
value is then the one used: per-program options would override it).
"""

from __future__ import annotations

import functools
import os
from typing import Optional

__all__ = ["CPU_OPTIONS", "ENV_VAR", "options", "jit"]

#: The options impedax compiles its CPU programs with.
CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
#: ``IMPEDAX_XLA_DEFAULTS=1``: compile everything with XLA's defaults.
ENV_VAR = "IMPEDAX_XLA_DEFAULTS"


@functools.lru_cache(maxsize=None)
def _supported() -> bool:
    """Whether this jaxlib knows the options (a removed XLA flag must not break a rollout)."""
    import jax
    import jax.numpy as jnp

    try:
        jax.jit(lambda x: x + 1, compiler_options=dict(CPU_OPTIONS)).lower(jnp.zeros((), jnp.float32)).compile()
        return True
    except Exception:  # noqa: BLE001 (XLA: INVALID_ARGUMENT "No such compile option")
        return False


def options(platform: Optional[str] = None) -> Optional[dict]:
    """``compiler_options`` for a program compiled for ``platform`` (default: JAX's default backend).

    :data:`CPU_OPTIONS` for the CPU, None (XLA's defaults) for other platforms, when ``IMPEDAX_XLA_DEFAULTS=1``,
    when ``XLA_FLAGS`` already names the option, or when this jaxlib does not know it.
    """
    if os.environ.get(ENV_VAR) == "1":
        return None
    if any(k in os.environ.get("XLA_FLAGS", "") for k in CPU_OPTIONS):
        return None
    if platform is None:
        import jax

        platform = jax.default_backend()
    if platform != "cpu" or not _supported():
        return None
    return dict(CPU_OPTIONS)


def jit(fn, **kwargs):
    """``jax.jit(fn, compiler_options=options(), **kwargs)``: for programs built at run time (the default
    backend is known by then)."""
    import jax

    return jax.jit(fn, compiler_options=options(), **kwargs)
