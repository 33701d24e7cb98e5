"""The experiments' diagnostics and reporting helpers. experiments/gain_slice.py (why a gradient answer stopped
short of a black-box one) on a synthetic run folder:
two answers differing in one gain, scored on MuJoCo's C engine at toy size. The element scan must name and move
the differing gain, and its end (A with C's value) is C itself: any index slip between names, the line and the
scan shows as a mismatch."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))


def _start_gains(task):
    """The task's start gains (its gains space's initial point)."""
    from impedax.sim import tasks

    sp = tasks.get(task).gains_space()
    return sp.constrain(sp.init())


def _run_folder(tmp_path, task, answers):
    """A synthetic tune_gains.py output folder: results.json naming ``task`` and ``<task>/<method>_params.json``
    for each ``method: params`` of ``answers``."""
    from impedax import tuning

    run = tmp_path / "run"
    (run / task).mkdir(parents=True)
    (run / "results.json").write_text(json.dumps({"tasks": {task: {"methods": {}}}}))
    for method, params in answers.items():
        tuning.save_gains(run / task / f"{method}_params.json", params)
    return run


def test_gain_slice_moves_and_names_the_differing_gain(tmp_path):
    import gain_slice

    g = _start_gains("panda_track")
    gC = dataclasses.replace(g, stiffness=jnp.asarray(g.stiffness).at[3].set(400.0))
    run = _run_folder(tmp_path, "panda_track", dict(adam_proj=g, cmaes=gC))
    doc = gain_slice.main(["--run", str(run), "--n-envs", "2", "--horizon", "40", "--points", "3",
                           "--element-points", "2", "--out", str(tmp_path / "out")])
    assert [m["element"] for m in doc["single_moves"]] == ["stiffness[3]"]
    move = doc["single_moves"][0]
    assert move["u_C"] > move["u_A"]
    np.testing.assert_allclose(move["A_with_C_value"], doc["loss_C"], rtol=1e-6)
    np.testing.assert_allclose(move["C_with_A_value"], doc["loss_A"], rtol=1e-6)
    assert doc["loss_A"] != doc["loss_C"]  # the gain matters over 40 ms of tracking
    assert (tmp_path / "out" / "gain_slice.json").exists()


def test_roughness_separates_a_line_a_staircase_and_noise():
    """wipe_solver_smoothness.roughness against closed forms: 0 on a line, ~0 on a smooth curve, sqrt(3) on
    independent noise, sqrt(2) on a staircase of isolated jumps (each jump one first and two second differences)."""
    from wipe_solver_smoothness import roughness

    h = np.linspace(-1, 1, 401)
    assert roughness(3 * h + 1) < 1e-9
    assert roughness(h ** 2) < 0.02
    noise = np.random.default_rng(0).normal(size=20_000)
    assert abs(roughness(noise) - np.sqrt(3)) < 0.03
    stairs = np.repeat(np.arange(16.0), 25)  # 15 interior jumps
    assert abs(roughness(stairs) - np.sqrt(2)) < 0.01


def test_contact_events_counts_lift_offs_after_first_contact():
    """wipe_contact_events.contact_events on hand-made force records: steps before the first contact are not
    'off contact', every contact -> zero transition is a lift-off, the first lift-off's step is reported."""
    from wipe_contact_events import contact_events

    f = np.array([[0, 0, 5, 5, 0, 0, 5, 0, 5, 5],   # touches at 2, lifts at 4 (2 steps) and 7 (1 step)
                  [3, 3, 3, 3, 3, 3, 3, 3, 3, 3],   # always in contact
                  [0, 0, 0, 0, 0, 0, 0, 0, 0, 0],   # never in contact
                  [4, 0, 0, 0, 0, 0, 0, 0, 0, 0]],  # lifts at 1 and stays off (9 steps)
                 float).T
    lifts, off, first = contact_events(f)
    assert lifts.tolist() == [2, 0, 0, 1]
    assert off.tolist() == [3, 0, 0, 9]
    assert first.tolist() == [4, -1, -1, 1]


def test_validation_cost_counts_k_candidates_per_validation():
    """validation_cost.costs on a hand-made results.json: K = --learners candidates per validation for
    many_proj, 1 for CMA-ES, each val_envs x T env-steps; the answer is the first validation at the best."""
    from validation_cost import costs

    doc = dict(args=dict(val_envs=None, n_envs=10, horizon=5, learners=4), tasks=dict(t=dict(
        target_loss=2.0,
        curves=dict(many_proj=dict(env_steps=[100, 200, 300, 400], best_val=[5.0, 3.0, 1.5, 1.5]),
                    cmaes=dict(env_steps=[1000, 2000, 3000], best_val=[4.0, 2.0, 2.0])))))
    r = costs(doc)["t"]
    m, c = r["many_proj"], r["cmaes"]
    assert m["answer_env_steps"] == 300 and m["answer_val_env_steps"] == 3 * 4 * 50
    assert m["total_val_env_steps"] == 4 * 4 * 50 and c["answer_val_env_steps"] == 2 * 50
    assert m["target_env_steps"] == 300 and m["target_val_env_steps"] == 3 * 4 * 50
    assert m["answer_ratio"] == 2000 / 300
    assert m["answer_ratio_with_val"] == (2000 + 100) / (300 + 600)


def test_tune_gains_validation_options_and_table():
    """tune_gains.py: --val-every / --average reach the method and the driver, and the table shows the validation
    env-steps (to the target in parentheses)."""
    import tune_gains

    a = tune_gains.parse(["--methods", "default,many_proj,cmaes", "--val-every", "0", "--average", "0.9",
                          "--learners", "3", "--test-envs", "256", "--n-envs", "32"])
    assert a.val_every == 0 and a.average == 0.9
    import jax

    from impedax import tuning

    class _Problem:
        space = tuning.Space(jnp.zeros(4), tuning.Free())

    m = tune_gains.make_method("many_proj", a, 10, 4)
    state = m.init(_Problem(), jnp.zeros(4), jax.random.PRNGKey(0))
    assert m.name == "many_proj" and "avg" in state and state["x"].shape == (3, 4)
    row = dict(final_loss=1.0, test_loss=1.1, env_steps=100, wall_s=1.0, val_env_steps=30, steps_to_target=80,
               steps_to_target_with_val=110, wall_to_target=0.5)
    tab = tune_gains.table(dict(tasks=dict(t=dict(params="gains", methods=dict(many_proj=row)))))
    assert "validation env-steps" in tab.splitlines()[0] and tab.splitlines()[-1].endswith("| 30 (30) |")


def test_tune_gains_controller_kernel_reaches_every_env(monkeypatch, tmp_path):
    """tune_gains.py --controller-kernel fused: the task's env and the softened-contact env are built with it
    (build_env intercepted before any rollout), and build_env hands it to the Env."""
    import _tune_tasks
    import tune_gains

    seen = []

    class _Stop(Exception):
        pass

    def fake_build_env(name, quick, soft=None, **kw):
        seen.append((soft is not None, kw.get("controller_kernel")))
        if soft is None:
            return real(name, quick, **kw)
        raise _Stop

    real = _tune_tasks.build_env
    monkeypatch.setattr(tune_gains, "build_env", fake_build_env)
    a = tune_gains.parse(["--tasks", "panda_wipe", "--controller-kernel", "fused", "--soft-contact", "0.3",
                          "--quick"])
    try:
        tune_gains.run_task("panda_wipe", a, tmp_path)
    except _Stop:
        pass
    assert seen == [(False, "fused"), (True, "fused")]
    assert real("panda_track", True, controller_kernel="fused")[0].controller_kernel == "fused"


def test_truncation_bias_matches_differences_and_separates_the_windows(tmp_path):
    """experiments/truncation_bias.py at toy size in float64 with the tree's derivatives (the experiments'
    setting): the full-horizon gradient agrees with central differences of the loss (MJX's values) to a few % of
    its largest element (the tree's derivatives are of a model without MJX's implicit joint terms), and windows
    of 5 of 20 steps see a much smaller gradient."""
    import jax
    import truncation_bias

    from impedax import tuning
    from impedax.sim import tasks

    sp = tasks.get("panda_track").gains_space()
    g = sp.constrain(sp.init())
    g = dataclasses.replace(g, stiffness=jnp.asarray(g.stiffness).at[4].set(120.0))  # off its bounds: a slope
    tuning.save_gains(tmp_path / "a.json", g)
    x64 = jax.config.jax_enable_x64
    try:
        doc = truncation_bias.main(["--task", "panda_track", "--answer", str(tmp_path / "a.json"), "--quick",
                                    "--x64", "--h", "1e-4", "--out", str(tmp_path / "out")])
    finally:
        jax.config.update("jax_enable_x64", x64)
    rows = {r["name"]: r for r in doc["rows"]}
    assert "stiffness[4]" in rows and len(rows) >= 3
    assert doc["full_vs_fd"]["max_rel"] < 0.05 and doc["full_vs_fd"]["cosine"] > 0.999
    big = max(abs(r["fd"]) for r in rows.values())
    for r in rows.values():
        assert abs(r["ad_full"] - r["fd"]) < 0.05 * big, r
        assert np.sign(r["ad_full"]) == np.sign(r["fd"]) or abs(r["fd"]) < 0.01 * big, r
    w = doc["windowed_vs_full"]["windows:5"]
    assert w["norm_ratio"] < 0.2  # 5-step windows of a 20-step rollout: most of each gain's effect is cut
    assert json.loads((tmp_path / "out" / "truncation_bias.json").read_text())["windows"] == [5]


def test_contact_gradients_smoothed_estimate_and_its_ceiling_on_a_closed_form():
    """experiments/contact_gradients.py's reference (the randomized-smoothing gradient from antithetic pairs) on
    L(x) = g.x + x.A.x / 2 + c sin(w.x): the smoothed gradient is g + A theta + c w cos(w.theta)
    exp(-sigma^2 |w|^2 / 2) in closed form; the estimate must match it in direction and size, and the split-half
    noise ceiling must predict the estimate's cosine with it (on average over independent draws, at sizes where
    the estimate is noisy)."""
    import contact_gradients as cg

    rng = np.random.default_rng(0)
    d, sigma, c = 14, 0.3, 0.5
    g, w, theta = rng.normal(size=d), rng.normal(size=d), rng.normal(size=d)
    a = rng.normal(size=(d, d))
    a = a @ a.T / d

    def loss(x):
        return x @ g + 0.5 * np.einsum("...i,ij,...j->...", x, a, x) + c * np.sin(x @ w)

    def draw(n):
        eps = rng.normal(size=(n, d))
        return eps, cg.smoothed_gradient(loss(theta + sigma * eps), loss(theta - sigma * eps), eps, sigma)

    exact = g + a @ theta + c * w * np.cos(w @ theta) * np.exp(-0.5 * sigma ** 2 * (w @ w))
    eps, (est, _, _) = draw(4000)
    assert cg.cos(est, exact) > 0.99
    np.testing.assert_allclose(np.linalg.norm(est), np.linalg.norm(exact), rtol=0.03)
    for n in (32, 128):  # Monte Carlo: 300 independent estimates of n pairs each (128: the experiments')
        got, predicted = [], []
        for _ in range(300):
            _, (e, h1, h2) = draw(n)
            got.append(cg.cos(e, exact))
            predicted.append(cg.noise_ceiling(cg.cos(h1, h2)))
        assert abs(np.mean(predicted) - np.mean(got)) < 0.03, (n, np.mean(predicted), np.mean(got))
    # leading horizon axes are carried through: (N, H) losses -> (H, d)
    lp, lm = np.stack([loss(theta + sigma * eps)] * 2, 1), np.stack([loss(theta - sigma * eps)] * 2, 1)
    two = cg.smoothed_gradient(lp, lm, eps, sigma)[0]
    assert two.shape == (2, d) and np.allclose(two[1], est)
    assert cg.noise_ceiling(-0.2) == 0.0


def test_descent_check_ratio_is_one_for_the_right_derivative_and_not_for_a_wrong_one():
    """experiments/descent_check.taylor_check on L(x) = b.x + x.A.x / 2 (A positive definite): along the right
    gradient the change over -eps|g| is 1 - eps g.A.g / (2|g|^3) in closed form; a derivative with one element's
    sign flipped, or a random one, shows ratios away from 1 at every small step."""
    from descent_check import taylor_check

    rng = np.random.default_rng(1)
    d = 14
    b, x0 = rng.normal(size=d), rng.normal(size=d)
    a = rng.normal(size=(d, d))
    a = a @ a.T / d + np.eye(d)

    def values(c):
        return c @ b + 0.5 * np.einsum("ni,ij,nj->n", c, a, c)

    g = b + a @ x0
    steps = [1e-4, 1e-3, 1e-2, 1e-1]
    out = taylor_check(values, g, x0, steps)
    n = np.linalg.norm(g)
    closed = [1 - e * (g @ a @ g) / (2 * n ** 3) for e in steps]
    np.testing.assert_allclose(out["ratio"], closed, rtol=1e-6)
    np.testing.assert_allclose(out["loss0"], values(x0[None])[0])
    assert out["cands"].shape == (len(steps) + 1, d) and np.allclose(out["cands"][0], x0)
    wrong = g.copy()
    i = int(np.argmax(np.abs(g)))
    wrong[i] = -wrong[i]
    for bad in (wrong, rng.normal(size=d)):
        r = np.asarray(taylor_check(values, bad, x0, steps[:2])["ratio"])
        assert np.all(np.abs(r - 1) > 0.05), r
    assert np.all(np.isnan(taylor_check(values, np.zeros(d), x0, steps)["ratio"]))


def test_c_engine_scorer_scores_the_continuous_force_surrogate_on_request():
    """bound_gap.c_engine_scorer(continuous_force=True) scores the loss with its force term swapped for
    force_continuous (what tune_gains.py --continuous-force differentiates), and the task's own loss otherwise."""
    from bound_gap import c_engine_scorer

    _, nominal = c_engine_scorer("panda_wipe", 1, 1, 5)
    _, surrogate = c_engine_scorer("panda_wipe", 1, 1, 5, continuous_force=True)
    assert "force" in nominal.loss.weights and "force_continuous" not in nominal.loss.weights
    assert "force_continuous" in surrogate.loss.weights and "force" not in surrogate.loss.weights
    assert surrogate.loss.weights["force_continuous"] == nominal.loss.weights["force"]


def test_tune_gains_steps_ratios_and_the_task_name_kept():
    """tune_gains.steps_ratios: the fastest black-box method to the target over the gradient method, with and
    without validation (None where none reached it). And run_task never rebinds its task ``name`` (a loop
    variable of that name once sent the answers of runs whose gradient method reached the target to a folder
    named after a results key)."""
    import ast
    import inspect

    import tune_gains

    res = dict(g=dict(steps_to_target=100, steps_to_target_with_val=125),
               c=dict(steps_to_target=2400, steps_to_target_with_val=2500),
               s=dict(steps_to_target=1200, steps_to_target_with_val=None), r=dict(steps_to_target=None,
                                                                                   steps_to_target_with_val=None))
    assert tune_gains.steps_ratios(res, "g", ["c", "s", "r"]) == dict(steps_ratio_best_baseline=12.0,
                                                                      steps_ratio_best_baseline_with_val=20.0)
    assert tune_gains.steps_ratios(res, "g", ["r"]) == dict(steps_ratio_best_baseline=None,
                                                           steps_ratio_best_baseline_with_val=None)
    tree = ast.parse(inspect.getsource(tune_gains.run_task))
    stores = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Name) and n.id == "name"
              and isinstance(n.ctx, ast.Store)]
    assert stores == [], f"run_task rebinds 'name' (lines {stores} of the function)"


def test_rescore_paired_interval_covers_the_true_difference():
    """experiments/rescore.paired: on per-env losses whose differences are N(mu, s^2), the 95 % interval of the
    mean paired difference covers mu in about 95 % of independent draws (Monte Carlo), the relative difference is
    against the second answer's mean, and identical losses give a zero-width interval at 0."""
    from rescore import paired

    rng = np.random.default_rng(3)
    mu, s, n = 0.2, 1.5, 256
    hits = []
    for _ in range(400):
        lb = 50 + rng.normal(size=n) * 10  # env-to-env spread far above the paired noise
        q = paired(lb + mu + s * rng.normal(size=n), lb)
        hits.append(q["ci95"][0] <= mu <= q["ci95"][1])
        assert abs(q["se"] - s / np.sqrt(n)) < 0.25 * s / np.sqrt(n)
    assert 0.92 <= np.mean(hits) <= 0.98, np.mean(hits)
    same = paired(lb, lb)
    assert same["mean_diff"] == 0 and same["ci95"] == [0.0, 0.0]
    np.testing.assert_allclose(paired(lb + 1.0, lb)["rel"], 1.0 / np.mean(lb))


def test_rescore_scores_answers_on_one_fresh_env_set(tmp_path):
    """experiments/rescore.py on a synthetic run at toy size (C engine): the same gains twice differ by exactly
    0 on every env; a changed gain gives a nonzero paired difference; the per-env losses average to the scorer's
    mean, and the default policy equals the impedance policy passed explicitly."""
    import rescore
    from bound_gap import c_engine_scorer

    from impedax.sim import policies

    task = "panda_track"
    g = _start_gains(task)
    run = _run_folder(tmp_path, task, dict(a=g, b=g, c=dataclasses.replace(g, stiffness=jnp.asarray(g.stiffness) * 0.3)))
    doc = rescore.main(["--answers", f"{run}:a", f"{run}:b", f"{run}:c", "--n-envs", "3", "--chunks", "2",
                        "--horizon", "30", "--out", str(tmp_path / "out")])
    assert doc["n_envs"] == 6 and [r["method"] for r in doc["answers"]] == ["a", "b", "c"]
    assert doc["pairs"][0]["mean_diff"] == 0.0 and doc["pairs"][0]["se"] == 0.0
    assert doc["pairs"][1]["mean_diff"] != 0.0
    _, score = c_engine_scorer(task, 3, 2, 30, seed0=40_000)
    per = score.per_env(g)
    assert per.shape == (6,)
    np.testing.assert_allclose(per.mean(), doc["answers"][0]["mean"], rtol=1e-12)
    np.testing.assert_array_equal(per, score.per_env(g, policies.impedance_policy))
    assert not np.allclose(per, c_engine_scorer(task, 3, 2, 30)[1].per_env(g))  # tune_gains' test envs differ
    assert (tmp_path / "out" / "rescore.md").read_text().count("\n| ") >= 5


def test_wipe_contact_events_runs_each_files_policy(tmp_path):
    """experiments/wipe_contact_events.py part 1 runs the policy a file names: a residual MLP at init (zero output
    layer) reproduces its base gains' loss terms (to float32 rounding), and a bias-only output layer
    that halves the stiffness along the wipe changes them (C engine, toy size)."""
    import jax
    import wipe_contact_events

    from impedax.sim import init_residual_mlp

    g = _start_gains("panda_wipe")
    r = init_residual_mlp(jax.random.PRNGKey(0), g)
    w, b = r.weights[-1]
    c = jnp.zeros(12).at[1].set(-np.arctanh(np.log(2.0)))  # y (wiping direction) stiffness x 1/2
    run = _run_folder(tmp_path, "panda_wipe", dict(base=g, rmlp=r, soft=r.replace(weights=r.weights[:-1] + [(w, c)])))
    out = wipe_contact_events.main(["--answers", f"{run}:base", f"{run}:rmlp", f"{run}:soft", "--n-envs", "2",
                                    "--horizon", "40", "--out", str(tmp_path / "out")])
    rows = [out["answers"][f"{run}:{m}"] for m in ("base", "rmlp", "soft")]
    keys = sorted(rows[0]["loss_terms"])
    terms = [np.array([r["loss_terms"][k] for k in keys]) for r in rows]
    np.testing.assert_allclose(terms[1], terms[0], rtol=1e-5)  # float32 controller: rounding only
    assert not np.allclose(terms[2], terms[0], rtol=1e-3)
