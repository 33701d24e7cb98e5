"""``impedax tune``: gradient-based tuning of the impedance gains through batched MJX rollouts.

A thin front end over :mod:`impedax.tuning`: the env is built with :func:`impedax.tuning.make_env` (MJX,
``impl="jax"``, a solver reverse mode can pass through), the gains space with
:func:`impedax.tuning.gains_space` (log-scaled, bounded; z stiffness may reach 0 for ``--task wipe``), the
loss with :func:`~impedax.tuning.tracking_loss` (or :func:`~impedax.tuning.wiping_loss`), and the loop is
:func:`impedax.tuning.tune` with the optax optimizer named by ``--optimizer``. Afterwards the tuned and the
initial gains are evaluated on ``--eval-envs`` held-out envs (a different seed) on the MuJoCo C backend
(its default solver settings, not the tuning env's single solver iteration).

Writes ``loss_curve.json`` and ``best_params.json`` (:func:`impedax.tuning.save_gains` format),
``gains.json`` (the same format, with the plain numbers in its ``meta``; for ``--gains``), ``learning_curve.png`` and ``metrics.json``.
"""

from __future__ import annotations

import time

from impedax.cli._common import (UsageError, _device_line, _gpu_present, _out_dir, _say, _save_config, _setup_jax,
                                 _throughput_line, controller_kernel, gains_dict, make_gains, make_setup,
                                 metrics_table, run_rollout, write_json)


def run(args) -> int:
    return run_tune(args)


def _run_method(args, tuning, obj, opt, B, val, out):
    """``--method`` other than 'gradient': :func:`impedax.tuning.run` (fresh envs each iteration, the answer
    chosen on ``val``), returned in the shape of :class:`impedax.tuning.TuneResult` for the outputs below."""
    import jax
    import numpy as np

    m = args.method
    if m == "many":
        meth = tuning.methods.many(8, opt, lr_scales=np.geomspace(0.25, 4.0, 8), projected=args.projected)
    elif m == "smoothed":
        meth = tuning.smoothing.smoothed(opt, pairs=2, sigma=0.3, alpha=args.smooth_alpha, projected=args.projected)
    else:
        meth = tuning.METHODS[m](**({} if m == "bo" else dict(popsize=16)))
    r = tuning.run(meth, tuning.Problem(obj, batch_size=B, key=jax.random.PRNGKey(args.seed + 1)), max_iters=args.iterations,
                   validation=val, val_pad=16 if m != "many" else 8, patience=args.patience, progress=args.progress,
                   out_dir=out)
    hist = [dict(h, loss=h.get("best_val", h["loss"])) for h in r.history]  # validation loss: comparable
    return tuning.TuneResult(params=r.params, theta=obj.space.unravel(r.x), best_loss=r.best_val, history=hist,
                             stopped=r.stopped, compile_s=r.compile_s)


def _contact_advice(args, task):
    """The measured advice for a run that differentiates a contact task over >= 100 steps (None otherwise): the
    event-continuous force loss, over the whole horizon (experiments/README_tuning.md, session 20)."""
    method = getattr(args, "method", "gradient")
    uses_derivatives = method in ("gradient", "many") or (method == "smoothed" and args.smooth_alpha != 0)
    if not (getattr(task, "contacts", False) and uses_derivatives and args.steps >= 100):
        return None
    if not args.continuous_force:
        return ("note: in contact the scored force jumps when the tool lifts off and its derivatives mislead; "
                "differentiating the event-continuous force did best (the wipe, one learner over the full 300 "
                "steps: 0.579 against 0.700 on the scored force, 0.652 through windows of 25; "
                "experiments/README_tuning.md, session 20): try --continuous-force without --truncate")
    if args.truncate is not None:
        return ("note: with --continuous-force the full horizon did better than windows (the wipe: 0.579 against "
                "0.611 through windows of 25; experiments/README_tuning.md, session 20): try without --truncate")
    return None


def run_tune(args) -> int:
    if args.backend == "mujoco":
        raise UsageError("tune differentiates MJX rollouts: use --backend mjx (or auto); MuJoCo's C engine is "
                         "not differentiable")
    if args.eval_envs < 0:
        raise UsageError(f"--eval-envs must be >= 0, got {args.eval_envs}")
    if args.parallel and not args.truncate:
        raise UsageError("--parallel needs --truncate K (the window length in steps)")
    if args.parallel and args.steps % args.truncate:
        raise UsageError(f"--parallel: --truncate {args.truncate} must divide --steps {args.steps}")
    if args.projected and getattr(args, "method", "gradient") not in ("gradient", "many", "smoothed"):
        raise UsageError(f"--projected is for the gradient methods (gradient, many, smoothed), not {args.method!r}")
    if args.smooth_alpha != "auto" and not 0.0 <= args.smooth_alpha <= 1.0:
        raise UsageError(f"--smooth-alpha must be in [0, 1], got {args.smooth_alpha}")
    _setup_jax(args)
    out = _out_dir(args)
    t_start = time.perf_counter()
    import jax
    import optax

    from impedax import plotting, sim

    try:
        from impedax import tuning
    except ImportError as e:
        raise RuntimeError(f"impedax.tuning is not available in this installation: {e}") from e

    gpu = _gpu_present()
    B = args.envs or (256 if gpu else 4)
    if not gpu and B * args.steps * args.iterations > 20_000:
        _say(f"note: MJX on a CPU runs tens of env-steps/s forward and slower in reverse: {B} envs x "
             f"{args.steps} steps x {args.iterations} iterations will take long; try --envs 2 --steps 50 "
             f"--iterations 5 here, or run on a GPU")
    gains0 = make_gains(args)
    robot, task, cfg, rnd = make_setup(args)
    if args.continuous_force and not ("force" in task.loss().weights and getattr(task, "contacts", False)):
        raise UsageError(f"--continuous-force is for a contact task with a force term (wipe), not {args.task!r}")
    kernel = controller_kernel(args, cfg)  # forward rollouts run it (search, validation); derivatives: impedax.step's
    try:
        env = tuning.make_env(robot, task=task, controller=cfg, randomization=rnd, dynamics_grad=args.dynamics_grad,
                              controller_kernel=kernel)
    except ValueError as e:
        raise UsageError(f"--dynamics-grad {args.dynamics_grad}: {e}") from None
    zero_axes = (2,) if args.task == "wipe" else ()
    space, policy = tuning.policy_space(args.params, tuning.gains_space(initial=gains0, zero_stiffness_axes=zero_axes),
                                        duration=args.steps * env.control_dt, n_knots=args.knots,
                                        key=jax.random.PRNGKey(args.seed))
    n_params = int(space.ravel(space.init()).size)  # the tuned ones (a schedule's knot times are fixed)
    loss = task.loss()  # the task's own tuning loss
    if args.continuous_force:
        loss = tuning.with_continuous_force(loss)  # the plane: the bound task's (LossContext.of)
    obj = tuning.Objective(env, space, loss, n_steps=args.steps, policy=policy, truncate=args.truncate,
                           checkpoint=args.checkpoint, parallel=args.parallel)
    opt = {"adam": optax.adam, "sgd": optax.sgd, "adamw": optax.adamw}[args.optimizer](args.lr)
    _say(f"impedax tune: {robot.name}, task {args.task}, {args.params} ({n_params} parameters), "
         f"{B} envs x {args.steps} steps per iteration, "
         f"{args.iterations} iterations of {args.optimizer}(lr={args.lr}), randomization {args.randomize}, "
         f"on {_device_line()}")
    advice = _contact_advice(args, task)
    if advice:
        _say(advice)
    states = env.reset(jax.random.PRNGKey(args.seed), B)
    if getattr(args, "method", "gradient") == "gradient":
        res = tuning.tune(obj, states, opt, n_iters=args.iterations, patience=args.patience, progress=args.progress,
                          out_dir=out, projected=args.projected)
    else:
        res = _run_method(args, tuning, obj, opt, B, env.reset(jax.random.PRNGKey(args.seed + 500), B), out)
    hist = res.history
    if not hist:
        raise RuntimeError(f"tuning stopped before the first iteration ({res.stopped})")
    best = res.params
    tuning.save_gains(out / "gains.json", best, meta=dict(gains=gains_dict(best), best_loss=res.best_loss,
                                                          robot=robot.name, task=args.task, params=args.params))
    plotting.plot_learning_curve(hist, x="env_steps", keys=["loss"], path=out / "learning_curve.png",
                                 title=f"Tuning {robot.name} ({args.task}): {B} envs x {args.steps} steps")
    _say(f"\nloss {hist[0]['loss']:.5g} -> best {res.best_loss:.5g} after {len(hist)} iterations "
         f"({res.stopped}); {hist[-1]['env_steps']:,} simulated env-steps, {hist[-1]['wall_s']:.1f} s "
         f"(+ compile {res.compile_s:.1f} s)")
    _say(f"tuned gains: {gains_dict(best)}")

    evaluation = None
    if args.eval_envs:
        from impedax.sim import Env

        env_c = Env(robot, cfg, task=task, backend="mujoco", randomization=rnd)
        st = env_c.reset(jax.random.PRNGKey(args.seed + 1000), args.eval_envs)  # envs the tuning never saw
        evaluation = {}
        for name, g, pol in (("initial", gains0, sim.impedance_policy), ("tuned", best, policy)):
            _, _, per_env, timing = run_rollout(env_c, st, pol, g, args.eval_steps, (), args.progress,
                                                f"held-out {name}")
            evaluation[name] = dict(gains=gains_dict(g), summary=sim.summarize(per_env), per_env=per_env,
                                    timing=timing)
            _say(f"\n[{name} gains, {args.eval_envs} held-out envs x {args.eval_steps} steps, MuJoCo C]")
            _say(metrics_table(evaluation[name]["summary"], args.task))
            _say(_throughput_line(timing, args.eval_envs))
    write_json(out / "metrics.json", dict(command="tune", robot=robot.name, task=args.task, params=args.params,
                                          n_parameters=n_params, n_envs=B,
                                          n_steps=args.steps, iterations=len(hist), stopped=res.stopped,
                                          initial_loss=hist[0]["loss"], best_loss=res.best_loss,
                                          compile_s=res.compile_s, device=_device_line(),
                                          initial_gains=gains_dict(gains0), tuned_gains=gains_dict(best),
                                          held_out=evaluation, eval_steps=args.eval_steps, wall_s=time.perf_counter() - t_start))
    _save_config(args, out)
    _say(f"\nwrote {out}/gains.json (use with --gains), best_params.json, loss_curve.json, learning_curve.png, "
         f"metrics.json")
    return 1 if res.stopped == "non_finite" else 0
