"""Which derivatives are right in contact? The wiping loss's gradient through MJX, three ways, against central
differences of the same loss on MuJoCo's C engine (an independent, converged simulator).

The ``panda_wipe`` set-up's nominal model (no randomization), its 12 gains at the start (``Gains.wiping()``), the
force error scored from the first step, ``--envs`` envs pressed on the table and starting to slide, ``--steps``
control steps. Gradients (one reverse pass each):

- ``tree_constraints``: MJX's values (solver ``--iterations``, converged), the tree's dynamics and the constraint
  solve's derivatives on its active set (:mod:`impedax.sim.constraint_grad`);
- ``tree``: the same values, constraint forces held (what ``dynamics_grad="tree"`` does; refused on contact
  tasks by ``make_env``, bypassed here to measure what holding costs);
- ``mjx``: MJX's own derivatives (one solver iteration, as ``make_env`` requires for them: a slightly different,
  unconverged simulation).

Each is compared with the C engine's central differences along the ``tree_constraints`` gradient and along
``--directions`` random unit directions (relative error ``|g.d - fd| / |g|``), and by cosine with the first.
Writes ``contact_fd.json``. CPU (about 6 min on the 2-core development machine)::

    python experiments/contact_fd.py --out experiments/results/cpu/contact_fd
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--envs", type=int, default=2)
    p.add_argument("--iterations", type=int, default=30, help="MJX solver iterations of the tree variants")
    p.add_argument("--directions", type=int, default=2)
    p.add_argument("--eps", type=float, default=1e-4)
    p.add_argument("--float32", action="store_true", help="float32 (default float64)")
    p.add_argument("--out", default="experiments/results/cpu/contact_fd")
    return p.parse_args(argv)


def main(argv=None):
    a = parse(argv)
    import jax

    jax.config.update("jax_enable_x64", not a.float32)
    import jax.flatten_util
    import jax.numpy as jnp
    import numpy as np

    import impedax.sim.tree_grad as tree_grad
    from impedax import tuning
    from impedax.sim import Env, rollout, tasks
    from impedax.sim.env import Randomization
    from impedax.sim.tasks.wipe import Wipe

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    e = tasks.get("panda_wipe")
    robot = e.load_robot()
    kw = dict(e.env_kwargs(robot), randomization=Randomization())
    task = Wipe(normal_force=10.0, speed=0.1, length=0.15, move_start=0.0, score_start=0.0)
    space, loss = e.gains_space(), e.loss()
    cfg = Env(robot, task=task, backend="mujoco", **kw).default_config(7, nullspace="damped")
    key, theta = jax.random.PRNGKey(4), space.init()
    res = dict(args=vars(a), device=str(jax.devices()[0]), variants={})
    grads = {}
    for name in ("tree_constraints", "tree", "mjx"):
        it = 1 if name == "mjx" else a.iterations
        env = tuning.make_env(robot, task=task, controller=cfg, dynamics_grad="mjx" if name == "mjx" else
                              "tree_constraints", solver_iterations=it, ls_iterations=20, **kw)
        env.engine.dynamics_grad = name
        t0 = time.perf_counter()
        check = tree_grad.check_model
        if name == "tree":  # held constraint forces on a contact model: the refusal bypassed for this measurement
            tree_grad.check_model = lambda *args, **kwargs: None
        try:
            (value, _), g = tuning.Objective(env, space, loss, a.steps).value_and_grad(theta, env.reset(key, a.envs))
        finally:
            tree_grad.check_model = check
        grads[name] = np.asarray(jax.flatten_util.ravel_pytree(g)[0])
        res["variants"][name] = dict(loss=float(value), solver_iterations=it, compile_and_run_s=time.perf_counter() - t0)
        print(f"{name:17s} loss {float(value):.12g}  ({time.perf_counter() - t0:.0f} s)", flush=True)

    c_env = Env(robot, controller=cfg, task=task, backend="mujoco", **kw)
    c_state = c_env.reset(key, a.envs)
    flat, unravel = jax.flatten_util.ravel_pytree(theta)

    def c_loss(vec):
        _, traj, _ = rollout(c_env, c_state, params=space.constrain(unravel(jnp.asarray(vec))), n_steps=a.steps,
                             record=loss.records, metrics=False)
        return float(loss(traj, tuning.LossContext.of(c_env, c_state))[0])

    x0 = np.asarray(flat)
    res["c_engine_loss"] = c_loss(x0)
    ref = grads["tree_constraints"]
    rng = np.random.default_rng(0)
    dirs = [("gradient", ref / np.linalg.norm(ref))] + [
        (f"random{i}", v / np.linalg.norm(v)) for i, v in enumerate(rng.normal(size=(a.directions, ref.size)))]
    res["directions"] = {}
    for dname, d in dirs:
        fd = (c_loss(x0 + a.eps * d) - c_loss(x0 - a.eps * d)) / (2 * a.eps)
        row = dict(c_engine_fd=fd)
        for name, g in grads.items():
            row[name] = dict(directional=float(g @ d), rel_error=float(abs(g @ d - fd) / np.linalg.norm(g)))
        res["directions"][dname] = row
        print(f"{dname:9s} C-engine FD {fd:+.6e}  " + "  ".join(
            f"{n}: {row[n]['directional']:+.6e} (err {row[n]['rel_error']:.1e})" for n in grads), flush=True)
    for name, g in grads.items():
        res["variants"][name]["cos_with_tree_constraints"] = float(g @ ref / np.linalg.norm(g) / np.linalg.norm(ref))
        print(f"cos({name}, tree_constraints) = {res['variants'][name]['cos_with_tree_constraints']:+.4f}")
    (out / "contact_fd.json").write_text(json.dumps(res, indent=1))
    print(f"wrote {out}/contact_fd.json")
    return res


if __name__ == "__main__":
    main()
