"""``impedax.fused``: the control step as one kernel (Pallas) gives ``impedax.step``'s values, faults included.

The reference is ``impedax.step`` itself (the law, tested against the reference library's formulas in
``test_controller.py``); float64, so any difference beyond rounding is a bug of the lane program
(``impedax.lanes``) or of the kernel's loads and stores. The kernel runs in Pallas' interpreter here (no GPU):
5 robots in programs of 4, so the last program's masked rows are exercised. ``impl="lanes"`` is the same lane
program as XLA code (off a GPU the default is ``impedax.step`` itself, faster there).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import impedax as ix
from impedax import fused, lanes
from impedax.filters import FilterParams
from impedax.sim.env import Env

jax.config.update("jax_enable_x64", True)

N = 7
B = 5
F64 = jnp.float64


def _inputs(config, batch=(B,), seed=0, batched_command=True):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=batch + (4,))
    meas = ix.Measurement(q=jnp.asarray(rng.normal(size=batch + (N,))), dq=jnp.asarray(rng.normal(size=batch + (N,))),
                          position=jnp.asarray(0.3 * rng.normal(size=batch + (3,))),
                          orientation=jnp.asarray(q / np.linalg.norm(q, axis=-1, keepdims=True)),
                          jacobian=jnp.asarray(rng.normal(size=batch + (6, N))),
                          bias=jnp.asarray(rng.normal(size=batch + (N,))) if config.compensate_bias else None)
    cb = batch if batched_command else ()
    cq = rng.normal(size=cb + (4,))
    cmd = ix.Command.create(0.3 * rng.normal(size=cb + (3,)), cq / np.linalg.norm(cq, axis=-1, keepdims=True),
                            rng.normal(size=cb + (N,)), stiffness=rng.uniform(100, 800, cb + (6,)),
                            nullspace_stiffness=rng.uniform(0, 20, cb), wrench=rng.normal(size=cb + (6,)), dtype=F64)
    start = cmd.replace(position=cmd.position + 0.05, stiffness=0.5 * cmd.stiffness)
    state = ix.init(config, cmd, current=start)
    return state.replace(tau=jnp.asarray(rng.normal(size=batch + (N,)))), meas, cmd


def _assert_same(out, ref, rtol=1e-9):
    leaves, ref_leaves = jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(ref)
    assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(ref)
    for (path, r), x in zip(jax.tree_util.tree_flatten_with_path(ref)[0], leaves):
        assert x.shape == r.shape and x.dtype == r.dtype, path
        np.testing.assert_allclose(np.asarray(x, float), np.asarray(r, float), rtol=rtol, atol=rtol, err_msg=str(path))


CONFIGS = {
    "sim-default": Env.default_config(N),
    "damped-ee-frames": ix.ControllerConfig(
        n_joints=N, nullspace="damped", stiffness_frame="end_effector", wrench_frame="end_effector",
        compensate_bias=True, torque_limit=5.0, stiffness_max=600.0, wrench_min=-0.5, wrench_max=0.5,
        delta_tau_max=float("inf"), filter_pose=0.5, filter_stiffness=0.3),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_lane_program_matches_step(name):
    cfg = CONFIGS[name]
    s, m, c = _inputs(cfg)
    ref = jax.jit(lambda s, m, c: ix.step(cfg, s, m, c))(s, m, c)
    out = jax.jit(lambda s, m, c: fused.step(cfg, s, m, c, impl="lanes"))(s, m, c)
    _assert_same(out, ref)


def test_lane_program_broadcast_command_traced_filters_and_batch_shapes():
    """Shared (unbatched) inputs: a command for all robots and traced filter parameters; in the kernel they ride
    in the packed operand, repeated on every row (checked in the interpreter for the (2, 3) batch)."""
    cfg = CONFIGS["damped-ee-frames"]
    filt = FilterParams(jnp.asarray(0.2), jnp.asarray(0.9), jnp.asarray(0.4), jnp.asarray(1.0))
    for batch, batched_command in (((2, 3), False), ((), False), ((B,), True)):
        s, m, c = _inputs(cfg, batch=batch, batched_command=batched_command)
        ref = ix.step(cfg, s, m, c, filters=filt)
        out = jax.jit(lambda s, m, c, f: fused.step(cfg, s, m, c, f, impl="lanes"))(s, m, c, filt)
        _assert_same(out, ref)
        if batch == (2, 3):
            out = jax.jit(lambda s, m, c, f: fused.step(cfg, s, m, c, f, block=4, impl="interpret"))(s, m, c, filt)
            _assert_same(out, ref)


def _bad(m, c, s):
    """Five robots, four kinds of bad input: a NaN joint velocity, a negative gain with a NaN target, a zero
    command quaternion, a NaN in the rate limiter's memory; robot 4 is clean."""
    m = m.replace(dq=m.dq.at[0, 2].set(jnp.nan))
    c = c.replace(stiffness=c.stiffness.at[1, 0].set(-5.0), position=c.position.at[1, 1].set(jnp.nan),
                  orientation=c.orientation.at[2].set(0.0))
    s = s.replace(tau=s.tau.at[3, 4].set(jnp.nan))
    return m, c, s


def test_kernel_in_the_interpreter_matches_step_with_bad_input_and_in_a_scan():
    cfg = CONFIGS["sim-default"]
    s, m, c = _inputs(cfg)
    m, c, s = _bad(m, c, s)
    ref = jax.jit(lambda s, m, c: ix.step(cfg, s, m, c))(s, m, c)
    out = jax.jit(lambda s, m, c: fused.step(cfg, s, m, c, block=4, impl="interpret"))(s, m, c)
    _assert_same(out, ref)
    info = out[2]
    assert np.asarray(info.measurement_fault).tolist() == [True, False, False, False, False]
    assert np.asarray(info.command_fault).tolist() == [False, True, True, False, False]
    assert np.asarray(info.state_fault).tolist() == [False, False, False, True, False]
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(out[:2]))

    def rollout(step_fn):  # the state is the scan's carry: the kernel writes it in place (input_output_aliases)
        def body(st, k):
            tau, st, _ = step_fn(st, m.replace(q=m.q + 1e-3 * k), c)
            return st, tau
        return jax.jit(lambda st: jax.lax.scan(body, st, jnp.arange(3.0)))(s)

    _assert_same(rollout(lambda st, mm, cc: fused.step(cfg, st, mm, cc, block=4, impl="interpret")),
                 rollout(lambda st, mm, cc: ix.step(cfg, st, mm, cc)))


def test_derivatives_are_the_reference_steps():
    cfg = CONFIGS["sim-default"]
    s, m, c = _inputs(cfg)

    def loss(step_fn, k):
        tau, st, info = step_fn(s, m, c.replace(stiffness=k))
        return jnp.sum(tau ** 2) + jnp.sum(st.stiffness) + jnp.sum(info.tau_task)

    g_ref = jax.grad(lambda k: loss(lambda *a: ix.step(cfg, *a), k))(c.stiffness)
    g = jax.jit(jax.grad(lambda k: loss(lambda *a: fused.step(cfg, *a, impl="lanes"), k)))(c.stiffness)
    np.testing.assert_allclose(g, g_ref, rtol=1e-10, atol=1e-12)
    assert float(jnp.max(jnp.abs(g_ref))) > 0  # the loss depends on the gains
    t_ref = jax.jvp(lambda k: ix.step(cfg, s, m, c.replace(stiffness=k))[0], (c.stiffness,), (jnp.ones_like(g),))[1]
    t = jax.jvp(lambda k: fused.step(cfg, s, m, c.replace(stiffness=k), impl="interpret", block=4)[0],
                (c.stiffness,), (jnp.ones_like(g),))[1]
    np.testing.assert_allclose(t, t_ref, rtol=1e-10, atol=1e-12)


def test_errors_name_the_field_or_the_setting():
    s, m, c = _inputs(CONFIGS["sim-default"])
    for bad in (ix.ControllerConfig(n_joints=N, nullspace="exact"), ix.ControllerConfig(n_joints=N, nullspace="dynamic")):
        with pytest.raises(ValueError, match="no fused form"):
            fused.step(bad, s, m, c)
        assert not fused.supported(bad)
    with pytest.raises(ValueError, match="block must be a power of two"):
        fused.step(CONFIGS["sim-default"], s, m, c, block=48)
    with pytest.raises(ValueError, match="impl must be one of"):
        fused.step(CONFIGS["sim-default"], s, m, c, impl="cuda")
    with pytest.raises(ValueError, match="Measurement.jacobian"):
        fused.step(CONFIGS["sim-default"], s, m.replace(jacobian=m.jacobian[:, :5]), c)


# ------------------------------------------------------------------------- impedax.lanes on its own


def _lane_eval(fn, *xs, lane=4):
    """``fn`` (a single-sample function) through the lane evaluator on ``lane`` samples stacked on axis 0."""
    closed = jax.make_jaxpr(fn)(*[x[0] for x in xs])
    args = [lanes.lanes_of(np.empty(x.shape[1:]), lambda idx, x=x: x[(slice(None),) + idx]) for x in xs]
    outs = lanes.evaluate(closed, *args, lane_shape=(lane,))
    return [jnp.stack([l for _, l in lanes.from_lanes(o, (lane,), jnp.float64)], -1).reshape((lane,) + o.shape)
            for o in outs]


def test_lanes_structural_ops_reductions_and_products():
    rng = np.random.default_rng(1)
    a, b = jnp.asarray(rng.normal(size=(4, 3, 5))), jnp.asarray(rng.normal(size=(4, 5, 2)))

    def fn(a, b):
        p = a @ b  # dot_general
        t = jnp.concatenate([p.T, jnp.ones((2, 1))], axis=1)  # transpose, broadcast, concatenate
        top, rest = jnp.split(a, [1], axis=0)
        z = jnp.where(jnp.array(True), jnp.max(a, axis=1), jnp.min(a, axis=1))  # constant predicate, reductions
        w = jnp.arctan2(top[0], rest[1]) ** 3 + jnp.sum(jnp.sqrt(jnp.abs(b)), axis=0).mean()
        return t, z, w, jnp.linalg.norm(a[0])

    got = _lane_eval(fn, a, b)
    want = jax.vmap(fn)(a, b)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12)


def test_lanes_refuses_what_has_no_scalar_form():
    x = jnp.ones((4, 3))
    with pytest.raises(lanes.Unsupported, match="while"):
        _lane_eval(lambda v: jax.lax.fori_loop(0, jnp.int32(v[0] > 0) + 2, lambda i, y: 2 * y, v), x)
    with pytest.raises(lanes.Unsupported, match="svd"):
        _lane_eval(lambda v: jnp.linalg.svd(v.reshape(1, 3), compute_uv=False), x)


def test_vmap_joins_the_robot_axis_in_one_kernel():
    """The envs of a simulation: ``vmap`` over 3 envs of 2 arms each, the command shared by the envs (not mapped):
    one kernel for the 6 robots (``custom_vmap``: the same rule for both implementations), not a program per env,
    and ``impedax.step``'s values."""
    cfg = CONFIGS["sim-default"]
    s, m, c = _inputs(cfg, batch=(3, 2))
    c = jax.tree_util.tree_map(lambda x: x[0], c)
    axes = (0, 0, None)
    fn = {impl: jax.vmap(lambda s, m, c, impl=impl: fused.step(cfg, s, m, c, block=4, impl=impl), in_axes=axes)
          for impl in ("lanes", "pallas")}
    _assert_same(jax.jit(fn["lanes"])(s, m, c), jax.vmap(lambda s, m, c: ix.step(cfg, s, m, c), in_axes=axes)(s, m, c))
    text = str(jax.make_jaxpr(fn["pallas"])(s, m, c))  # traced, not compiled (no GPU here)
    assert text.count("pallas_call[") == 1 and "grid=(2,)" in text.replace(" ", "")


def test_nested_vmap_population_by_envs_is_one_kernel():
    """Black-box tuning's shape: ``vmap`` over a population of 2, each with its own command shared by its 3 envs
    of 2 arms (an inner ``vmap``): one kernel for all 12 robots and ``impedax.step``'s values (the kernel in
    Pallas' interpreter)."""
    cfg = CONFIGS["sim-default"]
    s, m, c = _inputs(cfg, batch=(2, 3, 2))
    c = jax.tree_util.tree_map(lambda x: x[:, 0], c)

    def nest(step):
        return jax.vmap(jax.vmap(step, in_axes=(0, 0, None)), in_axes=(0, 0, 0))

    f = nest(lambda s, m, c: fused.step(cfg, s, m, c, block=4, impl="interpret"))
    _assert_same(jax.jit(f)(s, m, c), nest(lambda s, m, c: ix.step(cfg, s, m, c))(s, m, c))
    assert str(jax.make_jaxpr(f)(s, m, c)).count("pallas_call[") == 1


def test_env_with_the_fused_controller_runs_the_same_closed_loop(monkeypatch):
    """``Env(controller_kernel="fused")``: MuJoCo's C engine in the loop, 2 envs (the lane program, forced: off a GPU
    the default is ``impedax.step``), the same trajectories as the default controller; a config the kernel cannot
    fuse is refused up front."""
    import impedax.robots as robots
    import impedax.sim as sim

    robot = robots.load("panda")
    calls, real = [], fused.step
    monkeypatch.setattr(fused, "step", lambda *a, **k: calls.append(1) or real(*a, **{**k, "impl": "lanes"}))
    out = {}
    for kernel in ("xla", "fused"):
        env = sim.Env(robot, task=sim.Reach(), backend="mujoco", controller_kernel=kernel)
        state = env.reset(jax.random.PRNGKey(1), 2)
        out[kernel] = sim.rollout(env, state, n_steps=30, record=("q", "tau"), metrics=False)[1]
    assert calls  # the fused env's control step is impedax.fused.step
    for name in ("q", "tau"):
        assert np.all(np.isfinite(out["fused"][name]))
        np.testing.assert_allclose(out["fused"][name], out["xla"][name], rtol=1e-4, atol=1e-4, err_msg=name)
    assert float(np.max(np.abs(out["xla"]["tau"]))) > 1.0  # the arm is driven, not at rest
    with pytest.raises(ValueError, match="controller_kernel='fused' needs"):
        sim.Env(robot, controller=Env.default_config(N, exact_solver="svd"), controller_kernel="fused")
    with pytest.raises(ValueError, match="controller_kernel must be"):
        sim.Env(robot, controller_kernel="pallas")


def test_off_a_gpu_the_default_is_impedax_step_itself():
    """Off a GPU ``fused.step`` runs ``impedax.step`` (faster there than the lane program): bit for bit."""
    assert jax.default_backend() == "cpu"
    cfg = CONFIGS["sim-default"]
    s, m, c = _inputs(cfg)
    out = jax.jit(lambda s, m, c: fused.step(cfg, s, m, c))(s, m, c)
    ref = jax.jit(lambda s, m, c: ix.step(cfg, s, m, c))(s, m, c)
    for x, r in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(r))
