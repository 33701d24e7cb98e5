"""Deprecated: ``impedax tune`` lives in :mod:`impedax.cli.tune` (this alias stays for one release)."""

from impedax.cli.tune import run, run_tune  # noqa: F401
