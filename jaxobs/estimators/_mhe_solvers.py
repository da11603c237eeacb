"""The MHE window problem: cost, Gauss-Newton blocks, block-tridiagonal solves, implicit gradient.

A window has K = N+1 nodes (times k-N..k). Decision variables are the window's states
z (K, n) (multiple shooting; the process noises are omega_i = z_{i+1} - F(z_i, u_i)). The cost is

    J(z) = |z_0 - x_bar|^2_P + sum_{i<K-1} |z_{i+1} - F(z_i, u_i)|^2_Ww
                             + sum_i m_i |y_i - h(z_i)|^2_Wv

with P the prior (arrival) weight and m_i in {0, 1} masking nodes without a measurement yet
(the full-information phase). Wv may be one per node (``WindowData.measurement_weight``
(K, p, p)): zero in the rows and columns of a node's missing outputs, which then add nothing
(``node_measurement_weights``); the block algebra takes either. The Gauss-Newton Hessian of
J/2 is block tridiagonal, so a step is a block-Cholesky (Riccati / RTS-like) sweep over the
nodes: O(K n^3).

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
from jax.custom_batching import custom_vmap
from jaxtyping import Array

from jaxobs._fastpath.fusion import staged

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


def entries(a):
    """The entries of a (..., n, n) as nested lists [i][j] of (...) arrays."""
    n = a.shape[-1]
    return [[a[..., i, j] for j in range(n)] for i in range(n)]


def stack_entries(rows):
    """Nested lists [i][j] of (...) arrays -> (..., n, m)."""
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def chol_entries(a):
    """Lower Cholesky factor of the entries a[i][j] (n x n): (L[i][j] for j <= i, 1 / L[i][i])."""
    n = len(a)
    L = [[None] * n for _ in range(n)]
    inv = [None] * n
    for j in range(n):
        s = a[j][j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        L[j][j] = jnp.sqrt(s)
        inv[j] = 1.0 / L[j][j]
        for i in range(j + 1, n):
            s = a[i][j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s * inv[j]
    return L, inv


def forward_entries(L, inv, b):
    """L^-1 b for the factor of ``chol_entries`` and b a list of n entries."""
    y = []
    for i in range(len(b)):
        s = b[i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y.append(s * inv[i])
    return y


def backward_entries(L, inv, y):
    """L^-T y for the factor of ``chol_entries`` and y a list of n entries."""
    n = len(y)
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k][i] * x[k]
        x[i] = s * inv[i]
    return x


def block_tridiag_solve(diag, off, rhs):
    """Solve H x = rhs for symmetric positive definite block-tridiagonal H.

    diag (K, n, n) the diagonal blocks, off (K-1, n, n) the blocks H[i, i+1], rhs (K, n).
    The block Cholesky factor H = L L^T (L_i L_i^T = S_i the Schur complements,
    L[i+1, i] = M_i^T with M_i = L_i^-1 H[i, i+1], S_{i+1} = H[i+1, i+1] - M_i^T M_i) and the
    forward sweep w_i = L_i^-1 (rhs_i - M_{i-1}^T w_{i-1}) in one scan, the back substitution
    x_i = L_i^-T (w_i - M_i x_{i+1}) in a second: O(K n^3), the small matrices as entries
    (fast under vmap).
    """
    n = rhs.shape[-1]

    def fwd(carry, inp):
        S, b = carry
        D_next, B, b_next = inp
        L, inv = chol_entries(entries(S))
        w = forward_entries(L, inv, [b[..., i] for i in range(n)])
        Be = entries(B)
        M = [forward_entries(L, inv, [Be[i][j] for i in range(n)]) for j in range(n)]  # M[:, j]
        S_next = [[D_next[..., i, j] - sum(M[i][k] * M[j][k] for k in range(n))
                   for j in range(n)] for i in range(n)]
        b_next = [b_next[..., j] - sum(M[j][k] * w[k] for k in range(n)) for j in range(n)]
        zero = jnp.zeros_like(inv[0])
        L_full = [[L[i][j] if j <= i else zero for j in range(n)] for i in range(n)]
        out = (stack_entries(L_full), jnp.stack(inv, -1), jnp.stack(w, -1),
               stack_entries([[M[j][i] for j in range(n)] for i in range(n)]))
        return (stack_entries(S_next), jnp.stack(b_next, -1)), out

    (S_last, b_last), (Ls, invs, ws, Ms) = jax.lax.scan(
        fwd, (diag[0], rhs[0]), (diag[1:], off, rhs[1:]))
    L, inv = chol_entries(entries(S_last))
    w = forward_entries(L, inv, [b_last[..., i] for i in range(n)])
    x_last = jnp.stack(backward_entries(L, inv, w), -1)

    def bwd(x_next, inp):
        L, inv, w, M = inp
        Me = entries(M)
        r = [w[..., i] - sum(Me[i][j] * x_next[..., j] for j in range(n)) for i in range(n)]
        x = jnp.stack(backward_entries(entries(L), [inv[..., i] for i in range(n)], r), -1)
        return x, x

    _, xs = jax.lax.scan(bwd, x_last, (Ls, invs, ws, Ms), reverse=True)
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
    measurement_weight (p, p) shared by the nodes, or (K, p, p) one per node (missing outputs:
    ``node_measurement_weights``), y (K, p), u (K, s), mask (K,) 1.0 where node i has a
    measurement.
    """

    x_bar: Array
    prior_weight: Array
    process_weight: Array
    measurement_weight: Array
    y: Array
    u: Array
    mask: Array


def node_measurement_weights(weight, present, R=None):
    """The per-node measurement weights (K, p, p) of a window whose outputs are missing where
    ``present`` (K, p) is 0.0: node i's weight is that of its present outputs alone,
    M_i (M_i R_i M_i + I - M_i)^-1 M_i with M_i = diag(present_i) and R_i the node's
    measurement covariance, ``R`` (K, p, p) or weight^-1 for every node (the present rows'
    block of R_i inverted, the missing rows and columns zero: the measurement with those rows
    removed, as in the Kalman update ``linalg.masked_rows``; for a diagonal weight, its present
    rows and columns)."""
    R = jnp.linalg.inv(weight) if R is None else R
    m = present[:, :, None] * present[:, None, :]
    inner = m * R + jax.vmap(jnp.diag)(1.0 - present)
    return m * jnp.linalg.inv(0.5 * (inner + tr(inner)))


class Model(NamedTuple):
    """The window's discrete model: transition F(x, u) -> (n,) and the output, either linear,
    ``output_matrix`` C (p, n) a numpy constant (h(x) = C x: the fast path, C's zeros skipped in
    the blocks), or a function ``output`` h(x, u) -> (p,) (``output_matrix`` None: its Jacobian
    at every node in the Gauss-Newton blocks, its curvature in the exact Hessian). Static."""

    transition: Callable
    output_matrix: np.ndarray | None
    output: Callable | None = None


def is_linear_output(model: Model) -> bool:
    """Whether the model's output is the constant linear map C x (the fast path)."""
    return model.output_matrix is not None


def node_outputs(model: Model, z, u):
    """h at the nodes z (K, n), u (K, s): (K, p)."""
    if is_linear_output(model):
        return z @ model.output_matrix.T
    return point_nodes(model.output, z, u)


def residuals(model: Model, z, d: WindowData):
    """r0 (n,), rw (K-1, n), rv (K, p): prior, process-noise and measurement residuals."""
    r0 = z[0] - d.x_bar
    fz = jax.vmap(model.transition)(z[:-1], d.u[:-1])
    rw = z[1:] - fz
    rv = d.y - (z @ model.output_matrix.T if is_linear_output(model)
                else jax.vmap(model.output)(z, d.u))
    return r0, rw, rv


def _point(fn, jacobian: bool):
    def point(x, u):
        return _value_and_jac(lambda xx: fn(xx, u), x) if jacobian else fn(x, u)

    return point


def point_nodes(fn: Callable, x, u, jacobian: bool = False, seeds_last: bool = True):
    """fn(x_i, u_i) at the nodes x (P, n), u (P, s): (P, m), with ``jacobian`` also the
    Jacobians d fn / dx (P, m, n) (forward mode).

    Under ``vmap`` (the seeds) on the CPU backend the batch of points is evaluated seeds-last
    through the fusion plan of ``_fastpath.fusion.staged`` (each transcendental once per point,
    float64 sin and cos vectorized, products as sums): about half the time of the vmapped
    forward-mode Jacobian. Same values up to the last ulp or two of sin and cos. Derivatives
    (``jvp``, ``grad``) are those of the plain vmapped evaluation. ``seeds_last`` False: the
    plain evaluation under ``vmap`` too (cheaper to compile: for what runs once per run or only
    in derivatives).
    """
    point = _point(fn, jacobian)

    def plain(x, u):
        return jax.vmap(point)(x, u)

    if not seeds_last:
        return plain(x, u)

    fast = custom_vmap(plain)

    @fast.def_vmap
    def nodes_batched(axis_size, in_batched, x, u):
        x = x if in_batched[0] else jnp.broadcast_to(x, (axis_size,) + x.shape)
        u = u if in_batched[1] else jnp.broadcast_to(u, (axis_size,) + u.shape)
        lead, n, s = x.shape[:-1], x.shape[-1], u.shape[-1]
        q = int(np.prod(lead))
        xs, us = x.reshape(q, n).T, u.reshape(q, s).T
        fn = jax.vmap(point, in_axes=(1, 1), out_axes=-1)
        if jax.default_backend() == "cpu":
            fn = staged(fn, jax.ShapeDtypeStruct(xs.shape, xs.dtype),
                        jax.ShapeDtypeStruct(us.shape, us.dtype))
        out = jax.tree.map(lambda a: jnp.moveaxis(a, -1, 0).reshape(lead + a.shape[:-1]),
                           fn(xs, us))
        return out, jax.tree.map(lambda _: True, out)

    @jax.custom_jvp
    def nodes(x, u):
        return fast(x, u)

    @nodes.defjvp
    def nodes_jvp(primals, tangents):  # derivatives (implicit gradient) by the plain path
        return jax.jvp(plain, primals, tangents)

    return nodes(x, u)


def transition_nodes(model: Model, x, u, jacobian: bool = False):
    """F at the nodes x (P, n), u (P, s): F (P, n), with ``jacobian`` also dF/dx (P, n, n)
    (``point_nodes``)."""
    return point_nodes(model.transition, x, u, jacobian)


def _quad(W, r):
    """[sum_j W[i][j] r[j]]_i for entries W (n x n) and r (n)."""
    n = len(r)
    return [sum(W[i][j] * r[j] for j in range(n)) for i in range(n)]


def _output_rows(C: np.ndarray, z: list):
    """C z for the constant C (p, n) and the entries z (n): structural zeros skipped."""
    rows = []
    for a in range(C.shape[0]):
        terms = [z[j] if C[a, j] == 1.0 else C[a, j] * z[j] for j in range(C.shape[1])
                 if C[a, j] != 0.0]
        rows.append(sum(terms[1:], terms[0]) if terms else jnp.zeros_like(z[0]))
    return rows


def _cost_terms(model: Model, z, fz, d: WindowData, hz=None):
    """The residual entries and their weighted copies (lists over the state / output entries);
    ``hz`` (K, p) the outputs at the nodes (None: the linear output C z, zeros skipped)."""
    n = z.shape[-1]
    zi = [z[:, i] for i in range(n)]
    r0 = [zi[i][0] - d.x_bar[i] for i in range(n)]
    rw = [zi[i][1:] - fz[:, i] for i in range(n)]
    rows = (_output_rows(model.output_matrix, zi) if hz is None
            else [hz[:, a] for a in range(hz.shape[-1])])
    rv = [d.y[:, a] - h for a, h in enumerate(rows)]
    Wr0 = _quad(entries(d.prior_weight), r0)
    Wrw = _quad(entries(d.process_weight), rw)
    Wrv = [d.mask * w for w in _quad(entries(d.measurement_weight), rv)]
    cost = (sum(r0[i] * Wr0[i] for i in range(n)) + jnp.sum(sum(rw[i] * Wrw[i] for i in range(n)))
            + jnp.sum(sum(rv[a] * Wrv[a] for a in range(len(rv)))))
    return cost, Wr0, Wrw, Wrv


def window_cost(model: Model, z, d: WindowData):
    """J(z) (the module docstring's cost, no factor 1/2)."""
    fz = transition_nodes(model, z[:-1], d.u[:-1])
    hz = None if is_linear_output(model) else point_nodes(model.output, z, d.u)
    return _cost_terms(model, z, fz, d, hz)[0]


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


class NodeModel(NamedTuple):
    """The model at a window's nodes z (K, n): F (K-1, n) and dF/dx (K-1, n, n) at the
    intervals' first nodes; h (K, p) and dh/dx (K, p, n) at every node (both None for the
    linear output). What ``linearize`` evaluates; the rest is arithmetic (``assemble``)."""

    fz: Array
    A: Array
    hz: Array | None = None
    H: Array | None = None


def model_at_nodes(model: Model, z, u, seeds_last: bool = True) -> NodeModel:
    """The ``NodeModel`` at z (K, n) with the inputs u (K, s) (``seeds_last``: ``point_nodes``)."""
    fz, A = point_nodes(model.transition, z[:-1], u[:-1], True, seeds_last)
    if is_linear_output(model):
        return NodeModel(fz, A)
    hz, H = point_nodes(model.output, z, u, True, seeds_last)
    return NodeModel(fz, A, hz, H)


def linearize(model: Model, z, d: WindowData, seeds_last: bool = True) -> Linearization:
    """Cost, gradient and Gauss-Newton Hessian (block tridiagonal) of J/2 at z (``assemble``
    of ``model_at_nodes``)."""
    return assemble(model, z, d, model_at_nodes(model, z, d.u, seeds_last))


def assemble(model: Model, z, d: WindowData, nodes: NodeModel) -> Linearization:
    """The ``Linearization`` at z from the model's values and Jacobians there (``nodes``).

    The small matrix products are written entry by entry ((K,) arrays per entry; a linear
    output's C a constant, its zeros skipped; a nonlinear output's Jacobian H_i per node):
    under vmap they fuse into a few loops, where batched (n, n) products and reductions over
    short axes run slowly on CPU.
    """
    K, n = z.shape
    cost, Wr0, Wrw, Wrv = _cost_terms(model, z, nodes.fz, d, nodes.hz)
    Ae = entries(nodes.A)  # [i][j] (K-1,)
    Ww, Wv, P = entries(d.process_weight), entries(d.measurement_weight), entries(d.prior_weight)
    m = d.mask
    zero1 = jnp.zeros((1,), z.dtype)
    if is_linear_output(model):
        C = model.output_matrix
        p = C.shape[0]

        def HtWrv(i):  # (H^T Wv rv)_i, zeros of C skipped
            return [C[a, i] * Wrv[a] for a in range(p) if C[a, i] != 0.0]

        def HtWvH(i, j):
            return [C[a, i] * C[b, j] * Wv[a][b] for a in range(p) for b in range(p)
                    if C[a, i] != 0.0 and C[b, j] != 0.0]
    else:
        He = [[nodes.H[:, a, j] for j in range(n)] for a in range(nodes.H.shape[1])]  # (K,)
        p = len(He)
        WvH = [[sum(Wv[a][b] * He[b][j] for b in range(p)) for j in range(n)] for a in range(p)]

        def HtWrv(i):
            return [He[a][i] * Wrv[a] for a in range(p)]

        def HtWvH(i, j):
            return [He[a][i] * WvH[a][j] for a in range(p)]
    grad = []
    for i in range(n):
        AtWrw = sum(Ae[k][i] * Wrw[k] for k in range(n))
        g = (jnp.concatenate([Wr0[i][None], Wrw[i]]) - jnp.concatenate([AtWrw, zero1]))
        for t in HtWrv(i):
            g = g - t
        grad.append(g)
    WA = [[sum(Ww[i][k] * Ae[k][j] for k in range(n)) for j in range(n)] for i in range(n)]
    diag = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(n):
            AtWA = sum(Ae[k][i] * WA[k][j] for k in range(n))
            d_ij = (jnp.concatenate([P[i][j][None], jnp.broadcast_to(Ww[i][j], (K - 1,))])
                    + jnp.concatenate([AtWA, zero1]))
            hwh = HtWvH(i, j)
            if hwh:
                d_ij = d_ij + m * sum(hwh[1:], hwh[0])
            diag[i][j] = d_ij
    off = [[-WA[j][i] for j in range(n)] for i in range(n)]  # H[i, i+1] = -A_i^T Ww
    return Linearization(cost, jnp.stack(grad, -1), stack_entries(diag), stack_entries(off))


def exact_hessian_blocks(model: Model, z, d: WindowData):
    """Blocks of the exact Hessian of J/2: Gauss-Newton blocks plus second-order model terms
    (of F, and of h when the output is nonlinear); the model evaluated the plain way (this runs
    in derivatives only)."""
    lin = linearize(model, z, d, seeds_last=False)
    _, rw, rv = residuals(model, z, d)
    Wrw = mv(d.process_weight, rw)

    def curvature(fn):
        def curv(x, u, lam):
            return jax.hessian(lambda xx: lam @ fn(xx, u))(x)

        return curv

    curv = jax.vmap(curvature(model.transition))(z[:-1], d.u[:-1], Wrw)
    diag = lin.diag - jnp.concatenate([curv, jnp.zeros_like(curv[:1])], axis=0)
    if not is_linear_output(model):
        Wrv = mv(d.measurement_weight, rv) * d.mask[:, None]
        diag = diag - jax.vmap(curvature(model.output))(z, d.u, Wrv)
    return diag, lin.off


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
