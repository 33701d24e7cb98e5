"""Closed loop: physics alone vs physics + impedax, same model, batch and physics settings, in one run.

MJX (``--mjx``, batches ``--batches``; default device, a GPU where present):

- ``physics``: a jitted ``lax.scan`` over control periods of ``vmap(mjx.step)`` with gravity compensation
  torques ``ctrl = qfrc_bias`` (the arm holds itself up, as under the controller: an arm falling onto its
  joint limits would make the solver work harder and be no fair baseline);
- ``physics+modelparams``: the same, with the per-env model fields (masses, inertias, damping, friction)
  swapped into the model in every env step, as ``impedax.sim`` does to support randomization;
- ``impedax``: ``impedax.sim.rollout`` (Hold task, default gains, no recording, no metrics): MJX physics,
  MJX measurements (site pose, Jacobian, mass matrix, bias), the policy and ``impedax.step`` fused in one
  scan; ``impedax+metrics``: the same with the on-the-fly metrics of ``evaluate``; ``impedax-damped``: the
  simulation's default controller settings but the damped nullspace projector instead of the exact one (SVD);
  ``impedax-fused``: ``impedax`` with the control step as one Pallas kernel for all envs
  (``Env(controller_kernel="fused")``, :mod:`impedax.fused`; GPU only in meaning, not a default row).

Ratios are env-steps/s of each row over ``physics`` (goal for impedax: >= 0.95). An env-step is one
control period (``physics_substeps`` physics steps; 1 for the embedded models at 1 kHz).

MuJoCo C (``--c``, batches ``--c-batches``, CPU): ``physics`` (``mj_step1``, ``ctrl = qfrc_bias``,
``mj_step2`` per env), ``physics+gather`` (the same with the C backend's per-env gathering of the raw
kinematics, ``CBackend.sense``, but no controller call: the per-env Python cost) vs ``impedax``
(``impedax.sim.rollout`` on the C backend's per-env MjData loop, ``gather="block"``: one copy per env of the span of MuJoCo's buffer
that holds qpos, qvel and the frames, the Jacobians formed in the jitted call), ``impedax-fields`` (the same
with ``CBackend(gather="fields")``: one copy per field and ``mj_jacSite``; both: per env ``mj_step1``, ``mj_fullM``
only where the control function reads the mass matrix, then one jitted batched measurement + controller call
per control step), ``impedax-state`` (``CBackend(gather="state")``: no per-env Python; the batch stepped by
``mujoco.rollout``'s thread pool, one call per control period, the measurement from qpos/qvel by
``impedax.tree`` in JAX), ``impedax-state-barrier`` (the same with the tree's intermediate values held by
``jax.lax.optimization_barrier`` as before session 11, which XLA's CPU pipeline drops before fusion: the tree's
chains recomputed in every consumer kernel; :func:`impedax.linalg.materialize` side by side),
``physics-threads`` (the physics alone on those threads, constant gravity torques; ``ratio_vs_physics_threads``
is each row over it), and ``impedax-packed``: an independent loop with the controller as one AOT-compiled batched
executable over packed arrays (``impedax.realtime``'s layouts; a cross-check of the same closed loop, see
``_packed_c_loop``).

    python experiments/bench_closed_loop.py --out results/                      # MJX if a GPU is there, and C
    python experiments/bench_closed_loop.py --mjx --batches 4096,32768 --out $OUT  # GPU
    python experiments/bench_closed_loop.py --quick --out /tmp/cl
"""

from __future__ import annotations

import time

import _bench_common as bc

GOAL_RATIO = 0.95
GOAL_ENV_STEPS_32768 = 10e6


def _env(robot_name: str, backend: str, iterations: int, ls_iterations: int, no_limits: bool, nullspace=None,
         controller_kernel: str = "xla"):
    import mujoco

    import impedax.robots as robots
    import impedax.sim as sim

    robot = robots.load(robot_name)
    env = sim.Env(robot, backend=backend, contacts=False, solver_iterations=iterations, ls_iterations=ls_iterations,
                  controller_kernel=controller_kernel)
    if nullspace is not None:  # the simulation's own default config with another projector
        env = sim.Env(robot, controller=env.config.replace(nullspace=nullspace), backend=backend,
                      contacts=False, solver_iterations=iterations, ls_iterations=ls_iterations)
    if no_limits:  # before the MJX model is built: both sides see the same settings
        env.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_LIMIT)
    return env


def physics_step(env, with_mp: bool = False):
    """One env's control period of the physics alone (the baseline ``physics`` row): ``(dx, mp) -> dx`` with
    ``ctrl = qfrc_bias`` (gravity compensation through the motors), ``physics_substeps`` ``mjx.step`` s, the
    per-env model fields of ``mp`` (masses, inertias, damping, friction) when ``with_mp``."""
    import jax.numpy as jnp

    from impedax.sim.env import Env

    mjx, mx, arm = Env._mjx_module(), env.mjx_model, env.arms[0]
    act, dofs, sub = jnp.asarray(arm.actuator_ids), jnp.asarray(arm.dof_adr), env.physics_substeps

    def env_step(dx, mp):
        m = mx.replace(body_mass=mp.body_mass, body_ipos=mp.body_ipos, body_inertia=mp.body_inertia,
                       dof_damping=mp.dof_damping, dof_frictionloss=mp.dof_frictionloss) if with_mp else mx
        dx = dx.replace(ctrl=dx.ctrl.at[act].set(dx.qfrc_bias[dofs]))
        for _ in range(sub):
            dx = mjx.step(m, dx)
        return dx
    return env_step


def _timed_call(fn, repeat: int):
    """(compile+first-run seconds, best of ``repeat`` later runs in seconds)."""
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return first, best


def mjx_rows(a, info):
    import jax

    import impedax.sim as sim

    env = _env(a.robot, "mjx", a.iterations, a.ls_iterations, a.no_limits)
    rows = []

    def physics_fn(n_steps, with_mp):
        env_step = physics_step(env, with_mp)

        def run(dx, mp):
            def body(dx, _):
                return jax.vmap(env_step)(dx, mp), None
            return jax.lax.scan(body, dx, None, length=n_steps)[0]
        return jax.jit(run)

    for B in a.batch_list:
        n_steps = a.steps
        state = env.reset(jax.random.PRNGKey(0), B)
        variants = {
            "physics": lambda f=physics_fn(n_steps, False): f(state.physics, state.model),
            "physics+modelparams": lambda f=physics_fn(n_steps, True): f(state.physics, state.model),
            "impedax": lambda: sim.rollout(env, state, n_steps=n_steps, record=(), metrics=False)[0],
        }
        variants["impedax+metrics"] = lambda: sim.rollout(env, state, n_steps=n_steps, record=(), metrics=True)[2]
        if "impedax-damped" in a.variant_list:
            env_d = _env(a.robot, "mjx", a.iterations, a.ls_iterations, a.no_limits, nullspace="damped")
            state_d = env_d.reset(jax.random.PRNGKey(0), B)
            variants["impedax-damped"] = lambda: sim.rollout(env_d, state_d, n_steps=n_steps, record=(),
                                                             metrics=False)[0]
        if "impedax-fused" in a.variant_list:  # the control step as one Pallas kernel (impedax.fused)
            env_f = _env(a.robot, "mjx", a.iterations, a.ls_iterations, a.no_limits, controller_kernel="fused")
            state_f = env_f.reset(jax.random.PRNGKey(0), B)
            variants["impedax-fused"] = lambda: sim.rollout(env_f, state_f, n_steps=n_steps, record=(),
                                                            metrics=False)[0]
        res = {}
        for name, fn in variants.items():
            if name not in a.variant_list:
                continue
            first, best = _timed_call(fn, a.repeat)
            res[name] = dict(compile_and_first_s=first, wall_s=best, env_steps_per_s=B * n_steps / best)
        if "impedax" in res and "impedax-fused" in res:  # the same closed loop: the final joint positions agree
            import numpy as np

            qx, qf = (np.asarray(variants[v]().physics.qpos) for v in ("impedax", "impedax-fused"))
            res["impedax-fused"]["max_abs_qpos_vs_impedax"] = float(np.max(np.abs(qf - qx)))
            res["impedax-fused"]["finite"] = bool(np.all(np.isfinite(qf)))
        base = res["physics"]["env_steps_per_s"]
        for name, r in res.items():
            row = dict(backend="mjx", variant=name, batch=B, steps=n_steps, **r,
                       ratio_vs_physics=r["env_steps_per_s"] / base)
            if name.startswith("impedax"):
                row["goal_ratio>=0.95"] = "yes" if row["ratio_vs_physics"] >= GOAL_RATIO else "no"
                if B == 32768:
                    row["goal_10M@32768"] = "yes" if row["env_steps_per_s"] >= GOAL_ENV_STEPS_32768 else "no"
            rows.append(row)
            print(bc.table([row], list(row)), flush=True)
            _partial(a, info, rows)
    return rows


def _partial(a, info, rows):
    """Write what exists so far (a time limit that kills the run leaves these rows)."""
    bc.write_json(a.out, "closed_loop_partial", dict(machine=info, robot=a.robot, rows=rows, partial=True),
                  quiet=True)


def c_rows(a):
    import jax
    import mujoco
    import numpy as np

    import impedax.sim as sim
    from impedax import tree as tree_mod
    from impedax.sim.c_backend import CBackend
    from impedax.sim.c_threads import StateBatch, default_threads

    env = _env(a.robot, "mujoco", a.iterations, a.ls_iterations, a.no_limits)
    env.engine = CBackend(env.layout, gather="block")  # "impedax": the per-env MjData loop at every batch size
    m = env.model
    arm = env.arms[0]
    act, dofs, sub = np.asarray(arm.actuator_ids), np.asarray(arm.dof_adr), env.physics_substeps
    rows = []
    for B in a.c_batch_list:
        n_steps = a.c_steps
        state = env.reset(jax.random.PRNGKey(0), B)
        datas = [mujoco.MjData(m) for _ in range(B)]

        def physics():
            for b, d in enumerate(datas):
                d.qpos[:], d.qvel[:] = state.physics.qpos[b], 0.0
                d.qacc_warmstart[:] = 0.0
            for _ in range(n_steps):
                for d in datas:
                    mujoco.mj_step1(m, d)
                    d.ctrl[act] = d.qfrc_bias[dofs]
                    mujoco.mj_step2(m, d)
                    for _ in range(sub - 1):
                        mujoco.mj_step(m, d)
            return None

        engine = env.engine
        gathered = engine.batch(B, state.model)

        def physics_gather():  # the C backend's own per-env gathering (sense), no controller call
            gathered.load(state.physics)
            for _ in range(n_steps):
                engine.sense(gathered, mass=False)
                for mb, d, *_ in gathered.envs:
                    d.ctrl[act] = d.qfrc_bias[dofs]
                    mujoco.mj_step2(mb, d)
                    for _ in range(sub - 1):
                        mujoco.mj_step(mb, d)

        env_fields = _env(a.robot, "mujoco", a.iterations, a.ls_iterations, a.no_limits)
        env_fields.engine = CBackend(env_fields.layout, gather="fields")
        env_state = _env(a.robot, "mujoco", a.iterations, a.ls_iterations, a.no_limits)
        env_state.engine = CBackend(env_state.layout, gather="state")  # at every batch size (the default: >= 128)
        steps = StateBatch(m, B, state.model, sub, default_threads(B))

        def physics_threads():  # the physics alone on mujoco.rollout's threads (the state gather's stepping)
            steps.load(state.physics)
            d0 = mujoco.MjData(m)
            d0.qpos[:] = state.physics.qpos[0]
            mujoco.mj_forward(m, d0)
            steps.set_control(act, np.broadcast_to(d0.qfrc_bias[dofs], (B, len(dofs))))  # gravity torques, held
            for _ in range(n_steps):
                steps.step()

        env_barrier = _env(a.robot, "mujoco", a.iterations, a.ls_iterations, a.no_limits)
        env_barrier.engine = CBackend(env_barrier.layout, gather="state")

        def state_barrier():  # the tree's values held by optimization_barrier (traced on the first call)
            keep = tree_mod._keep
            tree_mod._keep = _barrier
            try:
                return sim.rollout(env_barrier, state, n_steps=n_steps, record=(), metrics=False)[0].time
            finally:
                tree_mod._keep = keep

        variants = {"physics": physics, "physics-threads": physics_threads, "physics+gather": physics_gather,
                    "impedax-state": lambda: sim.rollout(env_state, state, n_steps=n_steps, record=(),
                                                         metrics=False)[0].time,
                    "impedax-state-barrier": state_barrier,
                    "impedax": lambda: sim.rollout(env, state, n_steps=n_steps, record=(), metrics=False)[0].time,
                    "impedax-fields": lambda: sim.rollout(env_fields, state, n_steps=n_steps, record=(),
                                                          metrics=False)[0].time,
                    "impedax-packed": _packed_c_loop(env, state, datas, n_steps)}
        res = _round_robin(variants, a.repeat)
        for r in res.values():
            r["env_steps_per_s"] = B * n_steps / r["wall_s"]
        # the packed loop is the same closed loop: same final joint positions as impedax.sim's C backend
        fin = sim.rollout(env, state, n_steps=n_steps, record=(), metrics=False)[0]
        variants["impedax-packed"]()
        res["impedax-packed"]["max_abs_qpos_diff_vs_impedax"] = float(np.max(np.abs(
            np.asarray(fin.physics.qpos) - np.stack([d.qpos for d in datas]))))
        base, threaded = res["physics"]["env_steps_per_s"], res["physics-threads"]["env_steps_per_s"]
        rounds = {name: np.array(r.pop("rounds_s")) for name, r in res.items()}
        for name, r in res.items():
            row = dict(backend="mujoco-c", variant=name, batch=B, steps=n_steps, **r,
                       ratio_vs_physics=r["env_steps_per_s"] / base,
                       ratio_vs_physics_round_median=float(np.median(rounds["physics"] / rounds[name])),
                       ratio_vs_physics_threads=r["env_steps_per_s"] / threaded)
            rows.append(row)
            print(bc.table([row], list(row)), flush=True)
    return rows


def _round_robin(variants: dict, repeat: int) -> dict:
    """Each variant's compile + first call, then ``repeat`` rounds that time every variant once, in turn (a
    burst of load on a shared machine then hits all variants of a round, not one variant's block of runs):
    ``{name: {compile_and_first_s, wall_s (best), rounds_s (every round's seconds)}}``."""
    import jax

    res = {}
    for name, fn in variants.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        res[name] = dict(compile_and_first_s=time.perf_counter() - t0, rounds_s=[])
    for _ in range(repeat):
        for name, fn in variants.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            res[name]["rounds_s"].append(time.perf_counter() - t0)
    for r in res.values():
        r["wall_s"] = min(r["rounds_s"])
    return res


def _barrier(*xs):
    """``jax.lax.optimization_barrier`` as ``impedax.tree._keep`` (before session 11)."""
    import jax

    out = jax.lax.optimization_barrier(xs)
    return out[0] if len(xs) == 1 else out


def _packed_c_loop(env, state, datas, n_steps):
    """The C closed loop with the controller as one AOT-compiled, batched executable over packed arrays.

    An independent implementation of the closed loop (its final joint positions are compared with
    ``impedax.sim``'s): per env ``mj_step1``, the measurement written straight into one (B, M) float array (``mj_jacSite``, ``qfrc_bias``; no mass matrix
    unless ``nullspace="dynamic"``), one controller call for the batch (the layouts of ``impedax.realtime``),
    ``ctrl = tau``, ``mj_step2``. The command holds the home pose with the default gains (the Hold task).
    """
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    import impedax as ix
    from impedax.realtime import command_layout, measurement_layout, state_layout

    m, cfg, arm = env.model, env.config, env.arms[0]
    n, B = cfg.n_joints, len(datas)
    sl, ml, cl = state_layout(n), measurement_layout(cfg), command_layout(n)
    dtype = np.dtype(jnp.result_type(float))
    cmd = ix.Command.create(env.home.position[0], env.home.orientation[0], env.home.q[0],
                            stiffness=(500.0,) * 3 + (50.0,) * 3, nullspace_stiffness=10.0, dtype=dtype)
    cmd_vec = jax.device_put(cl.pack(cmd, dtype))

    def one(carry, mv, cv):
        tau, s, _ = ix.step(cfg, sl.unpack(carry[n:]), ml.unpack(mv), cl.unpack(cv))
        return jnp.concatenate([tau, sl.pack_traced(s)])

    spec = lambda *shape: jax.ShapeDtypeStruct(shape, dtype)  # noqa: E731
    step = jax.jit(jax.vmap(one, in_axes=(0, 0, None))).lower(spec(B, n + sl.size), spec(B, ml.size),
                                                                spec(cl.size)).compile()
    # the controller starts where impedax.sim's reset put it (holding each env's initial pose)
    cs = jax.tree_util.tree_map(np.asarray, state.controller)
    carry0 = np.stack([np.concatenate([np.zeros(n, dtype), sl.pack(jax.tree_util.tree_map(lambda x: x[b, 0], cs),
                                                                   dtype)]) for b in range(B)])
    off = ml.offsets()
    site, base, sbody = int(arm.site_id), int(arm.base_body_id), int(m.site_bodyid[arm.site_id])
    qadr, dadr, act = np.asarray(arm.qpos_adr), np.asarray(arm.dof_adr), np.asarray(arm.actuator_ids)
    mbuf = np.zeros((B, ml.size), dtype)
    jacp, jacr, full = np.zeros((3, m.nv)), np.zeros((3, m.nv)), np.zeros((m.nv, m.nv))
    qa, qb, qc = np.zeros(4), np.zeros(4), np.zeros(4)

    def run():
        carry = jax.device_put(carry0)
        for b, d in enumerate(datas):
            d.qpos[:], d.qvel[:], d.qacc_warmstart[:] = state.physics.qpos[b], 0.0, 0.0
        for _ in range(n_steps):
            for b, d in enumerate(datas):
                mujoco.mj_step1(m, d)
                row = mbuf[b]
                rot = d.xmat[base].reshape(3, 3)
                mujoco.mj_jacSite(m, d, jacp, jacr, site)
                row[off["q"]] = d.qpos[qadr]
                row[off["dq"]] = d.qvel[dadr]
                row[off["position"]] = rot.T @ (d.site_xpos[site] - d.xpos[base])
                mujoco.mju_mulQuat(qa, d.xquat[sbody], m.site_quat[site])
                mujoco.mju_negQuat(qb, d.xquat[base])
                mujoco.mju_mulQuat(qc, qb, qa)
                row[off["orientation"]] = qc
                row[off["jacobian"]] = np.concatenate([rot.T @ jacp[:, dadr], rot.T @ jacr[:, dadr]]).ravel()
                if "mass_matrix" in off:
                    mujoco.mj_fullM(m, d, full)
                    row[off["mass_matrix"]] = full[np.ix_(dadr, dadr)].ravel()
                if "bias" in off:
                    row[off["bias"]] = d.qfrc_bias[dadr]
            carry = step(carry, mbuf, cmd_vec)
            tau = np.asarray(carry)[:, :n]
            for b, d in enumerate(datas):
                d.ctrl[act] = tau[b]
                mujoco.mj_step2(m, d)
                for _ in range(env.physics_substeps - 1):
                    mujoco.mj_step(m, d)
        return carry

    return run


def main():
    p = bc.parser(__doc__.split("\n")[0], "results/closed_loop")
    p.add_argument("--robot", default="panda", choices=("panda", "iiwa14"))
    p.add_argument("--mjx", action="store_true", help="run the MJX comparison (default: when a GPU is present)")
    p.add_argument("--c", action="store_true", help="run the MuJoCo C comparison (default: when no GPU)")
    p.add_argument("--batches", default=None, help="MJX batches (default 1024,4096,16384,32768,65536)")
    p.add_argument("--steps", type=int, default=None, help="MJX control steps per rollout (default 200)")
    p.add_argument("--c-batches", default=None, help="C batches (default 1,4,16,64,256)")
    p.add_argument("--c-steps", type=int, default=None, help="C control steps per rollout (default 200)")
    p.add_argument("--iterations", type=int, default=4, help="constraint solver iterations (default 4)")
    p.add_argument("--ls-iterations", type=int, default=8, help="line-search iterations (default 8)")
    p.add_argument("--no-limits", action="store_true", help="also disable joint-limit constraints (both sides)")
    p.add_argument("--variants", default=None,
                   help="MJX rows (default physics,physics+modelparams,impedax,impedax+metrics,impedax-damped; "
                        "also impedax-fused; "
                        "--quick: physics,physics+modelparams,impedax)")
    p.add_argument("--repeat", type=int, default=None, help="timed runs after the first (best is kept)")
    a = p.parse_args()
    info = bc.machine_info()
    gpu = info["backend"] == "gpu"
    run_mjx = a.mjx or (not a.c and gpu)
    run_c = a.c or not gpu
    if a.quick:
        a.batch_list = [int(x) for x in (a.batches or ("1024" if gpu else "2")).split(",")]
        a.steps = a.steps or (50 if gpu else 2)
        a.c_batch_list = [int(x) for x in (a.c_batches or "1,16").split(",")]
        a.c_steps = a.c_steps or 50
        a.repeat = a.repeat or 1
        run_mjx = run_mjx or a.mjx
    else:
        a.batch_list = [int(x) for x in (a.batches or "1024,4096,16384,32768,65536").split(",")]
        a.steps = a.steps or 200
        a.c_batch_list = [int(x) for x in (a.c_batches or "1,4,16,64,256").split(",")]
        a.c_steps = a.c_steps or 200
        a.repeat = a.repeat or 3
    a.variant_list = (a.variants or ("physics,physics+modelparams,impedax" if a.quick else
                                     "physics,physics+modelparams,impedax,impedax+metrics,impedax-damped")).split(",")
    if "physics" not in a.variant_list:
        a.variant_list.insert(0, "physics")  # the baseline of every ratio
    rows = []
    if run_mjx:
        rows += mjx_rows(a, info)
    if run_c:
        rows += c_rows(a)
    title = (f"closed loop, {a.robot}, free space (contacts off), solver {a.iterations}/{a.ls_iterations} iterations"
             f"{', no joint limits' if a.no_limits else ''}; {info['device_kind']} ({info['backend']}), jax {info['jax']}")
    print(bc.table(rows, ["backend", "variant", "batch", "steps", "compile_and_first_s", "wall_s", "env_steps_per_s",
                          "ratio_vs_physics", "goal_ratio>=0.95", "goal_10M@32768", "max_abs_qpos_diff_vs_impedax"], title))
    bc.write_json(a.out, "closed_loop", dict(machine=info, robot=a.robot, iterations=a.iterations,
                                             ls_iterations=a.ls_iterations, no_limits=a.no_limits, rows=rows))


if __name__ == "__main__":
    main()
