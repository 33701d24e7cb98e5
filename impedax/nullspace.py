"""Nullspace projection of a joint torque ``tau0``: ``tau_ns = N^T tau0`` for the three projectors.

- ``damped`` (the reference library's): ``N^T = I - J^T pinv(J^T)``, ``pinv(J^T) = (J J^T + lambda^2 I)^-1 J``.
  Cheap and smooth, but leaks a little torque into the task space (``J N != 0``) when ``lambda > 0``.
- ``exact``: ``I - J^+ J`` from an SVD of J, dropping singular values below ``rcond * s_max``: the
  orthogonal projector onto the nullspace of J, exactly ``J N = 0``, for any number of joints, and
  well-defined at singularities (the lost directions are simply not projected out).
- ``exact`` with ``exact_solver="cholesky"``: ``I - J^T (J J^T + mu I)^-1 J`` with a tiny
  ``mu = eps * trace(J J^T) / m`` (``eps = max(rcond^2, 10 * machine eps)``): the same projector to
  ``~mu / s_min^2`` away from singularities, no SVD (an unrolled Cholesky: the damped law's cost, fast on GPUs),
  smooth everywhere (finite gradients), and directions with ``s^2 << mu`` are left unprojected.
- ``dynamic``: dynamically consistent ``I - J^T Jbar^T`` with ``Jbar = M^-1 J^T Lambda``,
  ``Lambda = (J M^-1 J^T)^+`` (Khatib): the projected torque causes no task-space acceleration.

Each function returns the projected torque directly (no n x n matrix is formed for "damped").
"""

from __future__ import annotations

import jax.numpy as jnp

from impedax.linalg import cholesky_solve, frobenius2, gram, spd_project


def damped_pinv_transpose(jacobian, damping):
    """``pinv(J^T) = (J J^T + damping^2 I)^-1 J`` (6 x n), the reference library's damped pseudo-inverse."""
    return cholesky_solve(gram(jacobian, damping * damping), jacobian)


def project_damped(jacobian, tau0, damping):
    return spd_project(jacobian, tau0, jnp.asarray(damping * damping, jacobian.dtype))


def _row_space_basis(jacobian, rcond):
    """Right singular vectors (m, n) of J and a 0/1 mask of those kept (s > rcond * s_max)."""
    _, s, vt = jnp.linalg.svd(jacobian, full_matrices=False)
    keep = (s > rcond * jnp.max(s)) & (s > 0)
    return vt, keep.astype(jacobian.dtype)


def project_exact(jacobian, tau0, rcond):
    vt, keep = _row_space_basis(jacobian, rcond)
    return tau0 - vt.T @ (keep * (vt @ tau0))


def project_exact_cholesky(jacobian, tau0, rcond):
    m = jacobian.shape[0]
    eps = max(float(rcond) ** 2, 10.0 * float(jnp.finfo(jacobian.dtype).eps))
    mu = eps * frobenius2(jacobian) / m + jnp.finfo(jacobian.dtype).tiny ** 0.5  # frobenius2 = trace(J J^T)
    return spd_project(jacobian, tau0, mu)


def projector_exact(jacobian, rcond=1e-6):
    """The n x n matrix ``I - J^+ J`` (symmetric, idempotent)."""
    vt, keep = _row_space_basis(jacobian, rcond)
    n = jacobian.shape[1]
    return jnp.eye(n, dtype=jacobian.dtype) - vt.T @ (keep[:, None] * vt)


def _task_inertia_pinv_apply(a, y, rcond):
    """``a^+ y`` for symmetric PSD ``a`` via an eigendecomposition with a relative cut-off."""
    w, v = jnp.linalg.eigh(a)
    keep = w > rcond * jnp.max(w)
    inv = jnp.where(keep, 1.0 / jnp.where(keep, w, 1.0), 0.0)
    return v @ (inv * (v.T @ y))


def project_dynamic(jacobian, tau0, mass_matrix, rcond):
    minv_jt = cholesky_solve(mass_matrix, jacobian.T)  # (n, m)
    a = jacobian @ minv_jt  # J M^-1 J^T = Lambda^-1
    a = 0.5 * (a + a.T)
    y = jacobian @ cholesky_solve(mass_matrix, tau0)  # J M^-1 tau0
    return tau0 - jacobian.T @ _task_inertia_pinv_apply(a, y, rcond)


def project(mode, jacobian, tau0, *, damping=0.2, rcond=1e-6, mass_matrix=None, exact_solver="svd"):
    """Project ``tau0`` (n,) into the nullspace of ``jacobian`` (m, n) with projector ``mode``.

    ``exact_solver`` picks the numerics of ``"exact"``: ``"svd"`` (to rounding) or ``"cholesky"`` (no SVD).
    """
    if mode == "damped":
        return project_damped(jacobian, tau0, damping)
    if mode == "exact":
        if exact_solver == "cholesky":
            return project_exact_cholesky(jacobian, tau0, rcond)
        return project_exact(jacobian, tau0, rcond)
    if mode == "dynamic":
        if mass_matrix is None:
            raise ValueError('nullspace="dynamic" needs Measurement.mass_matrix')
        return project_dynamic(jacobian, tau0, mass_matrix, rcond)
    raise ValueError(f"unknown nullspace mode {mode!r}")
