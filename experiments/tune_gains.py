"""Gradient-based gain tuning (optax Adam through differentiable MJX rollouts) vs black-box tuning.

Every method tunes the same parameters on the same objective (the same fixed batch of randomized envs, the
same horizon and loss) with the same budget of simulated env-steps, in one run on one machine:

- ``adam``: optax Adam on ``d loss / d theta`` by reverse mode through the MJX rollout; one step costs the
  B x T env-steps of its forward rollout (the backward pass shows up in the wall-clock, not the env-steps);
- ``cmaes``: evosax CMA-ES, a population of P candidates per generation, evaluated in one batched rollout
  of P x B envs (P x B x T env-steps per generation);
- ``bo``: Bayesian optimisation (``bayesian-optimization``), sequential, one candidate (B x T env-steps) per
  evaluation, in a box of the unconstrained parameters;
- ``random``: uniform random search in the same box, P candidates per batched rollout;
- ``default``: the hand-set gains (the floor), evaluated once.

Tasks: ``panda_track`` / ``iiwa_track`` (free space: a random target step plus a moving circular reference,
randomized payloads, joint damping/friction and initial configurations) and ``panda_wipe`` (the arm on
the table, pressing a commanded normal force while wiping along a line; force tracking).

Outputs in ``--out``: ``results.json`` (everything), ``table.md`` (the summary table), ``curves_<task>.png``
(best-so-far training loss vs env-steps and vs wall-clock), ``<task>/<method>_gains.json`` (loadable with
``impedax.tuning.load_gains``). The tuned gains are also scored on held-out envs (a different seed).

GPU (the intended run, ~10 min on one H100 with the defaults)::

    python experiments/tune_gains.py --out out/tune

CPU smoke test (tiny sizes, one task)::

    python experiments/tune_gains.py --quick --out /tmp/tune_quick
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--backend", default="mjx", choices=["mjx"],
                   help="physics backend (MJX: the only differentiable one; all methods use the same)")
    p.add_argument("--tasks", default="panda_track,iiwa_track,panda_wipe")
    p.add_argument("--methods", default="default,adam,cmaes,bo,random")
    p.add_argument("--n-envs", type=int, default=256, help="training envs B (the same for every method)")
    p.add_argument("--horizon", type=int, default=300, help="control steps T per rollout (1 kHz)")
    p.add_argument("--budget-env-steps", type=float, default=None,
                   help="env-steps per method and task (default: 128 x B x T)")
    p.add_argument("--popsize", type=int, default=16, help="CMA-ES / random-search candidates per batch")
    p.add_argument("--bo-max-evals", type=int, default=64,
                   help="cap on BO evaluations (its Gaussian-process cost grows with every point)")
    p.add_argument("--method-time-s", type=float, default=45.0,
                   help="wall-clock cap per method and task (compile excluded); 0: none")
    p.add_argument("--lr", type=float, default=0.1, help="Adam learning rate (unconstrained parameters)")
    p.add_argument("--truncate", type=int, default=100, help="truncated backprop window [steps] (0: off)")
    p.add_argument("--heldout-batches", type=int, default=2, help="held-out batches of B envs per task")
    p.add_argument("--share-compile", action="store_true",
                   help="BO evaluates through the population program (one compile less; its wall-clock then "
                        "includes P-1 padded candidates); on by default with --quick")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="out/tune_gains")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke test (panda_track only)")
    a = p.parse_args(argv)
    if a.quick:
        a.n_envs, a.horizon, a.popsize, a.heldout_batches = 2, 20, 4, 1
        if a.budget_env_steps is None:
            a.budget_env_steps = 8 * a.n_envs * a.horizon
        if a.tasks == p.get_default("tasks"):
            a.tasks = "panda_track"
        a.truncate = 0  # no truncation / checkpointing in the smoke test: a smaller program to compile
        a.share_compile = True
        a.method_time_s = 0.0
    if a.budget_env_steps is None:
        a.budget_env_steps = 128 * a.n_envs * a.horizon
    a.budget_env_steps = int(a.budget_env_steps)
    a.tasks = [t for t in a.tasks.split(",") if t]
    a.methods = [m for m in a.methods.split(",") if m]
    bad = [t for t in a.tasks if t not in TASKS] + [m for m in a.methods if m not in METHODS]
    if bad:
        p.error(f"unknown tasks/methods {bad}; tasks {list(TASKS)}, methods {METHODS}")
    return a


TASKS = ("panda_track", "iiwa_track", "panda_wipe")
METHODS = ("default", "adam", "cmaes", "bo", "random")
#: black-box search box of each unconstrained coordinate (sigmoid(+-6) covers 0.25 %..99.75 % of a range)
BOX = 6.0


# ------------------------------------------------------------------------------------------ tasks


def _track_task_cls():
    import jax
    import jax.numpy as jnp

    from impedax import orientation as ori
    from impedax.sim import Reference, Task

    class TrackTargets(Task):
        """A random target pose (step from the home pose) plus a circular moving reference around it.

        Position: ``home + offset + r (cos(w t + phi) - cos phi, sin(w t + phi) - sin phi, 0)`` with offset
        uniform in +-``offset`` [m], r uniform in ``radius`` [m], w = 2 pi / ``period``, random phase phi;
        orientation: a random rotation of up to ``max_angle`` [rad] from home, fixed.
        """

        name = "track"

        def __init__(self, offset=(0.08, 0.08, 0.08), max_angle=0.2, radius=(0.02, 0.05), period=1.0):
            self.offset, self.max_angle = tuple(map(float, offset)), float(max_angle)
            self.radius, self.period = tuple(map(float, radius)), float(period)

        def init(self, key, home):
            a = home.q.shape[0]
            k1, k2, k3, k4, k5 = jax.random.split(key, 5)
            off = jax.random.uniform(k1, (a, 3), minval=-1.0, maxval=1.0) * jnp.asarray(self.offset)
            axis = jax.random.normal(k2, (a, 3))
            axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
            angle = jax.random.uniform(k3, (a, 1), minval=0.0, maxval=self.max_angle)
            dq = jnp.concatenate([jnp.cos(angle / 2), jnp.sin(angle / 2) * axis], -1)
            r = jax.random.uniform(k4, (a,), minval=self.radius[0], maxval=self.radius[1])
            phi = jax.random.uniform(k5, (a,), minval=0.0, maxval=2 * jnp.pi)
            return dict(position=jnp.asarray(home.position) + off,
                        orientation=ori.multiply(dq, jnp.asarray(home.orientation)), q=jnp.asarray(home.q),
                        radius=r, phase=phi)

        def reference(self, ts, t):
            w = 2 * jnp.pi / self.period
            r, phi = ts["radius"], ts["phase"]
            d = jnp.stack([r * (jnp.cos(w * t + phi) - jnp.cos(phi)), r * (jnp.sin(w * t + phi) - jnp.sin(phi)),
                           jnp.zeros_like(r)], -1)
            a = ts["q"].shape[0]
            return Reference(ts["position"] + d, ts["orientation"], ts["q"], jnp.zeros((a, 6)), jnp.zeros((a,)))

    return TrackTargets


def _controller(robot, quick):
    """The sim's default controller settings; ``quick``: the reference's damped nullspace projector
    (no SVD in the program: about half the CPU compile time of the differentiable rollout)."""
    import impedax as ix

    n = robot.arms[0].n_joints
    return ix.ControllerConfig(n_joints=n, filter_pose=0.999, filter_stiffness=0.999, filter_nullspace=0.999,
                               filter_wrench=0.999, nullspace="damped" if quick else "exact", exact_solver="cholesky")


def build_task(name, quick):
    """(env, space, loss, description) of one task."""
    import jax
    import jax.numpy as jnp

    from impedax import robots, tuning
    from impedax.sim import Gains, Randomization, Wipe, impedance_policy, rollout
    from impedax.sim.env import Env
    from impedax.sim.tasks import HomePose

    if name in ("panda_track", "iiwa_track"):
        robot = robots.load("panda" if name == "panda_track" else "iiwa14")
        env = tuning.make_env(robot, task=_track_task_cls()(), controller=_controller(robot, quick),
                              randomization=Randomization.robust())
        space = tuning.gains_space()
        loss = tuning.tracking_loss()
        desc = ("free-space tracking: random target step (+-8 cm, <=0.2 rad) + circle (r 2-5 cm, 1 s period); "
                "payload 0-1.5 kg, joint damping/friction x0.7-1.3, q0 +-0.1 rad")
        return env, space, loss, desc
    if name == "panda_wipe":
        from impedax.sim.tool import wiping_robot

        robot = wiping_robot("panda")  # the table scene with a compliant spherical pad on the flange
        gains = Gains.wiping()
        # settle the arm on the table once (C engine, one env, no motion): every env starts in contact there
        pre = Env(robot, task=Wipe(move_start=1e9), backend="mujoco")
        st = pre.reset(jax.random.PRNGKey(0), 1)
        st, traj, _ = rollout(pre, st, impedance_policy, gains, 2500, record=("q", "position", "orientation"),
                              metrics=False)
        home = HomePose(q=np.asarray(traj["q"][-1, 0]), position=np.asarray(traj["position"][-1, 0]),
                        orientation=np.asarray(traj["orientation"][-1, 0]))
        task = Wipe(normal_force=10.0, speed=0.1, length=0.15, move_start=0.0, score_start=0.1,
                    surface_z=pre.task.surface_z, start_xy=pre.task.start_xy)
        env = tuning.make_env(robot, task=task, controller=_controller(robot, quick), randomization=Randomization(
            payload_mass=(0.0, 1.0), joint_damping_scale=(0.7, 1.3), friction_scale=(0.7, 1.3)))
        env.home = home  # reset() starts every env from the settled contact configuration
        space = tuning.Space(gains, Gains(
            stiffness=tuning.per_element([tuning.LogScale(50.0, 5000.0)] * 2 + [tuning.Softplus(0.0, 500.0)]
                                         + [tuning.LogScale(5.0, 500.0)] * 3),
            damping_factors=tuning.Fixed(),  # explicit damping replaces the factors
            nullspace_stiffness=tuning.Softplus(0.0, 100.0),
            nullspace_damping_factor=tuning.LogScale(0.05, 4.0),
            damping=tuning.Softplus(0.0, 500.0)))
        loss = tuning.wiping_loss()
        desc = ("wiping on the table: -10 N normal force, 0.1 m/s along y, start in contact; payload 0-1 kg, "
                "joint damping/friction x0.7-1.3")
        return env, space, loss, desc
    raise ValueError(name)


# ------------------------------------------------------------------------------------------ methods


class Curve:
    """Best-so-far loss vs env-steps and wall-clock of one method."""

    def __init__(self):
        self.env_steps, self.wall, self.loss, self.best = [], [], [], []
        self.best_vec, self.t0 = None, time.perf_counter()

    def add(self, steps, loss, vec):
        loss = float(loss)
        b = self.best[-1] if self.best else math.inf
        if math.isfinite(loss) and loss < b:
            b, self.best_vec = loss, np.asarray(vec, float)
        self.env_steps.append(int(steps))
        self.wall.append(time.perf_counter() - self.t0)
        self.loss.append(loss)
        self.best.append(b)

    def to_dict(self):
        return dict(env_steps=self.env_steps, wall_s=self.wall, loss=self.loss, best=self.best)


def run_adam(obj, states, budget, a, x0):
    import jax
    import jax.numpy as jnp
    import optax

    from impedax import tuning

    sp = obj.space
    c = Curve()
    n_iters = budget // (int(states.time.shape[0]) * obj.n_steps)
    res = tuning.tune(obj, states, optax.adam(a.lr), n_iters=n_iters, theta0=sp.unravel(jnp.asarray(x0)),
                      clip_norm=1.0, budget_env_steps=budget, progress=True,
                      time_limit_s=a.method_time_s or None)
    # rebuild the curve from the history (tune times each step itself, compile excluded)
    for h in res.history:
        c.env_steps.append(h["env_steps"])
        c.wall.append(h["wall_s"])
        c.loss.append(h["loss"])
        c.best.append(h["best"])
    c.best_vec = np.asarray(sp.ravel(res.theta), float)
    gn = [h["grad_norm"] for h in res.history]
    return c, dict(iterations=len(res.history), stopped=res.stopped, grad_norm_first=gn[0], grad_norm_last=gn[-1])


def run_population(obj, states, budget, a, x0, kind):
    import jax
    import jax.numpy as jnp

    B, T, P = int(states.time.shape[0]), obj.n_steps, a.popsize
    per_batch = P * B * T
    n_batches = budget // per_batch
    key = jax.random.PRNGKey(a.seed + 17)
    c = Curve()
    steps = 0
    if kind == "cmaes":
        from evosax.algorithms import CMA_ES

        es = CMA_ES(population_size=P, solution=jnp.zeros(len(x0)))
        params = es.default_params.replace(std_init=jnp.asarray(1.0))
        key, k = jax.random.split(key)
        es_state = es.init(k, jnp.asarray(x0), params)
        ask, tell = jax.jit(es.ask), jax.jit(es.tell)
    stopped = "budget"
    for g in range(n_batches):
        if a.method_time_s and time.perf_counter() - c.t0 >= a.method_time_s:
            stopped = "time"
            break
        key, k1, k2 = jax.random.split(key, 3)
        if kind == "cmaes":
            x, es_state = ask(k1, es_state, params)
            x = jnp.clip(x, -3 * BOX, 3 * BOX)
        else:
            x = jax.random.uniform(k1, (P, len(x0)), minval=-BOX, maxval=BOX)
        losses, _ = obj.population(x, states)
        losses = np.asarray(losses)
        steps += per_batch
        i = int(np.nanargmin(np.where(np.isfinite(losses), losses, np.inf))) if np.any(np.isfinite(losses)) else 0
        c.add(steps, losses[i], x[i])
        if kind == "cmaes":
            fit = jnp.where(jnp.isfinite(losses), losses, 1e9)
            es_state, _ = tell(k2, x, fit, es_state, params)
    return c, dict(batches=len(c.loss), candidates=len(c.loss) * P, stopped=stopped)


def run_bo(obj, states, budget, a, x0):
    import jax.numpy as jnp
    from bayes_opt import BayesianOptimization

    B, T = int(states.time.shape[0]), obj.n_steps
    n_evals = min(budget // (B * T), a.bo_max_evals)
    stopped = "budget" if n_evals == budget // (B * T) else "max_evals"
    d = len(x0)
    names = [f"x{i:02d}" for i in range(d)]
    bo = BayesianOptimization(f=None, pbounds={n: (-BOX, BOX) for n in names}, random_state=a.seed, verbose=0,
                              allow_duplicate_points=True)
    c = Curve()
    steps = 0
    rng = np.random.default_rng(a.seed)
    n_init = min(5, max(1, n_evals // 4))
    for i in range(n_evals):
        if a.method_time_s and time.perf_counter() - c.t0 >= a.method_time_s:
            stopped = "time"
            break
        if i == 0:
            x = np.clip(np.asarray(x0, float), -BOX, BOX)  # start from the hand-set gains
        elif i < n_init:
            x = rng.uniform(-BOX, BOX, d)
        else:
            s = bo.suggest()
            x = np.asarray([s[n] for n in names])
        if a.share_compile:
            xs = np.broadcast_to(x, (a.popsize, d))
            loss = float(obj.population(jnp.asarray(xs, jnp.result_type(float)), states)[0][0])
        else:
            loss = float(obj.value(obj.space.unravel(jnp.asarray(x, jnp.result_type(float))), states)[0])
        steps += B * T
        c.add(steps, loss, x)
        bo.register(dict(zip(names, x)), -loss if math.isfinite(loss) else -1e9)
    return c, dict(evaluations=len(c.loss), stopped=stopped)


# ------------------------------------------------------------------------------------------ experiment


def first_reach(curve: dict, target: float):
    for s, w, b in zip(curve["env_steps"], curve["wall_s"], curve["best"]):
        if b <= target:
            return s, w
    return None, None


def run_task(name, a, out: Path):
    import jax
    import jax.numpy as jnp

    from impedax import tuning

    t_task = time.perf_counter()
    env, space, loss, desc = build_task(name, a.quick)
    obj = tuning.Objective(env, space, loss, a.horizon, truncate=a.truncate or None, checkpoint=not a.quick)
    B = a.n_envs
    states = env.reset(jax.random.PRNGKey(a.seed), B)
    heldout = [env.reset(jax.random.PRNGKey(a.seed + 1000 + i), B) for i in range(a.heldout_batches)]
    x0 = np.asarray(space.ravel(space.init()), float)
    print(f"[{name}] {desc}\n  {space.size} parameters, B={B}, T={a.horizon}, budget {a.budget_env_steps:.3g} "
          f"env-steps/method", flush=True)

    # compile everything first (excluded from the methods' wall-clock, reported separately)
    need = set(a.methods)
    methods = ["population"] if need & {"cmaes", "random", "default"} or a.heldout_batches else []
    if "bo" in need and not a.share_compile:
        methods.append("value")
    if "adam" in need:
        methods.append("value_and_grad")
    for m in methods:
        t0 = time.perf_counter()
        obj.compile(states, (m,), population=a.popsize)
        print(f"  compiled {m} in {time.perf_counter() - t0:.1f} s", flush=True)

    results, curves = {}, {}
    vecs = {}
    pad = lambda xs: np.stack(list(xs) + [xs[-1]] * (a.popsize - len(xs)))  # noqa: E731
    if "default" in need:
        t0 = time.perf_counter()
        l0, terms0 = obj.population(jnp.asarray(pad([x0])), states)
        jax.block_until_ready(l0)
        results["default"] = dict(final_loss=float(l0[0]), env_steps=B * a.horizon, wall_s=time.perf_counter() - t0)
        vecs["default"] = x0
    for m in a.methods:
        if m == "default":
            continue
        t0 = time.perf_counter()
        if m == "adam":
            c, info = run_adam(obj, states, a.budget_env_steps, a, x0)
        elif m == "bo":
            c, info = run_bo(obj, states, a.budget_env_steps, a, x0)
        else:
            c, info = run_population(obj, states, a.budget_env_steps, a, x0, m)
        wall = time.perf_counter() - t0
        curves[m] = c.to_dict()
        vecs[m] = c.best_vec if c.best_vec is not None else x0
        results[m] = dict(final_loss=c.best[-1] if c.best else math.nan, env_steps=c.env_steps[-1] if c.env_steps else 0,
                          wall_s=wall, **info)
        print(f"  {m:8s} best loss {results[m]['final_loss']:.5g} after {results[m]['env_steps']:.3g} env-steps, "
              f"{wall:.1f} s", flush=True)

    # target: the best black-box final loss; env-steps / wall-clock of each method to reach it
    bb = [results[m]["final_loss"] for m in ("cmaes", "bo", "random") if m in results]
    target = min(bb) if bb else None
    for m, c in curves.items():
        s, w = first_reach(c, target) if target is not None else (None, None)
        results[m].update(steps_to_target=s, wall_to_target=w)
    if "adam" in results and target is not None:
        s_adam = results["adam"]["steps_to_target"]
        s_bb = [results[m]["steps_to_target"] for m in ("cmaes", "bo", "random") if m in results]
        s_best_bb = min(x for x in s_bb if x is not None) if any(x is not None for x in s_bb) else None
        results["adam"]["steps_ratio_best_baseline"] = (s_best_bb / s_adam) if s_adam and s_best_bb else None

    # held-out envs (different seeds): every method's best gains in one batched call per batch
    order = [m for m in METHODS if m in vecs]
    for i, h in enumerate(heldout):
        l, terms = obj.population(jnp.asarray(pad([vecs[m] for m in order])), h)
        for j, m in enumerate(order):
            r = results[m].setdefault("heldout", dict(loss=[], terms={}))
            r["loss"].append(float(l[j]))
            for k, v in terms.items():
                r["terms"].setdefault(k, []).append(float(v[j]))
    tdir = out / name
    tdir.mkdir(parents=True, exist_ok=True)
    for m in order:
        r = results[m]
        r["heldout"] = dict(loss=float(np.mean(r["heldout"]["loss"])),
                            terms={k: float(np.mean(v)) for k, v in r["heldout"]["terms"].items()},
                            n_envs=B * len(heldout))
        params = space.constrain(space.unravel(jnp.asarray(vecs[m], jnp.result_type(float))))
        tuning.save_gains(tdir / f"{m}_gains.json", params, meta=dict(task=name, method=m, train_loss=r["final_loss"],
                                                                       heldout_loss=r["heldout"]["loss"]))
        r["gains"] = tuning.io.params_to_json(params)
    plot_curves(name, curves, results.get("default", {}).get("final_loss"), out / f"curves_{name}.png")
    return dict(description=desc, n_params=space.size, n_envs=B, horizon=a.horizon, budget_env_steps=a.budget_env_steps,
                popsize=a.popsize, compile_s=dict(obj.compile_s), target_loss=target, methods=results, curves=curves,
                task_wall_s=time.perf_counter() - t_task)


def plot_curves(name, curves, default_loss, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for m, c in curves.items():
        axes[0].plot(c["env_steps"], c["best"], label=m, marker=".")
        axes[1].plot(c["wall_s"], c["best"], label=m, marker=".")
    for ax, xl in zip(axes, ("simulated env-steps", "wall-clock [s] (compile excluded)")):
        if default_loss is not None:
            ax.axhline(default_loss, color="k", ls="--", lw=1, label="default gains")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # decade labels only
        ax.set_xlabel(xl)
        ax.set_ylabel("best training loss")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"{name}: best-so-far loss")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(res) -> str:
    lines = ["| task | method | final train loss | held-out loss | env-steps used | wall [s] | env-steps to target | "
             "wall to target [s] |", "|---|---|---|---|---|---|---|---|"]
    fmt = lambda x, f: "-" if x is None else format(x, f)  # noqa: E731
    for t, r in res["tasks"].items():
        for m, v in r["methods"].items():
            lines.append(f"| {t} | {m} | {v['final_loss']:.4g} | {v['heldout']['loss']:.4g} | {v['env_steps']:.3g} | "
                         f"{v['wall_s']:.1f} | {fmt(v.get('steps_to_target'), '.3g')} | "
                         f"{fmt(v.get('wall_to_target'), '.1f')} |")
    return "\n".join(lines)


def main(argv=None):
    a = parse(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    import jax

    jax.config.update("jax_compilation_cache_dir", str(out / "jax_cache"))
    t0 = time.perf_counter()
    res = dict(args={k: v for k, v in vars(a).items()}, device=str(jax.devices()[0]),
               platform=jax.default_backend(), tasks={})
    for t in a.tasks:
        res["tasks"][t] = run_task(t, a, out)
        (out / "results.json").write_text(json.dumps(res, indent=1, default=float))
    res["total_wall_s"] = time.perf_counter() - t0
    (out / "results.json").write_text(json.dumps(res, indent=1, default=float))
    tab = table(res)
    (out / "table.md").write_text(tab + "\n")
    print(tab)
    print(f"total {res['total_wall_s']:.1f} s on {res['device']}; results in {out}")
    return res


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
