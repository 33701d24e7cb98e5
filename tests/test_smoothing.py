"""Descent on a randomized-smoothing objective (impedax.tuning.smoothing) against closed forms.

No simulation: duck-typed objectives through the real Problem / driver / compiled-population plumbing. The
smoothed gradient of a step and of a quadratic have closed forms; a staircase loss (zero derivative almost
everywhere) is where the simulation's derivatives cannot move and the smoothed estimate must.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from impedax import tuning
from impedax.tuning import smoothing

jax.config.update("jax_enable_x64", True)


class _Batch(NamedTuple):
    time: jnp.ndarray  # (B,)


class _Env:
    randomization, backend, impl = None, "mjx", "jax"
    engine = type("E", (), {"traceable": True})()
    model = type("M", (), {"opt": type("O", (), {"iterations": 1})()})()

    def reset(self, key, n, randomization=None):
        return _Batch(jnp.zeros(n))


class _Fn(tuning.Objective):
    """An Objective whose rollout loss is ``fn(x)`` of the flat parameters (Free transforms: y = theta)."""

    def __init__(self, fn, d, space=None):
        self.env, self.n_steps, self.fn = _Env(), 10, fn
        self.space = space or tuning.Space(jnp.zeros(d), tuning.Free())
        self.compile_s, self._compiled, self.truncate = {}, {}, None

    def rollout_loss(self, theta, state):
        return self.fn(self.space.ravel(theta)) + 0.0 * jnp.sum(state.time), {"q": jnp.asarray(0.0)}


C = jnp.asarray([0.2, -0.4, 0.1])
W = jnp.asarray([1.0, 2.0, 0.5])


def _step(x):  # sum_i w_i H(x_i - c_i): zero derivative everywhere it has one
    return jnp.sum(W * (x > C).astype(x.dtype))


def _quad(x):
    return jnp.sum(W * (x - C) ** 2)


def test_zeroth_order_estimate_is_the_smoothed_gradient_of_a_step_and_first_order_misses_it():
    y, sigma, pairs = np.asarray([0.3, -0.5, 0.4]), 0.25, 20_000
    u = (y - np.asarray(C)) / sigma
    exact = np.asarray(W) * np.exp(-0.5 * u * u) / np.sqrt(2 * np.pi) / sigma  # d/dy E[H(y + s eps - c)] = w phi(u) / s
    obj = _Fn(_step, 3)
    prob = tuning.Problem(obj, batch_size=2)
    eps = jax.random.normal(jax.random.PRNGKey(3), (pairs, 3), jnp.float64)
    mask = jnp.zeros(3, bool)
    ys, thetas = smoothing._perturb(jnp.asarray(y), eps, sigma, mask)
    (losses, _), grads = obj.population_value_and_grad(thetas, prob.draw(jax.random.PRNGKey(0)))
    g1, g0 = smoothing._estimates(losses, grads, ys, eps, sigma, mask)
    np.testing.assert_array_equal(np.asarray(g1), 0.0)  # AD of a step: zero
    # standard error of the mean of (dL / 2 sigma) eps: |dL| <= sum(W), so <= 3.5 / (2 sigma sqrt(pairs))
    se = float(np.sum(np.asarray(W))) / (2 * sigma * np.sqrt(pairs))
    np.testing.assert_allclose(np.asarray(g0), exact, atol=4 * se)
    assert np.linalg.norm(exact) > 20 * se  # the comparison can fail: the signal is far above the noise


def test_both_estimates_of_a_quadratic_are_its_gradient():
    y, sigma, pairs = jnp.asarray([0.3, -0.5, 0.4]), 0.2, 4000
    exact = np.asarray(2 * W * (y - C))
    obj = _Fn(_quad, 3)
    st = tuning.Problem(obj, batch_size=2).draw(jax.random.PRNGKey(0))
    eps = jax.random.normal(jax.random.PRNGKey(4), (pairs, 3), jnp.float64)
    mask = jnp.zeros(3, bool)
    ys, thetas = smoothing._perturb(y, eps, sigma, mask)
    (losses, _), grads = obj.population_value_and_grad(thetas, st)
    # population_value_and_grad is value_and_grad per vector
    (l0, _), gr0 = obj.value_and_grad(obj.space.unravel(thetas[5]), st)
    np.testing.assert_allclose(losses[5], l0, rtol=1e-12)
    np.testing.assert_allclose(grads[5], obj.space.ravel(gr0), rtol=1e-12)
    g1, g0 = smoothing._estimates(losses, grads, ys, eps, sigma, mask)
    np.testing.assert_allclose(np.asarray(g1), exact, rtol=1e-10)  # antithetic pairs: exact for a quadratic
    # (L+ - L-) / 2 sigma = g . eps exactly, so g0 = mean((g . eps) eps): unbiased, error ~ |g| / sqrt(pairs)
    np.testing.assert_allclose(np.asarray(g0), exact, atol=5 * np.linalg.norm(exact) / np.sqrt(pairs))


def _staircase(x):
    # a quadratic bowl quantised into flat terraces 0.05 wide: the derivative is 0 almost everywhere
    return jnp.sum(jnp.floor(20.0 * (x - 1.0) ** 2) / 20.0)


@pytest.mark.parametrize("alpha, moves", [(0.5, True), (0.0, True), (1.0, False)])
def test_smoothed_descends_a_staircase_that_the_simulations_derivative_cannot(alpha, moves):
    obj = _Fn(_staircase, 3)
    prob = tuning.Problem(obj, batch_size=2)
    val = prob.draw(jax.random.PRNGKey(9), 2)
    x0 = jnp.zeros(3)  # loss 3.0, the optimum 0 at x = 1
    m = smoothing.smoothed(optax.adam(0.05), pairs=4, sigma=0.2, alpha=alpha)
    res = tuning.run(m, prob, x0, max_iters=60, validation=val)
    if moves:
        assert res.best_val < 0.2, res.best_val
        assert np.all(np.abs(res.x - 1.0) < 0.3)
    else:  # the first-order estimate alone is the derivative of the terraces: zero, no step
        assert res.best_val == pytest.approx(3.0) and np.allclose(res.x, 0.0)
    plain = tuning.run(tuning.methods.gradient(optax.adam(0.05)), prob, x0, max_iters=20, validation=val)
    assert plain.best_val == pytest.approx(3.0)  # the plain gradient method does not move either


def test_cost_accounting_projection_and_forward_only_mode():
    space = tuning.Space(jnp.ones(3), tuning.LogScale(0.1, 10.0))  # box coordinates with projected=True

    class Loud(_Fn):
        def population_value_and_grad(self, vecs, state):
            raise AssertionError("alpha = 0 must not run a reverse pass")

    obj = Loud(lambda x: jnp.sum((x - 50.0) ** 2), 3, space=space)  # theta = 50: z = 2 - 4e-22, the bound
    prob = tuning.Problem(obj, batch_size=3)
    m = smoothing.smoothed(optax.sgd(5.0), pairs=2, sigma=0.5, alpha=0.0, projected=True, batch_size=3)
    res = tuning.run(m, prob, jnp.zeros(3), max_iters=20)
    assert res.env_steps == 20 * m.cost(prob) == 20 * 2 * 2 * 3 * 10  # 2K rollouts of 3 envs x 10 steps
    assert [h["env_steps"] for h in res.history][:2] == [120, 240]
    z = 4 * jax.nn.sigmoid(res.x) - 2  # the box coordinate: clipped to [-2, 2], so at the bound, not past it
    assert np.all(np.asarray(z) <= 2.0 + 1e-9) and np.max(np.asarray(z)) > 1.999 and np.mean(np.asarray(z)) > 1.0
    # with a reverse pass the cost is the gradient's (2x with time-parallel windows: Problem.gradient_env_steps)
    m1 = smoothing.smoothed(pairs=3, alpha=0.5)
    assert m1.cost(prob) == 2 * 3 * prob.gradient_env_steps(3)
    info = smoothing.smoothed(pairs=2, sigma=lambda i: 0.3 / (1 + i), alpha=0.5).update(
        tuning.Problem(_Fn(_quad, 3), batch_size=2), smoothing.smoothed(pairs=2).init(
            tuning.Problem(_Fn(_quad, 3), batch_size=2), jnp.zeros(3), None), jax.random.PRNGKey(0))[1]
    assert info["sigma"] == pytest.approx(0.3) and -1 <= info["cos_fo_zo"] <= 1 and info["env_steps"] == 2 * 2 * 20
    for bad in (dict(pairs=0), dict(alpha=1.5), dict(alpha=-0.1), dict(sigma=0.0)):
        with pytest.raises(ValueError):
            smoothing.smoothed(**bad)
    assert tuning.METHODS["smoothed"] is smoothing.smoothed


def test_projected_first_order_estimate_is_the_box_coordinates_gradient_and_steps_stay_in_the_box():
    space = tuning.Space(jnp.ones(3), tuning.LogScale(0.1, 10.0))
    obj = _Fn(lambda th: jnp.sum(W * (th - C) ** 2), 3, space=space)
    prob = tuning.Problem(obj, batch_size=2)
    m = smoothing.smoothed(optax.sgd(0.0), pairs=2, sigma=1e-5, alpha=1.0, clip_norm=None, projected=True)
    st = m.init(prob, jnp.asarray([0.3, -1.0, 2.0]), None)
    _, info = m.update(prob, st, jax.random.PRNGKey(0))
    mask = jnp.ones(3, bool)
    dz = jax.grad(lambda z: obj.fn(smoothing._from_box(z, mask)))(st["y"])  # dL/dz at the centre
    assert info["fo_norm"] == pytest.approx(float(jnp.linalg.norm(dz)), rel=1e-6)
    # a large step towards a target beyond the bound: the box coordinate itself is clipped to [-2, 2]
    far = _Fn(lambda th: -jnp.sum(th), 3, space=space)
    mb = smoothing.smoothed(optax.sgd(10.0), pairs=2, sigma=0.1, alpha=1.0, clip_norm=None, projected=True)
    pb = tuning.Problem(far, batch_size=2)
    s = mb.init(pb, jnp.zeros(3), None)
    for i in range(3):
        s, _ = mb.update(pb, s, jax.random.PRNGKey(i))
    np.testing.assert_allclose(np.asarray(s["y"]), 2.0)


def _sawtooth(x):
    # terraces of a bowl in u = (x - 1)^2, each tilted the wrong way: the derivative says "away from the optimum"
    # (dL/du = -0.5 on every terrace) while the loss falls 0.5 h per terrace towards it (smoothed dL/du = +0.5)
    u = (x - 1.0) ** 2
    fl = jnp.floor(u / 0.05) * 0.05
    return jnp.sum(fl - 0.5 * (u - fl))


@pytest.mark.parametrize("fn, trusted", [(_quad, True), (_sawtooth, False)])
def test_auto_alpha_trusts_exact_derivatives_and_not_wrong_ones(fn, trusted):
    obj = _Fn(fn, 3)
    prob = tuning.Problem(obj, batch_size=2)
    val = prob.draw(jax.random.PRNGKey(9), 2)
    x0 = jnp.zeros(3)
    start = float(fn(x0))
    m = smoothing.smoothed(optax.adam(0.05), pairs=4, sigma=0.2, alpha="auto")
    res = tuning.run(m, prob, x0, max_iters=60, validation=val)
    alphas = np.asarray([h["info"]["alpha"] for h in res.history])
    assert np.all((alphas >= 0) & (alphas <= 1))
    assert res.best_val < 0.05 * start, res.best_val  # descends both
    if trusted:  # the derivatives agree with the finite differences within their noise: mostly the derivatives
        assert alphas.mean() > 0.8, alphas.mean()
    else:  # a persistent disagreement: mostly the finite differences
        assert alphas.mean() < 0.35, alphas.mean()
        wrong = tuning.run(smoothing.smoothed(optax.adam(0.05), pairs=4, sigma=0.2, alpha=1.0), prob, x0,
                           max_iters=60, validation=val)
        assert wrong.best_val > 0.9 * start  # the derivatives alone climb the terraces' tilt: the test can fail
    assert m.cost(prob) == 2 * 4 * prob.gradient_env_steps(2)  # 'auto' always runs the reverse pass


def test_auto_alpha_memory_is_an_ema_whose_variance_factor_matches_monte_carlo():
    beta, n = 0.9, 40_000
    rng = np.random.default_rng(0)
    x = rng.standard_normal((n, 30))
    ema = np.zeros(n)
    for t in range(1, 31):  # the bias-corrected EMA of i.i.d. unit-variance samples, simulated
        ema = beta * ema + (1 - beta) * x[:, t - 1]
        c_mc = np.var(ema / (1 - beta ** t))
        if t in (1, 2, 5, 30):
            # constant inputs d = D, v0 = V, v1 = 0 for t iterations: alpha = c V / (c V + max(D^2 - c V, 0))
            mem = dict(d=jnp.zeros(1), v1=jnp.asarray(0.0), v0=jnp.asarray(0.0), t=jnp.asarray(0))
            for _ in range(t):
                mem, a, b2 = smoothing._auto_alpha(mem, jnp.asarray([1.0]), jnp.asarray(0.0), jnp.asarray(0.5), beta)
            want = c_mc * 0.5 / (c_mc * 0.5 + max(1.0 - c_mc * 0.5, 0.0))
            assert float(a) == pytest.approx(want, rel=0.03), (t, float(a), want)
            assert float(b2) == pytest.approx(max(1.0 - c_mc * 0.5, 0.0), rel=0.03, abs=0.01)
    # no disagreement at all: both estimates trusted by their variances alone
    mem = dict(d=jnp.zeros(2), v1=jnp.asarray(0.0), v0=jnp.asarray(0.0), t=jnp.asarray(0))
    _, a, _ = smoothing._auto_alpha(mem, jnp.zeros(2), jnp.asarray(1.0), jnp.asarray(3.0), beta)
    assert float(a) == pytest.approx(0.75)
    for bad in (dict(alpha="auto", pairs=1), dict(alpha="fast"), dict(alpha="auto", alpha_memory=1.0)):
        with pytest.raises(ValueError):
            smoothing.smoothed(**bad)


def test_auto_alpha_at_a_bound_compares_the_derivative_of_the_clipped_points():
    # a quadratic in the box coordinate z with its minimum beyond the bound z = 2: smooth, so the derivatives are
    # right; at the bound half of each perturbation is clipped, which the finite differences see as a flat loss
    space = tuning.Space(jnp.ones(3), tuning.LogScale(0.1, 10.0))
    obj = _Fn(lambda x: jnp.sum((4 * jax.nn.sigmoid(x) - 2 - 2.5) ** 2), 3, space=space)
    prob = tuning.Problem(obj, batch_size=2)
    m = smoothing.smoothed(optax.adam(0.1), pairs=4, sigma=0.2, alpha="auto", projected=True)
    res = tuning.run(m, prob, jnp.zeros(3), max_iters=60)
    np.testing.assert_allclose(np.asarray(4 * jax.nn.sigmoid(res.x) - 2), 2.0, atol=1e-3)  # at the bound
    alphas = np.asarray([h["info"]["alpha"] for h in res.history])
    assert alphas[-20:].mean() > 0.9, alphas[-20:].mean()  # still trusted there (unmasked derivatives: ~0.4)
