"""How much of the loss's slope does a windowed (truncated) gradient see? Per parameter, at a tuned answer.

At an answer A (a ``tune_gains.py`` params file of constant gains) on a task of ``_tune_tasks``, on the test envs
of ``tune_gains.py`` (seeds 10 000 + i, ``--batches`` x ``--n-envs``): the derivative of the tuning loss with
respect to each of the space's unconstrained parameters from

- the full-horizon reverse pass (``Objective(truncate=None)``),
- the windowed ones the tuning runs use (``Objective(truncate=W, parallel=True)``, each ``--truncate`` W), which
  drop how a parameter acts beyond W control steps,
- central differences of the same loss (its values through the full program, step ``--h`` in unconstrained units),

and the cosine and norm ratio of each windowed gradient against the full one. ``--x64`` runs every rollout in
float64 (the comparison against finite differences then holds to a few digits); ``--dynamics-grad`` picks the
derivatives of the dynamics (``mjx``: MJX's own; ``tree``: the rigid-body tree's).

    python experiments/truncation_bias.py --task iiwa_track \\
        --answer experiments/results/cpu/siiwa_many16_fin4x128_seed0/iiwa_track/many_proj_params.json \\
        --x64 --out experiments/results/cpu/truncation_bias_iiwa
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="iiwa_track", help="a task of _tune_tasks (panda_track, iiwa_track, panda_wipe)")
    p.add_argument("--answer", required=True, help="a tune_gains.py params file of constant Gains (the point A)")
    p.add_argument("--truncate", default="50,100", help="window lengths W [control steps], comma-separated")
    p.add_argument("--n-envs", type=int, default=32)
    p.add_argument("--batches", type=int, default=2, help="test batches of --n-envs (seeds 10 000 + i)")
    p.add_argument("--horizon", type=int, default=300)
    p.add_argument("--h", type=float, default=0.01, help="central-difference step [unconstrained units]")
    p.add_argument("--min-grad", type=float, default=1e-6,
                   help="finite differences only for elements with |full derivative| above this (others: saturated)")
    p.add_argument("--dynamics-grad", default="tree", help="mjx, tree or tree_constraints")
    p.add_argument("--x64", action="store_true", help="float64 rollouts")
    p.add_argument("--quick", action="store_true", help="the CI check: 2 envs, 20 steps, windows of 5")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    if a.quick:
        a.n_envs, a.batches, a.horizon, a.truncate = 2, 1, 20, "5"
    import jax

    if a.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from _tune_tasks import TASKS, build_env
    from gain_slice import element_names
    from impedax import tuning
    from impedax.sim.policies import Gains

    if a.task not in TASKS:
        p.error(f"unknown task {a.task!r}; {TASKS}")
    windows = [int(w) for w in a.truncate.split(",") if w]
    if any(w < 1 or w >= a.horizon for w in windows):
        p.error(f"--truncate: windows in [1, --horizon); got {windows}")
    env, base, loss, _ = build_env(a.task, a.quick, dynamics_grad=a.dynamics_grad)
    _, gains, meta = tuning.load_policy(a.answer)
    if not isinstance(gains, Gains):
        raise SystemExit(f"--answer {a.answer}: needs constant Gains, got {type(gains).__name__}")
    space = base.with_initial(gains)
    theta = space.init()
    x0 = np.asarray(space.ravel(theta), float)
    batches = [env.reset(jax.random.PRNGKey(10_000 + i), a.n_envs) for i in range(a.batches)]

    out = dict(task=a.task, answer=str(a.answer), n_envs=a.n_envs, batches=a.batches, horizon=a.horizon,
               h=a.h, x64=a.x64, dynamics_grad=a.dynamics_grad, windows=windows, device=str(jax.devices()[0]))
    grads, times, objs = {}, {}, {}
    for name, kw in [("full", {})] + [(f"windows:{w}", dict(truncate=w, parallel=True)) for w in windows]:
        objs[name] = obj = tuning.Objective(env, space, loss, a.horizon, **kw)
        t0 = time.perf_counter()
        gs = [np.asarray(space.ravel(obj.value_and_grad(theta, b)[1]), float) for b in batches]
        grads[name], times[name] = np.mean(gs, 0), time.perf_counter() - t0
        print(f"{name}: |g| {np.linalg.norm(grads[name]):.4g} ({times[name]:.0f} s with compile)", flush=True)

    def loss_at(x):  # the mean loss through the compiled full program (a forward-only one would compile again)
        th = space.unravel(jnp.asarray(x, jnp.result_type(float)))
        return float(np.mean([float(objs["full"].value_and_grad(th, b)[0][0]) for b in batches]))

    # central differences of the same loss, the elements with a slope (the others sit on a bound)
    full = grads["full"]
    els = [i for i in range(len(x0)) if abs(full[i]) > a.min_grad]
    e = np.eye(len(x0))
    fd = np.asarray([(loss_at(x0 + a.h * e[i]) - loss_at(x0 - a.h * e[i])) / (2 * a.h) for i in els])
    labels = element_names(space, gains)
    rows = []
    for n, i in enumerate(els):
        row = dict(element=i, name=labels[i], fd=float(fd[n]), **{f"ad_{k}": float(g[i]) for k, g in grads.items()})
        rows.append(row)
        print(f"{i:3d} {labels[i]:28s} fd {fd[n]:+.5g}  " + "  ".join(f"{k} {g[i]:+.5g}" for k, g in grads.items()),
              flush=True)
    out["rows"] = rows
    out["gradient_s"] = times
    nf = np.linalg.norm(full)
    out["windowed_vs_full"] = {k: dict(cosine=float(g @ full / max(np.linalg.norm(g) * nf, 1e-300)),
                                       norm_ratio=float(np.linalg.norm(g) / max(nf, 1e-300)))
                               for k, g in grads.items() if k != "full"}
    if els:  # how well the full reverse pass matches the differences (the reference)
        fa = np.asarray([full[i] for i in els])
        out["full_vs_fd"] = dict(cosine=float(fa @ fd / max(np.linalg.norm(fa) * np.linalg.norm(fd), 1e-300)),
                                 max_rel=float(np.max(np.abs(fa - fd)) / max(np.max(np.abs(fd)), 1e-300)))
    print("windowed vs full:", {k: {kk: round(vv, 4) for kk, vv in v.items()} for k, v in out["windowed_vs_full"].items()},
          "| full vs fd:", {k: round(v, 4) for k, v in out.get("full_vs_fd", {}).items()}, flush=True)
    Path(a.out).mkdir(parents=True, exist_ok=True)
    (Path(a.out) / "truncation_bias.json").write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
