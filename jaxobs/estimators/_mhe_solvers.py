"""The MHE window problem: cost, Gauss-Newton blocks, block-tridiagonal solves, implicit gradient.

A window has K = N+1 nodes (times k-N..k). Decision variables are the window's states
z (K, n) (multiple shooting; the process noises are omega_i = z_{i+1} - F(z_i, u_i)). The cost is

    J(z) = |z_0 - x_bar|^2_P + sum_{i<K-1} |z_{i+1} - F(z_i, u_i)|^2_Ww
                             + sum_i m_i |y_i - h(z_i)|^2_Wv

with P the prior (arrival) weight and m_i in {0, 1} masking nodes without a measurement yet
(the full-information phase). The Gauss-Newton Hessian of J/2 is block tridiagonal, so a step
is a block-Cholesky (Riccati / RTS-like) sweep over the nodes: O(K n^3).

The solvers (``mhe_optax``) return the optimum through ``attach_implicit``: forward it is the
identity, and its JVP is the implicit-function-theorem derivative dz* = -H^-1 d(grad J) with H
the *exact* block-tridiagonal Hessian, so derivatives w.r.t. weights, prior and data are those of
the true optimum whatever iterations ran (and the iteration loops need no differentiation).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

# ---------------------------------------------------------------------------------------------
# small dense linear algebra, written as broadcast-and-sum / unrolled entries (fast under vmap)


def mm(a, b):
    """a (..., i, j) @ b (..., j, k) by broadcast-and-sum."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def mv(a, v):
    """a (..., i, j) @ v (..., j)."""
    return jnp.sum(a * v[..., None, :], axis=-1)


def tr(a):
    return jnp.swapaxes(a, -1, -2)


def _chol(a):
    """Lower Cholesky factor of a (..., n, n), entries unrolled for a small static n."""
    n = a.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = a[..., j, j]
        for k in range(j):
            s = s - L[j][k] ** 2
        L[j][j] = jnp.sqrt(s)
        inv = 1.0 / L[j][j]
        for i in range(j + 1, n):
            s = a[..., i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s * inv
    zero = jnp.zeros_like(a[..., 0, 0])
    return jnp.stack(
        [jnp.stack([L[i][j] if j <= i else zero for j in range(n)], -1) for i in range(n)], -2
    )


def _cho_solve(L, b):
    """Solve (L L^T) x = b for b (..., n) or (..., n, m); L from ``_chol``."""
    vec = b.ndim == L.ndim - 1
    if vec:
        b = b[..., None]
    n = L.shape[-1]
    y = [None] * n
    for i in range(n):
        s = b[..., i, :]
        for k in range(i):
            s = s - L[..., i, k, None] * y[k]
        y[i] = s / L[..., i, i, None]
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[..., k, i, None] * x[k]
        x[i] = s / L[..., i, i, None]
    out = jnp.stack(x, axis=-2)
    return out[..., 0] if vec else out


def block_tridiag_solve(diag, off, rhs):
    """Solve H x = rhs for symmetric block-tridiagonal H.

    diag (K, n, n) the diagonal blocks, off (K-1, n, n) the blocks H[i, i+1], rhs (K, n).
    A block-Cholesky forward sweep and a back substitution: O(K n^3).
    """

    def fwd(carry, inp):
        S_prev, c_prev = carry
        D, B_prev, b = inp
        L = _chol(S_prev)
        X = _cho_solve(L, B_prev)
        yv = _cho_solve(L, c_prev)
        S = D - mm(tr(B_prev), X)
        c = b - mv(tr(B_prev), yv)
        return (S, c), (L, c_prev)

    (S_last, c_last), (Ls, cs) = jax.lax.scan(
        fwd, (diag[0], rhs[0]), (diag[1:], off, rhs[1:]), unroll=1
    )
    x_last = _cho_solve(_chol(S_last), c_last)

    def bwd(x_next, inp):
        L, c, B = inp
        x = _cho_solve(L, c - mv(B, x_next))
        return x, x

    _, xs = jax.lax.scan(bwd, x_last, (Ls, cs, off), reverse=True, unroll=1)
    return jnp.concatenate([xs, x_last[None]], axis=0)


class BlockCholesky(NamedTuple):
    """H = L L^T with L block lower bidiagonal: diagonal blocks ``lower`` (K, n, n) (lower
    triangular) and sub-diagonal blocks ``sub`` (K-1, n, n) (L[i+1, i])."""

    lower: Array
    sub: Array


def block_tridiag_cholesky(diag, off) -> BlockCholesky:
    """The block Cholesky factor of the symmetric positive definite block-tridiagonal H
    (``block_tridiag_solve``'s diag, off): L[i+1, i] = H[i, i+1]^T L_i^-T,
    L_{i+1} L_{i+1}^T = H[i+1, i+1] - L[i+1, i] L[i+1, i]^T."""

    def fwd(L_prev, inp):
        D, B = inp
        M = tr(jax.scipy.linalg.solve_triangular(L_prev, B, lower=True))
        L = jnp.linalg.cholesky(D - mm(M, tr(M)))
        return L, (L, M)

    L0 = jnp.linalg.cholesky(diag[0])
    _, (Ls, Ms) = jax.lax.scan(fwd, L0, (diag[1:], off))
    return BlockCholesky(jnp.concatenate([L0[None], Ls], axis=0), Ms)


def block_cholesky_solve_t(f: BlockCholesky, w):
    """x = L^-T w (K, n) for the factor of ``block_tridiag_cholesky`` (a backward sweep)."""

    def solve_t(L, b):
        return jax.scipy.linalg.solve_triangular(L, b, lower=True, trans="T")

    x_last = solve_t(f.lower[-1], w[-1])

    def bwd(x_next, inp):
        L, M_next, wi = inp
        x = solve_t(L, wi - mv(tr(M_next), x_next))
        return x, x

    _, xs = jax.lax.scan(bwd, x_last, (f.lower[:-1], f.sub, w[:-1]), reverse=True)
    return jnp.concatenate([xs, x_last[None]], axis=0)


def block_cholesky_matvec(f: BlockCholesky, v):
    """L v (K, n) for the factor of ``block_tridiag_cholesky``."""
    out = mv(f.lower, v)
    return out.at[1:].add(mv(f.sub, v[:-1]))


def block_tridiag_matvec(diag, off, v):
    """H v for the block-tridiagonal H of ``block_tridiag_solve``."""
    out = mv(diag, v)
    out = out.at[:-1].add(mv(off, v[1:]))
    out = out.at[1:].add(mv(tr(off), v[:-1]))
    return out


# ---------------------------------------------------------------------------------------------
# the window problem


class WindowData(NamedTuple):
    """Everything the window cost depends on (all differentiable array leaves).

    x_bar (n,) prior mean of node 0, prior_weight (n, n), process_weight (n, n),
    measurement_weight (p, p), y (K, p), u (K, s), mask (K,) 1.0 where node i has a measurement.
    """

    x_bar: Array
    prior_weight: Array
    process_weight: Array
    measurement_weight: Array
    y: Array
    u: Array
    mask: Array


class Model(NamedTuple):
    """The discrete model: transition F(x, u) -> (n,) and the output matrix C (p, n) of the
    linear output h(x) = C x (a ``ControlAffineSystem``'s); static, C a numpy constant."""

    transition: Callable
    output_matrix: np.ndarray


def residuals(model: Model, z, d: WindowData):
    """r0 (n,), rw (K-1, n), rv (K, p): prior, process-noise and measurement residuals."""
    r0 = z[0] - d.x_bar
    fz = jax.vmap(model.transition)(z[:-1], d.u[:-1])
    rw = z[1:] - fz
    rv = d.y - z @ model.output_matrix.T
    return r0, rw, rv


def window_cost(model: Model, z, d: WindowData):
    """J(z) (the module docstring's cost, no factor 1/2)."""
    r0, rw, rv = residuals(model, z, d)
    c0 = r0 @ d.prior_weight @ r0
    cw = jnp.sum(rw * mv(d.process_weight, rw))
    cv = jnp.sum(d.mask * jnp.sum(rv * mv(d.measurement_weight, rv), axis=-1))
    return c0 + cw + cv


def _value_and_jac(fun, x):
    """fun(x) (m,) and its Jacobian (m, n) by forward mode."""
    n = x.shape[-1]
    push = functools.partial(jax.jvp, fun, (x,))
    val, jac = jax.vmap(push, out_axes=(None, -1))((jnp.eye(n, dtype=x.dtype),))
    return val, jac


class Linearization(NamedTuple):
    """cost J, gradient of J/2 (K, n), Gauss-Newton blocks of the Hessian of J/2."""

    cost: Array
    grad: Array
    diag: Array
    off: Array


def linearize(model: Model, z, d: WindowData) -> Linearization:
    """Cost, gradient and Gauss-Newton Hessian (block tridiagonal) of J/2 at z."""
    K = z.shape[0]
    fz, A = jax.vmap(lambda x, u: _value_and_jac(lambda xx: model.transition(xx, u), x))(
        z[:-1], d.u[:-1]
    )
    C = jnp.asarray(model.output_matrix)
    hz = mv(C, z)  # products as broadcast sums: batched tiny dot_generals are slow on CPU
    r0 = z[0] - d.x_bar
    rw = z[1:] - fz
    rv = d.y - hz
    P, Ww, Wv, m = d.prior_weight, d.process_weight, d.measurement_weight, d.mask
    Wr0 = mv(P, r0)
    Wrw = mv(Ww, rw)  # (K-1, n)
    Wrv = m[:, None] * mv(Wv, rv)  # (K, p)
    cost = jnp.sum(r0 * Wr0) + jnp.sum(rw * Wrw) + jnp.sum(rv * Wrv)
    zero_n = jnp.zeros_like(r0)[None]
    grad = (-mv(tr(C), Wrv) + jnp.concatenate([Wr0[None], Wrw], axis=0)
            - jnp.concatenate([mv(tr(A), Wrw), zero_n], axis=0))
    WA = mm(Ww, A)  # (K-1, n, n)
    zero_nn = jnp.zeros_like(P)[None]
    diag = (m[:, None, None] * mm(tr(C), mm(Wv, C))
            + jnp.concatenate([P[None], jnp.broadcast_to(Ww, (K - 1,) + Ww.shape)], axis=0)
            + jnp.concatenate([mm(tr(A), WA), zero_nn], axis=0))
    off = -tr(WA)  # H[i, i+1] = -A_i^T Ww
    return Linearization(cost, grad, diag, off)


def exact_hessian_blocks(model: Model, z, d: WindowData):
    """Blocks of the exact Hessian of J/2: Gauss-Newton blocks plus second-order model terms."""
    lin = linearize(model, z, d)
    _, rw, _ = residuals(model, z, d)
    Wrw = mv(d.process_weight, rw)

    def curv_f(x, u, lam):
        return jax.hessian(lambda xx: lam @ model.transition(xx, u))(x)

    curv = jax.vmap(curv_f)(z[:-1], d.u[:-1], Wrw)
    return lin.diag - jnp.concatenate([curv, jnp.zeros_like(curv[:1])], axis=0), lin.off


def grad_half(model: Model, z, d: WindowData):
    """Gradient of J/2 w.r.t. z (K, n), differentiable in d."""
    return 0.5 * jax.grad(window_cost, argnums=1)(model, z, d)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def attach_implicit(model: Model, z_star, d: WindowData):
    """Identity on z_star; its JVP is the implicit derivative of the optimum w.r.t. d."""
    return z_star


@attach_implicit.defjvp
def attach_implicit_jvp(model: Model, primals, tangents):
    z_star, d = primals
    _, d_dot = tangents
    z_star = jax.lax.stop_gradient(z_star)
    _, g_dot = jax.jvp(lambda dd: grad_half(model, z_star, dd), (d,), (d_dot,))
    diag, off = exact_hessian_blocks(model, z_star, jax.lax.stop_gradient(d))

    def matvec(v):
        return block_tridiag_matvec(diag, off, v)

    def solve(_, b):
        return block_tridiag_solve(diag, off, b)

    z_dot = jax.lax.custom_linear_solve(matvec, -g_dot, solve, symmetric=True)
    return z_star, z_dot
