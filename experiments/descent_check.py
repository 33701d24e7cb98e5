"""Does a step along the negative gradient lower the loss? A Taylor check of the wipe's derivatives at a point.

At the unconstrained gains ``theta`` (the hand-set start, or ``--answer FILE``), on one fixed batch of envs
(``--n-envs``, seed ``--seed``) and the full horizon T: the derivative ``g`` of the differentiated loss (variant
``tree``: the nominal loss, ``tree_continuous``: the event-continuous force surrogate; both through
``dynamics_grad="tree_constraints"``, the tuning runs' setting), then that loss and the nominal one at
``theta - eps * g / |g|`` for each step ``eps`` in ``--steps`` (unconstrained units), on the same envs, so that the
only difference between two values is the step. A right derivative gives ``(L(theta - eps u) - L(theta)) /
(-eps |g|) -> 1`` as ``eps -> 0``, the ratio falling off only where the loss curves; a wrong one gives a ratio far
from 1 or below 0 at every step (the loss goes *up* along the "descent" direction). Unlike a cosine against a
smoothed estimate, it needs no reference gradient, so it also answers where the smoothed slope is zero (a minimum of
the smoothed loss).

    python experiments/descent_check.py --answer experiments/results/cpu/twipe_cpu_long/panda_wipe/cmaes_params.json \\
        --out experiments/results/cpu/descent_check_cmaes

Writes ``descent_check.json``. CPU check: ``--quick``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _tune_tasks import build_env  # noqa: E402
from contact_gradients import _prefix_losses  # noqa: E402

VARIANTS = ("tree", "tree_continuous")


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--answer", default=None, help="gains file to check at (default: the task's start gains)")
    p.add_argument("--variants", default="tree,tree_continuous", help=f"comma-separated of {VARIANTS}")
    p.add_argument("--horizon", type=int, default=300, help="control steps T")
    p.add_argument("--n-envs", type=int, default=16)
    p.add_argument("--seed", type=int, default=0, help="the env batch's key")
    p.add_argument("--steps", default="1e-4,3e-4,1e-3,3e-3,1e-2,3e-2,1e-1,3e-1",
                   help="step lengths eps along -g/|g| [unconstrained units]")
    p.add_argument("--fade", type=float, default=1e-5, help="tree_continuous: LossContext.contact_fade [m]")
    p.add_argument("--out", default="out/descent_check")
    p.add_argument("--quick", action="store_true", help="CPU sizes (1 env, 20 steps)")
    a = p.parse_args(argv)
    if a.quick:
        a.horizon, a.n_envs = 20, 1
    a.steps = sorted(float(s) for s in a.steps.split(","))
    a.variants = [v for v in a.variants.split(",") if v]
    bad = [v for v in a.variants if v not in VARIANTS]
    if bad or not a.steps or min(a.steps) <= 0:
        p.error(f"--variants of {VARIANTS} (got {bad}); --steps > 0")
    return a


def taylor_check(values, g, x0, steps):
    """The losses along the normalised negative gradient and their first-order prediction.

    ``values(cands) -> (n,)`` losses of ``n`` flat vectors (each in one list, the same envs), ``g`` the derivative
    at ``x0``, ``steps`` the lengths ``eps``. Returns ``dict(grad_norm, loss0, loss, change, ratio)`` with
    ``ratio = (L(x0 - eps g/|g|) - L(x0)) / (-eps |g|)`` (1 for a right derivative as ``eps -> 0``; NaN for g = 0)
    and the candidates themselves (``cands``: row 0 is ``x0``)."""
    g, x0, S = np.asarray(g, float), np.asarray(x0, float), np.asarray(steps, float)
    gnorm = float(np.linalg.norm(g))
    u = g / gnorm if gnorm > 0 else np.zeros_like(g)
    cands = np.concatenate([x0[None], x0[None] - S[:, None] * u[None]])
    ls = np.asarray(values(cands), float)
    change = ls[1:] - ls[0]
    ratio = change / (-S * gnorm) if gnorm > 0 else np.full(len(S), np.nan)
    return dict(grad_norm=gnorm, loss0=float(ls[0]), loss=ls[1:].tolist(), change=change.tolist(),
                ratio=ratio.tolist(), cands=cands)


def main(argv=None):
    a = parse(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    import jax
    import jax.numpy as jnp

    from impedax import codegen, tuning
    from impedax.sim import policies

    env, space, _, _ = build_env("panda_wipe", a.quick, dynamics_grad="tree_constraints")
    env.mjx_model  # built outside any trace
    state = env.reset(jax.random.PRNGKey(a.seed), a.n_envs)
    x0 = jnp.asarray(space.ravel(space.unconstrain(tuning.load_gains(a.answer)) if a.answer else space.init()),
                     jnp.float32)
    T, S = a.horizon, np.asarray(a.steps)
    pop_nom = None  # the nominal loss's values, compiled only for a variant that differentiates another loss
    res = dict(args=vars(a), device=str(jax.devices()[0]), n_params=int(x0.size), variants={})
    for var in a.variants:
        vloss = tuning.wiping_loss(continuous=var == "tree_continuous")
        value, grads = _prefix_losses(env, space, vloss, policies.impedance_policy, T, [T], None, not a.quick,
                                      contact_fade=a.fade)
        t0 = time.perf_counter()
        g = np.asarray(codegen.jit(grads)(x0, state))[0]
        grad_s = time.perf_counter() - t0
        pop = codegen.jit(jax.vmap(value, in_axes=(0, None)))
        chk = taylor_check(lambda c: np.asarray(pop(jnp.asarray(c, jnp.float32), state))[:, 0], g, x0, S)
        cands = chk.pop("cands")
        if var == "tree":  # the differentiated loss is the nominal one
            ln = np.array([chk["loss0"]] + chk["loss"])
        else:
            if pop_nom is None:
                value_nom, _ = _prefix_losses(env, space, tuning.wiping_loss(), policies.impedance_policy, T, [T],
                                              None, False)
                pop_nom = codegen.jit(jax.vmap(value_nom, in_axes=(0, None)))
            ln = np.asarray(pop_nom(jnp.asarray(cands, jnp.float32), state), float)[:, 0]
        row = dict(chk, finite=bool(np.all(np.isfinite(g))), grad_s=grad_s, steps=list(S), nominal0=float(ln[0]),
                   nominal_change=(ln[1:] - ln[0]).tolist())
        res["variants"][var] = row
        print(f"{var} at {'the start' if not a.answer else a.answer}: |g| {row['grad_norm']:.3g}, L0 "
              f"{row['loss0']:.5f} (nominal {ln[0]:.5f})", flush=True)
        for e, r, dl, dn in zip(S, row["ratio"], row["change"], row["nominal_change"]):
            print(f"  eps {e:.0e}: change {dl:+.2e} (ratio to -eps|g| {r:+.2f}); nominal change {dn:+.2e}", flush=True)
        (out / "descent_check.json").write_text(json.dumps(res, indent=1, default=float))
    print(f"wrote {out / 'descent_check.json'}")
    return res


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
