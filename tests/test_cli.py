"""The ``impedax`` command line: help, argument errors, config files, and short real runs of each command."""

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from impedax import cli

PNG = b"\x89PNG\r\n\x1a\n"


def _png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG and path.stat().st_size > 10_000


@pytest.mark.parametrize("cmd", [[], ["demo"], ["evaluate"], ["tune"], ["bench"], ["render"]])
def test_help(cmd, capsys):
    assert cli.main(cmd + ["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: impedax")
    if cmd:
        assert "--out" in out and "--config" in out


def test_version(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("impedax ")


def test_dynamics_grad_choices_are_the_backends():
    from impedax.cli import _args
    from impedax.sim.mjx_backend import DYNAMICS_GRADS

    assert _args.DYNAMICS_GRADS == DYNAMICS_GRADS


@pytest.mark.parametrize("argv, msg", [
    ([], "required: command"),
    (["nosuch"], "invalid choice"),
    (["demo", "--envs", "0"], "--envs: expected a positive integer"),
    (["demo", "--robot", "ur5"], "invalid choice: 'ur5'"),
    (["demo", "--stiffness", "1", "2", "3"], "--stiffness takes 2 values"),
    (["demo", "--stiffness", "-5", "1"], "finite number >= 0"),
    (["demo", "--task", "reach", "--force", "1", "0", "0"], "--force applies to the hold and teach"),
    (["demo", "--filter", "1.5"], "in (0, 1]"),
    (["demo", "--config", "/nonexistent/impedax.json"], "no such file"),
    (["bench", "nosuch"], "unknown benchmark"),
    (["tune", "--backend", "mujoco"], "not differentiable"),
    (["tune", "--eval-envs", "-1"], "--eval-envs must be >= 0"),
    (["tune", "--parallel"], "--parallel needs --truncate"),
    (["tune", "--parallel", "--truncate", "7", "--steps", "30"], "--truncate 7 must divide --steps 30"),
    (["tune", "--method", "cmaes", "--projected"], "--projected is for the gradient methods"),
    (["tune", "--method", "smoothed", "--smooth-alpha", "1.5"], "--smooth-alpha must be in"),
    (["tune", "--method", "smoothed", "--smooth-alpha", "fast"], "--smooth-alpha: expected a number"),
    (["tune", "--task", "wipe", "--dynamics-grad", "tree"], "--dynamics-grad tree: dynamics_grad='tree' cannot model: contacts"),
    (["tune", "--task", "reach", "--continuous-force"], "--continuous-force is for a contact task"),
    (["demo", "--delta-tau-max", "0"], "--delta-tau-max: expected a finite number > 0"),
    (["demo", "--controller-kernel", "fused", "--nullspace", "dynamic"], "--controller-kernel fused needs"),
    (["demo", "--controller-kernel", "pallas"], "invalid choice: 'pallas'"),
    (["tune", "--controller-kernel", "fused", "--nullspace", "dynamic"], "--controller-kernel fused needs"),
])
def test_bad_arguments_exit_2(argv, msg, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "error" in err and msg in err


@pytest.mark.parametrize("cfg, msg", [
    ({"envs": "many"}, "envs: expected a positive integer"),
    ({"envs": [2, 3]}, "envs takes one value"),
    ({"steps": True}, "steps: expected one value"),
    ({"stiffness": {"k": 1}}, "stiffness: expected a list of values"),
    ({"force": [1, 2]}, "force takes 3 values"),
    ({"robot": "ur5"}, "robot: invalid choice"),
    ({"filter": [0.5, [1]]}, "filter takes one value"),
    ({"delta_tau_max": 0}, "delta_tau_max: expected a finite number > 0"),
])
def test_config_value_errors_name_the_key(tmp_path, capsys, cfg, msg):
    j = tmp_path / "c.json"
    j.write_text(json.dumps(cfg))
    assert cli.main(["demo", "--config", str(j)]) == 2
    err = capsys.readouterr().err
    assert msg in err and "unrecognized arguments" not in err, err


def test_gains_file_unknown_key_exit_2(tmp_path, capsys):
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"stiffnes": [500] * 6, "nullspace_stiffness": 5.0}))  # misspelt
    assert cli.main(["demo", "--gains", str(g), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "unknown key(s) ['stiffnes']" in err and "valid keys" in err


def test_bad_gains_file_exit_2(tmp_path, capsys):
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"stiffness": [1, 2]}))
    assert cli.main(["demo", "--gains", str(g), "--out", str(tmp_path / "o")]) == 2
    assert "stiffness" in capsys.readouterr().err


def test_gains_file_from_tuning(tmp_path):
    """``--gains`` reads what ``impedax.tuning.save_gains`` writes (the ``impedax tune`` output)."""
    import jax.numpy as jnp

    from impedax import tuning
    from impedax.sim import Gains

    g = Gains(jnp.array([700.0, 710, 720, 60, 61, 62]), jnp.full(6, 0.8), jnp.asarray(3.0), jnp.asarray(0.9))
    path = tuning.save_gains(tmp_path / "best_params.json", g, meta=dict(best_loss=1.0))
    out = tmp_path / "o"
    assert cli.main(["demo", "--gains", str(path), "--envs", "1", "--steps", "5", "--out", str(out)]) == 0
    got = json.loads((out / "metrics.json").read_text())["gains"]
    np.testing.assert_allclose(got["stiffness"], [700, 710, 720, 60, 61, 62])
    np.testing.assert_allclose([got["nullspace_stiffness"], got["nullspace_damping_factor"]], [3.0, 0.9], rtol=1e-6)
    np.testing.assert_allclose(got["damping_factors"], [0.8] * 6, rtol=1e-6)


def test_config_files(tmp_path, capsys):
    j = tmp_path / "c.json"
    j.write_text(json.dumps({"envs": 5, "stiffness": [300, 30], "progress": False, "x64": True, "task": "circle"}))
    a = cli.parse_args(["demo", "--config", str(j)])
    assert (a.envs, a.stiffness, a.progress, a.x64, a.task) == (5, [300.0, 30.0], False, True, "circle")
    a = cli.parse_args(["demo", "--config", str(j), "--envs", "7"])  # the command line wins
    assert a.envs == 7 and a.stiffness == [300.0, 30.0]
    t = tmp_path / "c.toml"
    t.write_text('seed = 3\n[demo]\nsteps = 123\nnullspace-stiffness = 4.5\n[evaluate]\nsteps = 9\n')
    a = cli.parse_args(["demo", "--config", str(t)])
    assert (a.seed, a.steps, a.nullspace_stiffness) == (3, 123, 4.5)
    assert cli.parse_args(["evaluate", "--config", str(t)]).steps == 9
    b = tmp_path / "b.json"
    b.write_text(json.dumps({"names": ["closed-loop"], "quick": True}))
    a = cli.parse_args(["bench", "--config", str(b)])
    assert a.names == ["closed-loop"] and a.quick
    assert cli.parse_args(["bench", "controller", "--config", str(b)]).names == ["controller"]
    for bad, msg in (({"bogus": 1}, "unknown setting 'bogus'"), ({"envs": -3}, "positive integer"),
                     ({"progress": "yes"}, "true or false")):
        j.write_text(json.dumps(bad))
        assert cli.main(["demo", "--config", str(j)]) == 2
        assert msg in capsys.readouterr().err
    j.write_text("{not json")
    assert cli.main(["demo", "--config", str(j)]) == 2
    assert "cannot parse" in capsys.readouterr().err


def test_demo_writes_metrics_and_plots(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--envs", "3", "--steps", "300", "--out", str(out), "--progress"]) == 0
    cap = capsys.readouterr()
    assert "env-steps/s" in cap.out and "RMS position error" in cap.out and "backend mujoco" in cap.out
    assert "step" in cap.err  # the progress bar
    m = json.loads((out / "metrics.json").read_text())
    assert m["backend"] == "mujoco" and m["n_envs"] == 3 and m["n_steps"] == 300
    assert m["timing"]["env_steps_per_s"] > 0 and not m["timing"]["includes_compile"]
    per = {k: np.asarray(v) for k, v in m["per_env"].items()}
    assert per["rms_position_error"].shape == (3,)
    assert np.isclose(m["summary"]["rms_position_error"]["mean"], per["rms_position_error"].mean())
    assert m["summary"]["nan"]["max"] == 0.0
    assert m["gains"]["stiffness"] == [500.0, 500.0, 500.0, 50.0, 50.0, 50.0]
    for name in ("rollout.png", "tracking_error.png", "torques.png"):
        assert _png(out / name), name
    # the resolved settings re-run the same demo (here shorter)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["envs"] == 3 and cfg["command"] == "demo"
    out2 = tmp_path / "again"
    assert cli.main(["demo", "--config", str(out / "config.json"), "--steps", "20", "--out", str(out2)]) == 0
    assert json.loads((out2 / "metrics.json").read_text())["n_steps"] == 20


def test_demo_iiwa_wipe_plots_contact_force(tmp_path):
    out = tmp_path / "wipe"
    assert cli.main(["demo", "--robot", "iiwa14", "--task", "wipe", "--envs", "2", "--steps", "200",
                     "--normal-force", "8", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["robot"] == "iiwa14" and m["task"] == "wipe"
    assert m["gains"]["stiffness"][2] == 0.0  # force control along z
    assert _png(out / "contact_force.png")


def test_demo_hold_with_force_prints_hookes_law(tmp_path, capsys):
    """The printed expectation equals F/K computed here (the world force in the arm's root frame over the
    stiffness), and the flange really settles there (the printed and the recorded displacement)."""
    import re

    import mujoco

    from impedax import robots

    F, K = np.array([3.0, 0.0, 10.0]), 400.0
    assert cli.main(["demo", "--task", "hold", "--force", *map(str, F), "--stiffness", str(K), "40", "--envs", "1",
                     "--steps", "2500", "--out", str(tmp_path)]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("Hooke's law"))
    expected, got = (float(x) * 1e-3 for x in re.findall(r"([0-9.]+) mm", line))
    robot = robots.load("panda")
    d = mujoco.MjData(robot.model)
    mujoco.mj_kinematics(robot.model, d)
    rot = d.xmat[robot.arm.base_body_id].reshape(3, 3)
    f_over_k = np.linalg.norm(rot.T @ F / K)  # an isotropic translational stiffness: |R^T F| / K
    assert abs(expected - f_over_k) < 1e-6, (expected, f_over_k)
    recorded = json.loads((tmp_path / "metrics.json").read_text())["per_env"]["final_displacement"][0]
    assert abs(got - recorded) < 1e-6
    assert abs(recorded / f_over_k - 1.0) < 0.03, (recorded, f_over_k)  # settled at F/K


def test_demo_with_the_fused_controller_kernel(tmp_path, monkeypatch):
    """``--controller-kernel fused``: the env runs ``impedax.fused.step`` (its lane program, forced: off a GPU the
    default is ``impedax.step``) and ends where the default one does."""
    from impedax import fused

    calls, real = [], fused.step
    monkeypatch.setattr(fused, "step", lambda *a, **k: calls.append(1) or real(*a, **{**k, "impl": "lanes"}))
    errs = {}
    for kernel in ("xla", "fused"):
        out = tmp_path / kernel
        assert cli.main(["demo", "--backend", "mujoco", "--envs", "2", "--steps", "300", "--controller-kernel", kernel,
                         "--out", str(out)]) == 0
        errs[kernel] = json.loads((out / "metrics.json").read_text())["per_env"]["final_position_error"]
        assert bool(calls) == (kernel == "fused")
    np.testing.assert_allclose(errs["fused"], errs["xla"], rtol=1e-3, atol=1e-6)


def test_runtime_failure_exit_1(tmp_path, monkeypatch, capsys):
    import impedax.sim

    def boom(*a, **k):
        raise RuntimeError("simulated failure")

    monkeypatch.setattr(impedax.sim, "rollout", boom)
    assert cli.main(["demo", "--envs", "1", "--steps", "5", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "failed: RuntimeError: simulated failure" in err and "--debug" in err


def test_chunked_metrics_equal_one_rollout():
    """The MJX path's piecewise rollout (sim.rollout_pieces) has the metrics of one rollout (checked on the
    deterministic C engine)."""
    import jax

    from impedax import robots, sim

    env = sim.Env(robots.load("panda", scene="table"), task=sim.Wipe(move_start=0.05, score_start=0.05),
                  backend="mujoco")
    st = env.reset(jax.random.PRNGKey(1), 2)
    rec = ("active", "commanded_force", "contact_force")
    _, t_full, full = sim.rollout(env, st, sim.impedance_policy, sim.Gains.wiping(), 120, record=rec)
    _, t_merged, merged, times = sim.rollout_pieces(env, st, sim.impedance_policy, sim.Gains.wiping(), 120, 2, rec)
    assert set(merged) == set(full) and len(times) == 2
    for k in full:
        np.testing.assert_allclose(merged[k], np.asarray(full[k]), rtol=2e-5, atol=1e-7, err_msg=k)
    for k in rec:
        np.testing.assert_array_equal(t_merged[k], t_full[k])
    assert np.asarray(full["force_error"]).max() > 0  # the force terms were exercised


def test_evaluate_gains_file_against_baseline(tmp_path, capsys):
    g = tmp_path / "gains.json"
    g.write_text(json.dumps({"gains": {"stiffness": [900, 900, 900, 80, 80, 80], "nullspace_stiffness": 5.0}}))
    out = tmp_path / "eval"
    assert cli.main(["evaluate", "--envs", "3", "--steps", "150", "--gains", str(g), "--baseline",
                     "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["randomize"] == "robust" and set(m["runs"]) == {"gains", "default"}
    assert m["runs"]["gains"]["gains"]["stiffness"][0] == 900.0
    assert m["runs"]["default"]["gains"]["stiffness"][0] == 500.0
    a = m["runs"]["gains"]["per_env"]["rms_position_error"]
    b = m["runs"]["default"]["per_env"]["rms_position_error"]
    assert len(a) == 3 and a != b
    assert _png(out / "metrics.png")
    assert capsys.readouterr().out.count("env-steps/s") == 2


def test_tune_command_wiring(tmp_path, monkeypatch, capsys):
    """``impedax tune`` builds a reverse-differentiable MJX objective from the flags, writes the results and
    compares the gains on held-out C-backend envs. The optimisation itself (impedax.tuning.tune, ~2 min of
    MJX compile on a CPU) is replaced here; tests/test_tuning.py tests it."""
    import jax.numpy as jnp

    from impedax import tuning
    from impedax.sim import Gains

    seen = {}

    def fake_tune(objective, states, optimizer, n_iters, patience, progress, out_dir, projected):
        seen.update(projected=projected, n_steps=objective.n_steps, backend=objective.env.backend, iters=objective.env.model.opt.iterations,
                    dynamics_grad=objective.env.engine.dynamics_grad, kernel=objective.env.controller_kernel,
                    truncate=objective.truncate, parallel=objective.parallel, terms=set(objective.loss.weights),
                    batch=int(states.time.shape[0]), n_iters=n_iters,
                    k0=np.asarray(objective.space.constrain(objective.space.init()).stiffness))
        g = Gains.default(translational=800.0, rotational=70.0)
        hist = [dict(iteration=i, loss=2.0 - i, terms={}, grad_norm=0.1, env_steps=100 * (i + 1), wall_s=0.1 * i,
                     best=2.0 - i) for i in range(2)]
        return tuning.TuneResult(params=g, theta=None, best_loss=1.0, history=hist, stopped="iterations",
                                 compile_s=0.0)

    monkeypatch.setattr(tuning, "tune", fake_tune)
    out = tmp_path / "tune"
    assert cli.main(["tune", "--envs", "2", "--steps", "30", "--iterations", "2", "--stiffness", "300", "30",
                     "--eval-envs", "2", "--eval-steps", "100", "--truncate", "10", "--parallel", "--projected",
                     "--controller-kernel", "fused", "--out", str(out)]) == 0
    assert seen["kernel"] == "fused"  # the tuned env's forward rollouts run impedax.fused (was ignored before session 25)
    assert seen["projected"] and seen["backend"] == "mjx" and seen["iters"] == 1 and seen["n_steps"] == 30 and seen["batch"] == 2
    assert seen["truncate"] == 10 and seen["parallel"]
    assert seen["n_iters"] == 2
    np.testing.assert_allclose(seen["k0"], [300, 300, 300, 30, 30, 30], rtol=1e-5)  # --stiffness is the start
    assert float(tuning.load_gains(out / "gains.json").stiffness[0]) == 800.0  # one gains format
    assert json.loads((out / "gains.json").read_text())["meta"]["gains"]["stiffness"][0] == 800.0
    m = json.loads((out / "metrics.json").read_text())
    assert m["initial_gains"]["stiffness"][0] == 300.0 and m["tuned_gains"]["stiffness"][0] == 800.0
    assert set(m["held_out"]) == {"initial", "tuned"}
    assert len(m["held_out"]["tuned"]["per_env"]["rms_position_error"]) == 2
    assert _png(out / "learning_curve.png")
    assert "held-out envs x 100 steps" in capsys.readouterr().out
    # a contact task with the constraint solve's derivatives (impedax.sim.constraint_grad): accepted and wired
    assert cli.main(["tune", "--task", "wipe", "--envs", "1", "--steps", "20", "--iterations", "2", "--eval-envs", "1",
                     "--eval-steps", "50", "--dynamics-grad", "tree_constraints", "--out", str(tmp_path / "w")]) == 0
    assert seen["dynamics_grad"] == "tree_constraints" and seen["backend"] == "mjx"
    assert "force" in seen["terms"] and "force_continuous" not in seen["terms"]  # the task's own loss by default
    assert "note: in contact" not in capsys.readouterr().out  # 20 steps: no lift-off to speak of
    # over a longer horizon the measured advice for contact is printed: the continuous force, the full horizon
    assert cli.main(["tune", "--task", "wipe", "--envs", "1", "--steps", "100", "--iterations", "2", "--eval-envs", "0",
                     "--out", str(tmp_path / "w100")]) == 0
    assert "try --continuous-force without --truncate" in capsys.readouterr().out and seen["truncate"] is None
    assert cli.main(["tune", "--task", "wipe", "--envs", "1", "--steps", "100", "--iterations", "2", "--eval-envs", "0",
                     "--continuous-force", "--truncate", "50", "--parallel", "--out", str(tmp_path / "w50")]) == 0
    assert "try without --truncate" in capsys.readouterr().out and seen["truncate"] == 50
    assert "force_continuous" in seen["terms"] and "force" not in seen["terms"]  # the surrogate is differentiated
    assert cli.main(["tune", "--task", "wipe", "--envs", "1", "--steps", "100", "--iterations", "2", "--eval-envs", "0",
                     "--continuous-force", "--out", str(tmp_path / "wc")]) == 0
    assert "note:" not in capsys.readouterr().out  # following the advice: nothing to say

    # --method smoothed runs tuning.smoothing.smoothed through the driver (here replaced: its tests are test_smoothing's)
    def fake_run(method, problem, **kw):
        seen.update(method=method.name, cost=method.cost(problem), batch=problem.batch_size, iters=kw["max_iters"])
        x = np.asarray(problem.space.ravel(problem.space.init()))
        return SimpleNamespace(params=Gains.default(), x=x, best_val=1.0, stopped="iterations", compile_s=0.0,
                               history=[dict(iteration=0, loss=1.0, env_steps=seen["cost"], wall_s=0.1, best_val=1.0)])

    monkeypatch.setattr(tuning, "run", fake_run)
    assert cli.main(["tune", "--task", "wipe", "--envs", "2", "--steps", "20", "--iterations", "3", "--eval-envs", "1",
                     "--eval-steps", "50", "--method", "smoothed", "--projected", "--out", str(tmp_path / "s")]) == 0
    assert seen["method"] == "smoothed" and seen["iters"] == 3 and seen["cost"] == 2 * 2 * 2 * 20  # 2K = 4 rollouts
    assert cli.main(["tune", "--task", "wipe", "--envs", "2", "--steps", "20", "--iterations", "3", "--eval-envs", "1",
                     "--eval-steps", "50", "--method", "smoothed", "--smooth-alpha", "0", "--truncate", "10",
                     "--parallel", "--out", str(tmp_path / "s0")]) == 0
    assert seen["cost"] == 2 * 2 * 2 * 20  # values only: forward rollouts, not the 2 x B x T of windowed gradients
    assert cli.main(["tune", "--task", "wipe", "--envs", "2", "--steps", "20", "--iterations", "3", "--eval-envs", "1",
                     "--eval-steps", "50", "--method", "smoothed", "--smooth-alpha", "auto", "--truncate", "10",
                     "--parallel", "--out", str(tmp_path / "sa")]) == 0
    assert seen["cost"] == 2 * 2 * 2 * 2 * 20  # 'auto' weighs the derivatives in: the windowed reverse pass


def test_tune_params_schedule_and_residual_mlp_are_tuned_saved_and_run(tmp_path, monkeypatch):
    """``impedax tune --params``: the objective differentiates the chosen parameterisation with its policy
    (a schedule of --knots knots over the horizon; the residual MLP on the task's gains, starting at them), the
    answer is saved with its policy (demo/evaluate --gains run it) and run on the held-out C-engine envs. The
    optimisation is replaced (it returns the space's start with one change, so the file must hold the answer)."""
    from impedax import tuning
    from impedax.sim import policies

    seen = {}

    def fake_tune(objective, states, optimizer, n_iters, patience, progress, out_dir, projected):
        sp = objective.space
        p = sp.constrain(sp.init())
        seen.update(policy=objective.policy, n=int(sp.ravel(sp.init()).size), start=p)
        if isinstance(p, policies.ResidualMLP):  # a non-zero output bias: a policy other than its base
            w = list(p.weights)
            w[-1] = (w[-1][0], w[-1][1].at[0].set(0.5))
            p = p.replace(weights=w)
        hist = [dict(iteration=0, loss=1.0, terms={}, grad_norm=0.1, env_steps=40, wall_s=0.1, best=1.0)]
        return tuning.TuneResult(params=p, theta=None, best_loss=1.0, history=hist, stopped="iterations",
                                 compile_s=0.0)

    monkeypatch.setattr(tuning, "tune", fake_tune)
    common = ["tune", "--envs", "2", "--steps", "20", "--iterations", "1", "--eval-envs", "2", "--eval-steps", "30"]
    assert cli.main(common + ["--params", "schedule", "--knots", "4", "--out", str(tmp_path / "s")]) == 0
    assert seen["policy"] is policies.schedule_policy and seen["n"] == 4 * 14
    assert np.asarray(seen["start"].knots.stiffness).shape == (4, 6)
    assert abs(float(seen["start"].duration) - 20 * 0.001) < 1e-9  # the knots span the 20 ms horizon
    _, sched, meta = tuning.load_policy(tmp_path / "s" / "gains.json")
    assert isinstance(sched, policies.GainSchedule) and meta["params"] == "schedule"

    assert cli.main(common + ["--params", "residual_mlp", "--stiffness", "300", "30", "--out", str(tmp_path / "r")]) == 0
    assert seen["policy"] is policies.residual_mlp_impedance and seen["n"] == 1914
    np.testing.assert_allclose(seen["start"].base.stiffness, [300.0] * 3 + [30.0] * 3, rtol=1e-5)  # the flags' base
    policy, saved, _ = tuning.load_policy(tmp_path / "r" / "gains.json")
    assert policy is policies.residual_mlp_impedance and isinstance(saved, policies.ResidualMLP)
    assert float(saved.weights[-1][1][0]) == 0.5  # the answer, not the start
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert m["params"] == "residual_mlp" and m["n_parameters"] == 1914
    assert m["tuned_gains"]["policy_params"] == "ResidualMLP"
    # held out: the tuned policy, not the constant gains (its first stiffness is 1.65x the base's: other errors)
    ini, tun = (np.asarray(m["held_out"][k]["per_env"]["rms_position_error"]) for k in ("initial", "tuned"))
    assert ini.shape == tun.shape == (2,) and not np.allclose(ini, tun, rtol=1e-6)
    assert cli.main(common + ["--params", "mlp"]) == 2  # the plain MLP: the experiment's, not a CLI choice


def test_bench_builtin(tmp_path, capsys):
    assert cli.main(["bench", "--list"]) == 0
    assert "controller" in capsys.readouterr().out
    out = tmp_path / "bench"
    assert cli.main(["bench", "controller", "--calls", "300", "--batches", "1", "8", "--out", str(out)]) == 0
    r = json.loads((out / "bench_controller.json").read_text())
    assert r["single"]["calls"] == 300 and 0 < r["single"]["p50_us"] <= r["single"]["p99_us"] <= r["single"]["max_us"]
    assert [b["batch"] for b in r["batched"]] == [1, 8]
    assert all(b["per_batch_step_us"] > 0 for b in r["batched"])
    assert "p99 [us]" in capsys.readouterr().out
    assert cli.main(["bench", "closed-loop", "--quick", "--batches", "2", "--out", str(out)]) == 0
    r = json.loads((out / "bench_closed_loop.json").read_text())["results"]
    assert [x["batch"] for x in r] == [2] and r[0]["physics_env_steps_per_s"] > r[0]["closed_loop_env_steps_per_s"] > 0


def test_render_command(tmp_path):
    out = tmp_path / "render"
    assert cli.main(["render", "--envs", "2", "--steps", "200", "--width", "64", "--height", "48", "--fps", "10",
                     "--format", "gif", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == [2, 48, 2 * 64 + 2, 3]  # 2 frames of two tiles side by side
    assert (out / "rollout.gif").stat().st_size > 1000 and _png(out / "rollout.png")


def test_entry_points():
    """``python -m impedax`` exits with the CLI's codes; the ``impedax`` console script is installed."""
    r = subprocess.run([sys.executable, "-m", "impedax", "demo", "--envs", "0"], capture_output=True, text=True)
    assert r.returncode == 2 and "positive integer" in r.stderr
    script = Path(sys.executable).with_name("impedax")
    assert script.is_file(), "the 'impedax' console script is not installed: pip install ."
    r = subprocess.run([str(script), "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("impedax")
