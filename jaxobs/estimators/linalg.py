"""The small fixed-size matrix algebra of the filters, per seed, written once.

Each function takes one seed's arrays (x (n,), P (n, n), ...). The seeds-last fast path is
derived from the same code (``_batching.run.seeds_last_of``: the step's jaxpr evaluated entry by
entry), so these are written for that evaluation too:

- ``symmetric(P)``: the upper triangle mirrored. Per seed it is a symmetrization; entry by
  entry the lower entries *are* the upper ones, so the products that only fed the lower
  triangle are never computed.
- ``spd_inverse`` / ``spd_solve``: closed forms for p <= 2 (one division), a Cholesky
  factorization with triangular solves otherwise; no pivoting (the matrices are innovation
  covariances, symmetric positive definite), so nothing depends on the data's ordering.
- ``stage(tree)``: a stage boundary (``lax.optimization_barrier``): the identity per seed; in
  the derived step, what it marks is computed once and read by every consumer.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve


def stage(tree):
    """The identity, marking a stage boundary for the fusion plan of the fast path."""
    return jax.lax.optimization_barrier(tree)


def symmetric(P):
    """(n, n) -> the symmetric matrix with P's upper triangle (mirrored below)."""
    return jnp.triu(P) + jnp.triu(P, 1).T


def spd_inverse(S):
    """S^-1 of a symmetric positive definite (p, p) matrix: closed form for p <= 2."""
    p = S.shape[0]
    return small_inverse(S) if p <= 2 else spd_solve(S, jnp.eye(p, dtype=S.dtype))


def small_inverse(M):
    """M^-1 of a general (p, p) matrix: closed form for p <= 2 (the adjugate over the
    determinant), ``jnp.linalg.inv`` (pivoted LU) otherwise."""
    p = M.shape[0]
    if p == 1:
        return 1.0 / M
    if p == 2:
        inv_det = 1.0 / (M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0])
        return jnp.array([[M[1, 1], -M[0, 1]], [-M[1, 0], M[0, 0]]]) * inv_det
    return jnp.linalg.inv(M)


def spd_solve(S, B):
    """S^-1 B for symmetric positive definite S (p, p), B (p, k): Cholesky, two triangular
    solves."""
    L = jax.lax.linalg.cholesky(S, symmetrize_input=False)
    return cho_solve((L, True), B)


def joseph_update(x, P, y, C, R):
    """The Kalman update of N(x (n,), P (n, n)) with y (p,) = C x + v, v ~ N(0, R), in Joseph
    form: (x+, P+, innovation r (p,), NIS r^T S^-1 r (), innovation covariance S (p, p))."""
    r = y - C @ x
    PCt = P @ C.T
    S = symmetric(C @ PCt + R)
    Sinv = spd_inverse(S)
    K, r, Sinv = stage((PCt @ Sinv, r, Sinv))
    L = jnp.eye(x.shape[0], dtype=x.dtype) - K @ C
    return x + K @ r, symmetric(L @ P @ L.T + K @ R @ K.T), r, r @ Sinv @ r, S


def masked_rows(mask, y, C, R):
    """(y, C, R) with the rows of the missing outputs (``mask`` (p,) False) taken out of the
    update: y and C rows zeroed, R's rows and columns replaced by the identity's. The Kalman
    update with them equals the update with those rows removed (the innovation covariance is
    block diagonal, the gain's columns for them zero). ``mask`` None: unchanged."""
    if mask is None:
        return y, C, R
    m = mask.astype(y.dtype)
    return m * y, m[:, None] * C, m[:, None] * R * m[None, :] + jnp.diag(1.0 - m)


def spd_logdet(S):
    """log det S of a symmetric positive definite (p, p) matrix: closed form for p <= 2, the
    Cholesky factor's diagonal otherwise."""
    p = S.shape[0]
    if p == 1:
        return jnp.log(S[0, 0])
    if p == 2:
        return jnp.log(S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0])
    L = jax.lax.linalg.cholesky(S, symmetrize_input=False)
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(L)))


def gaussian_log_density(nis, S, mask=None):
    """log N(r; 0, S) from the NIS r^T S^-1 r () and S (p, p):
    -(NIS + log det S + p log 2 pi) / 2. ``mask`` (p,) bool: the density of the present outputs
    only, p their number (S from ``masked_rows``: the missing rows' block is the identity, its
    log det 0, their innovation 0)."""
    p = S.shape[0] if mask is None else jnp.sum(mask.astype(S.dtype))
    return -0.5 * (nis + spd_logdet(S) + p * jnp.log(2.0 * jnp.pi))
