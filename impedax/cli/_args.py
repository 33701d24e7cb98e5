"""Argument parsing of the ``impedax`` command: flags, ``--config`` files, cross-argument checks."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Optional, Sequence

#: ``impedax tune --dynamics-grad`` choices: ``impedax.sim.mjx_backend.DYNAMICS_GRADS`` (repeated here so that
#: ``impedax --help`` does not import JAX; tests/test_cli.py checks they agree)
DYNAMICS_GRADS = ("mjx", "tree", "tree_constraints")

ROBOT_CHOICES = ("panda", "iiwa14", "panda_hand")
TASK_CHOICES = ("reach", "circle", "hold", "teach", "wipe")
BACKENDS = ("auto", "mujoco", "mjx")
COMMANDS = ("demo", "evaluate", "tune", "bench", "render")

#: Default batch per backend: sized so that ``impedax demo`` takes well under a minute on a 2-core CPU
#: (MuJoCo C, ~9 000 env-steps/s there) and keeps a GPU busy with MJX.
DEFAULT_ENVS = {"mujoco": 64, "mjx": 1024}


class UsageError(ValueError):
    """A bad argument value found after parsing (reported with exit code 2)."""


class _Command:
    """A subcommand's ``run(args)``, imported when called (keeps ``impedax --help`` free of JAX)."""

    def __init__(self, module: str):
        self.module = module

    def __call__(self, args) -> int:
        import importlib

        return importlib.import_module(f"impedax.cli.{self.module}").run(args)


# ============================================================================================ parsing


def _parse(s: str, cast, kind: str, ok, requirement: str):
    """``cast(s)`` for argparse: ``"expected <kind>"`` if it does not parse, ``"expected <requirement>"`` if not ``ok``."""
    try:
        v = cast(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {kind}, got {s!r}") from None
    if not ok(v):
        raise argparse.ArgumentTypeError(f"expected {requirement}, got {s if cast is float else v}")
    return v


def _positive_int(s: str) -> int:
    return _parse(s, int, "a positive integer", lambda v: v >= 1, "a positive integer")


def _nonneg_float(s: str) -> float:
    return _parse(s, float, "a number", lambda v: 0.0 <= v < float("inf"), "a finite number >= 0")


def _positive_float(s: str) -> float:
    return _parse(s, float, "a number", lambda v: 0.0 < v < float("inf"), "a finite number > 0")


def _alpha(text):
    """A float, or the word 'auto' (tuning.smoothing's per-iteration choice)."""
    return "auto" if text.strip().lower() == "auto" else _float(text)


def _float(s: str) -> float:
    return _parse(s, float, "a number", math.isfinite, "a finite number")


def _filter_param(s: str) -> float:
    v = _float(s)
    if not 0.0 < v <= 1.0:
        raise argparse.ArgumentTypeError(f"a filter parameter is in (0, 1], got {v}")
    return v


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    pass


def _add_common(p: argparse.ArgumentParser, out_default: str) -> None:
    g = p.add_argument_group("run")
    g.add_argument("--config", metavar="FILE", help="JSON or TOML file of settings (keys: the long flag names)")
    g.add_argument("--out", metavar="DIR", default=out_default, help="output folder (created)")
    g.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress bars (default: on when stderr is a terminal)")
    g.add_argument("--x64", action="store_true", help="float64 everywhere (default float32)")
    g.add_argument("--compile-cache", metavar="DIR", default=None,
                   help="keep compiled programs in DIR and reuse them in later runs (JAX's persistent compilation "
                        "cache; also $IMPEDAX_COMPILE_CACHE)")
    g.add_argument("--debug", action="store_true", help="print the traceback on failures")


def _add_sim(p: argparse.ArgumentParser, envs_help: str, steps: int, task: str = "reach") -> None:
    g = p.add_argument_group("simulation")
    g.add_argument("--robot", choices=ROBOT_CHOICES, default="panda", help="embedded robot model")
    g.add_argument("--task", choices=TASK_CHOICES, default=task,
                   help="reach: random target poses; circle: moving reference; hold: fixed pose (with --force: "
                        "Hooke's law); teach: zero stiffness, pushed; wipe: force control on a table")
    g.add_argument("--backend", choices=BACKENDS, default="auto",
                   help="physics: mujoco (C engine, CPU), mjx (MuJoCo MJX, for GPUs), auto (mjx where a GPU is "
                        "present, else mujoco)")
    g.add_argument("--envs", type=_positive_int, default=None, help=envs_help)
    g.add_argument("--steps", type=_positive_int, default=steps, help="control steps (1 kHz: 1000 = 1 s)")
    g.add_argument("--seed", type=int, default=0, help="PRNG seed (targets, randomization)")
    g.add_argument("--randomize", choices=("none", "robust"), default="none",
                   help="robust: payloads 0-1.5 kg, +-30%% joint damping/friction, +-0.1 rad initial joints")
    g.add_argument("--force", type=_float, nargs=3, metavar=("FX", "FY", "FZ"), default=None,
                   help="external force at the flange [N, world frame] for hold/teach")
    g.add_argument("--normal-force", type=_nonneg_float, default=10.0, help="wipe: commanded normal force [N]")
    c = p.add_argument_group("controller")
    c.add_argument("--stiffness", type=_nonneg_float, nargs="+", metavar="K", default=None,
                   help="Cartesian stiffness: 2 values (translational N/m, rotational Nm/rad) or 6 "
                        "(x y z [N/m], rx ry rz [Nm/rad]); default 500 50 (the task's own for teach/wipe)")
    c.add_argument("--damping-factor", type=_nonneg_float, default=None,
                   help="damping factor zeta: D = zeta * 2 sqrt(K) (default 1)")
    c.add_argument("--nullspace-stiffness", type=_nonneg_float, default=None, help="[Nm/rad] (default 10)")
    c.add_argument("--nullspace", choices=("damped", "exact", "dynamic"), default="exact",
                   help="nullspace projector (damped: the reference library's; leaks into the task space)")
    c.add_argument("--controller-kernel", choices=("xla", "fused"), default="xla",
                   help="how the control step is compiled: xla (impedax.step) or fused (impedax.fused: one Pallas "
                        "kernel per step for all envs on a GPU; needs --nullspace damped or exact)")
    c.add_argument("--filter", type=_filter_param, default=0.999,
                   help="filter parameter of pose, stiffness, nullspace and wrench (fraction of a step change "
                        "reached after 1 s; the reference's default is 0.1)")
    c.add_argument("--delta-tau-max", type=_positive_float, default=1.0, help="torque rate limit [Nm per step]")
    c.add_argument("--gains", metavar="FILE", default=None,
                   help="JSON gains (e.g. from 'impedax tune'): stiffness, damping_factors, nullspace_stiffness, "
                        "nullspace_damping_factor; flags above override its values")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``impedax`` command (subcommands set ``func``)."""
    from impedax import __version__

    p = argparse.ArgumentParser(
        prog="impedax", formatter_class=_Formatter,
        description="Cartesian impedance control in JAX, in the loop of MuJoCo / MJX.",
        epilog="Run 'impedax <command> --help' for a command's options. Exit codes: 0 ok, 2 bad arguments, "
               "1 runtime failure.")
    p.add_argument("--version", action="version", version=f"impedax {__version__}")
    sub = p.add_subparsers(dest="command", metavar="command")
    sub.required = True

    d = sub.add_parser("demo", formatter_class=_Formatter, help="batch of closed-loop rollouts: metrics, plot",
                       description="Run a batch of closed-loop rollouts of an embedded arm under the impedance "
                                   "controller, print the metrics and the throughput, write metrics.json and "
                                   "PNG plots of tracking error and torques.")
    _add_sim(d, f"parallel envs (default {DEFAULT_ENVS['mujoco']} on the C backend, {DEFAULT_ENVS['mjx']} on MJX)",
             2000)
    _add_common(d, "impedax-out/demo")
    d.set_defaults(func=_Command('demo'))

    e = sub.add_parser("evaluate", formatter_class=_Formatter, help="evaluate gains on randomized envs",
                       description="Evaluate gains (defaults, flags or a --gains file) on a batch of randomized "
                                   "envs; with --baseline also the default gains on the same envs. Writes "
                                   "metrics.json (summary and per-env) and histograms.")
    _add_sim(e, "parallel envs (default 256 on the C backend, 4096 on MJX)", 1000)
    e.set_defaults(randomize="robust")
    e.add_argument("--baseline", action="store_true", help="also evaluate the default gains, same envs")
    _add_common(e, "impedax-out/evaluate")
    e.set_defaults(func=_Command('evaluate'))

    t = sub.add_parser("tune", formatter_class=_Formatter, help="gradient-based gain tuning (MJX, optax)",
                       description="Tune stiffness and damping by gradient descent through batched MJX rollouts "
                                   "(impedax.tuning). Writes the learning curve (JSON, PNG) and the best gains "
                                   "(gains.json, usable with --gains). MJX on a CPU is slow: keep --envs, "
                                   "--steps and --iterations small there.")
    _add_sim(t, "envs per iteration (default 4 on a CPU, 256 on a GPU)", 200)
    t.add_argument("--iterations", type=_positive_int, default=20, help="optimizer iterations")
    t.add_argument("--lr", type=_float, default=0.05, help="learning rate (log-gain units)")
    t.add_argument("--optimizer", choices=("adam", "sgd", "adamw"), default="adam", help="optax optimizer")
    t.add_argument("--method", choices=("gradient", "many", "smoothed", "cmaes", "sep_cmaes", "snes", "random", "bo"),
                   default="gradient", help="tuning method (impedax.tuning): 'gradient' descends with --optimizer "
                   "on a fixed env batch; the others run through impedax.tuning.run with fresh envs every "
                   "iteration ('many': 8 --optimizer learners at --lr x 1/4..4; 'smoothed': --optimizer on the "
                   "randomized-smoothing loss, 2 antithetic pairs of perturbations (sigma 0.3) per iteration, "
                   "--smooth-alpha x their derivatives + the rest x their finite differences (tuning.smoothing); "
                   "black-box: 16 candidates per generation), --iterations iterations, the answer chosen on a "
                   "validation batch")
    t.add_argument("--smooth-alpha", type=_alpha, default=0.5,
                   help="--method smoothed: weight of the derivatives in [0, 1] (0: finite differences only, no "
                        "reverse pass; measured best on the wipe; 1: derivatives only, best in free space: "
                        "experiments/README_tuning.md), or 'auto': chosen every iteration from how far the "
                        "derivatives persistently disagree with the finite differences")
    t.add_argument("--params", choices=("gains", "schedule", "residual_mlp"), default="gains",
                   help="what is tuned (impedax.tuning.policy_space): 'gains': the 14 constant gains; 'schedule': "
                        "the gains on --knots knots over the --steps horizon, blended smoothly (14 x knots); "
                        "'residual_mlp': the constant gains and an MLP of position error, twist and contact force "
                        "that scales their 6 stiffnesses and 6 dampings every step within 2.7x (1 914 parameters; "
                        "where one gradient learner beat Sep-CMA-ES with 25x its env-steps: "
                        "experiments/README_tuning.md). Saved with its policy, run by demo/evaluate --gains")
    t.add_argument("--knots", type=_positive_int, default=16, help="--params schedule: knots over the horizon")
    t.add_argument("--truncate", type=_positive_int, default=None, help="truncated BPTT every k steps")
    t.add_argument("--checkpoint", action="store_true", help="jax.checkpoint each step (bounded memory)")
    t.add_argument("--parallel", action="store_true",
                   help="with --truncate: the truncation windows side by side (the same gradient, a reverse pass "
                        "--truncate steps long; 2 x envs x steps env-steps per gradient)")
    t.add_argument("--projected", action="store_true",
                   help="gradient methods: projected gradient descent on the gains' bounds (an optimum on a bound, "
                        "e.g. the largest stiffness, is reached in finite steps; tuning.methods.gradient)")
    t.add_argument("--dynamics-grad", choices=DYNAMICS_GRADS, default="mjx",
                   help="whose derivatives: MJX's own; 'tree': impedax.tree's rigid-body dynamics at MJX's values (a "
                        "smaller reverse program; joint friction and limit forces held; free-space tasks only); "
                        "'tree_constraints': the same plus the constraint solve's derivatives on its active set "
                        "(contacts, limits, friction; for contact tasks such as wipe)")
    t.add_argument("--continuous-force", action="store_true",
                   help="contact tasks (wipe): differentiate the force term on the force faded in over the tool tip's "
                        "last 10 um of depth (tuning.with_continuous_force: continuous across lift-offs, where the "
                        "scored per-step force jumps and its derivatives mislead; experiments/README_tuning.md, "
                        "session 20); the best gains are chosen on that surrogate, the held-out comparison is nominal")
    t.add_argument("--patience", type=_positive_int, default=None, help="early stop after this many iterations "
                   "without a 0.1%% improvement")
    t.add_argument("--eval-envs", type=int, default=16,
                   help="held-out envs (new seed, C backend) on which the tuned and the initial gains are "
                        "compared after tuning; 0: skip")
    t.add_argument("--eval-steps", type=_positive_int, default=1000,
                   help="control steps of the held-out comparison (the C backend is cheap: longer than --steps)")
    _add_common(t, "impedax-out/tune")
    t.set_defaults(func=_Command('tune'), backend="mjx")

    b = sub.add_parser("bench", formatter_class=_Formatter, help="benchmarks: built-in or experiments/bench_*",
                       description="Run benchmarks. 'controller' (built in): single-robot jitted step latency "
                                   "and batched controller throughput on this machine; 'closed-loop' (built "
                                   "in): MuJoCo C closed loop vs physics alone. Other names run "
                                   "experiments/bench_<name>.py of a source checkout with --out (and --quick).")
    b.add_argument("names", nargs="*", default=None, help="benchmarks to run (default: controller; see --list)")
    b.add_argument("--list", action="store_true", help="list the available benchmarks and exit")
    b.add_argument("--quick", action="store_true", help="short runs (well under a minute on a CPU)")
    b.add_argument("--robot", choices=ROBOT_CHOICES, default="panda", help="robot of the built-in benchmarks")
    b.add_argument("--calls", type=_positive_int, default=None,
                   help="controller: single-robot calls timed (default 100000, 10000 with --quick)")
    b.add_argument("--batches", type=_positive_int, nargs="+", default=None,
                   help="controller: batch sizes (default 1 16 256 4096 65536; --quick: 1 64 1024)")
    _add_common(b, "impedax-out/bench")
    b.set_defaults(func=_Command('bench'))

    r = sub.add_parser("render", formatter_class=_Formatter, help="render a rollout to MP4/GIF (headless)",
                       description="Run a short batch of rollouts and render one env, or a grid of several, to "
                                   "a video with MuJoCo's offscreen renderer (EGL or OSMesa; see docs/GUIDE.md).")
    _add_sim(r, "envs simulated and shown in a grid (default 4)", 2000)
    r.add_argument("--format", choices=("mp4", "gif"), default="mp4", help="video format")
    r.add_argument("--width", type=_positive_int, default=320, help="frame width per env [px]")
    r.add_argument("--height", type=_positive_int, default=240, help="frame height per env [px]")
    r.add_argument("--fps", type=_positive_int, default=30, help="video frame rate")
    r.add_argument("--shadows", action=argparse.BooleanOptionalAction, default=True,
                   help="shadows (off: ~2x faster software rendering)")
    _add_common(r, "impedax-out/render")
    r.set_defaults(func=_Command('render'))
    return p


def _load_config(path: str, command: str) -> dict:
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"--config {path}: no such file")
    text = p.read_text()
    try:
        if p.suffix.lower() == ".toml":
            try:
                import tomllib
            except ImportError:  # Python 3.10
                try:
                    import tomli as tomllib
                except ImportError:
                    raise UsageError("TOML config files need Python >= 3.11 or 'pip install tomli'; "
                                     "or use JSON") from None
            cfg = tomllib.loads(text)
        else:
            cfg = json.loads(text)
    except (ValueError, TypeError) as e:
        raise UsageError(f"--config {path}: cannot parse: {e}") from None
    if not isinstance(cfg, dict):
        raise UsageError(f"--config {path}: expected a table/object of settings")
    if isinstance(cfg.get(command), dict):  # a [demo] / {"demo": {...}} section
        cfg = {**{k: v for k, v in cfg.items() if not isinstance(v, dict)}, **cfg[command]}
    cfg.pop("command", None)
    return {k: v for k, v in cfg.items() if not (isinstance(v, dict) and k in COMMANDS)}  # other commands' tables


def _config_argv(sub: argparse.ArgumentParser, cfg: dict, path: str):
    """Settings of a config file as command-line tokens (so argparse checks them like flags).

    Returns ``(positionals, tokens)``: ``positionals`` maps a positional's dest to its values.
    """
    actions = {a.dest: a for a in sub._actions if a.option_strings}
    positional = {a.dest: a for a in sub._actions if not a.option_strings and a.dest != "help"}
    argv, pos = [], {}
    for key, val in cfg.items():
        dest = key.replace("-", "_")
        if dest in ("config", "help"):
            continue
        if dest in positional:
            pos[dest] = [str(v) for v in (val if isinstance(val, list) else [val])]
            continue
        if dest not in actions:
            valid = sorted(next(o for o in a.option_strings if o.startswith("--"))[2:] for a in actions.values()
                           if a.dest not in ("help", "config"))
            raise UsageError(f"--config {path}: unknown setting {key!r}; valid settings: {', '.join(valid)}")
        a = actions[dest]
        flag = next(s for s in a.option_strings if s.startswith("--"))
        where = f"--config {path}: {key}"
        if isinstance(a, argparse.BooleanOptionalAction):
            if not isinstance(val, bool):
                raise UsageError(f"{where} must be true or false, got {val!r}")
            argv.append(flag if val else "--no-" + flag[2:])
        elif a.nargs == 0:  # store_true
            if not isinstance(val, bool):
                raise UsageError(f"{where} must be true or false, got {val!r}")
            if val:
                argv.append(flag)
        elif val is None:
            continue
        else:
            vals = _config_values(a, val, where)
            argv += [flag] + [str(v) for v in vals]
    return pos, argv


def _config_values(a: argparse.Action, val, where: str) -> list:
    """The values of one config setting for flag action ``a``, checked as the flag would check them
    (count, type, choices); errors name the setting."""
    many = a.nargs in ("+", "*") or isinstance(a.nargs, int)
    if isinstance(val, (dict, bool)):
        raise UsageError(f"{where}: expected {'a list of values' if many else 'one value'}, got {val!r}")
    vals = val if isinstance(val, list) else [val]
    if not many and len(vals) != 1:
        raise UsageError(f"{where} takes one value, got {len(vals)}: {val!r}")
    if isinstance(a.nargs, int) and len(vals) != a.nargs:
        raise UsageError(f"{where} takes {a.nargs} values, got {len(vals)}: {val!r}")
    if a.nargs == "+" and not vals:
        raise UsageError(f"{where} takes at least one value")
    for v in vals:
        if isinstance(v, (dict, list, bool)) or v is None:
            raise UsageError(f"{where}: expected {'numbers or strings' if many else 'a number or a string'}, "
                             f"got {v!r}")
        if a.type is not None:
            try:
                x = a.type(str(v))
            except (argparse.ArgumentTypeError, ValueError) as e:
                raise UsageError(f"{where}: {e}") from None
        else:
            x = str(v)
        if a.choices is not None and x not in a.choices:
            raise UsageError(f"{where}: invalid choice {v!r} (choose from {', '.join(map(str, a.choices))})")
    return vals


def _subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return a.choices[name]
    raise KeyError(name)


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    """Parse ``argv`` (default ``sys.argv[1:]``), merging a ``--config`` file under the flags.

    Raises SystemExit(2) on bad arguments (argparse's convention).
    """
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    if getattr(args, "config", None):
        sub = _subparser(parser, args.command)
        try:
            pos, extra = _config_argv(sub, _load_config(args.config, args.command), args.config)
        except UsageError as e:
            sub.error(str(e))
        i = argv.index(args.command)
        cli_pos = {dest: getattr(args, dest) for dest in pos}
        args = parser.parse_args(argv[:i + 1] + extra + argv[i + 1:])  # command-line flags come last: they win
        for dest, vals in pos.items():  # positionals from the file only where the command line gave none
            if not cli_pos[dest]:
                setattr(args, dest, vals)
    args._parser = _subparser(parser, args.command)
    problem = _check_args(args)
    if problem:
        args._parser.error(problem)
    if getattr(args, "progress", False) is None:
        args.progress = sys.stderr.isatty()
    return args


def _check_args(args) -> Optional[str]:
    """Cross-argument checks argparse cannot express (before anything heavy is imported)."""
    if getattr(args, "stiffness", None) is not None and len(args.stiffness) not in (2, 6):
        return (f"--stiffness takes 2 values (translational N/m, rotational Nm/rad) or 6, "
                f"got {len(args.stiffness)}")
    if getattr(args, "force", None) is not None and args.task not in ("hold", "teach"):
        return f"--force applies to the hold and teach tasks, not {args.task!r}"
    return None
