"""Gain tuning: parameter transforms, gradients of MJX rollouts vs finite differences (free space and in
contact), the optax loop, and tuned gains on disk.

MJX on a 2-core CPU compiles a differentiable rollout in ~1 min: the MJX tests share one compiled objective
(a module fixture: 1 env, 20 control steps, a free-space and an in-contact state of the same shapes).
"""

import dataclasses
import json
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import impedax as ix
from impedax import tuning
from impedax.filters import FilterParams
from impedax.sim import Gains, Reach, Wipe, impedance_policy, rollout
from impedax.sim.env import Env
from impedax.sim.tasks import HomePose

jax.config.update("jax_enable_x64", True)

FAST = dict(filter_pose=1.0, filter_stiffness=1.0, filter_nullspace=1.0, filter_wrench=1.0, nullspace="damped")


# ------------------------------------------------------------------------------------------ transforms


@pytest.mark.parametrize("t", [tuning.LogScale(10.0, 5000.0), tuning.Softplus(0.0), tuning.Softplus(0.0, 500.0),
                               tuning.Bounded(1e-3, 1.0), tuning.Softplus(2.0)])
def test_transform_roundtrip_bounds_and_finite_gradients(t):
    lo, hi = t.bounds()
    top = 1e4 if math.isinf(hi) else hi
    x = jnp.asarray(np.geomspace(max(lo, 1e-3) + 1e-3 * (top - lo), top * 0.999, 9))
    np.testing.assert_allclose(t.forward(t.inverse(x)), x, rtol=1e-9)
    theta = jnp.linspace(-60.0, 60.0, 41)
    y = t.forward(theta)
    assert np.all(np.isfinite(y)) and np.all(y >= lo * (1 - 1e-12)) and np.all(y <= hi * (1 + 1e-12))
    g = jax.vmap(jax.grad(lambda th: t.forward(th)))(theta)
    assert np.all(np.isfinite(g)) and np.all(g >= 0)


def test_softplus_zero_edge_and_bounds_validation():
    t = tuning.Softplus(0.0, 500.0)
    th = t.inverse(0.0)  # on the bound: clipped just inside, finite
    assert np.isfinite(th) and 0.0 < float(t.forward(th)) < 1e-3
    with pytest.raises(ValueError, match="lo must be > 0"):
        tuning.LogScale(0.0, 1.0)
    with pytest.raises(ValueError, match="lo < hi"):
        tuning.Bounded(1.0, 1.0)
    with pytest.raises(ValueError, match="outside the bounds"):
        tuning.Space(Gains.default(translational=1e5),
                     Gains(tuning.LogScale(1.0, 1e4), tuning.Fixed(), tuning.Fixed(), tuning.Fixed()))


def test_space_pytrees_schedule_mlp_and_flat_view():
    g = Gains.default()
    sp = tuning.gains_space(g)
    np.testing.assert_allclose(sp.constrain(sp.init()).stiffness, g.stiffness, rtol=1e-9)
    lo, hi = sp.bounds()
    assert sp.size == 14 and lo.shape == hi.shape == (14,) and lo[0] == 10.0 and hi[3] == 500.0
    vec = sp.ravel(sp.init())
    for v in (vec, vec + 100.0, vec - 100.0):  # any flat vector maps inside the bounds
        p = sp.constrain(sp.unravel(v))
        k = np.asarray(p.stiffness)
        assert np.all(k >= lo[:6] * (1 - 1e-12)) and np.all(k <= hi[:6] * (1 + 1e-12))
    # a gain schedule: knot times fixed, per-knot gains tuned; a transform at an inner node covers a subtree
    times = jnp.asarray([0.0, 0.5, 1.0])
    sched = (times, jax.tree_util.tree_map(lambda x: jnp.stack([x] * 3), g))
    ssp = tuning.Space(sched, (tuning.Fixed(), Gains(tuning.LogScale(1.0, 1e4), tuning.LogScale(0.05, 4.0),
                                                      tuning.Softplus(0.0, 100.0), tuning.LogScale(0.05, 4.0))))
    assert ssp.size == 3 * 14
    out = ssp.constrain(jax.tree_util.tree_map(lambda x: x + 0.3, ssp.init()))
    np.testing.assert_array_equal(out[0], times)
    assert out[1].stiffness.shape == (3, 6) and not np.allclose(out[1].stiffness, sched[1].stiffness)
    # MLP weights: one Free() for the whole list of layers
    from impedax.sim import init_mlp
    w = init_mlp(jax.random.PRNGKey(0))
    msp = tuning.Space(w, tuning.Free())
    assert msp.size == sum(int(np.size(x)) for x in jax.tree_util.tree_leaves(w))
    back = msp.constrain(msp.unravel(msp.ravel(msp.init())))
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(w)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="prefix"):
        tuning.Space(g, (tuning.Free(), tuning.Free()))


def test_space_with_initial_warm_starts_the_same_space():
    sp = tuning.gains_space(Gains.default())
    g = Gains.default(translational=2000.0)
    warm = sp.with_initial(g)
    np.testing.assert_allclose(warm.constrain(warm.init()).stiffness, g.stiffness, rtol=1e-6)
    np.testing.assert_array_equal(warm.bounds()[0], sp.bounds()[0])
    v = sp.ravel(sp.init()) + 0.7  # the same map from unconstrained to physical parameters
    np.testing.assert_allclose(warm.constrain(warm.unravel(v)).stiffness, sp.constrain(sp.unravel(v)).stiffness)
    assert warm.size == sp.size and not np.allclose(warm.ravel(warm.init()), sp.ravel(sp.init()))
    sched = tuning.schedule_space(warm, 4, 0.3)  # every knot at the warm start
    np.testing.assert_allclose(sched.constrain(sched.init()).knots.stiffness, np.stack([g.stiffness] * 4), rtol=1e-6)
    with pytest.raises(ValueError, match="outside the bounds"):
        sp.with_initial(Gains.default(translational=1e5))
    with pytest.raises(ValueError, match="structure"):
        sp.with_initial((g, g))


def test_force_smooth_is_the_force_term_of_a_low_passed_force():
    T, B = 200, 2
    ctx = tuning.LossContext(dt=0.001, tau_max=jnp.ones((1, 7)), delta_tau_max=1.0, force_tau=0.02)
    t = np.arange(T) * 0.001
    chatter = 10.0 + 10.0 * np.sign(np.sin(2 * np.pi * t / 0.004))  # 0 / 20 N every 2 ms: mean 10 N
    traj = dict(contact_force=jnp.asarray(np.stack([np.full(T, 9.0), chatter], 1)[..., None]),
                commanded_force=jnp.full((T, B, 1), 10.0), active=jnp.ones((T, B, 1)))
    smooth = jax.jit(lambda tr: tuning.TERMS["force_smooth"](tr, ctx))(traj)  # traceable under jit
    raw = tuning.TERMS["force"](traj, ctx)
    np.testing.assert_allclose(smooth[0], raw[0], rtol=1e-9)  # a constant force: the same value (0.01)
    assert raw[1] > 0.9 and smooth[1] < 0.1 * raw[1]  # per-step chatter scored, its low-passed mean much less


def _tip_depth_reference(plane, offset, pos, quat):
    """The tip sphere's lowest point below the table top (``plane - offset - radius``, the flange height at touch
    minus the tool length), the sphere centred ``offset`` along the flange z axis (MuJoCo's rotation matrix)."""
    import mujoco

    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, float))
    centre = np.asarray(pos, float) + R.reshape(3, 3) @ np.array([0.0, 0.0, offset])
    return plane - offset - centre[2]  # (plane - L) - (centre_z - r), with offset = L - r


def test_force_continuous_is_the_force_term_away_from_events_and_continuous_across_them():
    from impedax.tuning.losses import tip_depth

    plane, offset, fade = 0.30, 0.085, 1e-4
    ctx = tuning.LossContext(dt=0.001, tau_max=jnp.ones((1, 7)), delta_tau_max=1.0, contact_plane_z=plane,
                             tool_offset=offset, contact_fade=fade)
    # tip depth of tilted flanges against MuJoCo's rotation of the tool axis
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(5, 4)) * [0.2, 1.0, 0.2, 0.2]
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    pos = np.column_stack([rng.normal(size=(5, 2)), plane + rng.normal(0, 0.01, 5)])
    got = tip_depth(dict(position=jnp.asarray(pos)[:, None, None], orientation=jnp.asarray(quats)[:, None, None]), ctx)
    want = [_tip_depth_reference(plane, offset, p, q) for p, q in zip(pos, quats)]
    np.testing.assert_allclose(np.asarray(got)[:, 0, 0], want, atol=1e-12)
    # pointing down: the depth is the plane height minus the flange height
    down = jnp.asarray([0.0, 1.0, 0.0, 0.0])

    def traj_of(z, f):  # (T, 1, 1) records of T steps at flange heights z and forces f
        T = len(z)
        return dict(position=jnp.asarray(np.column_stack([np.zeros((T, 2)), z]))[:, None, None],
                    orientation=jnp.broadcast_to(down, (T, 1, 1, 4)), contact_force=jnp.asarray(f)[:, None, None],
                    commanded_force=jnp.full((T, 1, 1), 10.0), active=jnp.ones((T, 1, 1)))

    deep = traj_of(plane - np.linspace(5e-4, 1e-3, 8), np.linspace(8.0, 12.0, 8))
    np.testing.assert_allclose(tuning.TERMS["force_continuous"](deep, ctx), tuning.TERMS["force"](deep, ctx),
                               rtol=1e-12)  # deeper than the fade everywhere: the force term itself
    # a lift-off moved by one step: the last contact step's 11 N at depth e, or no contact at height e
    for e in (1e-6, 1e-8):
        on = traj_of(plane - np.array([5e-4, e]), [10.0, 11.0])
        off = traj_of(plane - np.array([5e-4, -e]), [10.0, 0.0])
        raw = float(tuning.TERMS["force"](on, ctx)[0] - tuning.TERMS["force"](off, ctx)[0])
        cont = float(tuning.TERMS["force_continuous"](on, ctx)[0] - tuning.TERMS["force_continuous"](off, ctx)[0])
        assert raw < -0.4  # the scored term jumps by ~(1 - 0.01) / 2
        assert abs(cont) < 0.02 * e / 1e-6  # the surrogate's step shrinks with the depth (~f e / (fade f_cmd))
    loss = tuning.wiping_loss(continuous=True)
    assert "force_continuous" in loss.weights and {"position", "orientation"} <= set(loss.records)
    user = tuning.Loss(dict(force=2.0, tracking=0.5, mine=3.0), terms=dict(mine=lambda tr, c: tr["tau"][0, :, 0]),
                       records=("tau",))
    swapped = tuning.with_continuous_force(user)  # the same weights, the force term swapped, user terms kept
    assert swapped.weights == dict(force_continuous=2.0, tracking=0.5, mine=3.0)
    assert {"tau", "position", "orientation"} <= set(swapped.records) and swapped.terms["mine"] is user.terms["mine"]
    with pytest.raises(ValueError, match="no 'force' term"):
        tuning.with_continuous_force(tuning.tracking_loss())
    with pytest.raises(ValueError, match="contact_plane_z"):
        tuning.TERMS["force_continuous"](deep, tuning.LossContext(dt=0.001, tau_max=jnp.ones((1, 7)),
                                                                 delta_tau_max=1.0))


# ------------------------------------------------------------------------------------------ save / load


def test_save_load_roundtrip_into_command_and_config(tmp_path):
    g = Gains(jnp.asarray([700.0, 650.0, 0.0, 40.0, 45.0, 50.0]), jnp.asarray([0.8, 0.9, 1.0, 1.1, 1.2, 0.7]),
              jnp.asarray(3.5), jnp.asarray(0.6), jnp.asarray([50.0, 50.0, 30.0, 2.0, 2.0, 2.0]))
    f = FilterParams(*(jnp.asarray(x) for x in (0.5, 0.9, 0.99, 1.0)))
    p = tuning.WithFilters(g, f)
    path = tuning.save_gains(tmp_path / "g.json", p, meta=dict(loss=1.25))
    back, meta = tuning.load_gains(path, with_meta=True)
    assert meta["loss"] == 1.25 and isinstance(back, tuning.WithFilters) and isinstance(back.policy, Gains)
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(p)):
        np.testing.assert_array_equal(a, b)
    cmd = ix.Command.create(np.zeros((4, 3)), np.tile([1.0, 0, 0, 0], (4, 1)), np.zeros((4, 7)))
    cmd2 = tuning.apply_to_command(cmd, back)
    assert cmd2.stiffness.shape == (4, 6) and cmd2.damping.shape == (4, 6)
    np.testing.assert_array_equal(cmd2.stiffness[2], g.stiffness)
    ix.validate(ix.ControllerConfig(n_joints=7), command=cmd2)
    cfg = tuning.apply_to_config(ix.ControllerConfig(n_joints=7), back)
    assert (cfg.filter_nullspace, cfg.filter_stiffness, cfg.filter_pose, cfg.filter_wrench) == (0.5, 0.9, 0.99, 1.0)
    # a schedule and plain Gains too
    sched = (jnp.asarray([0.0, 1.0]), jax.tree_util.tree_map(lambda x: jnp.stack([x, 2 * x]), Gains.default()))
    back2 = tuning.load_gains(tuning.save_gains(tmp_path / "s.json", sched))
    assert isinstance(back2, tuple) and back2[1].stiffness.shape == (2, 6)
    (tmp_path / "bad.json").write_text(json.dumps(dict(format="other")))
    with pytest.raises(ValueError, match="not an impedax"):
        tuning.load_gains(tmp_path / "bad.json")


# ------------------------------------------------------------------------------------------ high-dimensional policies


def test_gain_schedule_blend_bounds_smoothness_and_files(tmp_path):
    from impedax.sim.policies import GainSchedule, schedule_policy

    g = Gains.default()
    sch = GainSchedule.constant(g, 16, 0.3)
    space = tuning.schedule_space(tuning.gains_space(g), 16, 0.3)
    assert space.size == 16 * 14 >= 100
    lo, hi = space.bounds()
    assert lo.shape == (224,) and lo[0] == 10.0 and hi[3] == 500.0 and hi[14 + 3] == 500.0  # per knot
    moved = space.constrain(jax.tree_util.tree_map(lambda x: x + 0.5, space.init()))
    assert moved.knots.stiffness.shape == (16, 6) and float(moved.duration) == 0.3
    assert np.all(np.asarray(moved.knots.stiffness)[:, 3:] <= 500.0) and np.all(np.asarray(moved.knots.stiffness)[:, :3] > 500.0)
    ts = np.linspace(-0.05, 0.35, 97)
    at = jax.vmap(sch.at)(jnp.asarray(ts))
    np.testing.assert_allclose(at.stiffness, np.broadcast_to(g.stiffness, (97, 6)), rtol=1e-12)  # partition of 1
    # random knots: every blend inside the knots' range, C1 in time (no jumps in the slope)
    k = jnp.asarray(np.random.default_rng(0).uniform(100.0, 1000.0, (16, 6)))
    sch2 = sch.replace(knots=sch.knots.replace(stiffness=k))
    v = np.asarray(jax.vmap(sch2.at)(jnp.asarray(ts)).stiffness)
    assert v.min() >= float(k.min()) - 1e-9 and v.max() <= float(k.max()) + 1e-9
    knot_t = np.arange(1, 15) * 0.3 / 15  # interior knots
    slope = jax.vmap(jax.jacfwd(lambda t: sch2.at(t).stiffness))
    left, right = np.asarray(slope(jnp.asarray(knot_t - 1e-9))), np.asarray(slope(jnp.asarray(knot_t + 1e-9)))
    assert np.max(np.abs(left - right)) < 1e-4 * np.max(np.abs(left))  # C1: no slope jump at the knots
    # a held schedule runs the same closed loop as the fixed gains (C engine)
    env = Env(load_robot("panda"), task=Reach(), backend="mujoco")
    run = lambda pol, p: rollout(env, env.reset(jax.random.PRNGKey(0), 2), pol, p, 30,  # noqa: E731
                                 record=("tau",), metrics=False)[1]["tau"]
    np.testing.assert_allclose(run(schedule_policy, sch), run(impedance_policy, g), rtol=1e-9, atol=1e-9)
    # the one gains file format names the policy; load_policy gives it back with the parameters
    pol, back, _ = tuning.load_policy(tuning.save_gains(tmp_path / "s.json", sch2))
    assert pol is schedule_policy and isinstance(back, GainSchedule)
    np.testing.assert_array_equal(back.knots.stiffness, k)


def test_mlp_policy_has_over_1000_parameters_and_roundtrips(tmp_path):
    from impedax.sim import init_mlp, mlp_variable_impedance

    w = init_mlp(jax.random.PRNGKey(0))
    assert tuning.Space(w, tuning.Free()).size >= 1000
    path = tuning.save_gains(tmp_path / "mlp.json", w, policy="mlp")
    pol, back, _ = tuning.load_policy(path)
    assert pol is mlp_variable_impedance
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(w)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="does not name its policy"):
        tuning.load_policy(tuning.save_gains(tmp_path / "w.json", w))
    with pytest.raises(ValueError, match="unknown policy"):
        tuning.save_gains(tmp_path / "x.json", w, policy="nope")


def test_residual_mlp_starts_at_its_base_and_scales_it_in_closed_form(tmp_path):
    """residual_mlp_impedance on the C engine: at init (zero output layer) the closed loop is the base gains'
    one; with a bias-only output layer ``c`` it is the loop of the constant gains ``base * exp(s tanh(c))``
    (stiffness from outputs 0-5, damping factors, or the explicit damping where the base has it, from 6-11);
    with random weights the recorded stiffness varies per step inside ``[base e^-s, base e^s]``; the file
    names its policy and round-trips."""
    from impedax.sim import ResidualMLP, init_residual_mlp, residual_mlp_impedance

    env = Env(load_robot("panda"), task=Reach(), backend="mujoco")
    st = env.reset(jax.random.PRNGKey(0), 2)
    run = lambda pol, p, rec="tau": rollout(env, st, pol, p, 30, record=(rec,), metrics=False)[1][rec]  # noqa: E731
    c = jnp.asarray(np.linspace(-1.5, 1.2, 12))
    for base in (Gains.default(translational=400.0), Gains.of([400.0] * 3 + [40.0] * 3, [1.0] * 6, 10.0, 1.0,
                                                             damping=[30.0] * 3 + [3.0] * 3)):
        p = init_residual_mlp(jax.random.PRNGKey(1), base, max_log_scale=0.7)
        assert isinstance(p, ResidualMLP) and tuning.Space(p.weights, tuning.Free()).size == 1900
        np.testing.assert_allclose(run(residual_mlp_impedance, p), run(impedance_policy, base), rtol=1e-9, atol=1e-9)
        w, _ = p.weights[-1]
        biased = p.replace(weights=p.weights[:-1] + [(w, c)])
        f = np.exp(0.7 * np.tanh(np.asarray(c)))
        if base.damping is None:
            scaled = Gains.of(np.asarray(base.stiffness) * f[:6], np.asarray(base.damping_factors) * f[6:], 10.0, 1.0)
        else:
            scaled = Gains.of(np.asarray(base.stiffness) * f[:6], base.damping_factors, 10.0, 1.0,
                              damping=np.asarray(base.damping) * f[6:])
        np.testing.assert_allclose(run(residual_mlp_impedance, biased), run(impedance_policy, scaled), rtol=1e-9,
                                   atol=1e-9)
    rng = np.random.default_rng(0)
    wild = p.replace(weights=[(jnp.asarray(rng.normal(size=w.shape) * 3), jnp.asarray(rng.normal(size=b.shape)))
                              for w, b in p.weights])
    k = np.asarray(run(residual_mlp_impedance, wild, "stiffness"))  # (T, B, 6)
    lo, hi = np.asarray(base.stiffness) * np.exp(-0.7), np.asarray(base.stiffness) * np.exp(0.7)
    assert np.all(k >= lo - 1e-9) and np.all(k <= hi + 1e-9) and np.std(k[:, 0, 0]) > 1.0
    pol, back, _ = tuning.load_policy(tuning.save_gains(tmp_path / "r.json", wild))
    assert pol is residual_mlp_impedance and isinstance(back, ResidualMLP)
    np.testing.assert_array_equal(back.weights[0][0], wild.weights[0][0])
    np.testing.assert_array_equal(back.base.damping, base.damping)


def test_cli_demo_and_evaluate_run_schedule_and_mlp_gains_files(tmp_path):
    """``impedax demo/evaluate --gains FILE`` run the policy the file names (C engine, tiny sizes)."""
    from impedax.cli import main
    from impedax.sim import init_mlp
    from impedax.sim.policies import GainSchedule

    sch = GainSchedule.constant(Gains.default(translational=300.0), 4, 0.02)
    sch = sch.replace(knots=sch.knots.replace(stiffness=sch.knots.stiffness.at[-1, :3].set(900.0)))
    fs = tuning.save_gains(tmp_path / "sched.json", sch)
    fm = tuning.save_gains(tmp_path / "mlp.json", init_mlp(jax.random.PRNGKey(0)), policy="mlp")
    common = ["--backend", "mujoco", "--envs", "2", "--steps", "20", "--task", "reach", "--no-progress"]
    assert main(["evaluate", "--gains", str(fs), "--out", str(tmp_path / "e")] + common) == 0
    runs = json.loads((tmp_path / "e" / "metrics.json").read_text())["runs"]
    assert runs["gains"]["gains"] == dict(policy_params="GainSchedule", n_params=4 * 14 + 1)  # + the duration
    assert main(["demo", "--gains", str(fm), "--out", str(tmp_path / "d")] + common) == 0
    assert json.loads((tmp_path / "d" / "metrics.json").read_text())["gains"]["n_params"] >= 1000
    assert main(["demo", "--gains", str(fm), "--stiffness", "100", "10", "--out", str(tmp_path / "x")] + common) == 2
    from impedax.sim import init_residual_mlp

    fr = tuning.save_gains(tmp_path / "rmlp.json", init_residual_mlp(jax.random.PRNGKey(0), Gains.default()))
    assert main(["evaluate", "--gains", str(fr), "--out", str(tmp_path / "r")] + common) == 0
    g = json.loads((tmp_path / "r" / "metrics.json").read_text())["runs"]["gains"]["gains"]
    assert g["policy_params"] == "ResidualMLP" and g["n_params"] >= 1900


# ------------------------------------------------------------------------------------------ loop logic


class _Quadratic:
    """A duck-typed objective (no simulation) for the loop's bookkeeping."""

    def __init__(self, space):
        self.space, self.n_steps, self.compile_s = space, 10, {"value_and_grad": 0.0}

    def compile(self, state, methods):
        return self.compile_s

    def value_and_grad(self, theta, state):
        f = lambda th: (sum(jnp.sum((x - 1.0) ** 2) for x in th), {"q": jnp.asarray(0.0)})  # noqa: E731
        return jax.value_and_grad(f, has_aux=True)(theta)


def test_tune_loop_budget_early_stop_and_files(tmp_path):
    sp = tuning.Space(jnp.zeros(3), tuning.Free())
    state = type("S", (), {"time": jnp.zeros(4)})()  # 4 envs x 10 steps = 40 env-steps per iteration
    res = tuning.tune(_Quadratic(sp), state, optax.sgd(0.1), n_iters=1000, budget_env_steps=400, progress=False,
                      out_dir=tmp_path)
    assert res.stopped == "budget" and len(res.history) == 10 and res.history[-1]["env_steps"] == 400
    losses = [h["loss"] for h in res.history]
    assert all(b < a for a, b in zip(losses, losses[1:]))
    assert json.loads((tmp_path / "loss_curve.json").read_text())["history"][3]["loss"] == losses[3]
    np.testing.assert_allclose(tuning.load_gains(tmp_path / "best_params.json"), res.params)
    res = tuning.tune(_Quadratic(sp), state, optax.sgd(1.0), n_iters=1000, patience=3, progress=False)
    assert res.stopped == "early_stop" and len(res.history) < 10  # sgd(1.0) oscillates: no improvement


# ------------------------------------------------------------------------------------------ driver and methods


class _Batch(NamedTuple):
    time: jnp.ndarray  # (B,)
    shift: jnp.ndarray  # (B, 3): each env moves the optimum (a noisy objective with fresh draws)


class _NoisyEnv:
    randomization, backend, impl = None, "mjx", "jax"
    engine = type("E", (), {"traceable": True})()
    model = type("M", (), {"opt": type("O", (), {"iterations": 1})()})()

    def reset(self, key, n, randomization=None):
        return _Batch(jnp.zeros(n), 0.3 * jax.random.normal(key, (n, 3)))


class _NoisyQuadratic(tuning.Objective):
    """An Objective whose rollout is a quadratic (no simulation): the real vmapped/compiled plumbing,
    optimum at 1 + mean(shift)."""

    def __init__(self):
        self.env, self.space, self.n_steps = _NoisyEnv(), tuning.Space(jnp.zeros(3), tuning.Free()), 10
        self.compile_s, self._compiled, self.truncate = {}, {}, None

    def rollout_loss(self, theta, state):
        x = theta[0]
        return jnp.mean(jnp.sum((x - 1.0 - state.shift) ** 2, -1)), {"q": jnp.asarray(0.0)}


def test_objective_many_value_and_grad_equals_single_learners():
    obj = _NoisyQuadratic()
    prob = tuning.Problem(obj, batch_size=4)
    st = prob.draw_many(jax.random.PRNGKey(1), 3)
    assert st.shift.shape == (3, 4, 3)
    xs = jnp.asarray(np.random.default_rng(0).normal(size=(3, 3)))
    (ls, _), gs = obj.many_value_and_grad(xs, st)
    for i in range(3):
        one = jax.tree_util.tree_map(lambda a: a[i], st)
        (l1, _), g1 = obj.value_and_grad(obj.space.unravel(xs[i]), one)
        np.testing.assert_allclose(ls[i], l1, rtol=1e-12)
        np.testing.assert_allclose(gs[i], obj.space.ravel(g1), rtol=1e-12)


def test_driver_budget_history_validation_and_snapshots():
    obj = _NoisyQuadratic()
    prob = tuning.Problem(obj, batch_size=8)  # fresh envs per iteration
    val = obj.env.reset(jax.random.PRNGKey(99), 256)
    res = tuning.run(tuning.methods.gradient(optax.adam(0.1)), prob, budget_env_steps=50 * 80, validation=val)
    h = res.history
    assert res.stopped == "budget" and len(h) == 50 and h[-1]["env_steps"] == 50 * 80 == res.env_steps
    assert all(b["wall_s"] > a["wall_s"] for a, b in zip(h, h[1:])) and all(r["dt_s"] > 0 for r in h)
    # fresh draws: the training losses are noisy, the validation loss falls towards the noise floor
    x_opt = 1.0 + np.mean(np.asarray(val.shift), 0)
    assert res.best_val < 0.2 * h[0]["val"][0] and np.linalg.norm(res.x - x_opt) < 0.3
    s, w, x, v = res.at(env_steps=h[9]["env_steps"])
    assert s <= h[9]["env_steps"] and v >= res.best_val and res.at(env_steps=0) is None
    assert res.compile_s >= 0 and res.eval_s > 0
    res = tuning.run(tuning.methods.gradient(optax.sgd(0.0)), prob, max_iters=100, validation=val, patience=3)
    assert res.stopped == "early_stop" and len(res.history) == 4  # lr 0: no improvement after the first
    res = tuning.run(tuning.methods.gradient(), prob, time_limit_s=0.0, max_iters=10)
    assert res.stopped == "time" and len(res.history) == 1 and np.isnan(res.best_val)
    with pytest.raises(ValueError, match="budget"):
        tuning.run(tuning.methods.gradient(), prob)


class _CornerQuadratic(_NoisyQuadratic):
    """Optimum beyond the upper bound of elements 0, 1 (log x -> log 100, bound 10), inside for element 2
    (x = 2), and at y = 10 for a Softplus(0, 50) element started at its bound 0 (a zero stiffness)."""

    def __init__(self):
        super().__init__()
        self.space = tuning.Space((jnp.ones(3), jnp.asarray(0.0)), (tuning.LogScale(0.1, 10.0), tuning.Softplus(0.0, 50.0)))

    def rollout_loss(self, theta, state):
        x, y = self.space.constrain(theta)
        target = jnp.log(jnp.asarray([100.0, 100.0, 2.0]))
        return jnp.sum((jnp.log(x) - target) ** 2) + (y - 10.0) ** 2 * 0.01 + 0.0 * jnp.sum(state.shift), \
            {"q": jnp.asarray(0.0)}


def test_projected_gradient_reaches_bounds_in_finite_steps():
    obj = _CornerQuadratic()
    assert obj.space.box_mask().tolist() == [True] * 4
    assert tuning.gains_space().box_mask().all() and not tuning.Space(jnp.zeros(2), tuning.Free()).box_mask().any()
    prob = tuning.Problem(obj, batch_size=2)
    val = obj.env.reset(jax.random.PRNGKey(9), 2)
    x = {}
    for proj in (False, True):
        res = tuning.run(tuning.methods.gradient(optax.adam(0.1), projected=proj), prob, max_iters=80, validation=val)
        x[proj], y = obj.space.constrain(obj.space.unravel(res.x))
        np.testing.assert_allclose(x[proj][2], 2.0, rtol=2e-2)  # the interior optimum either way
        if proj:  # on the bound, and away from the zero bound to the interior optimum
            np.testing.assert_allclose(x[proj][:2], 10.0, rtol=1e-4)
            np.testing.assert_allclose(float(y), 10.0, rtol=0.05)
        else:  # the sigmoid approaches the bound only asymptotically and leaves theta = logit(1e-6) slowly
            assert np.all(x[proj][:2] < 9.9) and float(y) < 8.0
    # one plain SGD step: z moves by -lr dL/dz (forward differences of L(theta(z)) at z0: y's z0 is on the box's
    # edge, where a central difference would reach outside), then stays in the box
    from impedax.tuning.methods import _from_box

    meth = tuning.methods.gradient(optax.sgd(1e-3), clip_norm=None, projected=True)
    s0 = meth.init(prob, obj.space.ravel(obj.space.init()), jax.random.PRNGKey(0))
    s1, _ = meth.update(prob, s0, jax.random.PRNGKey(1))
    mask = jnp.asarray(obj.space.box_mask())
    f = lambda z: float(obj.rollout_loss(obj.space.unravel(_from_box(z, mask)), val)[0])  # noqa: E731
    z0, h = np.asarray(s0["z"]), 1e-7
    fd = np.asarray([(f(z0 + h * e) - f(z0)) / h for e in np.eye(z0.size)])
    np.testing.assert_allclose((z0 - np.asarray(s1["z"])) / 1e-3, fd, rtol=1e-4, atol=1e-5)
    # K learners in one program, each projected
    res = tuning.run(tuning.methods.many(2, optax.adam(0.1), lr_scales=[1.0, 0.5], projected=True), prob, max_iters=80,
                     validation=val)
    xm, ym = obj.space.constrain(obj.space.unravel(res.x))
    np.testing.assert_allclose(xm[:2], 10.0, rtol=1e-4)
    np.testing.assert_allclose(xm[2], 2.0, rtol=2e-2)
    np.testing.assert_allclose(float(ym), 10.0, rtol=0.05)
    big = tuning.methods.gradient(optax.sgd(100.0), clip_norm=None, projected=True)
    s2, _ = big.update(prob, big.init(prob, obj.space.ravel(obj.space.init()), None), jax.random.PRNGKey(1))
    assert np.all(np.abs(np.asarray(s2["z"])) <= 2.0) and np.any(np.abs(np.asarray(s2["z"])) == 2.0)


def test_tune_projected_reaches_the_bound():
    sp = tuning.Space(jnp.ones(2), tuning.LogScale(0.1, 10.0))

    class Corner(_Quadratic):  # optimum beyond the upper bound (log x -> log 100) for both elements
        def value_and_grad(self, theta, state):
            f = lambda th: (jnp.sum((jnp.log(sp.constrain(th)) - jnp.log(100.0)) ** 2), {"q": jnp.asarray(0.0)})  # noqa: E731
            return jax.value_and_grad(f, has_aux=True)(theta)

    state = type("S", (), {"time": jnp.zeros(2)})()
    k = {p: np.asarray(tuning.tune(Corner(sp), state, optax.adam(0.1), n_iters=60, progress=False, projected=p).params)
         for p in (False, True)}
    np.testing.assert_allclose(k[True], 10.0, rtol=1e-4)
    assert np.all(k[False] < 9.9)


def test_driver_warmup_is_timed_apart_and_leaves_the_run_unchanged():
    obj = _NoisyQuadratic()
    prob = tuning.Problem(obj, batch_size=8)
    val = obj.env.reset(jax.random.PRNGKey(99), 64)
    kw = dict(max_iters=5, validation=val, key=jax.random.PRNGKey(3))
    calls = []
    base = tuning.methods.gradient(optax.adam(0.1))
    counted = dataclasses.replace(base, update=lambda p, s, k: (calls.append(1), base.update(p, s, k))[1])
    a = tuning.run(counted, prob, **kw)
    assert len(calls) == 5 and a.warmup_s == 0.0
    b = tuning.run(counted, prob, warmup=True, **kw)
    assert len(calls) == 5 + 6 and b.warmup_s > 0  # one discarded update first
    np.testing.assert_array_equal([h["loss"] for h in a.history], [h["loss"] for h in b.history])
    np.testing.assert_array_equal(a.x, b.x)
    assert a.env_steps == b.env_steps and a.best_val == b.best_val
    calls.clear()  # a method whose update mutates its state: the warm-up only draws a batch
    c = tuning.run(dataclasses.replace(counted, pure=False), prob, warmup=True, **kw)
    assert len(calls) == 5 and c.warmup_s > 0
    assert not tuning.blackbox.bo().pure and tuning.blackbox.cmaes(4).pure and tuning.methods.many(2).pure


def test_many_learners_return_all_and_the_best_by_validation():
    obj = _NoisyQuadratic()
    prob = tuning.Problem(obj, batch_size=8)
    val = obj.env.reset(jax.random.PRNGKey(99), 256)
    m = tuning.methods.many(3, optax.adam(0.1), lr_scales=[0.0, 0.1, 1.0])
    res = tuning.run(m, prob, max_iters=30, validation=val)
    assert res.final_x.shape == (3, 3) and len(res.final_val) == 3 and res.env_steps == 30 * 3 * 80
    assert np.argmin(res.final_val) == 2 and res.final_val[0] > res.final_val[1] > res.final_val[2]
    np.testing.assert_allclose(res.final_x[0], 0.0)  # lr scale 0: never moved
    # the answer: the best validation loss over learners and iterations (the last snapshot)
    assert res.best_val <= min(res.final_val) and res.snapshots[-1][3] == res.best_val
    np.testing.assert_allclose(float(obj.population(res.x[None], val)[0][0]), res.best_val, rtol=1e-12)
    # multi-start: learners 1..K-1 start at x0 + spread x N(0, 1) (learner 0 at x0), in projected mode too
    for proj in (False, True):
        ms = tuning.methods.many(4, optax.adam(0.1), init_spread=0.5, projected=proj).init(prob, jnp.zeros(3),
                                                                                         jax.random.PRNGKey(5))
        starts = np.asarray(ms["x"])
        np.testing.assert_array_equal(starts[0], 0.0)
        assert np.all(np.abs(starts[1:]) > 0) and 0.1 < np.std(starts[1:]) < 1.5
        assert len({tuple(r) for r in starts.round(6)}) == 4
    # task variants: one Randomization per learner (here any object the env's reset accepts)
    prob_v = tuning.Problem(obj, batch_size=8, variants=["a", "b", "c"])
    assert prob_v.draw_many(jax.random.PRNGKey(0), 3).shift.shape == (3, 8, 3)
    with pytest.raises(ValueError, match="variants"):
        prob_v.draw_many(jax.random.PRNGKey(0), 2)


@pytest.mark.parametrize("name", ["cmaes", "sep_cmaes", "snes", "random", "bo"])
def test_blackbox_methods_behind_the_driver(name):
    obj = _NoisyQuadratic()
    prob = tuning.Problem(obj, batch_size=8)
    val = obj.env.reset(jax.random.PRNGKey(99), 256)
    kw = dict(n_init=4) if name == "bo" else dict(popsize=8)
    if name in ("bo", "random"):
        kw["box"] = 2.0  # the optimum (1, 1, 1) in a box of [-2, 2]^3
    m = tuning.METHODS[name](**kw)
    iters = 12 if name == "bo" else 20
    res = tuning.run(m, prob, max_iters=iters, validation=val)
    per = 1 if name == "bo" else 8
    assert res.env_steps == iters * per * 80 and len(res.history) == iters
    v0 = float(obj.population(jnp.zeros((1, 3)), val)[0][0])  # the start x0 = 0: loss about 3
    assert res.best_val < 0.5 * v0, (res.best_val, v0)


# ------------------------------------------------------------------------------------------ MJX gradients


def _assert_grad_matches_fd(obj, states, eps_rel, eps_abs, theta=None, seed=0):
    """Reverse-mode gradient vs central finite differences (float64) along directions u: g.u == dL/du.

    Two directions: the gradient itself (catches a wrong scale or sign) and a Gaussian one, made orthogonal
    to the gradient, so that AD says dL/du = 0 exactly and the finite difference measures the component of
    the true gradient that AD missed (any wrong entry shows up: u mixes every coordinate). 4 rollouts.
    """
    sp = obj.space
    theta = sp.init() if theta is None else theta
    (v, terms), g = obj.value_and_grad(theta, states)
    g = np.asarray(sp.ravel(g))
    assert np.isfinite(float(v)) and np.all(np.isfinite(g)) and np.linalg.norm(g) > 0
    x0 = np.asarray(sp.ravel(theta))
    # the compiled value_and_grad program (a forward-only program would be one more compile)
    f = lambda x: float(obj.value_and_grad(sp.unravel(jnp.asarray(x)), states)[0][0])  # noqa: E731
    scale = np.maximum(np.abs(x0) * eps_rel, eps_abs)  # per-coordinate step scale
    gs = g * scale  # the gradient in the scaled coordinates
    r = np.random.default_rng(seed).normal(size=g.size)
    r -= (r @ gs) / (gs @ gs) * gs
    for u in (gs / np.linalg.norm(gs), r / np.linalg.norm(r)):
        step = scale * u
        fd = (f(x0 + step) - f(x0 - step)) / 2.0  # = dL/dh along (scale * u)
        ad = float(g @ step)
        ref = max(abs(fd), 1e-3 * float(np.linalg.norm(gs)))
        assert abs(ad - fd) <= 1e-4 * ref + 1e-12, (u, ad, fd)
    return float(v), terms


ALL_TERMS = dict(force=1.0, tracking=0.3, orientation=0.3, effort=1.0, torque_rate=0.1, overshoot=0.1, settling=0.1)


@pytest.fixture(scope="module")
def table():
    """One compiled differentiable objective for the free-space and the contact checks: the wiping Panda on
    the table (randomized payload, joint damping and friction; only the pad collides, as in the panda_wipe
    set-up), 1 env x 20 steps, truncation and checkpointing on, physical parameters with z stiffness exactly 0. Two B = 1 states of the same
    shapes: ``contact`` starts pressed on the table (settled 2.5 s on the C engine with the sim's default,
    filtered controller), ``free`` starts from the robot's home pose, above the table (no contact in 20 ms)."""
    from impedax.sim import Randomization
    from impedax.sim.tool import wiping_robot

    robot = wiping_robot("panda")  # table scene, compliant spherical pad on the flange
    gains = Gains.wiping()
    pre = Env(robot, task=Wipe(move_start=1e9), backend="mujoco")
    st, traj, _ = rollout(pre, pre.reset(jax.random.PRNGKey(0), 1), impedance_policy, gains, 2500,
                          record=("q", "position", "orientation", "contact_force"), metrics=False)
    assert abs(float(traj["contact_force"][-1, 0, 0]) - 10.0) < 1.0  # settled, pressing 10 N
    task = Wipe(speed=0.1, move_start=0.0, score_start=0.0, surface_z=pre.task.surface_z, start_xy=pre.task.start_xy)
    env = tuning.make_env(robot, task=task, controller=ix.ControllerConfig(n_joints=7, **FAST), contacts="tool",
                          randomization=Randomization(payload_mass=(0.0, 0.3), joint_damping_scale=(0.7, 1.3),
                                                      friction_scale=(0.7, 1.3)))
    free = env.reset(jax.random.PRNGKey(2), 1)  # from the home pose, above the table
    env.home = HomePose(q=np.asarray(traj["q"][-1, 0]), position=np.asarray(traj["position"][-1, 0]),
                        orientation=np.asarray(traj["orientation"][-1, 0]))
    contact = env.reset(jax.random.PRNGKey(1), 1)
    # physical parameters directly (Free): the gradient at K_z = 0 exactly must be finite
    space = tuning.Space(gains, Gains(tuning.Free(), tuning.Fixed(), tuning.Free(), tuning.Free(), tuning.Free()))
    assert float(space.constrain(space.init()).stiffness[2]) == 0.0
    obj = tuning.Objective(env, space, tuning.Loss(ALL_TERMS), n_steps=20, truncate=20, checkpoint=True)
    return obj, free, contact


@pytest.mark.slow
def test_gradient_in_free_space_and_in_contact_matches_finite_differences(table):
    obj, free, contact = table
    sp = obj.space
    # at K_z = 0 exactly the gradient is finite (in contact: the force loop's axis)
    (_, _), g0 = obj.value_and_grad(sp.init(), contact)
    assert np.all(np.isfinite(np.asarray(sp.ravel(g0))))
    # finite differences where every probe keeps K_z >= 0 (a negative stiffness is an invalid command: the
    # controller substitutes a safe one, a jump no derivative describes)
    theta = sp.unconstrain(sp.initial.replace(stiffness=sp.initial.stiffness.at[2].set(2e-3)))
    v, terms = _assert_grad_matches_fd(obj, free, eps_rel=1e-5, eps_abs=1e-3, theta=theta)
    assert set(terms) == set(ALL_TERMS)
    assert abs(float(terms["force"]) - 1.0) < 1e-9  # no contact force at all: free space the whole time
    v, terms = _assert_grad_matches_fd(obj, contact, eps_rel=1e-5, eps_abs=1e-3, theta=theta)  # roundoff-limited below
    assert float(terms["force"]) < 0.1  # in contact the whole time: |f - 10 N| / 10 N small


@pytest.mark.slow
def test_tune_and_driver_decrease_loss(table, tmp_path):
    """The plain loop (tune) and the driver's gradient method on the compiled objective of the gradient test."""
    obj, free, _ = table
    # relative steps, elementwise (the parameters are physical: N/m next to damping ratios)
    rel = optax.stateless(lambda u, p: jax.tree_util.tree_map(lambda a, b: a * jnp.abs(b), u, p))  # K_z stays 0
    opt = optax.chain(optax.adam(0.03), rel)
    res = tuning.tune(obj, free, opt, n_iters=3, clip_norm=None, progress=False, out_dir=tmp_path)
    losses = [h["loss"] for h in res.history]
    assert len(losses) == 3 and losses[0] > losses[1] > losses[2], losses
    g = tuning.load_gains(tmp_path / "best_params.json")
    np.testing.assert_allclose(g.stiffness, res.params.stiffness, rtol=1e-12)
    (loss_best, _), _ = obj.value_and_grad(obj.space.unconstrain(g), free)
    np.testing.assert_allclose(float(loss_best), res.best_loss, rtol=1e-6)
    prob = tuning.Problem(obj, batch_size=1, fresh=False)
    prob._fixed[1] = free
    r = tuning.run(tuning.methods.gradient(opt, clip_norm=None), prob, max_iters=3)
    np.testing.assert_allclose([h["loss"] for h in r.history], losses, rtol=1e-9)  # the same three steps
    assert r.env_steps == 3 * 20 and r.stopped == "iterations"


def load_robot(name, scene=None):
    from impedax.robots import load
    return load(name, scene=scene)


def test_filter_env_passes_traced_filters_to_the_controller():
    """FilterEnv with WithFilters(p) runs exactly the closed loop of a config with those filter values
    (C engine: the same jitted controller path, cheap), and other filter values change it."""
    robot = load_robot("panda")
    p = dict(filter_pose=0.3, filter_stiffness=0.6, filter_nullspace=0.8, filter_wrench=1.0)
    gains = Gains.default()
    ref_env = Env(robot, controller=Env.default_config(7, **p), task=Reach(), backend="mujoco")
    f_env = tuning.FilterEnv(robot, controller=Env.default_config(7), task=Reach(), backend="mujoco")
    key = jax.random.PRNGKey(3)
    fp = FilterParams(jnp.asarray(0.8), jnp.asarray(0.6), jnp.asarray(0.3), jnp.asarray(1.0))
    run = lambda env, params: rollout(env, env.reset(key, 2), impedance_policy, params, 30,  # noqa: E731
                                      record=("position", "tau"), metrics=False)[1]
    a, b = run(ref_env, gains), run(f_env, tuning.WithFilters(gains, fp))
    np.testing.assert_allclose(b["tau"], a["tau"], rtol=1e-9, atol=1e-9)
    c = run(f_env, tuning.WithFilters(gains, fp.replace(pose=jnp.asarray(0.99))))
    assert np.max(np.abs(c["tau"] - a["tau"])) > 1e-3


def test_driver_counts_the_validations_env_steps_apart():
    """K candidates x the validation batch x its horizon per validation, in ``val_env_steps`` (not in
    ``env_steps``); ``eval_every=0`` validates once, after the last iteration."""
    obj = _NoisyQuadratic()
    prob = tuning.Problem(obj, batch_size=8)
    val = obj.env.reset(jax.random.PRNGKey(99), 256)
    per = obj.env_steps(val, obj.n_steps)  # one candidate on the validation batch
    m = tuning.methods.many(3, optax.adam(0.1))
    res = tuning.run(m, prob, max_iters=30, validation=val, val_pad=5)  # padded copies are not counted
    assert res.env_steps == 30 * 3 * 80 and res.val_env_steps == 30 * 3 * per
    assert res.val_env_steps_at(res.history[9]["env_steps"]) == 10 * 3 * per and res.val_env_steps_at(0) == 0
    res = tuning.run(m, prob, max_iters=30, validation=val, eval_every=7)
    assert [h["iteration"] for h in res.history if "val" in h] == [0, 7, 14, 21, 28, 29]
    assert res.val_env_steps == 6 * 3 * per
    once = tuning.run(m, prob, budget_env_steps=30 * 3 * 80, validation=val, eval_every=0)
    assert [h["iteration"] for h in once.history if "val" in h] == [29] and once.val_env_steps == 3 * per
    assert once.best_val == min(once.final_val)
    with pytest.raises(ValueError, match="eval_every"):
        tuning.run(m, prob, max_iters=3, validation=val, eval_every=0, patience=2)


def test_driver_finalists_rescored_on_a_larger_batch():
    """``run(finalists=n, final_validation=...)``: the n best validated answers, re-scored on the final batches
    (losses averaged by batch size, here against the closed form), the best there returned and its env-steps
    counted."""
    obj = _NoisyQuadratic()
    prob = tuning.Problem(obj, batch_size=8)
    val = obj.env.reset(jax.random.PRNGKey(95), 2)  # a noisy first stage: its best is not the best
    finals = [obj.env.reset(jax.random.PRNGKey(7), 64), obj.env.reset(jax.random.PRNGKey(8), 192)]
    m = tuning.methods.many(6, optax.sgd(0.05), init_spread=1.0)
    res = tuning.run(m, prob, max_iters=3, validation=val, eval_every=0, finalists=3, final_validation=finals,
                     key=jax.random.PRNGKey(1))
    st = res.final_stage
    order = np.argsort(res.final_val)[:3]
    np.testing.assert_allclose(st["val1"], np.asarray(res.final_val)[order])
    shifts = np.concatenate([np.asarray(b.shift) for b in finals])  # 256 envs: the weighted mean by hand
    xs = np.asarray(res.final_x)[order]
    want = [np.mean(np.sum((x - 1.0 - shifts) ** 2, -1)) for x in xs]
    np.testing.assert_allclose(st["val2"], want, rtol=1e-10)
    assert st["n"] == 3 and st["envs"] == 256 and st["chosen"] == int(np.argmin(want)) == 1
    np.testing.assert_array_equal(res.x, xs[1])
    assert np.isclose(res.best_val, min(want)) and res.snapshots[-1][3] == min(res.final_val)  # snapshots: stage 1
    np.testing.assert_array_equal(st["first_stage_best"], xs[0])
    per_val, per_final = obj.env_steps(val, obj.n_steps), obj.env_steps(finals[0], obj.n_steps) * 4
    assert st["env_steps"] == 3 * per_final and res.val_env_steps == 6 * per_val + 3 * per_final
    assert res.val_env_steps_at(res.env_steps) == res.val_env_steps
    # distinct answers only: two learners that never move are one finalist, however often they are validated
    still = tuning.run(tuning.methods.many(2, optax.sgd(0.1), lr_scales=[0.0, 0.0]), prob, max_iters=4,
                       validation=val, finalists=3, final_validation=finals[0])
    assert still.final_stage["n"] == 1 and still.val_env_steps == 4 * 2 * per_val + per_final // 4
    for kw in (dict(finalists=2), dict(final_validation=val), dict(finalists=-1, final_validation=val)):
        with pytest.raises(ValueError, match="finalists"):
            tuning.run(m, prob, max_iters=1, validation=val, **kw)
    with pytest.raises(ValueError, match="finalists"):
        tuning.run(m, prob, max_iters=1, finalists=2, final_validation=val)


def test_many_learners_averaged_iterates():
    """``many(average=D)``: the descent is the same, the answers are bias-corrected EMAs of the iterates, and on
    noisy gradients (8 fresh envs each) the average lies closer to the optimum than the last iterate."""
    obj = _NoisyQuadratic()
    prob = tuning.Problem(obj, batch_size=8)
    val = obj.env.reset(jax.random.PRNGKey(99), 256)
    x_opt = 1.0 + np.mean(np.asarray(val.shift), 0)
    key = jax.random.PRNGKey(3)
    plain = tuning.run(tuning.methods.many(4, optax.sgd(0.3)), prob, max_iters=60, key=key)
    avg = tuning.run(tuning.methods.many(4, optax.sgd(0.3), average=0.9), prob, max_iters=60, key=key)
    last = np.asarray(plain.final_x)
    assert avg.history[-1]["loss"] == plain.history[-1]["loss"]  # the same descent
    # the answers: the bias-corrected EMA of the iterates, by hand over two updates
    m = tuning.methods.many(2, optax.sgd(0.3), average=0.9)
    s0 = m.init(prob, jnp.zeros(3), jax.random.PRNGKey(0))
    s1, _ = m.update(prob, s0, jax.random.PRNGKey(1))
    s2, _ = m.update(prob, s1, jax.random.PRNGKey(2))
    want = (0.9 * 0.1 * np.asarray(s1["x"]) + 0.1 * np.asarray(s2["x"])) / (0.1 * 0.9 + 0.1)
    np.testing.assert_allclose(m.candidates(s2), want, rtol=1e-6)
    err_last = np.linalg.norm(last - x_opt, axis=1).mean()
    err_avg = np.linalg.norm(np.asarray(avg.final_x) - x_opt, axis=1).mean()
    assert err_avg < 0.6 * err_last
    # projected: the average stays in the box and the bias correction makes the first answer the first iterate
    pm = tuning.methods.many(2, optax.adam(0.1), projected=True, average=0.99)
    cobj = _CornerQuadratic()
    cp = tuning.Problem(cobj, batch_size=2)
    s0 = pm.init(cp, cobj.space.ravel(cobj.space.init()), jax.random.PRNGKey(0))
    s1, _ = pm.update(cp, s0, jax.random.PRNGKey(1))
    np.testing.assert_allclose(pm.candidates(s1), s1["x"], rtol=1e-6, atol=1e-9)
    with pytest.raises(ValueError, match="average"):
        tuning.methods.many(2, average=1.0)
