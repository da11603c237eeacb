"""Maximum likelihood by gradient: optax over parameters constrained by parametrization.

    result = fit(loglik, {"Q": Q0, "R": R0, "c": c0}, data,
                 kinds={"Q": "covariance", "R": "covariance", "c": "positive"})

``loglik(params, data) -> scalar`` is the user's (batch it over trajectories with a vmap inside
and sum). Each parameter leaf has a kind: "covariance" (SPD (n, n) matrix, log-Cholesky: the
lower triangle of L = chol(P) with log of its diagonal, a vector (n (n + 1) / 2,)), "positive"
(log) or "free" (identity). The optimizer runs on the unconstrained values; one jitted step,
a Python loop over iterations for early stopping and progress (never over time or seeds).
``gradient="forward"`` takes the gradient by forward mode (one JVP per unconstrained value,
vmapped): for a handful of parameters through a long scan it compiles and runs faster than
reverse mode (no residuals of the scan stored, no transpose); the numbers are the same.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxobs._validation import JaxobsError, check_choice, check_pd, check_positive

KINDS = ("covariance", "positive", "free")
GRADIENTS = ("reverse", "forward")


class FitResult(NamedTuple):
    """params: the fitted parameters (same tree as the initial ones); losses (iterations,):
    -loglik at each iterate, ``params`` being the last one; converged: stopped by the
    relative-change rule; reason: why it stopped, in words."""

    params: Any
    losses: np.ndarray
    iterations: int
    converged: bool
    reason: str


def cholesky_to_vector(P) -> jax.Array:
    """SPD (n, n) -> (n (n + 1) / 2,): rows of tril(chol(P)), log on the diagonal."""
    L = jnp.linalg.cholesky(P)
    n = L.shape[-1]
    L = L - jnp.diag(jnp.diag(L)) + jnp.diag(jnp.log(jnp.diag(L)))
    return L[jnp.tril_indices(n)]


def vector_to_cholesky(v) -> jax.Array:
    """Inverse of `cholesky_to_vector`: (n (n + 1) / 2,) -> SPD (n, n), for any real v."""
    n = int(round((np.sqrt(8 * v.shape[-1] + 1) - 1) / 2))
    if n * (n + 1) // 2 != v.shape[-1]:
        raise JaxobsError(f"covariance vector: expected length n (n + 1) / 2, got {v.shape[-1]}")
    L = jnp.zeros((n, n), v.dtype).at[jnp.tril_indices(n)].set(v)
    d = jnp.diag(L)
    L = L - jnp.diag(d) + jnp.diag(jnp.exp(d))
    return L @ L.T


def to_unconstrained(params, kinds=None):
    """Map params to the optimizer's unconstrained values; ``kinds`` mirrors params (None: free)."""
    return _map(params, kinds, {"covariance": cholesky_to_vector, "positive": jnp.log,
                                "free": jnp.asarray})


def from_unconstrained(values, kinds=None):
    """Inverse of `to_unconstrained`: covariances SPD and positives > 0 for any real values."""
    return _map(values, kinds, {"covariance": vector_to_cholesky, "positive": jnp.exp,
                                "free": jnp.asarray})


def fit(loglik: Callable, params, data, *, kinds=None,
        optimizer: optax.GradientTransformation | None = None, learning_rate: float = 0.05,
        max_iter: int = 1000, rtol: float = 1e-6, patience: int = 20, print_every: int = 0,
        callback: Callable | None = None, gradient: str = "reverse") -> FitResult:
    """Maximize ``loglik(params, data)`` over params (kinds as in `to_unconstrained`).

    Stops when |loss_i - loss_{i - patience}| <= rtol |loss_i| (converged), at max_iter, or at a
    non-finite loss (params from the last finite one). optimizer defaults to
    optax.adam(learning_rate); any optax transformation, also one with a line search
    (``optax.lbfgs()``: it is given the value, the gradient and the loss function).
    print_every > 0 prints a progress line every that many iterations;
    callback(iteration, loss, params) is called at every iteration. ``gradient``: "reverse"
    (``jax.value_and_grad``) or "forward" (``forward_value_and_grad``; module docstring).
    """
    for name, value in (("max_iter", max_iter), ("patience", patience)):
        if isinstance(value, bool) or int(value) != value or value < 1:
            raise JaxobsError(f"{name}: expected a positive integer, got {value!r}")
    check_positive("rtol", rtol)
    check_choice("gradient", gradient, GRADIENTS)
    _check_initial(params, kinds)
    opt = optax.adam(check_positive("learning_rate", learning_rate)) if optimizer is None \
        else optimizer

    def loss(z, data):
        return -loglik(from_unconstrained(z, kinds), data)

    value_and_grad = jax.value_and_grad(loss) if gradient == "reverse" else \
        forward_value_and_grad(loss)

    @jax.jit
    def step(z, state, data):
        value, grad = value_and_grad(z, data)
        # optimizers with a line search (optax.lbfgs) take the value and the loss function
        updates, state = opt.update(grad, state, z, value=value, grad=grad,
                                    value_fn=lambda v: loss(v, data))
        return optax.apply_updates(z, updates), state, value

    z = to_unconstrained(params, kinds)
    state, losses, last = opt.init(z), [], z
    converged, reason = False, f"max_iter ({max_iter}) reached"
    for i in range(int(max_iter)):
        z_next, state, value = step(z, state, data)
        value = float(value)
        if not np.isfinite(value):
            reason = f"non-finite loss at iteration {i}"
            break
        last = z  # the iterate whose loss is `value`
        losses.append(value)
        if callback is not None:
            callback(i, value, from_unconstrained(z, kinds))
        if print_every and i % print_every == 0:
            print(f"fit: iteration {i}  loss {value:.8g}", flush=True)
        if i >= patience and abs(value - losses[-1 - patience]) <= rtol * abs(value):
            converged = True
            reason = f"relative loss change <= {rtol:g} over {patience} iterations"
            break
        z = z_next
    if print_every:
        print(f"fit: stopped after {len(losses)} iterations: {reason}", flush=True)
    return FitResult(from_unconstrained(last, kinds), np.array(losses), len(losses), converged,
                     reason)


def forward_value_and_grad(fun: Callable) -> Callable:
    """``jax.value_and_grad(fun)`` (w.r.t. the first argument, a pytree of arrays) by forward
    mode: the JVPs along the unit vectors of the flattened argument, vmapped."""
    from jax.flatten_util import ravel_pytree

    def value_and_grad(z, *args):
        flat, unravel = ravel_pytree(z)

        def along(e):
            return jax.jvp(lambda w: fun(unravel(w), *args), (flat,), (e,))

        values, slopes = jax.vmap(along)(jnp.eye(flat.shape[0], dtype=flat.dtype))
        return values[0], unravel(slopes)

    return value_and_grad


def _map(tree, kinds, maps: dict):
    if kinds is None:
        return jax.tree.map(jnp.asarray, tree)

    def one(path, kind, leaf):
        return maps[check_choice(f"kinds{jax.tree_util.keystr(path)}", kind, KINDS)](leaf)

    return jax.tree_util.tree_map_with_path(one, kinds, tree)


def _check_initial(params, kinds):
    if kinds is None:
        return

    def one(path, kind, leaf):
        name = f"params{jax.tree_util.keystr(path)}"
        check_choice(f"kinds{jax.tree_util.keystr(path)}", kind, KINDS)
        if kind == "covariance":
            check_pd(name, leaf)
        elif kind == "positive" and not np.all(np.asarray(leaf) > 0):
            raise JaxobsError(f"{name}: expected positive values, got {np.asarray(leaf)!r}")

    try:
        jax.tree_util.tree_map_with_path(one, kinds, params)
    except ValueError as err:  # structures differ (JaxobsError is a ValueError: re-raise it)
        if isinstance(err, JaxobsError):
            raise
        want, got = jax.tree.structure(params), jax.tree.structure(kinds)
        raise JaxobsError(f"kinds: expected one kind per parameter of {want}, got {got}") from None
