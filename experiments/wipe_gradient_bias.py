"""Does the gradient projected Adam follows on the wipe see the descent that gain_slice.py found at its answer?

At a tuned answer A (a tune_gains.py params file), on the panda_wipe set-up with ``dynamics_grad`` (default
``tree_constraints``) and one fixed batch of envs: the directional derivative of the tuning loss along two
directions in the space's unconstrained coordinates (towards the black-box answer C, and the x stiffness alone
towards C's value), from the full-horizon gradient, from the windowed gradient tune_gains uses (``--truncate``
steps side by side), and from central differences of the same loss at steps ``--h``.

    python experiments/wipe_gradient_bias.py --run experiments/results/cpu/twipe_cpu_long \\
        --out experiments/results/cpu/wipe_gradient_bias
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
    p.add_argument("--run", required=True, help="a tune_gains.py output folder with panda_wipe/*_params.json")
    p.add_argument("--gradient", default="adam_proj")
    p.add_argument("--blackbox", default="cmaes")
    p.add_argument("--n-envs", type=int, default=16)
    p.add_argument("--horizon", type=int, default=300)
    p.add_argument("--truncate", type=int, default=50)
    p.add_argument("--h", default="0.01,0.03,0.1", help="central-difference steps (unconstrained units)")
    p.add_argument("--dynamics-grad", default="tree_constraints")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from _tune_tasks import build_env
    from impedax import tuning

    env, space, loss, _ = build_env("panda_wipe", False, dynamics_grad=a.dynamics_grad)
    run = Path(a.run) / "panda_wipe"
    gA, gC = (tuning.load_gains(run / f"{m}_params.json") for m in (a.gradient, a.blackbox))
    thA, thC = space.unconstrain(gA), space.unconstrain(gC)
    xA, xC = np.asarray(space.ravel(thA), float), np.asarray(space.ravel(thC), float)
    kx = gA.replace(stiffness=jnp.asarray(gA.stiffness).at[0].set(gC.stiffness[0]))
    xK = np.asarray(space.ravel(space.unconstrain(kx)), float)
    dirs = {"towards C": (xC - xA) / np.linalg.norm(xC - xA), "x stiffness towards C": (xK - xA) / np.linalg.norm(xK - xA)}
    states = env.reset(jax.random.PRNGKey(7), a.n_envs)
    full = tuning.Objective(env, space, loss, a.horizon)
    win = tuning.Objective(env, space, loss, a.horizon, truncate=a.truncate, parallel=True)
    out = dict(run=str(a.run), gradient=a.gradient, blackbox=a.blackbox, n_envs=a.n_envs, horizon=a.horizon,
               truncate=a.truncate, dynamics_grad=a.dynamics_grad, rows=[])
    grads = {}
    for name, obj in (("full", full), (f"windows:{a.truncate}", win)):
        t0 = time.perf_counter()
        (v, _), g = obj.value_and_grad(thA, states)
        grads[name] = np.asarray(space.ravel(g), float)
        print(f"{name}: loss {float(v):.5f}, |g| {np.linalg.norm(grads[name]):.4g} ({time.perf_counter() - t0:.0f} s)",
              flush=True)
        out[f"loss_{name}"] = float(v)

    def f(x):  # the loss through the compiled value_and_grad program (a forward-only one would compile again)
        return float(full.value_and_grad(space.unravel(jnp.asarray(x, jnp.float32)), states)[0][0])

    hs = [float(h) for h in a.h.split(",")]
    for dname, d in dirs.items():
        row = {"direction": dname}
        for name, g in grads.items():
            row[f"ad_{name}"] = float(g @ d)
        for h in hs:
            row[f"fd_h{h}"] = (f(xA + h * d) - f(xA - h * d)) / (2 * h)
        out["rows"].append(row)
        print(dname, {k: round(v, 5) for k, v in row.items() if k != "direction"}, flush=True)
    out["cos_windows_full"] = float(grads["full"] @ grads[f"windows:{a.truncate}"]
                                    / (np.linalg.norm(grads["full"]) * np.linalg.norm(grads[f"windows:{a.truncate}"])))
    print("cosine windowed vs full", round(out["cos_windows_full"], 4))
    Path(a.out).mkdir(parents=True, exist_ok=True)
    (Path(a.out) / "wipe_gradient_bias.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
