"""Where gradients win and where not: gradient-based tuning through MJX rollouts vs black-box search.

Every method runs behind the one driver of ``impedax.tuning`` (:func:`impedax.tuning.run`: budget in
env-steps, time limit, validation every ``--val-every`` iterations, per-iteration env-steps and wall-clock) on the same task,
parameterisation and horizon, and is scored on ONE common test set (``--test-envs`` randomized envs from a
fixed seed, never used for training or selection); the answer of each method is its best on a validation
batch (``--val-envs``, another fixed seed).

Methods (``--methods``):

- ``default``: the start (no tuning), the floor: the hand-set gains, or those of ``--init FILE`` (a warm
  start, e.g. a gain schedule refined from the best constant gains of an earlier run);
- ``adam``: stochastic gradients: each iteration draws ``--grad-envs`` fresh randomized envs (new key) and
  takes an optax Adam step with a cosine learning-rate schedule (``--lr`` down to ``--lr / 10``); one
  iteration costs grad-envs x T env-steps (the backward pass costs wall-clock, not env-steps);
- ``adam_proj``: ``adam`` as projected gradient descent on the bounds (``methods.gradient(projected=True)``: the
  bounded gains in the box coordinate 4 sigmoid(theta) - 2, clipped to [-2, 2] after each step), so that an
  optimum on a bound (the 14-gain tracking optimum: every stiffness at its upper, every damping factor at its
  lower bound) is reached in finite steps, not approached through a saturating sigmoid;
- ``adam_soft`` (wipe only; needs ``--soft-contact``, ``--smooth-force`` or ``--continuous-force``): ``adam``
  differentiating the softened pad model and/or the low-passed (or the event-continuous) force loss, scored like every method on the nominal model and
  loss; with both ``adam`` and ``adam_soft`` in one run the effect of the softening is measured side by side;
- ``adam_proj_soft``: ``adam_soft`` as projected descent (both of the above: the wipe's gains start on a bound);
- ``many``: ``--learners`` K Adam learners in one compiled iteration (vmap), learning rates ``--lr`` x
  geometric factors 1/4..4, each on its own fresh envs; the answer is the best of K on validation;
- ``many_proj``: ``many`` as projected descent; with ``--init-spread S`` the learners but the first start at
  random points around the start (multi-start: a plateau one learner stalls on, another may not reach);
- ``smooth_proj``: projected Adam on the randomized-smoothing objective E[L(y + sigma eps)]
  (:func:`impedax.tuning.smoothing.smoothed`): ``--smooth-pairs`` K antithetic pairs per iteration on one batch
  of ``--smooth-envs`` fresh envs (default --grad-envs / 2K: the env-steps of one gradient), the estimate
  ``--smooth-alpha`` x (mean derivative at the 2K points) + (1 - alpha) x (finite differences of the pairs), sigma
  ``--smooth-sigma`` (box units) annealed to a tenth; ``smooth_fo_proj``: the same with alpha = 1 (the
  derivatives only); ``smooth_auto_proj``: alpha chosen every iteration (``alpha="auto"``: from how far the
  derivatives persistently disagree with the finite differences); ``es_proj``: alpha = 0 (the values only,
  forward rollouts: a black-box method);
- ``cmaes`` (full covariance, skipped above 100 parameters), ``sep_cmaes`` (diagonal, any dimension),
  ``random`` (uniform in the box), ``bo`` (Gaussian process, sequential; skipped above 50 parameters): P
  candidates per generation on ``--n-envs`` fresh envs.

Budgets: gradient methods get ``--budget-env-steps`` (``many``: K times it); black-box methods
``--bb-factor`` (>= 10) times as many (or ``--bb-budget-env-steps``, at least 10x); ``--grad-iters N``
sets the gradient budget to N iterations, which is also the length of the learning-rate schedule (so that a
run cut by the time limit has annealed: the schedule runs over the iterations the budget allows); every method is also capped at ``--method-time-s`` of wall-clock
(compile, validation and one discarded warm-up update excluded, compile and warm-up times reported apart:
``tuning.run(warmup=True)``; ``--no-warmup`` charges the first iteration's one-time costs). Equal-budget comparisons are read from the
runs themselves: each black-box method's best answer within the gradient method's env-steps and within its
wall-clock (``at_grad_env_steps``, ``at_grad_wall``), both scored on the test set.

``results.json``: ``tasks -> methods -> {final_loss (best validation loss), env_steps, wall_s,
steps_to_target, wall_to_target, heldout: {loss (test set), n_envs}, test_loss, ...}``, the target being the
best black-box validation loss; ``env_steps`` and ``steps_to_target`` count the method's own rollouts, the
validations apart: ``val_env_steps`` (K candidates x ``--val-envs`` x T per validation: K = ``--learners``
for ``many``, 1 otherwise) and ``steps_to_target_with_val`` (both; ``--val-every 0`` validates once, after
the last iteration); curves (validation loss vs env-steps and wall-clock) and
``curves_<task>.png``, ``<task>/<method>_params.json`` (``impedax.tuning.load_policy``). ``--finalists N
--final-envs M``: every method's N best validated answers are re-scored on M more envs (``final_stage``),
``final_loss`` and the target are final-stage losses, ``steps_to_target`` is then the whole run's (the answer
exists only at its end).

Parts (one command each, GPU): see ``experiments/README_tuning.md``. CPU check of the pipeline::

    python experiments/tune_gains.py --quick --out /tmp/tune_quick
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _tune_tasks import PARAMS, TASKS, build_env, parameterise  # noqa: E402

METHODS = ("default", "adam", "adam_proj", "adam_soft", "adam_proj_soft", "many", "many_proj", "smooth_proj",
           "smooth_fo_proj", "smooth_auto_proj", "cmaes", "sep_cmaes", "es_proj", "random", "bo")
BLACKBOX = ("cmaes", "sep_cmaes", "es_proj", "random", "bo")
GRADIENT = ("adam", "adam_proj", "adam_soft", "adam_proj_soft", "many", "many_proj", "smooth_proj", "smooth_fo_proj",
            "smooth_auto_proj")
SMOOTHED = ("smooth_proj", "smooth_fo_proj", "smooth_auto_proj", "es_proj")  # tuning.smoothing.smoothed: 2K perturbed rollouts
MANY = ("many", "many_proj")  # K learners: K x the gradient budget
SOFT = ("adam_soft", "adam_proj_soft")  # differentiate the softened model / loss


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--backend", default="mjx", choices=["mjx"], help="physics backend (MJX: differentiable)")
    p.add_argument("--tasks", default="panda_track,iiwa_track,panda_wipe")
    p.add_argument("--params", default="gains", choices=PARAMS, help="parameterisation")
    p.add_argument("--knots", type=int, default=16, help="knots of the schedule parameterisation")
    p.add_argument("--methods", default=",".join(m for m in METHODS if m not in SOFT + SMOOTHED + ("adam_proj", "many_proj")),
                   help="comma-separated; a gradient method may name its own learning rate: adam:0.5")
    p.add_argument("--n-envs", type=int, default=256, help="envs per black-box evaluation (and per validation)")
    p.add_argument("--grad-envs", type=int, default=32, help="fresh envs per gradient step")
    p.add_argument("--val-envs", type=int, default=None, help="validation envs (default --n-envs)")
    p.add_argument("--val-every", type=int, default=1,
                   help="score each method's answers on the validation batch every N iterations and after the last "
                        "(0: after the last only); these env-steps are reported apart (val_env_steps)")
    p.add_argument("--finalists", type=int, default=0,
                   help="two-stage selection for every method: its N best validated answers (over the whole run) are "
                        "re-scored on --final-envs fresh envs and the best there is its answer (tuning.run(finalists=N)); "
                        "counted in val_env_steps; the target is then the best black-box final-stage loss")
    p.add_argument("--final-envs", type=int, default=0, help="envs of the final stage (multiple of --n-envs)")
    p.add_argument("--test-envs", type=int, default=1024, help="the common test set (multiple of --n-envs)")
    p.add_argument("--horizon", type=int, default=300, help="control steps T per rollout (1 kHz)")
    p.add_argument("--budget-env-steps", type=float, default=None,
                   help="env-steps of a gradient method (default 100 x grad-envs x T)")
    p.add_argument("--grad-iters", type=int, default=None,
                   help="gradient budget in iterations (overrides --budget-env-steps; the schedule's length)")
    p.add_argument("--bb-factor", type=float, default=10.0, help="black-box budget / gradient budget")
    p.add_argument("--bb-budget-env-steps", type=float, default=None,
                   help="black-box budget [env-steps] (overrides --bb-factor; at least 10x the gradient budget)")
    p.add_argument("--popsize", type=int, default=16, help="candidates per black-box generation")
    p.add_argument("--learners", type=int, default=8, help="K learners of 'many' / 'many_proj'")
    p.add_argument("--init-spread", type=float, default=0.0,
                   help="'many' / 'many_proj': learners 1..K-1 start at the start + this x N(0, 1) (unconstrained units)")
    p.add_argument("--average", type=float, default=None,
                   help="'many' / 'many_proj': answer with the EMA of each learner's iterates at this decay "
                        "(methods.many(average=...)) instead of the last iterates")
    p.add_argument("--sigma", type=float, default=1.0, help="initial ES step [unconstrained units]")
    p.add_argument("--smooth-pairs", type=int, default=2, help="smoothed methods: K antithetic pairs per iteration")
    p.add_argument("--smooth-envs", type=int, default=None,
                   help="smoothed methods: envs per perturbed rollout (default --grad-envs / 2K: the same env-steps "
                        "per iteration as one gradient of --grad-envs)")
    p.add_argument("--smooth-sigma", type=float, default=0.3,
                   help="smoothed methods: smoothing scale [y units: box units of [-2, 2] for bounded gains], "
                        "annealed linearly to a tenth over the schedule")
    p.add_argument("--smooth-alpha", type=float, default=0.5,
                   help="smooth_proj: weight of the first-order estimate (smooth_fo_proj: 1, smooth_auto_proj: "
                        "chosen per iteration, es_proj: 0)")
    p.add_argument("--box", type=float, default=6.0, help="random search / BO box [-box, box] per coordinate")
    p.add_argument("--bo-max-evals", type=int, default=64, help="cap on BO evaluations (GP cost grows)")
    p.add_argument("--method-time-s", type=float, default=45.0, help="wall-clock cap per method (0: none)")
    p.add_argument("--lr", type=float, default=0.2, help="Adam learning rate (unconstrained parameters)")
    p.add_argument("--truncate", type=int, default=100, help="truncated backprop window [steps] (0: off)")
    p.add_argument("--parallel", action="store_true",
                   help="time-parallel truncated backprop: the --truncate windows side by side (impedax.sim.windows;"
                        " the same gradient, a reverse pass --truncate steps long, 2 x B x T env-steps)")
    p.add_argument("--no-checkpoint", action="store_true", help="no per-step rematerialisation")
    p.add_argument("--remat", default=None,
                   help="checkpoint option of impedax.sim.rollout for the gradient ('step', 'dots', 'solver', 'every:K')")
    p.add_argument("--solver-grad", default="full", choices=("full", "straight_through"),
                   help="MJX constraint solver in reverse mode (MJXBackend.solver_grad)")
    p.add_argument("--controller-kernel", default="xla", choices=("xla", "fused"),
                   help="the control step of every rollout: impedax.step (xla) or one Pallas kernel on a GPU (fused, "
                        "impedax.fused: the forward rollouts of every method, black-box search and validation; the "
                        "derivatives stay impedax.step's)")
    p.add_argument("--dynamics-grad", default="mjx", choices=("mjx", "tree", "tree_constraints"),
                   help="whose derivatives the gradient methods take (MJXBackend.dynamics_grad): MJX's own, "
                        "impedax.tree's at MJX's values ('tree', impedax.sim.tree_grad; free space only), or those "
                        "plus the constraint solve's on its active set ('tree_constraints', impedax.sim."
                        "constraint_grad; contact tasks)")
    p.add_argument("--soft-contact", type=float, default=0.0,
                   help="wipe: solref time constant [s] of the pad in the differentiated model only (0: off)")
    p.add_argument("--cut-at-contact", action="store_true",
                   help="the gradient methods cut an env's gradient history after each step in which its contact "
                        "was made or lost (tuning.Objective(cut_at_contact=True); not with --parallel)")
    p.add_argument("--continuous-force", action="store_true",
                   help="wipe: the gradient methods differentiate the force term on the force faded in over the tool "
                        "tip's last --contact-fade of depth (force_continuous: continuous across lift-offs)")
    p.add_argument("--contact-fade", type=float, default=1e-5, help="--continuous-force: the fade depth [m]")
    p.add_argument("--smooth-force", action="store_true",
                   help="wipe: the gradient methods differentiate the low-passed force loss (force_smooth)")
    p.add_argument("--no-warmup", action="store_true",
                   help="charge each method's first-iteration one-time costs to its wall-clock (default: one "
                        "discarded warm-up update per method, timed apart as warmup_s)")
    p.add_argument("--init", default=None,
                   help="start from the gains of a gains file (e.g. a previous run's <task>/cmaes_params.json): the "
                        "base space's initial gains; a schedule starts with every knot there")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="out/tune_gains")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CPU check of the pipeline")
    p.add_argument("--heldout-batches", type=int, default=None, help=argparse.SUPPRESS)  # old flag: ignored
    p.add_argument("--share-compile", action="store_true", help=argparse.SUPPRESS)  # old flag: always shared now
    a = p.parse_args(argv)
    if a.quick:
        a.n_envs, a.grad_envs, a.val_envs, a.test_envs, a.horizon = 2, 2, 2, 4, 20
        a.popsize, a.learners, a.knots, a.bo_max_evals = 4, 2, 4, 6
        if a.budget_env_steps is None:
            a.budget_env_steps = 3 * a.grad_envs * a.horizon
        if a.tasks == p.get_default("tasks"):
            a.tasks = "panda_track"
        a.truncate, a.no_checkpoint, a.method_time_s = (10 if a.parallel else 0), True, 0.0
    a.val_envs = a.val_envs or a.n_envs
    if a.budget_env_steps is None:
        a.budget_env_steps = 100 * a.grad_envs * a.horizon
    a.budget_env_steps = int(a.budget_env_steps)
    if a.test_envs % a.n_envs or a.val_envs != a.n_envs:
        p.error("--test-envs must be a multiple of --n-envs and --val-envs equal to it (one compiled program)")
    if (a.finalists > 0) != (a.final_envs > 0) or a.final_envs % a.n_envs or a.finalists < 0:
        p.error("--finalists N and --final-envs M go together (M a multiple of --n-envs)")
    a.tasks = [t for t in a.tasks.split(",") if t]
    a.methods = [m for m in a.methods.split(",") if m]
    bad = [t for t in a.tasks if t not in TASKS] + [m for m in a.methods if not _valid(m)]
    if bad:
        p.error(f"unknown tasks/methods {bad}; tasks {TASKS}, methods {METHODS}")
    if a.smooth_force and a.continuous_force:
        p.error("--smooth-force or --continuous-force, not both")
    if any(method_of(m) in SOFT for m in a.methods) and not (a.soft_contact or a.smooth_force or a.continuous_force):
        p.error("adam_soft / adam_proj_soft need --soft-contact, --smooth-force or --continuous-force")
    if a.cut_at_contact and a.parallel:
        p.error("--cut-at-contact runs one rollout per gradient: not with --parallel")
    if a.grad_iters is not None and a.grad_iters < 1:
        p.error("--grad-iters must be >= 1")
    if a.smooth_pairs < 1 or not a.smooth_sigma > 0 or not 0.0 <= a.smooth_alpha <= 1.0:
        p.error("--smooth-pairs >= 1, --smooth-sigma > 0, --smooth-alpha in [0, 1]")
    if "smooth_auto_proj" in map(method_of, a.methods) and a.smooth_pairs < 2:
        p.error("smooth_auto_proj needs --smooth-pairs >= 2 (the spread of the pairs' estimates)")
    if a.smooth_envs is None:
        a.smooth_envs = max(1, a.grad_envs // (2 * a.smooth_pairs))
    return a


def method_of(m):
    """The method of a ``--methods`` entry (``adam:0.5`` -> ``adam``)."""
    return m.partition(":")[0]


def _valid(m):
    name, sep, lr = m.partition(":")
    if name not in METHODS or (sep and name not in GRADIENT):
        return False
    try:
        return not sep or float(lr) > 0
    except ValueError:
        return False


def make_method(label, a, n_iters, d):
    import optax

    from impedax import tuning

    name, _, lr = label.partition(":")
    sched = optax.cosine_decay_schedule(float(lr) if lr else a.lr, max(1, n_iters), alpha=0.1)
    if name in ("adam", "adam_proj", "adam_soft", "adam_proj_soft"):
        return tuning.methods.gradient(optax.adam(sched), name=label, projected=name in ("adam_proj", "adam_proj_soft"))
    if name in SMOOTHED:
        alpha = dict(smooth_fo_proj=1.0, smooth_auto_proj="auto", es_proj=0.0).get(name, a.smooth_alpha)
        sig = optax.linear_schedule(a.smooth_sigma, a.smooth_sigma / 10, max(1, n_iters))
        return tuning.smoothing.smoothed(optax.adam(sched), pairs=a.smooth_pairs, sigma=sig, alpha=alpha,
                                         batch_size=a.smooth_envs, name=label, projected=True)
    if name in MANY:
        k = a.learners
        scales = np.geomspace(0.25, 4.0, k) if k > 1 else np.ones(1)
        return tuning.methods.many(k, optax.adam(sched), lr_scales=scales, init_spread=a.init_spread, name=label,
                                   projected=name == "many_proj", average=a.average)
    if name == "cmaes":
        return None if d > 100 else tuning.blackbox.cmaes(a.popsize, sigma=a.sigma, box=3 * a.box)
    if name == "sep_cmaes":
        return tuning.blackbox.sep_cmaes(a.popsize, sigma=a.sigma, box=3 * a.box)
    if name == "random":
        return tuning.blackbox.random_search(a.popsize, box=a.box)
    if name == "bo":
        return None if d > 50 else tuning.blackbox.bo(box=a.box, pad_to=a.popsize, seed=a.seed)
    raise ValueError(name)


def smoothed_cost(label, a, obj):
    """Env-steps of one iteration of a smoothed method: 2K rollouts of --smooth-envs (gradients but for es_proj)."""
    n = a.smooth_envs
    per = n * a.horizon if method_of(label) == "es_proj" else obj.gradient_env_steps(n)
    return 2 * a.smooth_pairs * per


def first_reach(res, target):
    for s, w, _, v in res.snapshots:
        if v <= target:
            return s, w
    return None, None


def test_losses(obj, vecs, test_batches, P):
    """Mean test loss of each flat vector: the population program (P candidates, one chunk of envs)."""
    import jax.numpy as jnp

    vecs = [np.asarray(v, float) for v in vecs]
    out = np.zeros(len(vecs))
    for i in range(0, len(vecs), P):
        chunk = vecs[i:i + P]
        pad = np.stack(chunk + [chunk[-1]] * (P - len(chunk)))
        ls = np.mean([np.asarray(obj.population(jnp.asarray(pad), b)[0], float) for b in test_batches], 0)
        out[i:i + len(chunk)] = ls[:len(chunk)]
    return out


def steps_ratios(results, gm, bb):
    """The env-steps to the target of the fastest black-box method in ``bb`` over the gradient method ``gm``'s,
    without and with the validation's env-steps: ``{steps_ratio_best_baseline, ..._with_val}`` (None where no
    black-box method reached the target)."""
    out = {}
    for key, ratio in (("steps_to_target", "steps_ratio_best_baseline"),
                       ("steps_to_target_with_val", "steps_ratio_best_baseline_with_val")):
        s_bb = [results[m][key] for m in bb if results[m][key]]
        out[ratio] = min(s_bb) / results[gm][key] if s_bb else None
    return out


def run_task(name, a, out: Path):
    import jax
    import jax.numpy as jnp

    from impedax import tuning
    from impedax.sim.policies import Gains

    t_task = time.perf_counter()
    env, base, loss, desc = build_env(name, a.quick, controller_kernel=a.controller_kernel)
    if a.init:  # warm start: the same transforms and bounds, the file's gains as the start ("default" scores it)
        _, init_gains, meta = tuning.load_policy(a.init)
        if not isinstance(init_gains, Gains):
            raise SystemExit(f"--init {a.init}: needs a file of constant Gains, got {type(init_gains).__name__}")
        if meta.get("task") not in (None, name):
            print(f"  note: --init file was tuned on {meta.get('task')!r}, this task is {name!r}", flush=True)
        base = base.with_initial(init_gains)
    horizon_s = a.horizon * env.control_dt
    space, policy = parameterise(a.params, base, horizon_s, a.knots, a.seed)
    ck = a.remat if a.remat else not a.no_checkpoint
    par = bool(a.parallel and a.truncate)
    obj = tuning.Objective(env, space, loss, a.horizon, policy=policy, truncate=a.truncate or None, checkpoint=ck,
                           parallel=par)
    grad_obj = obj  # what the gradient methods differentiate ("adam" the nominal one when "adam_soft" runs)
    if (a.soft_contact or a.smooth_force or a.continuous_force) and name != "panda_wipe":
        raise SystemExit("--soft-contact / --smooth-force / --continuous-force apply to panda_wipe only")
    if a.soft_contact or a.smooth_force or a.continuous_force or a.cut_at_contact:
        # gradients of a softened model, a smoother loss and/or cut at contact events; every score on the nominal
        senv = build_env(name, a.quick, soft=dict(solref_time=a.soft_contact),
                         controller_kernel=a.controller_kernel)[0] if a.soft_contact else env
        gloss = (tuning.wiping_loss(smooth=True) if a.smooth_force else
                 tuning.with_continuous_force(loss) if a.continuous_force else loss)
        fade = dict(contact_fade=a.contact_fade) if a.continuous_force else {}
        grad_obj = tuning.Objective(senv, space, gloss, a.horizon, policy=policy, truncate=a.truncate or None,
                                    checkpoint=ck, parallel=par, cut_at_contact=a.cut_at_contact, **fade)
    if a.solver_grad != "full":  # the forward values are unchanged: only the gradient programs differ
        for o in {id(obj): obj, id(grad_obj): grad_obj}.values():
            o.env.engine.solver_grad = a.solver_grad
    if a.dynamics_grad != "mjx":  # MJX's values, the tree's derivatives (every program: the values are MJX's)
        for o in {id(obj): obj, id(grad_obj): grad_obj}.values():
            o.env.engine.set_dynamics_grad(a.dynamics_grad)
    d, P = space.size, a.popsize
    val = env.reset(jax.random.PRNGKey(20_000 + a.seed), a.val_envs)
    tests = [env.reset(jax.random.PRNGKey(10_000 + i), a.n_envs) for i in range(a.test_envs // a.n_envs)]
    finals = [env.reset(jax.random.PRNGKey(30_000 + 100 * a.seed + i), a.n_envs)
              for i in range(a.final_envs // a.n_envs)] or None
    x0 = np.asarray(space.ravel(space.init()), float)
    per_it = grad_obj.gradient_env_steps(a.grad_envs)
    G = a.grad_iters * per_it if a.grad_iters else a.budget_env_steps
    BB = int(a.bb_budget_env_steps) if a.bb_budget_env_steps else int(a.bb_factor * G)
    if BB < 10 * G:
        print(f"  warning: black-box budget {BB:.3g} < 10x the gradient budget {G:.3g}", flush=True)
    print(f"[{name}/{a.params}] {desc}\n  {d} parameters, T={a.horizon}, grad {a.grad_envs} envs/step, black-box "
          f"P={P} x {a.n_envs} envs, budgets {G:.3g} (gradient) / {BB:.3g} (black-box) env-steps, "
          f"test {a.test_envs} envs" + (f", final stage: {a.finalists} finalists x {a.final_envs} envs"
                                        if a.finalists else ""), flush=True)
    t0 = time.perf_counter()
    obj.compile(val, ("population",), population=P)
    print(f"  compiled population (P={P}) in {time.perf_counter() - t0:.1f} s", flush=True)

    results, runs = {}, {}
    if "default" in a.methods:
        results["default"] = dict(final_loss=float(test_losses(obj, [x0], [val], P)[0]), env_steps=0, wall_s=0.0)
    n_iters = max(1, G // per_it)  # the learning-rate schedule's length
    for m in a.methods:
        if m == "default":
            continue
        grad = method_of(m) in GRADIENT
        budget = G * (a.learners if method_of(m) in MANY else 1) if grad else BB
        its = n_iters
        if method_of(m) in SMOOTHED:  # its own iteration cost: the schedules run over the iterations its budget allows
            its = max(1, budget // smoothed_cost(m, a, grad_obj if grad else obj))
        meth = make_method(m, a, its, d)
        if meth is None:
            print(f"  {m}: skipped ({d} parameters)", flush=True)
            continue
        bs = a.smooth_envs if method_of(m) in SMOOTHED else a.grad_envs if grad else a.n_envs
        nominal = method_of(m) not in SOFT and any(method_of(x) in SOFT for x in a.methods)
        gobj = obj if nominal else grad_obj
        prob = tuning.Problem(gobj if grad else obj, batch_size=bs, key=jax.random.PRNGKey(a.seed + 1))
        # validation at least every black-box generation's env-steps (es_proj's iterations are small: scoring each
        # on the validation batch would cost more than the iteration)
        every = a.val_every
        if method_of(m) == "es_proj" and every == 1:
            every = max(1, (P * a.n_envs * a.horizon) // meth.cost(prob))
        t0 = time.perf_counter()
        r = tuning.run(meth, prob, x0, budget_env_steps=budget, time_limit_s=a.method_time_s or None,
                       max_iters=a.bo_max_evals if m == "bo" else None, validation=val, val_pad=P, eval_every=every,
                       val_objective=obj, key=jax.random.PRNGKey(a.seed + 7), warmup=not a.no_warmup,
                       finalists=a.finalists, final_validation=finals)
        runs[m] = r
        results[m] = dict(final_loss=r.best_val, env_steps=r.env_steps, val_env_steps=r.val_env_steps,
                          wall_s=r.wall_s, stopped=r.stopped,
                          iterations=len(r.history), compile_s=r.compile_s, eval_s=r.eval_s, warmup_s=r.warmup_s,
                          total_s=time.perf_counter() - t0)
        if method_of(m) in MANY:
            results[m]["learner_val"] = list(map(float, r.final_val))
        if r.final_stage is not None:
            results[m]["final_stage"] = {k: v for k, v in r.final_stage.items() if k != "first_stage_best"}
        print(f"  {m:9s} val {r.best_val:.5g} after {r.env_steps:.3g} env-steps, {r.wall_s:.1f} s "
              f"({len(r.history)} it, {r.stopped}; compile {r.compile_s:.1f} s, warm-up {r.warmup_s:.1f} s)",
              flush=True)

    # targets and equal-budget reads (from the runs' snapshots: the best answer within a budget)
    bb = [m for m in BLACKBOX if m in runs]
    target = min((runs[m].best_val for m in bb), default=None)
    gm = min((m for m in runs if method_of(m) in GRADIENT), key=lambda m: runs[m].best_val, default=None)
    vecs, labels = [], []
    for m in ([m for m in ("default",) if m in results] + list(runs)):
        vecs.append(x0 if m == "default" else runs[m].x)
        labels.append((m, "final"))
    for m in bb:
        for tag, kw in (("at_grad_env_steps", dict(env_steps=runs[gm].env_steps) if gm else None),
                        ("at_grad_wall", dict(wall_s=runs[gm].wall_s) if gm else None)):
            snap = runs[m].at(**kw) if kw else None
            results[m][tag] = None if snap is None else dict(env_steps=snap[0], wall_s=snap[1], val=snap[3])
            if snap is not None:
                vecs.append(snap[2])
                labels.append((m, tag))
    tl = test_losses(obj, vecs, tests, P)
    for (m, tag), v in zip(labels, tl):
        if tag == "final":
            results[m]["heldout"] = dict(loss=float(v), n_envs=a.test_envs)
            results[m]["test_loss"] = float(v)
        else:
            results[m][tag]["test_loss"] = float(v)
    for m, r in runs.items():
        if finals and target is not None:  # the answer exists only after the final stage: all of the run counts
            s, w = (r.env_steps, r.wall_s) if r.best_val <= target else (None, None)
        else:
            s, w = first_reach(r, target) if target is not None else (None, None)
        results[m].update(steps_to_target=s, wall_to_target=w,
                          steps_to_target_with_val=None if s is None else s + r.val_env_steps_at(s))
    if gm and target is not None and results[gm]["steps_to_target"]:
        results[gm].update(steps_ratios(results, gm, bb))
    tdir = out / name
    tdir.mkdir(parents=True, exist_ok=True)
    pol_name = "mlp" if a.params == "mlp" else None  # plain MLP weights; the other types name their policy
    for (m, tag), v in zip(labels, vecs):
        if tag == "final":
            tuning.save_gains(tdir / f"{m.replace(':', '_lr')}_params.json", space.constrain(space.unravel(jnp.asarray(v))), policy=pol_name,
                              meta=dict(task=name, method=m, params=a.params, test_loss=results[m]["test_loss"]))
    curves = {m: dict(zip(("env_steps", "wall_s", "best_val"), map(lambda x: x.tolist(), r.curve("best_val"))))
              for m, r in runs.items()}
    for m, r in runs.items():  # the iterate's own validation loss (not the best so far) and its training loss
        curves[m]["val"] = [float(np.nanmin(h["val"])) for h in r.history if "val" in h]
        curves[m]["train_loss"] = [h["loss"] for h in r.history if "val" in h]
        if method_of(m) in SMOOTHED and method_of(m) != "es_proj":  # how far the derivatives are from L_sigma's slope
            curves[m]["cos_fo_zo"] = [h["info"].get("cos_fo_zo") for h in r.history if "val" in h]
            curves[m]["alpha"] = [h["info"].get("alpha") for h in r.history if "val" in h]
    plot_curves(f"{name} ({a.params}, {d} parameters)", curves, results.get("default", {}).get("final_loss"),
                out / f"curves_{name}.png")
    return dict(description=desc, params=a.params, init=a.init, remat=ck, solver_grad=a.solver_grad,
                dynamics_grad=a.dynamics_grad, truncate=a.truncate,
                parallel_windows=par, soft_contact=a.soft_contact,
                smooth_force=a.smooth_force, continuous_force=a.continuous_force,
                contact_fade=a.contact_fade if a.continuous_force else None, cut_at_contact=a.cut_at_contact, n_params=d, horizon=a.horizon, grad_envs=a.grad_envs,
                n_envs=a.n_envs, test_envs=a.test_envs, budget_env_steps=G, bb_budget_env_steps=BB,
                grad_iters=int(n_iters),
                popsize=P, compile_s={k: float(v) for k, v in {**obj.compile_s, **(
                    {"soft_" + k: v for k, v in grad_obj.compile_s.items()} if grad_obj is not obj else {})}.items()},
                target_loss=target, best_gradient_method=gm, methods=results, curves=curves,
                task_wall_s=time.perf_counter() - t_task)


def plot_curves(title, curves, default_loss, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for m, c in curves.items():
        ls = "-" if method_of(m).split(" ")[0] in GRADIENT else "--"  # labels may add words after the method
        axes[0].plot(c["env_steps"], c["best_val"], ls, label=m, marker=".")
        axes[1].plot(c["wall_s"], c["best_val"], ls, label=m, marker=".")
    for ax, xl in zip(axes, ("training env-steps", "wall-clock [s] (compile and validation excluded)")):
        if default_loss is not None:
            ax.axhline(default_loss, color="k", ls=":", lw=1, label="default")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(xl)
        ax.set_ylabel("best validation loss")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _diff(a, b):
    return None if a is None or b is None else a - b


def table(res) -> str:
    lines = ["| task | params | method | validation loss | test loss | env-steps | wall [s] | env-steps to target | "
             "wall to target [s] | test loss at the gradient method's env-steps / wall | validation env-steps "
             "(to target) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    f = lambda x, spec: "-" if x is None else format(x, spec)  # noqa: E731
    for t, r in res["tasks"].items():
        for m, v in r["methods"].items():
            eq = "-"
            if "at_grad_env_steps" in v:
                a_, b_ = v.get("at_grad_env_steps"), v.get("at_grad_wall")
                eq = f"{f(a_ and a_['test_loss'], '.4g')} / {f(b_ and b_['test_loss'], '.4g')}"
            lines.append(f"| {t} | {r['params']} | {m} | {f(v['final_loss'], '.4g')} | "
                         f"{f(v.get('test_loss'), '.4g')} | {v['env_steps']:.3g} | {v['wall_s']:.1f} | "
                         f"{f(v.get('steps_to_target'), '.3g')} | {f(v.get('wall_to_target'), '.1f')} | {eq} | "
                         f"{f(v.get('val_env_steps'), '.3g')} ({f(_diff(v.get('steps_to_target_with_val'), v.get('steps_to_target')), '.3g')}) |")
    return "\n".join(lines)


def main(argv=None):
    a = parse(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    import jax

    from impedax import compile_cache

    cache = compile_cache.enable_from_env()  # $IMPEDAX_COMPILE_CACHE: compile times then include cache loads
    t0 = time.perf_counter()
    res = dict(args=vars(a), device=str(jax.devices()[0]), platform=jax.default_backend(), tasks={},
               compile_cache=None if cache is None else str(cache))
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
