"""Where do the wipe loss's jumps come from? Lift-offs of the pad, counted on MuJoCo's C engine.

Part 1, for each tuned answer (``--answers run:method ...``, tune_gains.py output folders; run with the policy its file
names: constant gains, a schedule, a residual MLP): on tune_gains'
first ``--n-envs`` test envs (seed 10 000), how often the pad leaves the table after its first contact (the
contact force falls to zero), for how many control steps, and when the first lift-off starts; at each lift-off,
the contact force of the last step in contact and the tool tip's depth there (``tuning.losses.tip_depth``: the
force drops from that value to zero as the tip leaves the plane), and how high the tip gets while off.

Part 2 (``--scan run:method``): the line ``theta_A + h e_i`` through one answer along one element ``i``
(``--element``, unconstrained units, ``--points`` points in ``[-span, span]``) on ``--scan-envs`` envs (seed
``--seed``): per env and point, the force term of the loss and the number of control steps off contact. A jump
of an env's force term between neighbouring points that comes with a change of its off-contact step count is a
lift-off or touch-down moved by a whole control step: a value change that no derivative of the step map sees.

    python experiments/wipe_contact_events.py \\
        --answers experiments/results/cpu/twipe_cpu_long:default experiments/results/cpu/twipe_cpu_long:adam_proj \\
                  experiments/results/cpu/twipe_cpu_long:cmaes \\
        --scan experiments/results/cpu/twipe_cpu_long:adam_proj --out experiments/results/cpu/wipe_contact_events
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def contact_events(force, eps=1e-6):
    """Per env of a (T, B) normal-force record [N]: ``(lift_offs, off_steps, first_lift)`` -- the number of
    contact -> no-contact transitions, the control steps without contact after the first contact, and the step
    of the first lift-off (-1: none)."""
    f = np.asarray(force, float)
    on = f > eps
    made = np.maximum.accumulate(on, axis=0)
    lifts = (~on[1:]) & on[:-1]
    first = np.where(lifts.any(0), np.argmax(lifts, axis=0) + 1, -1)
    return lifts.sum(0), ((~on) & made).sum(0), first


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--answers", nargs="+", required=True, help="run:method (a tune_gains.py folder and a method)")
    p.add_argument("--n-envs", type=int, default=64)
    p.add_argument("--horizon", type=int, default=300)
    p.add_argument("--scan", default=None, help="run:method of the line scan (part 2)")
    p.add_argument("--element", type=int, default=0, help="flat element of the scan (0: x stiffness)")
    p.add_argument("--span", type=float, default=0.05)
    p.add_argument("--points", type=int, default=21)
    p.add_argument("--scan-envs", type=int, default=16)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    import jax
    import jax.numpy as jnp

    from _tune_tasks import controller
    from impedax import tuning
    from impedax.sim import impedance_policy, rollout, tasks
    from impedax.tuning.losses import LossContext, tip_depth

    e = tasks.get("panda_wipe")
    robot = e.load_robot()
    env = e.make_env(robot, backend="mujoco", controller=controller(robot, False))
    space, loss = e.gains_space(), e.loss()
    rec = tuple(sorted(set(loss.records) | {"contact_force", "position", "orientation"}))

    def load_any(spec):  # (policy, params): constant gains, a schedule, a residual MLP
        run, _, method = spec.rpartition(":")
        return tuning.load_policy(Path(run) / "panda_wipe" / f"{method}_params.json")[:2]

    def load(spec):  # constant gains (the scan moves one of them)
        return load_any(spec)[1]

    def simulate(gains, states, policy=impedance_policy):
        _, traj, _ = rollout(env, states, policy, gains, n_steps=a.horizon, record=rec, metrics=False)
        ctx = LossContext.of(env, states)
        terms = loss(traj, ctx)[1]
        return (np.asarray(traj["contact_force"])[:, :, 0], {k: np.asarray(v, float) for k, v in terms.items()},
                np.asarray(tip_depth(traj, ctx))[:, :, 0])  # (T, B) force [N], per-env terms, (T, B) tip depth [m]

    t0 = time.perf_counter()
    out = dict(args=vars(a), answers={})
    test = env.reset(jax.random.PRNGKey(10_000), a.n_envs)
    for spec in a.answers:
        policy, params = load_any(spec)
        force, terms, depth = simulate(params, test, policy)
        lifts, off, first = contact_events(force)
        row = dict(envs_with_lift_off=float(np.mean(lifts > 0)), lift_offs_per_env=float(lifts.mean()),
                   off_contact_steps_per_env=float(off.mean()), first_lift_off_step_median=(
                       float(np.median(first[first >= 0])) if np.any(first >= 0) else None),
                   loss_terms={k: float(v.mean()) for k, v in terms.items()})
        on = force > 1e-6
        last = on[:-1] & ~on[1:]  # the last step in contact before a lift-off
        if last.any():
            pct = lambda x: [float(v) for v in np.percentile(x, [0, 50, 100])]  # noqa: E731
            row.update(force_before_lift_off_N=pct(force[:-1][last]), depth_before_lift_off_m=pct(depth[:-1][last]),
                       height_while_off_m=pct(-depth[~on & np.maximum.accumulate(on, axis=0)]))
            print(f"  before a lift-off: force {row['force_before_lift_off_N'][1]:.2f} N (median) at tip depth "
                  f"{row['depth_before_lift_off_m'][1] * 1e6:.1f} um; off the table up to "
                  f"{row['height_while_off_m'][2] * 1e6:.0f} um", flush=True)
        out["answers"][spec] = row
        print(f"{spec}: lift-off in {row['envs_with_lift_off']:.0%} of envs, {row['lift_offs_per_env']:.2f} per env, "
              f"{row['off_contact_steps_per_env']:.1f} steps off contact, first at step "
              f"{row['first_lift_off_step_median']}", flush=True)

    if a.scan:
        g = load(a.scan)
        x0 = np.asarray(space.ravel(space.unconstrain(g)), float)
        states = env.reset(jax.random.PRNGKey(a.seed), a.scan_envs)
        hs = np.linspace(-a.span, a.span, a.points)
        F, OFF = [], []
        for h in hs:
            x = x0.copy()
            x[a.element] += h
            force, terms, _ = simulate(space.constrain(space.unravel(jnp.asarray(x, jnp.float32))), states)
            F.append(terms["force"])
            OFF.append(contact_events(force)[1])
        F, OFF = np.array(F), np.array(OFF)
        dF, dOff = np.abs(np.diff(F, axis=0)), np.diff(OFF, axis=0) != 0
        big = dF > 10 * np.median(dF[dF > 0]) if np.any(dF > 0) else np.zeros_like(dF, bool)
        out["scan"] = dict(spec=a.scan, element=a.element, h=hs.tolist(), force_term=F.tolist(), off_steps=OFF.tolist(),
                           jumps=int(big.sum()), jumps_with_event_change=int((big & dOff).sum()),
                           event_changes=int(dOff.sum()), envs_with_jumps=int(big.any(0).sum()),
                           largest_jump=float(dF.max()), median_step=float(np.median(dF)))
        s = out["scan"]
        print(f"scan of element {a.element} through {a.scan}: {s['jumps']} jumps of an env's force term (> 10x the "
              f"median step) in {s['envs_with_jumps']} of {a.scan_envs} envs, {s['jumps_with_event_change']} of them "
              f"with a change of the off-contact step count ({s['event_changes']} such changes in all); largest "
              f"{s['largest_jump']:.4f}, median step {s['median_step']:.2e}", flush=True)
    out["wall_s"] = time.perf_counter() - t0
    Path(a.out).mkdir(parents=True, exist_ok=True)
    (Path(a.out) / "wipe_contact_events.json").write_text(json.dumps(out, indent=1))
    print(f"wrote {a.out}")
    return out


if __name__ == "__main__":
    main()
