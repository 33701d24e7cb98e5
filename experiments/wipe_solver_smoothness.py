"""Is the wipe's loss jagged because MJX's constraint solve is cut short? The loss along a line through a tuned
answer at a fine scale, with MJX's solver run for 1 iteration (the tuning default) and for more, beside the
converged C engine.

MJX's solver (one Newton iteration by default in :func:`impedax.tuning.make_env`) starts from the better of the
warm start and the unconstrained acceleration and runs a line search that stops at a tolerance: both are
discrete choices, so the unconverged constraint force, and with it the rollout, can jump where a parameter
changes smoothly. The converged solve is a continuous function of the state (a strictly convex problem). This
script measures the loss on ``--points`` points of ``theta_A + h d`` (``h`` in ``[-span, span]``, unconstrained
units, ``d`` the unit direction of one element or towards the black-box answer) on one batch of envs, per
``--solvers`` entry ``iterations/ls_iterations``, and reports the roughness: the RMS of the second difference of
the loss over the RMS of its first difference (0 for a line, sqrt(3) for white noise), and the derivative of
``dynamics_grad="tree_constraints"`` at ``h = 0`` beside the central difference of the curve's least-squares
quadratic fit.

    python experiments/wipe_solver_smoothness.py --run experiments/results/cpu/twipe_cpu_long \\
        --out experiments/results/cpu/wipe_solver_smoothness
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def roughness(y):
    """RMS of the second difference over RMS of the first: 0 for a straight line, sqrt(3) for white noise
    (independent values: the second difference has variance 6 s^2, the first 2 s^2)."""
    import numpy as np

    d1, d2 = np.diff(y), np.diff(y, 2)
    return float(np.sqrt(np.mean(d2 ** 2)) / max(np.sqrt(np.mean(d1 ** 2)), 1e-30))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="a tune_gains.py output folder with panda_wipe/*_params.json")
    p.add_argument("--answer", default="adam_proj", help="the method whose answer the line passes through")
    p.add_argument("--towards", default="cmaes", help="direction 'towards': this method's answer")
    p.add_argument("--element", type=int, default=0, help="direction 'element': this flat element (0: x stiffness)")
    p.add_argument("--span", type=float, default=0.05, help="half-length of the line [unconstrained units]")
    p.add_argument("--points", type=int, default=41)
    p.add_argument("--solvers", default="1/4,4/8,16/16", help="iterations/ls_iterations of MJX's solver, one per entry")
    p.add_argument("--n-envs", type=int, default=16)
    p.add_argument("--horizon", type=int, default=300)
    p.add_argument("--seed", type=int, default=7, help="env batch key")
    p.add_argument("--c-engine", action="store_true", help="also the converged C engine (host loop: slower)")
    p.add_argument("--x64", action="store_true", help="float64 MJX rollouts (default float32)")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    import jax

    if a.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from _tune_tasks import build_env
    from impedax import tuning
    from impedax.sim import tasks

    run = Path(a.run) / "panda_wipe"
    space = tasks.get("panda_wipe").gains_space()
    gA, gC = (tuning.load_gains(run / f"{m}_params.json") for m in (a.answer, a.towards))
    xA = np.asarray(space.ravel(space.unconstrain(gA)), float)
    xC = np.asarray(space.ravel(space.unconstrain(gC)), float)
    unit = np.zeros_like(xA)
    unit[a.element] = 1.0
    dirs = {"element": unit, "towards": (xC - xA) / np.linalg.norm(xC - xA)}
    hs = np.linspace(-a.span, a.span, a.points)
    dt = jnp.float64 if a.x64 else jnp.float32
    out = dict(args=vars(a), h=hs.tolist(), rows=[])
    for spec in a.solvers.split(","):
        it, ls = (int(v) for v in spec.split("/"))
        env, _, loss, _ = build_env("panda_wipe", False, dynamics_grad="tree_constraints", solver_iterations=it,
                                    ls_iterations=ls)
        states = env.reset(jax.random.PRNGKey(a.seed), a.n_envs)
        obj = tuning.Objective(env, space, loss, a.horizon)
        t0 = time.perf_counter()
        (v0, _), g = obj.value_and_grad(space.unravel(jnp.asarray(xA, dt)), states)
        g = np.asarray(space.ravel(g), float)
        for dname, d in dirs.items():
            vecs = jnp.asarray(xA[None] + hs[:, None] * d[None], dt)
            ys = np.asarray(obj.population(vecs, states)[0], float)
            fit = np.polyfit(hs, ys, 2)
            row = dict(solver=spec, direction=dname, loss=ys.tolist(), roughness=roughness(ys),
                       range=float(ys.max() - ys.min()), ad=float(g @ d), fit_slope=float(fit[1]),
                       fd_small=float((ys[a.points // 2 + 1] - ys[a.points // 2 - 1]) / (2 * (hs[1] - hs[0]))),
                       loss_at_0=float(v0))
            out["rows"].append(row)
            print(f"{spec:>6s} {dname:8s} roughness {row['roughness']:.3f} range {row['range']:.2e} "
                  f"d/dh: tree_constraints {row['ad']:+.4f}, quadratic fit {row['fit_slope']:+.4f}, "
                  f"central (one step) {row['fd_small']:+.4f}  ({time.perf_counter() - t0:.0f} s)", flush=True)
    if a.c_engine:
        from bound_gap import c_engine_scorer

        _, score = c_engine_scorer("panda_wipe", a.n_envs, 1, a.horizon)
        for dname, d in dirs.items():
            ys = np.array([score(space.constrain(space.unravel(jnp.asarray(xA + h * d, dt)))) for h in hs])
            row = dict(solver="C engine", direction=dname, loss=ys.tolist(), roughness=roughness(ys),
                       range=float(ys.max() - ys.min()), fit_slope=float(np.polyfit(hs, ys, 2)[1]))
            out["rows"].append(row)
            print(f"C engine {dname:8s} roughness {row['roughness']:.3f} range {row['range']:.2e} "
                  f"quadratic fit {row['fit_slope']:+.4f}", flush=True)
    Path(a.out).mkdir(parents=True, exist_ok=True)
    (Path(a.out) / "wipe_solver_smoothness.json").write_text(json.dumps(out, indent=1))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(dirs), figsize=(6 * len(dirs), 4))
        for ax, dname in zip(np.atleast_1d(axes), dirs):
            for r in out["rows"]:
                if r["direction"] == dname:
                    ax.plot(hs, np.asarray(r["loss"]) - r["loss"][a.points // 2], label=r["solver"])
            ax.set_title(f"{dname} (through {a.answer})")
            ax.set_xlabel("h [unconstrained units]")
            ax.set_ylabel("loss - loss(0)")
            ax.legend()
        fig.tight_layout()
        fig.savefig(Path(a.out) / "wipe_solver_smoothness.png", dpi=110)
    except ImportError:
        pass
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
