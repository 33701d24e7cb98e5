"""How good are gradients through contact? The wipe task's reverse-mode gradient vs a smoothed estimate.

For the 14 wiping gains (unconstrained parameters theta, at the hand-set start ``Gains.wiping()`` or at a tuned
answer, ``--answer FILE``: a gains file of tune_gains.py or ``impedax tune``), per
horizon H (a prefix of one rollout of T = max(H) steps) and truncation window W (``stop_gradient`` on the
simulation state every W steps):

- ``g_AD(H, W)``: reverse mode through the MJX rollout of the differentiated model (one forward pass and
  one vectorised backward pass for all H);
- ``g_S(H)``: the gradient of the randomized-smoothing objective ``E_e L(theta + sigma e)``, e ~ N(0, I),
  estimated by antithetic central differences over ``--pairs`` perturbation pairs of the *nominal* model
  (forward rollouts only): ``sum_i (L(theta + sigma e_i) - L(theta - sigma e_i)) e_i / (2 N sigma)``;
- cosine similarity ``cos(g_AD, g_S)``, and as the noise ceiling of the estimate the cosine an exact smoothed
  gradient would reach against it, from the cosine between the estimates of the two halves of the pairs
  (:func:`noise_ceiling`: ``sqrt(2 c_half / (1 + c_half))``).

Variants (``--variants``): ``nominal`` (the model and loss that are scored), ``soft`` (the tool pad's contact
``solref`` time constant ``--soft`` [s] in the differentiated model only), ``smooth`` (the force term on a
20 ms low-passed force, ``force_smooth``), ``soft_smooth`` (both), ``tree`` (the nominal model and loss with
``dynamics_grad="tree_constraints"``: MJX's values, the derivatives of the tree's dynamics and of the
constraint solve on its active set, :mod:`impedax.sim.constraint_grad`), ``tree_cut`` (``tree`` with the
gradient history of an env cut after each step in which its contact was made or lost:
``rollout(cut_at_contact=True)``), ``tree_continuous`` (``tree`` differentiating the force term on the force faded
in over the last ``--fade`` [m] of the tool tip's depth, ``force_continuous``: continuous across lift-offs). The smoothed reference is always the
nominal model with the nominal loss: a variant's gradient is useful when it points where the scored
objective goes down. ``--dynamics-grad`` sets whose derivatives the other variants take (``mjx``: MJX's own;
``tree_constraints``: as the ``tree`` variant, the setting of the tuning runs).

Writes ``contact_gradients.json`` and ``contact_gradients.png`` (cosine vs horizon per window and variant).
CPU check::

    python experiments/contact_gradients.py --quick --out /tmp/cg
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


VARIANTS = ("nominal", "soft", "smooth", "soft_smooth", "tree", "tree_cut", "tree_continuous")


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--horizons", default="50,100,200,400")
    p.add_argument("--windows", default="0,25,100", help="truncation windows [steps] (0: full backpropagation)")
    p.add_argument("--variants", default="nominal,soft,smooth,soft_smooth",
                   help="comma-separated; 'name:W1/W2' gives a variant its own windows (else --windows)")
    p.add_argument("--soft", type=float, default=0.3, help="pad solref time constant [s] of the soft variant")
    p.add_argument("--n-envs", type=int, default=64, help="envs per rollout (the gradient of their mean loss)")
    p.add_argument("--pairs", type=int, default=64, help="antithetic perturbation pairs of the smoothed estimate")
    p.add_argument("--chunk", type=int, default=32, help="perturbed candidates per forward program")
    p.add_argument("--sigma", type=float, default=0.1, help="smoothing scale [unconstrained units]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--answer", default=None, help="gains file to measure at (default: the task's start gains)")
    p.add_argument("--dynamics-grad", default="mjx", choices=("mjx", "tree_constraints"),
                   help="whose derivatives the variants other than 'tree' take")
    p.add_argument("--fade", type=float, default=1e-5,
                   help="tree_continuous: tip depth [m] over which the force is faded in (LossContext.contact_fade)")
    p.add_argument("--force-weight", type=float, default=1.0,
                   help="weight of the force term in every loss here (0: the motion terms only, to see which "
                        "terms the derivatives miss)")
    p.add_argument("--out", default="out/contact_gradients")
    p.add_argument("--quick", action="store_true", help="CPU sizes")
    p.add_argument("--replot", action="store_true",
                   help="no measurement: recompute the noise ceilings of --out's contact_gradients.json from its "
                        "split-half cosines and redraw its plot")
    a = p.parse_args(argv)
    if a.quick:
        a.horizons, a.windows, a.variants, a.n_envs, a.pairs, a.chunk = "10,30", "0,10", "nominal", 1, 8, 16
    a.horizons = sorted(int(h) for h in a.horizons.split(","))
    a.windows = [int(w) for w in a.windows.split(",")]
    a.variant_windows = {}
    for v in (v for v in a.variants.split(",") if v):
        name, _, ws = v.partition(":")
        if name not in VARIANTS:
            p.error(f"unknown variant {name!r}; {VARIANTS}")
        a.variant_windows[name] = [int(w) for w in ws.split("/")] if ws else list(a.windows)
    a.variants = list(a.variant_windows)
    return a


def _prefix_losses(env, space, loss, policy, T, horizons, truncate, checkpoint, cut_at_contact=False, **context):
    """``f(vec, state) -> (len(H),)`` losses of the first H steps of one T-step rollout, and its AD version
    ``g(vec, state) -> (len(H), d)`` (one forward, the backward pass vmapped over the H cotangents)."""
    import jax
    import jax.numpy as jnp

    from impedax.sim import rollout
    from impedax.tuning.losses import LossContext

    def traj_of(vec, state):
        params = space.constrain(space.unravel(vec))
        _, traj, _ = rollout(env, state, policy, params, T, record=loss.records, metrics=False,
                             truncate=truncate or None, checkpoint=checkpoint, jit=False, cut_at_contact=cut_at_contact)
        return traj

    def losses_of(traj, state):
        ctx = LossContext.of(env, state, **context)
        return jnp.stack([loss({k: v[:h] for k, v in traj.items()}, ctx)[0] for h in horizons])

    def value(vec, state):
        return losses_of(traj_of(vec, state), state)

    def grads(vec, state):
        traj, vjp = jax.vjp(lambda v: traj_of(v, state), vec)
        cot = jax.jacrev(lambda tr: losses_of(tr, state))(traj)  # pytree with a leading len(H) axis
        return jax.vmap(lambda c: vjp(c)[0])(cot)

    return value, grads


def smoothed_gradient(l_plus, l_minus, eps, sigma):
    """Antithetic estimate of the gradient of ``E_e L(theta + sigma e)``, e ~ N(0, I), from the losses
    ``l_plus``/``l_minus`` (N, ...) at ``theta +- sigma eps_i`` (eps: (N, d)): ``(g, g_first_half, g_second_half)``,
    each ``sum_i (l+_i - l-_i) eps_i / (2 n sigma)`` over its pairs, shape ``(..., d)``."""
    diff = np.asarray(l_plus, float) - np.asarray(l_minus, float)
    eps = np.asarray(eps, float)
    half = len(eps) // 2

    def est(dd, ee):
        return np.einsum("n...,nd->...d", dd, ee) / (2 * len(ee) * sigma)

    return est(diff, eps), est(diff[:half], eps[:half]), est(diff[half:], eps[half:])


def noise_ceiling(c_half):
    """The expected cosine between the whole estimate and the exact smoothed gradient, from the cosine ``c_half``
    between the estimates of its two halves. With each half the gradient ``g`` plus independent noise of squared
    norm ``s2``, ``c_half ~ |g|^2 / (|g|^2 + s2)`` and the whole (noise ``s2 / 2``) has cosine
    ``sqrt(2 c / (1 + c))`` with ``g`` (the square root of the Spearman-Brown reliability); 0 for ``c_half <= 0``
    (no signal seen). A derivative that points along the smoothed gradient reaches about this cosine."""
    c = float(c_half)
    return float(np.sqrt(2 * c / (1 + c))) if c > 0 else 0.0


def cos(a, b):
    return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-300))


def replot(out: Path):
    """Recompute the noise ceilings of ``out/contact_gradients.json`` with :func:`noise_ceiling` (from the stored
    split-half cosines) and redraw ``contact_gradients.png``."""
    path = out / "contact_gradients.json"
    res = json.loads(path.read_text())
    for row in res["smoothed"].values():
        row["ceiling"] = noise_ceiling(row["split_half_cos"])
    path.write_text(json.dumps(res, indent=1, default=float))
    plot(res, out / "contact_gradients.png")
    return res


def main(argv=None):
    a = parse(argv)
    out = Path(a.out)
    if a.replot:
        return replot(out)
    out.mkdir(parents=True, exist_ok=True)
    import jax
    import jax.numpy as jnp

    from impedax import codegen, tuning
    from impedax.sim import policies

    T, H = max(a.horizons), a.horizons
    quick = a.quick
    env, space, _, _ = build_env("panda_wipe", quick)
    loss_nom = tuning.wiping_loss(force_w=a.force_weight)
    state = env.reset(jax.random.PRNGKey(a.seed), a.n_envs)
    x0 = jnp.asarray(space.ravel(space.unconstrain(tuning.load_gains(a.answer)) if a.answer else space.init()),
                     jnp.float32)
    d = int(x0.size)
    res = dict(args={k: v for k, v in vars(a).items() if k != "variant_windows"},
               variant_windows=a.variant_windows, device=str(jax.devices()[0]), n_params=d, horizons=H, windows=a.windows,
               variants={}, smoothed={})

    # smoothed reference on the nominal model and loss: forward rollouts of theta +- sigma e_i, chunked
    value, _ = _prefix_losses(env, space, loss_nom, policies.impedance_policy, T, H, None, False)
    pop = codegen.jit(jax.vmap(value, in_axes=(0, None)))  # impedax's CPU code generator (impedax.codegen)
    eps = np.asarray(jax.random.normal(jax.random.PRNGKey(a.seed + 1), (a.pairs, d)))
    cands = np.concatenate([x0 + a.sigma * eps, x0 - a.sigma * eps])
    t0 = time.perf_counter()
    ls = []
    for i in range(0, len(cands), a.chunk):
        c = cands[i:i + a.chunk]
        c = np.concatenate([c, np.broadcast_to(c[-1:], (a.chunk - len(c), d))]) if len(c) < a.chunk else c
        ls.append(np.asarray(pop(jnp.asarray(c), state)))
        print(f"  smoothed: {min(i + a.chunk, len(cands))}/{len(cands)} candidates, {time.perf_counter() - t0:.0f} s",
              flush=True)
    ls = np.concatenate(ls)[:len(cands)]  # (2N, len(H))
    g_s, g_1, g_2 = smoothed_gradient(ls[:a.pairs], ls[a.pairs:], eps, a.sigma)
    for j, h in enumerate(H):
        c_half = cos(g_1[j], g_2[j])
        res["smoothed"][str(h)] = dict(norm=float(np.linalg.norm(g_s[j])), split_half_cos=c_half,
                                       ceiling=noise_ceiling(c_half))
    res["smoothed_wall_s"] = time.perf_counter() - t0
    print(f"smoothed estimate ({2 * a.pairs} rollouts of {a.n_envs} envs x {T} steps): "
          f"{res['smoothed_wall_s']:.0f} s; ceilings " +
          ", ".join(f"H={h}: {res['smoothed'][str(h)]['ceiling']:.2f}" for h in H), flush=True)

    for var in a.variants:
        soft = dict(solref_time=a.soft) if "soft" in var else None
        dg = "tree_constraints" if var.startswith("tree") else a.dynamics_grad
        venv = env if not soft and dg == "mjx" else build_env("panda_wipe", quick, soft=soft, dynamics_grad=dg)[0]
        venv.mjx_model  # put the model outside any trace (built lazily otherwise: a leaked tracer)
        vloss = tuning.wiping_loss(force_w=a.force_weight, smooth="smooth" in var, continuous="continuous" in var)
        res["variants"][var] = {}
        for w in a.variant_windows[var]:
            _, grads = _prefix_losses(venv, space, vloss, policies.impedance_policy, T, H, w, not quick,
                                      cut_at_contact=var == "tree_cut", contact_fade=a.fade)
            fn = codegen.jit(grads)
            t0 = time.perf_counter()
            jax.block_until_ready(fn(x0, state))  # compile (programs closing over arrays: call, not .lower())
            comp = time.perf_counter() - t0
            t0 = time.perf_counter()
            g = np.asarray(fn(x0, state))
            run_s = time.perf_counter() - t0
            comp -= run_s  # the first call also ran once
            row = {str(h): dict(cos=cos(g[j], g_s[j]), norm=float(np.linalg.norm(g[j])),
                                finite=bool(np.all(np.isfinite(g[j])))) for j, h in enumerate(H)}
            res["variants"][var][str(w)] = dict(per_horizon=row, compile_s=comp, run_s=run_s)
            print(f"  {var:11s} W={w or 'full':>4}: " + ", ".join(f"H={h}: cos {row[str(h)]['cos']:+.2f}" for h in H)
                  + f"  (compile {comp:.0f} s, run {run_s:.1f} s)", flush=True)
            (out / "contact_gradients.json").write_text(json.dumps(res, indent=1, default=float))
    plot(res, out / "contact_gradients.png")
    print(f"wrote {out}/contact_gradients.json, contact_gradients.png")
    return res


def plot(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    H = res["horizons"]
    fig, ax = plt.subplots(figsize=(7, 4))
    for var, rows in res["variants"].items():
        for w, r in rows.items():
            ax.plot(H, [r["per_horizon"][str(h)]["cos"] for h in H], marker="o",
                    label=f"{var}, W={'full' if w == '0' else w}")
    ax.plot(H, [res["smoothed"][str(h)]["ceiling"] for h in H], "k:", label="noise ceiling of the estimate")
    ax.set_xscale("log")
    ax.set_xlabel("horizon H [control steps]")
    ax.set_ylabel("cos(AD gradient, smoothed gradient)")
    ax.axhline(0, color="gray", lw=0.5)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("panda_wipe: gradient quality through contact")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
