"""The window solvers as optax transformations: the Gauss-Newton direction on a quadratic window,
the chain with optax's line search, the block Cholesky factor of the L-BFGS preconditioner."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxobs
from jaxobs.estimators._mhe_solvers import (
    Model,
    WindowData,
    block_cholesky_matvec,
    block_cholesky_solve_t,
    block_tridiag_cholesky,
    block_tridiag_solve,
    linearize,
    window_cost,
)
from jaxobs.estimators.mhe_optax import (
    SolverSpec,
    WindowProblem,
    scale_by_block_gauss_newton,
    solve_window,
)

assert jaxobs  # float64

K, N_X = 5, 2
A_LIN = np.array([[1.0, 0.1], [-0.2, 0.95]])


def _linear_window():
    """A window with a linear model F(x, u) = A x + u: J is quadratic in z."""
    rng = np.random.default_rng(3)
    model = Model(lambda x, u: jnp.asarray(A_LIN) @ x + u, np.array([[1.0, 0.0]]))
    d = WindowData(x_bar=jnp.asarray(rng.normal(size=N_X)), prior_weight=2.0 * jnp.eye(N_X),
                   process_weight=jnp.diag(jnp.array([50.0, 20.0])),
                   measurement_weight=jnp.eye(1) * 4.0, y=jnp.asarray(rng.normal(size=(K, 1))),
                   u=jnp.asarray(0.1 * rng.normal(size=(K, N_X))),
                   mask=jnp.array([1.0, 1.0, 0.0, 1.0, 1.0]))
    return model, d


def _dense_hessian(lin):
    """The (K n, K n) matrix of the block-tridiagonal blocks of ``linearize``."""
    H = np.zeros((K * N_X, K * N_X))
    for i in range(K):
        H[i * 2:i * 2 + 2, i * 2:i * 2 + 2] = lin.diag[i]
        if i < K - 1:
            H[i * 2:i * 2 + 2, i * 2 + 2:i * 2 + 4] = lin.off[i]
            H[i * 2 + 2:i * 2 + 4, i * 2:i * 2 + 2] = np.asarray(lin.off[i]).T
    return H


def _dense_minimizer(model, d):
    """argmin J by a dense Newton step from zero (J is quadratic, its Hessian the GN one)."""
    lin = linearize(model, jnp.zeros((K, N_X)), d)
    return (-np.linalg.solve(_dense_hessian(lin), np.asarray(lin.grad).ravel())).reshape(K, N_X)


def test_gauss_newton_direction_in_an_optax_chain_solves_a_quadratic_window():
    model, d = _linear_window()
    want = _dense_minimizer(model, d)
    opt = optax.chain(scale_by_block_gauss_newton(),
                      optax.scale_by_backtracking_linesearch(max_backtracking_steps=10))
    z = jnp.zeros((K, N_X))

    @jax.jit
    def one_update(z):
        lin = linearize(model, z, d)
        return opt.update(2.0 * lin.grad, opt.init(z), z, value=lin.cost, grad=2.0 * lin.grad,
                          value_fn=lambda zz, window: window_cost(model, zz, window.data),
                          window=WindowProblem(d, lin.diag, lin.off))

    upd, state = one_update(z)
    np.testing.assert_allclose(np.asarray(z + upd), want, atol=1e-12)  # one full step
    assert float(state[1].learning_rate) == 1.0
    # the jaxobs loop over the chain (and over preconditioned L-BFGS)
    for name in ("gauss-newton", "lbfgs"):
        spec = SolverSpec(name, 50, 1e-12, 0.0)
        z_star, info = jax.jit(lambda z0, spec=spec: solve_window(model, spec, z0, d))(z)
        np.testing.assert_allclose(np.asarray(z_star), want, atol=1e-10)
        assert bool(info.converged) and float(info.grad_norm) < 1e-10
        if name == "gauss-newton":
            assert int(info.iterations) == 1  # a quadratic window: one Gauss-Newton step


def test_block_cholesky_factor_and_solves_match_dense():
    model, d = _linear_window()
    lin = linearize(model, jnp.zeros((K, N_X)), d)
    H = _dense_hessian(lin)
    f = block_tridiag_cholesky(lin.diag, lin.off)
    L = np.linalg.cholesky(H)
    w = np.random.default_rng(0).normal(size=(K, N_X))
    np.testing.assert_allclose(np.asarray(block_cholesky_matvec(f, jnp.asarray(w))).ravel(),
                               L @ w.ravel(), atol=1e-12)
    np.testing.assert_allclose(np.asarray(block_cholesky_solve_t(f, jnp.asarray(w))).ravel(),
                               np.linalg.solve(L.T, w.ravel()), atol=1e-12)


def test_batched_window_algebra_matches_window_by_window():
    """Under vmap the model's Jacobians run seeds-last (``transition_nodes``'s batching rule) and
    the blocks and steps entry by entry: the same cost, gradient, blocks and Gauss-Newton step as
    one window at a time (and as a dense solve), and the same derivative of the cost."""
    _, d = _linear_window()
    model = Model(lambda x, u: x + 0.1 * jnp.sin(jnp.asarray(A_LIN) @ x) * x[::-1] + u,
                  np.array([[1.0, 0.0]]))
    zs = jnp.asarray(np.random.default_rng(1).normal(size=(3, K, N_X)))
    batched = jax.jit(jax.vmap(lambda z: linearize(model, z, d)))(zs)
    steps = jax.jit(jax.vmap(block_tridiag_solve))(batched.diag, batched.off, batched.grad)
    grads = jax.vmap(jax.grad(lambda z: window_cost(model, z, d)))(zs)
    for b in range(zs.shape[0]):
        one = linearize(model, zs[b], d)
        for got, want in zip(jax.tree.map(lambda a, b=b: a[b], batched), one, strict=True):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-13, atol=1e-13)
        dense = np.linalg.solve(_dense_hessian(one), np.asarray(one.grad).ravel())
        np.testing.assert_allclose(np.asarray(steps[b]).ravel(), dense, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(grads[b]), 2.0 * np.asarray(one.grad), rtol=1e-12,
                                   atol=1e-12)
