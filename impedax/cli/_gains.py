"""Gains of the CLI: the task's defaults, a ``--gains`` file and the flags, in one :class:`impedax.sim.Gains`.

``--gains`` files are those of :func:`impedax.tuning.save_gains` (format ``impedax.tuned/1``, what
``impedax tune`` writes). The plain JSON object of earlier versions (``{"stiffness": [...], ...}``, or a
results file with it under ``"gains"``/``"best_gains"``/``"best"``) is still read, with a deprecation note;
an unknown key in it is an error (as in config files).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from impedax.cli._args import UsageError

#: The keys of a plain gains object.
GAINS_KEYS = frozenset({"stiffness", "damping_factors", "nullspace_stiffness", "nullspace_damping_factor", "damping"})


def _load_gains_file(path: str) -> dict:
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"--gains {path}: no such file")
    try:
        g = json.loads(p.read_text())
    except ValueError as e:
        raise UsageError(f"--gains {path}: not JSON: {e}") from None
    if isinstance(g, dict) and "format" in g and "params" in g:  # written by impedax.tuning.save_gains
        from impedax import tuning

        try:
            params = tuning.load_gains(p)
        except ValueError as e:
            raise UsageError(f"--gains {path}: {e}") from None
        params = getattr(params, "policy", params)  # WithFilters: the gains part
        if not all(hasattr(params, k) for k in ("stiffness", "damping_factors")):
            raise UsageError(f"--gains {path}: holds {type(params).__name__} parameters, not impedance gains")
        return {k: getattr(params, k) for k in ("stiffness", "damping_factors", "nullspace_stiffness",
                                                 "nullspace_damping_factor", "damping")
                if getattr(params, k, None) is not None}
    # deprecated: the plain format of impedax <= 0.1 (an object of gains, or a results file holding one)
    for k in ("best_gains", "gains", "best"):  # a results file may hold them under one of these
        if isinstance(g, dict) and isinstance(g.get(k), dict):
            g = g[k]
            break
    if not isinstance(g, dict) or not (set(g) & GAINS_KEYS):
        raise UsageError(f"--gains {path}: expected an impedax.tuning.save_gains file or an object with some of "
                         f"{sorted(GAINS_KEYS)}")
    unknown = sorted(set(g) - GAINS_KEYS)
    if unknown:
        raise UsageError(f"--gains {path}: unknown key(s) {unknown}; valid keys: {', '.join(sorted(GAINS_KEYS))}")
    print(f"note: --gains {path}: plain gains JSON is deprecated; write gains with impedax.tuning.save_gains "
          "(the format 'impedax tune' writes)", file=sys.stderr)
    return dict(g)


def make_gains(args):
    """The policy's :class:`impedax.sim.Gains` from the task's default, a ``--gains`` file and the flags."""
    import jax.numpy as jnp
    import numpy as np

    from impedax.sim import Gains, tasks

    base = tasks.get(args.task).default_gains()
    g = dict(stiffness=np.asarray(base.stiffness, float), damping_factors=np.asarray(base.damping_factors, float),
             nullspace_stiffness=float(base.nullspace_stiffness),
             nullspace_damping_factor=float(base.nullspace_damping_factor),
             damping=None if base.damping is None else np.asarray(base.damping, float))
    if args.gains:
        for k, v in _load_gains_file(args.gains).items():
            g[k] = v
    if args.stiffness is not None:
        k = list(args.stiffness)
        if len(k) == 2:
            k = [k[0]] * 3 + [k[1]] * 3
        elif len(k) != 6:
            raise UsageError(f"--stiffness takes 2 values (translational, rotational) or 6, got {len(k)}")
        g["stiffness"] = np.asarray(k, float)
        g["damping"] = None  # explicit damping of a task default no longer matches: use the factor rule
    if args.damping_factor is not None:
        g["damping_factors"] = np.full(6, args.damping_factor)
        g["damping"] = None
    if args.nullspace_stiffness is not None:
        g["nullspace_stiffness"] = args.nullspace_stiffness
    try:
        st = np.broadcast_to(np.asarray(g["stiffness"], float), (6,))
        zf = np.broadcast_to(np.asarray(g["damping_factors"], float), (6,))
        d = None if g.get("damping") is None else np.broadcast_to(np.asarray(g["damping"], float), (6,))
    except ValueError as e:
        raise UsageError(f"gains: stiffness, damping_factors and damping need 6 values: {e}") from None
    for name, v in (("stiffness", st), ("damping_factors", zf), ("damping", d),
                    ("nullspace_stiffness", np.asarray(g["nullspace_stiffness"], float)),
                    ("nullspace_damping_factor", np.asarray(g["nullspace_damping_factor"], float))):
        if v is not None and (not np.all(np.isfinite(v)) or np.any(v < 0)):
            raise UsageError(f"gains: {name} must be finite and >= 0, got {np.asarray(v).tolist()}")
    f = jnp.result_type(float)
    return Gains(jnp.asarray(st, f), jnp.asarray(zf, f), jnp.asarray(g["nullspace_stiffness"], f),
                 jnp.asarray(g["nullspace_damping_factor"], f), None if d is None else jnp.asarray(d, f))


def make_policy(args):
    """``(policy, params)``: a ``--gains`` file that names a policy other than the impedance one (a gain
    schedule, an MLP: :func:`impedax.tuning.load_policy`) runs that policy with its parameters; anything else
    is :func:`impedax.sim.impedance_policy` with :func:`make_gains`."""
    from impedax import sim

    if args.gains and Path(args.gains).is_file():
        try:
            doc = json.loads(Path(args.gains).read_text())
        except ValueError:
            doc = None
        if isinstance(doc, dict) and doc.get("format") and doc.get("policy") not in (None, "impedance"):
            from impedax import tuning

            if any(getattr(args, k, None) is not None for k in ("stiffness", "damping_factor", "nullspace_stiffness")):
                raise UsageError(f"--gains {args.gains}: a {doc['policy']} policy file; gain flags do not apply")
            try:
                policy, params, _ = tuning.load_policy(args.gains)
            except ValueError as e:
                raise UsageError(f"--gains {args.gains}: {e}") from None
            return policy, params
    return sim.impedance_policy, make_gains(args)


def gains_dict(gains) -> dict:
    import numpy as np

    if not all(hasattr(gains, k) for k in ("stiffness", "damping_factors")):  # a schedule, MLP weights, ...
        import jax

        return dict(policy_params=type(gains).__name__,
                    n_params=int(sum(np.size(x) for x in jax.tree_util.tree_leaves(gains))))

    out = dict(stiffness=np.asarray(gains.stiffness).tolist(),
               damping_factors=np.asarray(gains.damping_factors).tolist(),
               nullspace_stiffness=float(gains.nullspace_stiffness),
               nullspace_damping_factor=float(gains.nullspace_damping_factor))
    if gains.damping is not None:
        out["damping"] = np.asarray(gains.damping).tolist()
    return out
