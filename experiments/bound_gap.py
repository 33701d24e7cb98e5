"""Is a gradient method's shortfall the bounds? Re-score tuned gains on the C engine with the elements near a bound
snapped onto it.

The 14-gain tracking optimum found by CMA-ES lies on the corner of the gains box (every stiffness at its upper
bound, every damping factor at its lower one). The gains spaces map the unconstrained parameters through a
sigmoid, which reaches a bound only as theta -> +-inf, so a gradient method approaches such an optimum only
asymptotically. This script scores, on MuJoCo's C engine (CPU) with the test envs of ``tune_gains.py`` (seeds
10 000 + i, ``--chunks`` x ``--n-envs``), each ``<method>_params.json`` of a ``tune_gains.py`` run and the
gradient method's answer with every tuned element whose sigmoid coordinate ``u`` is within ``--snap`` of 0 or 1
moved onto that bound. If the snapped answer matches the best black-box one, the gap was the bounds (which
``methods.gradient(projected=True)`` reaches in finite steps), not the gradient's direction.

    python experiments/bound_gap.py --run experiments/results/gpu/2026-12-16-s5/w14_track \\
        --out experiments/results/cpu/bound_gap
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _tune_tasks import controller  # noqa: E402


def run_parser(doc: str, chunks: int, out: str) -> argparse.ArgumentParser:
    """The arguments of the scripts that re-score a tune_gains.py run on the C engine."""
    p = argparse.ArgumentParser(description=doc.split("\n")[0])
    p.add_argument("--run", required=True, help="a tune_gains.py output folder (results.json, <task>/*_params.json)")
    p.add_argument("--task", default=None, help="task of the run (default: its only one)")
    p.add_argument("--n-envs", type=int, default=128)
    p.add_argument("--chunks", type=int, default=chunks, help="test chunks of --n-envs (seeds 10000 + i)")
    p.add_argument("--horizon", type=int, default=300)
    p.add_argument("--continuous-force", action="store_true",
                   help="score the event-continuous force surrogate (tuning.with_continuous_force), not the task's loss")
    p.add_argument("--out", default=out)
    return p


def open_run(a):
    """``(run folder, results.json, task, space, score)`` of the parsed :func:`run_parser` arguments ``a``."""
    run = Path(a.run)
    res = json.loads((run / "results.json").read_text())
    task = a.task or next(iter(res["tasks"]))
    return (run, res, task) + c_engine_scorer(task, a.n_envs, a.chunks, a.horizon, continuous_force=a.continuous_force)


def parse(argv=None):
    p = run_parser(__doc__, 2, "out/bound_gap")
    p.add_argument("--gradient", default="adam", help="the gradient method whose answer is snapped")
    p.add_argument("--snap", type=float, default=0.05, help="snap elements with u < snap or u > 1 - snap")
    return p.parse_args(argv)


def snapped(space, theta_vec, snap):
    """(flat vector with near-bound sigmoid elements moved onto the bound, indices moved)."""
    import jax

    from impedax.tuning.params import EDGE, _logit

    u = np.asarray(jax.nn.sigmoid(np.asarray(theta_vec, float)))
    mask = space.box_mask()
    lo, hi = (u < snap) & mask, (u > 1 - snap) & mask
    v = np.array(theta_vec, float)
    edge = float(_logit(EDGE))  # the Space's closest approach to a bound (1e-6 of the range)
    v[lo], v[hi] = edge, -edge
    return v, np.flatnonzero(lo | hi).tolist()


def c_engine_scorer(task: str, n_envs: int, chunks: int, horizon: int, continuous_force: bool = False,
                    seed0: int = 10_000):
    """``(space, score)`` for ``task``: its 14-gain space (tune_gains' base space, without building an MJX env) and
    ``score(gains) -> float``, the mean tuning loss on MuJoCo's C engine over ``chunks`` x ``n_envs`` randomized
    envs (keys ``seed0 + i``; the default 10 000 gives tune_gains' test envs), ``horizon`` control steps;
    ``score.per_env(gains, policy=None)``: the ``(chunks * n_envs,)`` losses it averages, in a fixed env order
    (paired comparisons), for any policy (default: the impedance law with ``gains``). ``continuous_force``: the loss with its force term swapped for the event-continuous one
    (:func:`impedax.tuning.with_continuous_force`, the task's default fade), the surrogate that ``tune_gains.py
    --continuous-force`` differentiates."""
    import jax

    from impedax import tuning
    from impedax.sim import rollout, tasks
    from impedax.tuning.losses import LossContext

    e = tasks.get(task)
    robot = e.load_robot()
    env = e.make_env(robot, backend="mujoco", controller=controller(robot, False))
    loss, space = e.loss(), e.gains_space()
    if continuous_force:
        loss = tuning.with_continuous_force(loss)
    states = [env.reset(jax.random.PRNGKey(seed0 + i), n_envs) for i in range(chunks)]

    def per_env(gains, policy=None):
        out = []
        for st in states:
            kw = {} if policy is None else dict(policy=policy)
            _, traj, _ = rollout(env, st, params=gains, n_steps=horizon, record=loss.records, metrics=False, **kw)
            out.append(np.asarray(loss.per_env(traj, LossContext.of(env, st))[0], float).reshape(-1))
        return np.concatenate(out)

    def score(gains):
        return float(np.mean(per_env(gains)))

    score.loss, score.per_env = loss, per_env  # what it scores (the task's loss, or its surrogate)
    return space, score


def main(argv=None):
    a = parse(argv)
    import jax.numpy as jnp

    from impedax import tuning

    run, res, task, space, score = open_run(a)

    rows, t0 = {}, time.perf_counter()
    for f in sorted((run / task).glob("*_params.json")):
        m = f.name[: -len("_params.json")]
        _, g, _ = tuning.load_policy(f)
        rows[m] = dict(c_engine_loss=score(g), gpu_test_loss=res["tasks"][task]["methods"].get(m, {}).get("test_loss"))
        print(f"  {m:12s} C engine {rows[m]['c_engine_loss']:.4f}  (tune_gains test {rows[m]['gpu_test_loss']})", flush=True)
    _, g, _ = tuning.load_policy(run / task / f"{a.gradient}_params.json")
    v, moved = snapped(space, space.ravel(space.unconstrain(g)), a.snap)
    gs = space.constrain(space.unravel(jnp.asarray(v)))
    key = f"{a.gradient}, snapped to the bounds"
    rows[key] = dict(c_engine_loss=score(gs), moved_elements=moved)
    print(f"  {key}: C engine {rows[key]['c_engine_loss']:.4f} ({len(moved)} of {space.size} elements moved)", flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    doc = dict(args=vars(a), task=task, n_test_envs=a.n_envs * a.chunks, rows=rows, wall_s=time.perf_counter() - t0)
    (out / "bound_gap.json").write_text(json.dumps(doc, indent=1))
    print(f"wrote {out / 'bound_gap.json'}")
    return doc


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
