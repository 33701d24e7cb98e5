"""impedax.linalg: the unrolled solves and projections against numpy.linalg (float64, 1e-10), and their
custom JVPs against autodiff through the factorization and central finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from impedax import linalg as la
from impedax import nullspace as ns


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def _jac(rng, m=6, n=7):
    return rng.normal(size=(m, n))


def _spd(rng, m=6):
    a = rng.normal(size=(m, m))
    return a @ a.T + 0.5 * np.eye(m)


def _np_project(J, t, shift):
    a = J @ J.T + shift * np.eye(J.shape[0])
    return t - J.T @ np.linalg.solve(a, J @ t)


def test_small_products_and_solve_match_numpy():
    rng = np.random.default_rng(0)
    for _ in range(5):
        J, x, y = _jac(rng), rng.normal(size=7), rng.normal(size=6)
        np.testing.assert_allclose(la.gram(jnp.asarray(J)), J @ J.T, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(la.gram(jnp.asarray(J), 0.3), J @ J.T + 0.3 * np.eye(6), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(la.matvec(jnp.asarray(J), jnp.asarray(x)), J @ x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(la.rmatvec(jnp.asarray(J), jnp.asarray(y)), J.T @ y, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(la.frobenius2(jnp.asarray(J)), np.trace(J @ J.T), rtol=1e-12)
        a = _spd(rng)
        b, bm = rng.normal(size=6), rng.normal(size=(6, 7))
        np.testing.assert_allclose(la.cholesky_solve(jnp.asarray(a), jnp.asarray(b)), np.linalg.solve(a, b),
                                   rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(la.cholesky_solve(jnp.asarray(a), jnp.asarray(bm)), np.linalg.solve(a, bm),
                                   rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("shift", [0.04, 1e-6])
def test_spd_project_matches_numpy(shift):
    rng = np.random.default_rng(1)
    for _ in range(5):
        J, t = _jac(rng), rng.normal(size=7)
        got = la.spd_project(jnp.asarray(J), jnp.asarray(t), jnp.asarray(shift))
        np.testing.assert_allclose(got, _np_project(J, t, shift), rtol=1e-10, atol=1e-10)


def test_projectors_match_numpy_and_svd():
    rng = np.random.default_rng(2)
    J, t = _jac(rng), rng.normal(size=7)
    np.testing.assert_allclose(ns.project("damped", jnp.asarray(J), jnp.asarray(t), damping=0.2),
                               _np_project(J, t, 0.04), rtol=1e-10, atol=1e-10)
    u, s, vt = np.linalg.svd(J, full_matrices=False)
    exact = t - vt.T @ (vt @ t)
    got = ns.project("exact", jnp.asarray(J), jnp.asarray(t), rcond=1e-6, exact_solver="cholesky")
    np.testing.assert_allclose(got, exact, rtol=1e-8, atol=1e-8)  # mu / s_min^2 ~ 1e-11 here
    pinv_t = ns.damped_pinv_transpose(jnp.asarray(J), 0.2)
    np.testing.assert_allclose(pinv_t, np.linalg.solve(J @ J.T + 0.04 * np.eye(6), J), rtol=1e-10, atol=1e-10)


def _check_derivatives(f, f_ref, primals, rng, eps=1e-6):
    """Directional derivatives of ``f`` (custom JVP) at ``primals`` along random tangents, against autodiff
    through the factorization (``f_ref``, 1e-10), central differences (1e-6), and reverse mode
    (``<u, df(d)> = <vjp(u), d>``, 1e-10)."""
    fj = jax.jit(f)
    jvp = jax.jit(lambda p, t: jax.jvp(f, p, t))
    jvp_ref = jax.jit(lambda p, t: jax.jvp(f_ref, p, t))
    vjp = jax.jit(lambda p, u: jax.vjp(f, *p)[1](u))
    for _ in range(3):
        tangents = tuple(jnp.asarray(rng.normal(size=np.shape(p))) for p in primals)
        y, dy = jvp(primals, tangents)
        np.testing.assert_allclose(dy, jvp_ref(primals, tangents)[1], rtol=1e-10, atol=1e-10)
        plus = fj(*(p + eps * t for p, t in zip(primals, tangents)))
        minus = fj(*(p - eps * t for p, t in zip(primals, tangents)))
        np.testing.assert_allclose(dy, (plus - minus) / (2 * eps), rtol=1e-6, atol=1e-7)
        u = jnp.asarray(rng.normal(size=np.shape(y)))
        lhs = float(jnp.sum(u * dy))
        rhs = sum(float(jnp.sum(g * t)) for g, t in zip(vjp(primals, u), tangents))
        np.testing.assert_allclose(lhs, rhs, rtol=1e-10, atol=1e-10)


def test_spd_project_derivatives():
    rng = np.random.default_rng(3)
    primals = (jnp.asarray(_jac(rng)), jnp.asarray(rng.normal(size=7)), jnp.asarray(0.05))
    _check_derivatives(la.spd_project, la.spd_project_autodiff, primals, rng)


def test_cholesky_solve_derivatives():
    rng = np.random.default_rng(4)
    J, b = jnp.asarray(_jac(rng)), jnp.asarray(rng.normal(size=6))
    # through a symmetric matrix built from J, as the projectors use it
    _check_derivatives(lambda J, b: la.cholesky_solve(la.gram(J, 0.1), b),
                       lambda J, b: la.cholesky_solve_autodiff(la.gram(J, 0.1), b), (J, b), rng)
    # the derivative w.r.t. a itself is the symmetric solve's: da enters through its lower triangle
    a = jnp.asarray(_spd(rng))
    d_lower = jnp.tril(jnp.asarray(rng.normal(size=(6, 6))))
    _, dx = jax.jvp(la.cholesky_solve, (a, b), (d_lower, jnp.zeros(6)))
    sym = d_lower + jnp.tril(d_lower, -1).T
    np.testing.assert_allclose(dx, -np.linalg.solve(a, sym @ np.linalg.solve(a, b)), rtol=1e-10, atol=1e-10)


def test_materialize_keeps_values_and_derivatives():
    x = jnp.linspace(-1.0, 1.0, 12).reshape(3, 4)

    def chain(hold):
        def f(x):  # one sin, consumed by a chain whose steps are each read twice
            s = hold(jnp.sin(x))
            y = s
            for _ in range(6):
                y = hold(y * s + jnp.cos(y[..., :1]) * y)
            return y
        return f

    held, plain = chain(la.materialize), chain(lambda v: v)
    np.testing.assert_array_equal(jax.jit(held)(x), jax.jit(plain)(x))
    loss = lambda f: lambda x: jnp.sum(f(x) ** 2)  # noqa: E731
    np.testing.assert_allclose(jax.grad(loss(held))(x), jax.grad(loss(plain))(x), rtol=1e-12)
    np.testing.assert_allclose(jax.jvp(held, (x,), (x,))[1], jax.jvp(plain, (x,), (x,))[1], rtol=1e-12)
    xb = jnp.stack([x, 2 * x])
    np.testing.assert_allclose(jax.vmap(held)(xb), jax.vmap(plain)(xb), rtol=1e-12)
    np.testing.assert_allclose(jax.vmap(jax.grad(loss(held)))(xb), jax.vmap(jax.grad(loss(plain)))(xb), rtol=1e-12)
    # NaN passes through unchanged (the conditional's predicate is false for NaN: the other branch, same values)
    assert np.isnan(la.materialize(jnp.array([np.nan, 1.0]))[0])
    a, b = la.materialize(jnp.ones(2), jnp.zeros(3))
    assert a.shape == (2,) and b.shape == (3,)
    # on the CPU: one conditional per call, under vmap too (not a select per element); tests/test_tree.py counts
    # the duplicated kernels it removes from the tree's program
    conditionals = lambda f, *a: jax.jit(f).lower(*a).compile().as_text().count(" conditional(")  # noqa: E731
    assert conditionals(held, x) == 7 and conditionals(jax.vmap(held), xb) == 7 and conditionals(plain, x) == 0
