"""The ``impedax`` command line: ``demo``, ``evaluate``, ``tune``, ``bench`` and ``render`` (one module each).

Every subcommand takes its settings from flags or from a ``--config`` file (JSON or TOML) whose keys are
the long flag names (``envs = 64``, ``stiffness = [500, 50]``, ``progress = false``; a TOML file may also
put them under a ``[demo]``/``[evaluate]``/... table); flags given on the command line win over the file.
Results go to ``--out`` (default ``impedax-out/<subcommand>``): ``metrics.json``, PNG plots, videos and
the resolved ``config.json`` (re-usable with ``--config``).

Exit codes: 0 success, 2 bad arguments (a message names the problem), 1 a failure while running
(``--debug`` prints the traceback), 130 interrupted.

Importing this module is cheap (no JAX, no MuJoCo): ``impedax --help`` answers at once; each subcommand
imports what it needs.
"""

from __future__ import annotations

import os
import sys
from typing import Optional, Sequence

from impedax.cli._args import BACKENDS, DEFAULT_ENVS, ROBOT_CHOICES, TASK_CHOICES, UsageError, build_parser, parse_args
from impedax.cli._common import _say

__all__ = ["main", "build_parser", "parse_args", "UsageError", "ROBOT_CHOICES", "TASK_CHOICES", "BACKENDS",
           "DEFAULT_ENVS"]


def __getattr__(name):
    """Deprecated: helpers that lived in the single-module CLI (now :mod:`impedax.cli._common` and friends)."""
    from impedax.cli import _common, _gains

    for mod in (_common, _gains):
        if hasattr(mod, name):
            return getattr(mod, name)
    raise AttributeError(f"module 'impedax.cli' has no attribute {name!r}")


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Console entry point; returns the exit code (0 ok, 1 failure, 2 bad arguments, 130 interrupted)."""
    try:
        args = parse_args(argv)
    except SystemExit as e:  # argparse: --help/--version (0) or a usage error (2)
        return int(e.code or 0) if isinstance(e.code, int) or e.code is None else 2
    os.environ.setdefault("MPLBACKEND", "Agg")
    try:
        return int(args.func(args) or 0)
    except UsageError as e:
        args._parser.print_usage(sys.stderr)
        _say(f"impedax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _say(f"impedax {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 (the CLI reports every failure with exit 1)
        if args.debug:
            import traceback

            traceback.print_exc()
        _say(f"impedax {args.command}: failed: {type(e).__name__}: {e}"
             + ("" if args.debug else "  (--debug for the traceback)"), file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
