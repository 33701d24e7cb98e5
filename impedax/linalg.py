"""Small dense linear algebra, unrolled for the fixed sizes of an arm (6 x 6, 6 x n, n x n).

Everything here is scalar (elementwise) code over the static matrix sizes: no ``dot``, no
LAPACK/cuSOLVER/cuBLAS call, no loop, and no intermediate matrix is stacked into an array (values flow
as Python lists of scalars; only results are stacked). Under ``vmap`` each scalar becomes a (B,) array,
so XLA fuses a whole solve or projection into a few elementwise kernels: fast for one robot on a CPU and
for thousands on a GPU (no batched-solver or batched-GEMM kernels, whose launches dominate a control
step there), and differentiable.

:func:`cholesky_solve` and :func:`spd_project` have custom JVPs (implicit differentiation): forward and
reverse mode reuse the primal's Cholesky factor instead of differentiating through the factorization.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero


def _sum(terms):
    """Sum of a non-empty iterable of arrays, left to right."""
    it = iter(terms)
    acc = next(it)
    for t in it:
        acc = acc + t
    return acc


def _dot(u, v):
    return _sum(a * b for a, b in zip(u, v))


def _mat(a):
    """(m, n) array -> m rows of n scalars (static slices)."""
    m, n = a.shape[-2:]
    return [[a[i, j] for j in range(n)] for i in range(m)]


def _vec(x):
    return [x[i] for i in range(x.shape[0])]


def _mv(A, x):
    """rows A (m x n lists) times list x (n): list (m)."""
    return [_dot(row, x) for row in A]


def _mtv(A, y):
    """A^T y for rows A (m x n lists) and list y (m): list (n)."""
    return [_sum(A[k][j] * y[k] for k in range(len(A))) for j in range(len(A[0]))]


def _gram(A, shift=None):
    """A A^T (+ shift I) as m x m lists (symmetric: each entry computed once)."""
    m = len(A)
    G = [[None] * m for _ in range(m)]
    for i in range(m):
        for j in range(i + 1):
            G[i][j] = G[j][i] = _dot(A[i], A[j])
        if shift is not None:
            G[i][i] = G[i][i] + shift
    return G


def _factor(G):
    """Lower Cholesky factor of the symmetric matrix whose lower triangle is ``G``: (L lists, 1/diag list).

    Pivots are floored at ``sqrt(tiny)`` so a semi-definite ``G`` gives large but finite values, not NaN."""
    m = len(G)
    tiny = jnp.finfo(jnp.result_type(G[0][0])).tiny ** 0.5
    L = [[None] * m for _ in range(m)]
    inv_diag = [None] * m
    for j in range(m):
        s = G[j][j] - _sum(L[j][k] * L[j][k] for k in range(j)) if j else G[j][j]
        inv_diag[j] = jax.lax.rsqrt(jnp.maximum(s, tiny))
        for i in range(j + 1, m):
            s = G[i][j] - _sum(L[i][k] * L[j][k] for k in range(j)) if j else G[i][j]
            L[i][j] = s * inv_diag[j]
    return L, inv_diag


def _substitute(L, inv_diag, b):
    """``(L L^T)^-1 b`` by forward and backward substitution; ``b``: list of m scalars (or (k,) rows)."""
    m = len(inv_diag)
    y = [None] * m
    for i in range(m):
        s = b[i] - _sum(L[i][k] * y[k] for k in range(i)) if i else b[i]
        y[i] = s * inv_diag[i]
    x = [None] * m
    for i in reversed(range(m)):
        s = y[i] - _sum(L[k][i] * x[k] for k in range(i + 1, m)) if i < m - 1 else y[i]
        x[i] = s * inv_diag[i]
    return x


def gram(a, shift=None):
    """``a a^T (+ shift I)`` of a small (m, n) matrix, unrolled: symmetric (m, m); ``shift`` a scalar."""
    return jnp.stack([jnp.stack(r) for r in _gram(_mat(a), shift)])


def matvec(a, x):
    """``a @ x`` for a small (m, n) matrix and an (n,) vector, unrolled: (m,)."""
    return jnp.stack(_mv(_mat(a), _vec(x)))


def rmatvec(a, y):
    """``a^T @ y`` for a small (m, n) matrix and an (m,) vector, unrolled: (n,)."""
    return jnp.stack(_mtv(_mat(a), _vec(y)))


def _solve(a, b):
    L, inv_diag = _factor(_mat(a))
    return jnp.stack(_substitute(L, inv_diag, [b[i] for i in range(a.shape[-1])]), axis=0), (L, inv_diag)


@jax.custom_jvp
def cholesky_solve(a, b):
    """Solve ``a x = b`` for symmetric positive-definite ``a`` (m, m); ``b`` is (m,) or (m, k).

    Unrolled over m (static); only the lower triangle of ``a`` is read (``a`` is taken as symmetric).
    Pivots are floored at a tiny positive value so a semi-definite ``a`` gives large but finite values
    instead of NaN. Derivatives by implicit differentiation, reusing the factor:
    ``dx = a^-1 (db - S(da) x)``, ``S(da)`` the symmetric matrix of ``da``'s lower triangle.
    """
    return _solve(a, b)[0]


def _cholesky_solve_jvp(primals, tangents):
    a, b = primals
    da, db = tangents
    x, (L, inv_diag) = _solve(a, b)
    m = a.shape[-1]
    if type(da) is SymbolicZero and type(db) is SymbolicZero:
        return x, jnp.zeros_like(x)
    rhs = [jnp.zeros_like(x[0])] * m if type(db) is SymbolicZero else [db[i] for i in range(m)]
    if type(da) is not SymbolicZero:
        el = lambda i, j: da[i, j] if i >= j else da[j, i]  # noqa: E731 (lower triangle, symmetric)
        rhs = [rhs[i] - _sum(el(i, k) * x[k] for k in range(m)) for i in range(m)]
    return x, jnp.stack(_substitute(L, inv_diag, rhs), axis=0)


cholesky_solve.defjvp(_cholesky_solve_jvp, symbolic_zeros=True)


def cholesky_solve_autodiff(a, b):
    """:func:`cholesky_solve` differentiated through the factorization (no custom JVP): a reference."""
    return _solve(a, b)[0]


def _project(J, t, shift):
    """Lists: ``P = t - J^T x``, ``x = (J J^T + shift I)^-1 J t``; returns (P, x, factor)."""
    L, inv_diag = _factor(_gram(J, shift))
    x = _substitute(L, inv_diag, _mv(J, t))
    w = _mtv(J, x)
    return [ti - wi for ti, wi in zip(t, w)], x, (L, inv_diag)


@jax.custom_jvp
def spd_project(jacobian, tau0, shift):
    """``tau0 - J^T (J J^T + shift I)^-1 J tau0`` for a small (m, n) ``J``, (n,) ``tau0``, scalar ``shift > 0``.

    The damped nullspace projection (``shift = lambda^2``) and the SVD-free exact one (``shift = mu``),
    unrolled (one elementwise chain, no library call). Derivatives by implicit differentiation with the
    primal's factor (``A = J J^T + shift I``, ``x = A^-1 J tau0``, ``P`` the result):
    ``v = dtau0 - dJ^T x``, ``dx = A^-1 (dJ P + J v - dshift x)``, ``dP = v - J^T dx``.
    """
    return jnp.stack(_project(_mat(jacobian), _vec(tau0), shift)[0])


def _spd_project_jvp(primals, tangents):
    J_, t_, s_ = primals
    dJ_, dt_, ds_ = tangents
    J, t = _mat(J_), _vec(t_)
    P, x, (L, inv_diag) = _project(J, t, s_)
    out = jnp.stack(P)
    if all(type(d) is SymbolicZero for d in tangents):
        return out, jnp.zeros_like(out)
    n = len(t)
    v = [jnp.zeros_like(P[0])] * n if type(dt_) is SymbolicZero else _vec(dt_)
    rhs = [jnp.zeros_like(x[0])] * len(x)
    if type(dJ_) is not SymbolicZero:
        dJ = _mat(dJ_)
        v = [vi - wi for vi, wi in zip(v, _mtv(dJ, x))]
        rhs = _mv(dJ, P)
    rhs = [r + jv for r, jv in zip(rhs, _mv(J, v))]
    if type(ds_) is not SymbolicZero:
        rhs = [r - ds_ * xi for r, xi in zip(rhs, x)]
    dx = _substitute(L, inv_diag, rhs)
    return out, jnp.stack([vi - wi for vi, wi in zip(v, _mtv(J, dx))])


spd_project.defjvp(_spd_project_jvp, symbolic_zeros=True)


def spd_project_autodiff(jacobian, tau0, shift):
    """:func:`spd_project` differentiated through the factorization (no custom JVP): a reference."""
    return jnp.stack(_project(_mat(jacobian), _vec(tau0), shift)[0])


def frobenius2(a):
    """Sum of squares of a small matrix's entries (``trace(a a^T)``), unrolled."""
    return _sum(e * e for row in _mat(a) for e in row)
