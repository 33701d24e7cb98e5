"""impedax.compile_cache: a second process loads what the first compiled instead of compiling it again."""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import sys, jax, jax.numpy as jnp
    from impedax import compile_cache
    compile_cache.enable(sys.argv[1], min_compile_s=0.0)
    f = jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T + float(sys.argv[2]))
    print(float(f(jnp.ones((8, 8)))[0, 0]))
""")


def _run(path, const):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(path), str(const)], env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return float(out.stdout.strip())


def _entries(path):
    """{file name: modification time [ns]} of the cache's program files (a miss would write them again)."""
    return {p.name: p.stat().st_mtime_ns for p in path.rglob("*-cache") if p.is_file()}


def test_second_process_reuses_the_cached_program(tmp_path):
    v1 = _run(tmp_path, 1.0)
    first = _entries(tmp_path)
    assert first, "nothing was written to the cache"
    assert _run(tmp_path, 1.0) == v1 and _entries(tmp_path) == first  # a hit: nothing compiled or written
    _run(tmp_path, 2.0)  # another program: a new entry
    assert len(_entries(tmp_path)) > len(first)


def test_enable_from_env(tmp_path, monkeypatch):
    from impedax import compile_cache

    monkeypatch.delenv(compile_cache.ENV_VAR, raising=False)
    assert compile_cache.enable_from_env() is None
