"""A persistent cache of compiled XLA programs across processes (JAX's compilation cache).

An MJX rollout's reverse pass takes tens of seconds to compile on a GPU (39-104 s measured on an H200) and
minutes on a CPU; a tuning run that is started again with the same shapes and settings compiles the same
programs again. :func:`enable` points JAX's persistent compilation cache at a folder, after which every
program that took longer than ``min_compile_s`` to compile is stored there and later processes load it
instead of compiling (keyed by JAX on the program, the compiler options, the device kind and the jax/jaxlib
versions: a changed program or another card compiles anew). ``impedax demo/evaluate/tune/bench
--compile-cache DIR`` calls it; the environment variable ``IMPEDAX_COMPILE_CACHE`` does the same for any
program that calls :func:`enable_from_env`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Union

__all__ = ["enable", "enable_from_env", "ENV_VAR"]

#: Environment variable naming the cache folder (read by :func:`enable_from_env`).
ENV_VAR = "IMPEDAX_COMPILE_CACHE"


def enable(path: Union[str, Path], min_compile_s: float = 1.0) -> Path:
    """Store compiled programs under ``path`` (created) and reuse them in later processes.

    Args:
      path: the cache folder.
      min_compile_s: only programs whose compile took at least this long [s] are stored.

    Returns the folder. Call before the first compile of the programs to be cached.
    """
    import jax

    p = Path(path).expanduser().resolve()
    p.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(p))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return p


def enable_from_env() -> Optional[Path]:
    """:func:`enable` with the folder of ``$IMPEDAX_COMPILE_CACHE`` if it is set (else nothing)."""
    path = os.environ.get(ENV_VAR)
    return enable(path) if path else None
