"""Time-parallel truncated rollouts (:mod:`impedax.sim.windows`) on the real drivers, with a toy physics.

The windows logic is independent of the physics, so these tests run :func:`rollout_windows` and
:func:`impedax.sim.rollout` (the real ``_run`` loop, MJX's ``lax.scan`` loop, remat and truncation) over a
toy env whose step is a damped spring tracking a moving reference (no MJX compile: milliseconds). They
check the trajectory against the sequential rollout, the gradient against the sequential truncated one
and against an independent NumPy reference (each window simulated from its start state, central finite
differences), a loss that couples steps across window edges, per-env parameters and the tuning objective's
accounting; and the cut at contact events (``rollout(cut_at_contact=True)``: each env's gradient history cut after a
step in which its contact changed) against a NumPy reference that restarts each env from its nominal state there.
The MJX version of the same equalities is ``experiments/bench_gradients.py --variants
.../windows:W`` (it reports the gradient's agreement with the sequential truncated one).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from impedax.sim.mjx_backend import MJXBackend
from impedax.sim.rollout import rollout
from impedax.sim.state import SimState
from impedax.sim.windows import check_window, rollout_windows

jax.config.update("jax_enable_x64", True)

DT = 0.01


class _ToyEngine:
    """The MJX backend's drivers (scan loop, remat, truncation) without MJX physics."""

    traceable = True
    loop = MJXBackend.loop
    checkpoint = MJXBackend.checkpoint
    truncate = MJXBackend.truncate
    cut_envs = MJXBackend.cut_envs
    jit = MJXBackend.jit


def _reference(t):
    return jnp.stack([jnp.sin(3.0 * t), jnp.cos(2.0 * t)], -1)


class _ToyEnv:
    """B envs of a unit mass in 2-D, u = k (r(t) - x) - d v (params (k, d), or (B, 2) per env), semi-implicit
    Euler; records ``tracking_error`` (x - r) and ``tau`` (u)."""

    def __init__(self):
        self.engine, self._cache, self._tau_max, self.control_dt = _ToyEngine(), {}, np.ones((1, 2)), DT
        self.home = type("Home", (), {"position": np.zeros((1, 3))})()

    def reset(self, key, batch):
        x0 = jax.random.normal(key, (batch, 2))
        z = jnp.zeros((batch,))
        return SimState(physics=dict(x=x0, v=jnp.zeros_like(x0)), controller=None, task=None, model=None,
                        time=z, contact_force=z[:, None], key=jax.random.split(key, batch))

    def step(self, st, params, policy, jit=False):
        k, d = (params[:, :1], params[:, 1:]) if params.ndim == 2 else (params[0], params[1])
        x, v, t = st.physics["x"], st.physics["v"], st.time
        u = k * (_reference(t) - x) - d * v
        v = v + DT * u
        x = x + DT * v
        new = dataclasses.replace(st, physics=dict(x=x, v=v), time=t + DT)
        return new, dict(tracking_error=x - _reference(t + DT), tau=u)


def _policy(obs, params, key):  # never called by the toy env; a hashable policy for the caches
    return params


class _PerEnv:
    batched_params = True

    def __call__(self, obs, params, key):
        return params


def _loss(traj):
    """Tracking plus a torque-rate term: couples consecutive steps, also across window edges."""
    e, u = traj["tracking_error"], traj["tau"]
    return jnp.mean(e ** 2) + 0.01 * jnp.mean(jnp.diff(u, axis=0) ** 2)


REC = ("tracking_error", "tau")


@pytest.fixture(scope="module")
def toy():
    env = _ToyEnv()
    return env, env.reset(jax.random.PRNGKey(0), 3), jnp.asarray([40.0, 3.0])


@pytest.mark.parametrize("checkpoint", [False, True])
def test_trajectory_and_gradient_equal_sequential_truncation(toy, checkpoint):
    env, st, p = toy
    T, W = 24, 6
    _, seq, _ = rollout(env, st, _policy, p, T, record=REC, metrics=False, jit=False)
    _, par = rollout_windows(env, st, _policy, p, T, W, record=REC, checkpoint=checkpoint)
    for r in REC:
        assert par[r].shape == seq[r].shape == (T, 3, 2)
        np.testing.assert_allclose(par[r], seq[r], rtol=1e-12, atol=1e-12)

    def seq_loss(q, truncate):
        return _loss(rollout(env, st, _policy, q, T, record=REC, metrics=False, truncate=truncate,
                             checkpoint=checkpoint, jit=False)[1])

    g_par = jax.grad(lambda q: _loss(rollout_windows(env, st, _policy, q, T, W, record=REC,
                                                     checkpoint=checkpoint, jit=False)[1]))(p)
    g_trunc = jax.grad(seq_loss)(p, W)
    g_full = jax.grad(seq_loss)(p, None)
    np.testing.assert_allclose(g_par, g_trunc, rtol=1e-10)
    # truncation changes the gradient here (the test would not notice a window that leaks nothing)
    assert np.max(np.abs(np.asarray(g_par - g_full))) > 1e-3 * np.max(np.abs(np.asarray(g_full)))


def _numpy_step(x, v, t, kk, dd):
    """One step of the toy in NumPy, written apart from the JAX env: ``(x, v, t, tracking error, u)``."""
    r = np.stack([np.sin(3.0 * t), np.cos(2.0 * t)], -1)
    u = kk * (r - x) - dd * v
    v = v + DT * u
    x = x + DT * v
    t = t + DT
    return x, v, t, x - np.stack([np.sin(3.0 * t), np.cos(2.0 * t)], -1), u


def _numpy_truncated_gradient(x0, k, d, T, W, h=1e-6):
    """Independent reference: the nominal trajectory gives each window's start (x, v, t); the truncated
    loss sums each window's loss simulated from that fixed start; its gradient by central differences."""
    def sim(x, v, t, kk, dd, n):
        es, us = [], []
        for _ in range(n):
            x, v, t, e, u = _numpy_step(x, v, t, kk, dd)
            es.append(e)
            us.append(u)
        return x, v, t, es, us

    starts, x, v, t = [], x0.copy(), np.zeros_like(x0), np.zeros(x0.shape[0])
    for _ in range(T // W):
        starts.append((x, v, t))
        x, v, t, _, _ = sim(x, v, t, k, d, W)

    def truncated(kk, dd):
        es, us = [], []
        for (xs, vs, ts) in starts:
            _, _, _, e, u = sim(xs, vs, ts[:, None], kk, dd, W)
            es += e
            us += u
        e, u = np.stack(es), np.stack(us)
        return np.mean(e ** 2) + 0.01 * np.mean(np.diff(u, axis=0) ** 2)

    return np.array([(truncated(k + h, d) - truncated(k - h, d)) / (2 * h),
                     (truncated(k, d + h) - truncated(k, d - h)) / (2 * h)])


def test_gradient_matches_independent_numpy_truncated_reference(toy):
    env, st, p = toy
    T, W = 30, 10
    g = jax.grad(lambda q: _loss(rollout_windows(env, st, _policy, q, T, W, record=REC, jit=False)[1]))(p)
    ref = _numpy_truncated_gradient(np.asarray(st.physics["x"]), 40.0, 3.0, T, W)
    np.testing.assert_allclose(g, ref, rtol=1e-6)


class _ToyContactEnv(_ToyEnv):
    """The toy with a "contact": the normal force is ``x[0] - WALL`` where positive (a spring wall), so that
    contact is made and lost along the rollout, at other steps in each env."""

    WALL = 0.3

    def step(self, st, params, policy, jit=False):
        new, out = super().step(st, params, policy, jit)
        f = jnp.maximum(new.physics["x"][:, :1] - self.WALL, 0.0)
        return dataclasses.replace(new, contact_force=f), dict(out, contact_force=f)


def _numpy_cut_gradient(x0, k, d, T, h=1e-6):
    """Independent reference: the nominal trajectory marks each env's event steps (its contact force zero on one
    side of the step and positive on the other) and the state after them; the cut loss simulates with the
    perturbed gains and puts each env back on its nominal state after each of its events; its gradient by
    central differences."""
    def sim(kk, dd, nominal=None):
        x, v, t, f = x0.copy(), np.zeros_like(x0), 0.0, np.zeros(x0.shape[0])
        es, us, states = [], [], []
        for i in range(T):
            x, v, t, e, u = _numpy_step(x, v, t, kk, dd)
            es.append(e)
            us.append(u)
            f_new = np.maximum(x[:, 0] - _ToyContactEnv.WALL, 0.0)
            if nominal is not None:
                ev, xn, vn = nominal[i]
                x, v = np.where(ev[:, None], xn, x), np.where(ev[:, None], vn, v)
            states.append(((f > 0) != (f_new > 0), x.copy(), v.copy()))
            f = f_new
        e, u = np.stack(es), np.stack(us)
        return np.mean(e ** 2) + 0.01 * np.mean(np.diff(u, axis=0) ** 2), states

    _, nominal = sim(k, d)
    n_events = sum(int(ev.sum()) for ev, _, _ in nominal)

    def cut(kk, dd):
        return sim(kk, dd, nominal)[0]

    g = np.array([(cut(k + h, d) - cut(k - h, d)) / (2 * h), (cut(k, d + h) - cut(k, d - h)) / (2 * h)])
    return g, n_events


def test_cut_at_contact_matches_independent_numpy_reference():
    env = _ToyContactEnv()
    st = env.reset(jax.random.PRNGKey(3), 4)
    p, T = jnp.asarray([40.0, 3.0]), 60

    def loss(q, cut):
        return _loss(rollout(env, st, _policy, q, T, record=REC, metrics=False, jit=False, cut_at_contact=cut)[1])

    g_cut, g_full = jax.grad(loss)(p, True), jax.grad(loss)(p, False)
    ref, n_events = _numpy_cut_gradient(np.asarray(st.physics["x"]), 40.0, 3.0, T)
    assert n_events >= 4  # contact made and lost along the rollout (else the test would see no cut)
    np.testing.assert_allclose(g_cut, ref, rtol=1e-6)
    np.testing.assert_allclose(loss(p, True), loss(p, False), rtol=1e-14)  # the values are unchanged
    assert np.max(np.abs(np.asarray(g_cut - g_full))) > 1e-2 * np.max(np.abs(np.asarray(g_full)))


def test_per_env_parameters_and_final_state(toy):
    env, st, p = toy
    per_env = jnp.stack([p, p * 1.5, p * 0.5])  # (B, 2)
    fin_seq, seq, _ = rollout(env, st, _PerEnv(), per_env, 12, record=REC, metrics=False, jit=False)
    fin_par, par = rollout_windows(env, st, _PerEnv(), per_env, 12, 4, record=REC)
    np.testing.assert_allclose(par["tau"], seq["tau"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fin_par.physics["x"], fin_seq.physics["x"], rtol=1e-12)
    np.testing.assert_allclose(fin_par.time, fin_seq.time, rtol=1e-12)


def test_window_must_divide_the_horizon(toy):
    env, st, p = toy
    assert check_window(300, 50) == 6
    for bad in (0, 7):
        with pytest.raises(ValueError, match="window"):
            rollout_windows(env, st, _policy, p, 20, bad, record=REC)


def test_objective_parallel_windows_options_and_env_step_accounting():
    from impedax import tuning
    from impedax.sim import tasks

    e = tasks.get("panda_track")
    robot = e.load_robot()
    env = tuning.make_env(robot, task=e.make_task(), **e.env_kwargs(robot))  # built, never compiled here
    space, loss = e.gains_space(), e.loss()
    with pytest.raises(ValueError, match="truncate"):
        tuning.Objective(env, space, loss, 20, parallel=True)
    with pytest.raises(ValueError, match="divide"):
        tuning.Objective(env, space, loss, 20, truncate=7, parallel=True)
    seq = tuning.Objective(env, space, loss, 20, truncate=5)
    par = tuning.Objective(env, space, loss, 20, truncate=5, parallel=True)
    assert seq.gradient_env_steps(8) == 8 * 20 and par.gradient_env_steps(8) == 2 * 8 * 20
    prob = tuning.Problem(par, batch_size=8)
    assert tuning.methods.gradient().cost(prob) == 2 * 8 * 20
    assert tuning.methods.many(3).cost(prob) == 3 * 2 * 8 * 20
    assert prob.env_steps(8) == 8 * 20  # forward rollouts (black-box methods) are not windowed
