"""Small dense linear algebra for the fixed sizes of an arm (6 x 6, 6 x n), without library calls.

Products with the Jacobian are broadcast products and sums over whole arrays; the 6 x 6 Cholesky factor and
its substitutions are unrolled scalar code over the static size. No ``dot``, no LAPACK/cuSOLVER/cuBLAS call,
no loop: under ``vmap`` XLA fuses a solve or projection into a few elementwise kernels (a control step's
cost on a GPU is its kernel launches), and it stays differentiable.

:func:`cholesky_solve` and :func:`spd_project` have custom JVPs (implicit differentiation): forward and
reverse mode reuse the primal's Cholesky factor instead of differentiating through the factorization.
Whole-array products matter in reverse mode: per-entry slices of an operand transpose into one zero-padded
copy of it per entry (measured on the CPU: 5-10x slower gradients at batch 1 024).
"""

from __future__ import annotations

import jax
import jax.custom_batching
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero


def _sum(terms):
    """Sum of a non-empty iterable of arrays, left to right."""
    it = iter(terms)
    acc = next(it)
    for t in it:
        acc = acc + t
    return acc


def small_sum(x, axis: int, keepdims: bool = False):
    """``jnp.sum(x, axis)`` over a small static axis as unrolled adds of its slices (``lax.split``: its
    transpose is one concatenate, not a zero-padded copy per slice). No ``reduce`` op: XLA's CPU backend
    hands reductions to a library (YNNPACK) whose per-call overhead is ~0.4 ms at batch 256 under
    ``vmap``, where the adds fuse into the surrounding elementwise kernel (GPU and CPU alike)."""
    axis = axis % x.ndim
    total = _sum(jax.lax.split(x, [1] * x.shape[axis], axis=axis))
    return total if keepdims else jnp.squeeze(total, axis)


@jax.custom_batching.custom_vmap
def _hold(xs: tuple) -> tuple:
    """``xs`` through a conditional on a runtime predicate (both branches give the same values, NaN included)."""
    first = jnp.ravel(xs[0])[0]
    return jax.lax.cond(first == first, lambda zs: zs, lambda zs: tuple(z + jnp.zeros((), z.dtype) for z in zs), xs)


@_hold.def_vmap
def _hold_vmap(axis_size, in_batched, xs):
    # the batched arrays through one conditional (a per-element predicate would make it a select: no barrier)
    return _hold(xs), in_batched[0]


@jax.custom_jvp
def _hold_cpu(xs: tuple) -> tuple:
    return _hold(xs)


@_hold_cpu.defjvp
def _hold_cpu_jvp(primals, tangents):
    return _hold_cpu(primals[0]), tangents[0]  # the identity's derivative (tangents are not held)


def materialize(*xs):
    """``xs`` unchanged, computed once and stored: XLA does not fuse their computation into each consumer.

    XLA's fusion duplicates an elementwise producer into every consumer kernel; for a chain (the tree's
    quaternion products, its ``sin``/``cos`` of the joint angles) that recomputes the chain many times over.
    ``jax.lax.optimization_barrier`` stops that on the GPU, but XLA's CPU pipeline removes barriers before fusion
    (seen in its optimised HLO: no barrier left, ``sin`` of the joint angles in 27 kernels of the tree's program).
    On the CPU the values pass through a conditional on a runtime predicate instead (both branches return the
    same values), which XLA neither inlines nor fuses through; under ``vmap`` the whole batch passes through one
    conditional (``custom_vmap``), and derivatives are the identity's. Other platforms get the barrier (chosen at
    lowering: ``lax.platform_dependent``). Returns one array for one argument, else a tuple."""
    out = jax.lax.platform_dependent(*xs, cpu=lambda *ys: _hold_cpu(ys),
                                     default=lambda *ys: jax.lax.optimization_barrier(ys))
    return out[0] if len(xs) == 1 else tuple(out)


def _mat(a):
    """(m, n) array -> m rows of n scalars (static slices)."""
    m, n = a.shape[-2:]
    return [[a[i, j] for j in range(n)] for i in range(m)]


def _vec(x):
    return [x[i] for i in range(x.shape[0])]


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
    """``a a^T (+ shift I)`` of a small (m, n) matrix: symmetric (m, m), a broadcast product and a sum (no dot);
    ``shift`` a scalar."""
    g = small_sum(a[:, None, :] * a[None, :, :], -1)
    return g if shift is None else g + shift * jnp.eye(a.shape[0], dtype=g.dtype)


def matvec(a, x):
    """``a @ x`` for a small (m, n) matrix and an (n,) vector (broadcast product and sum, no dot): (m,)."""
    return _aJ(a, x)


def rmatvec(a, y):
    """``a^T @ y`` for a small (m, n) matrix and an (m,) vector (broadcast product and sum, no dot): (n,)."""
    return _aJt(a, y)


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
    rhs = jnp.zeros_like(x) if type(db) is SymbolicZero else db
    if type(da) is not SymbolicZero:  # whole-array products (see _spd_project_jvp): S(da) x
        sym = jnp.tril(da) + jnp.swapaxes(jnp.tril(da, -1), -1, -2)
        rhs = rhs - (small_sum(sym * x[None, :], 1) if x.ndim == 1 else small_sum(sym[:, :, None] * x[None], 1))
    return x, jnp.stack(_substitute(L, inv_diag, [rhs[i] for i in range(m)]), axis=0)


cholesky_solve.defjvp(_cholesky_solve_jvp, symbolic_zeros=True)


def cholesky_solve_autodiff(a, b):
    """:func:`cholesky_solve` differentiated through the factorization (no custom JVP): a reference."""
    return _solve(a, b)[0]


def _aJt(J, x):
    """``J^T x`` for an (m, n) array J and an (m,) array x, as a broadcast product and a sum over m."""
    return small_sum(J * x[:, None], 0)


def _aJ(J, v):
    """``J v`` for an (m, n) array J and an (n,) array v, as a broadcast product and a sum over n."""
    return small_sum(J * v[None, :], 1)


def _project(J, t, shift):
    """``P = t - J^T x``, ``x = (J J^T + shift I)^-1 J t`` for arrays J (m, n), t (n,); returns (P, x, factor).

    The products with J are whole-array broadcasts and sums (no per-entry slices of J: reverse mode then
    transposes them into outer products, not into one zero-padded copy of J per entry); the m x m factor
    and substitutions are unrolled scalar code."""
    m = J.shape[0]
    G = small_sum(J[:, None, :] * J[None, :, :], -1) + shift * jnp.eye(m, dtype=J.dtype)
    L, inv_diag = _factor(_mat(G))
    x = jnp.stack(_substitute(L, inv_diag, _vec(_aJ(J, t))))
    return t - _aJt(J, x), x, (L, inv_diag)


@jax.custom_jvp
def spd_project(jacobian, tau0, shift):
    """``tau0 - J^T (J J^T + shift I)^-1 J tau0`` for a small (m, n) ``J``, (n,) ``tau0``, scalar ``shift > 0``.

    The damped nullspace projection (``shift = lambda^2``) and the SVD-free exact one (``shift = mu``): no
    library call (no dot, no LAPACK/cuSOLVER), the m x m Cholesky unrolled. Derivatives by implicit
    differentiation with the primal's factor (``A = J J^T + shift I``, ``x = A^-1 J tau0``, ``P`` the result):
    ``v = dtau0 - dJ^T x``, ``dx = A^-1 (dJ P + J v - dshift x)``, ``dP = v - J^T dx``.
    """
    return _project(jacobian, tau0, shift)[0]


def _spd_project_jvp(primals, tangents):
    J, t, s_ = primals
    dJ, dt, ds = tangents
    P, x, (L, inv_diag) = _project(J, t, s_)
    if all(type(d) is SymbolicZero for d in tangents):
        return P, jnp.zeros_like(P)
    v = jnp.zeros_like(P) if type(dt) is SymbolicZero else dt
    rhs = jnp.zeros_like(x)
    if type(dJ) is not SymbolicZero:
        v = v - _aJt(dJ, x)
        rhs = _aJ(dJ, P)
    rhs = rhs + _aJ(J, v)
    if type(ds) is not SymbolicZero:
        rhs = rhs - ds * x
    dx = jnp.stack(_substitute(L, inv_diag, _vec(rhs)))
    return P, v - _aJt(J, dx)


spd_project.defjvp(_spd_project_jvp, symbolic_zeros=True)


def spd_project_autodiff(jacobian, tau0, shift):
    """:func:`spd_project` differentiated through the factorization (no custom JVP): a reference."""
    return _project(jacobian, tau0, shift)[0]


def frobenius2(a):
    """Sum of squares of a small matrix's entries (``trace(a a^T)``), unrolled."""
    return _sum(e * e for row in _mat(a) for e in row)
