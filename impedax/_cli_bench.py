"""Deprecated: ``impedax bench`` lives in :mod:`impedax.cli.bench` (this alias stays for one release)."""

from impedax.cli.bench import BUILTIN, bench_closed_loop, bench_controller, experiments, run, run_bench  # noqa: F401
