"""Rauch-Tung-Striebel smoothers over a filter's outputs (pure JAX, jit- and vmap-safe).

Conventions (one trajectory; vmap the functions for a batch):
    filtered_means (N+1, n), filtered_covs (N+1, n, n): x_k | y_0..y_k, k = 0..N;
    transition(x, u) -> x_next (n,): the discrete map from step k to k+1 driven by u_k;
    Q (n, n) or (N, n, n): the process noise of that step (Q_k for k -> k+1);
    inputs (N, m) or None (then transition is called with u = None).

Each smoother computes the one-step predictions from the filtered moments for all k at once
(vmap over k: they do not depend on each other), then runs one reverse `lax.scan`:
    G_k = C_k P_{k+1|k}^{-1},   C_k = Cov(x_k, x_{k+1} | y_0..y_k)
    m_k^s = m_k + G_k (m_{k+1}^s - m_{k+1|k})
    P_k^s = P_k + G_k (P_{k+1}^s - P_{k+1|k}) G_k^T
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import cho_factor, cho_solve

from jaxobs._validation import JaxobsError
from jaxobs.estimators.ukf import UKFParams
from jaxobs.estimators.ukf import sigma_weights as ukf_sigma_weights


class Smoothed(NamedTuple):
    """Smoothed means (N+1, n), covariances (N+1, n, n) and smoother gains G_k (N, n, n)."""

    means: jax.Array
    covariances: jax.Array
    gains: jax.Array


SigmaParams = UKFParams
"""Van der Merwe's scaled sigma points (alpha, beta, kappa): the UKF's ``ukf.UKFParams``.
dynamax's defaults are alpha = sqrt(3), beta = 2, kappa = 1; jaxobs's UKF uses 1, 2, 0."""


def rts_from_predictions(filtered_means, filtered_covs, predicted_means, predicted_covs,
                         cross_covs, *, jitter: float = 0.0) -> Smoothed:
    """RTS recursion given the filter's one-step predictions.

    filtered_* are (N+1, ...) for k = 0..N; predicted_means (N, n), predicted_covs (N, n, n)
    are x_{k+1} | y_0..y_k; cross_covs (N, n, n) are C_k = Cov(x_k, x_{k+1} | y_0..y_k)
    (P_k F_k^T for a linearized transition). jitter is added to the diagonal of P_{k+1|k}
    before the gain's solve (dynamax's `psd_solve` adds 1e-9; 0 gives the exact recursion).
    """
    m, P = jnp.asarray(filtered_means), jnp.asarray(filtered_covs)
    _check_filtered(m, P)
    n_steps, n = m.shape[0] - 1, m.shape[1]
    for name, value, shape in (("predicted_means", predicted_means, (n_steps, n)),
                               ("predicted_covs", predicted_covs, (n_steps, n, n)),
                               ("cross_covs", cross_covs, (n_steps, n, n))):
        if jnp.shape(value) != shape:
            raise JaxobsError(f"{name}: expected shape {shape}, got {jnp.shape(value)}")

    def gain(P_pred, C):
        S = 0.5 * (P_pred + P_pred.T) + jitter * jnp.eye(n)
        return cho_solve(cho_factor(S, lower=True), C.T).T

    G = jax.vmap(gain)(predicted_covs, cross_covs)

    def back(carry, xs):
        ms_next, Ps_next = carry
        mk, Pk, m_pred, P_pred, Gk = xs
        ms = mk + Gk @ (ms_next - m_pred)
        Ps = Pk + Gk @ (Ps_next - P_pred) @ Gk.T
        Ps = 0.5 * (Ps + Ps.T)
        return (ms, Ps), (ms, Ps)

    _, (ms, Ps) = lax.scan(back, (m[-1], P[-1]),
                           (m[:-1], P[:-1], predicted_means, predicted_covs, G), reverse=True)
    return Smoothed(jnp.concatenate([ms, m[-1:]]), jnp.concatenate([Ps, P[-1:]]), G)


def extended_rts(filtered_means, filtered_covs, transition: Callable, Q, inputs=None, *,
                 jacobian: Callable | None = None, jitter: float = 0.0) -> Smoothed:
    """Extended RTS smoother: the transition linearized at each filtered mean.

    jacobian: a function (x, u) -> (n, n), default `jax.jacfwd(transition)`, or the filter's
    Jacobians F_k at the filtered means, (N, n, n); jitter as in `rts_from_predictions`.
    """
    n_steps, n = jnp.shape(filtered_means)[0] - 1, jnp.shape(filtered_means)[-1]
    if jacobian is None or callable(jacobian):
        F = jax.jacfwd(transition) if jacobian is None else jacobian
        Fs = None
    elif jnp.shape(jacobian) == (n_steps, n, n):
        F, Fs = None, jnp.asarray(jacobian)
    else:
        raise JaxobsError(f"jacobian: expected a function or shape ({n_steps}, {n}, {n}), "
                          f"got {jnp.shape(jacobian)}")
    Qs = _process_noise(Q, filtered_means)

    def predict(mk, Pk, u, Qk, Fk):
        Fk = F(mk, u) if Fk is None else Fk
        return transition(mk, u), Fk @ Pk @ Fk.T + Qk, Pk @ Fk.T

    return _smooth(predict, filtered_means, filtered_covs, Qs, inputs, jitter, Fs)


def unscented_rts(filtered_means, filtered_covs, transition: Callable, Q, inputs=None, *,
                  sigma: SigmaParams = SigmaParams(), jitter: float = 0.0) -> Smoothed:
    """Unscented RTS smoother (Sarkka 2008): predictions by the unscented transform.

    Sigma points m +- sqrt(n + lambda) L[:, i] with L = chol(P); the cross-covariance uses
    the covariance weights Wc, as dynamax and Sarkka do.
    """
    n = jnp.shape(filtered_means)[-1]
    wm, wc, spread = sigma_weights(n, sigma)
    Qs = _process_noise(Q, filtered_means)

    def predict(mk, Pk, u, Qk, _):
        L = jnp.linalg.cholesky(Pk)
        X = jnp.concatenate([mk[None], mk + spread * L.T, mk - spread * L.T])
        Y = jax.vmap(lambda x: transition(x, u))(X)
        m_pred = wm @ Y
        dX, dY = X - mk, Y - m_pred
        return m_pred, (wc[:, None] * dY).T @ dY + Qk, (wc[:, None] * dX).T @ dY

    return _smooth(predict, filtered_means, filtered_covs, Qs, inputs, jitter)


def sigma_weights(n: int, sigma: SigmaParams = SigmaParams()):
    """Mean weights Wm (2n+1,), covariance weights Wc (2n+1,) and the spread sqrt(n + lambda):
    the UKF's (``ukf.sigma_weights``) as arrays."""
    alpha, _, kappa = (float(v) for v in sigma)
    if not alpha**2 * (n + kappa) > 0:
        raise JaxobsError(f"sigma: expected alpha^2 (n + kappa) > 0 (n={n}), got {tuple(sigma)}")
    w = ukf_sigma_weights(n, SigmaParams(*sigma))
    return jnp.asarray(w.wm), jnp.asarray(w.wc), w.spread


def _smooth(predict: Callable, filtered_means, filtered_covs, Qs, inputs, jitter,
            extra=None) -> Smoothed:
    m, P = jnp.asarray(filtered_means), jnp.asarray(filtered_covs)
    _check_filtered(m, P)
    if inputs is not None and jnp.shape(inputs)[0] != m.shape[0] - 1:
        raise JaxobsError(f"inputs: expected {m.shape[0] - 1} rows (one per transition), "
                          f"got shape {jnp.shape(inputs)}")
    m_pred, P_pred, C = jax.vmap(predict)(m[:-1], P[:-1], inputs, Qs, extra)
    return rts_from_predictions(m, P, m_pred, P_pred, C, jitter=jitter)


def _process_noise(Q, filtered_means):
    n_steps, n = jnp.shape(filtered_means)[0] - 1, jnp.shape(filtered_means)[-1]
    Q = jnp.asarray(Q)
    if Q.shape not in ((n, n), (n_steps, n, n)):
        raise JaxobsError(f"Q: expected shape ({n}, {n}) or ({n_steps}, {n}, {n}), got {Q.shape}")
    return jnp.broadcast_to(Q, (n_steps, n, n))


def _check_filtered(m, P):
    if m.ndim != 2 or m.shape[0] < 2:
        raise JaxobsError(f"filtered_means: expected shape (N+1, n) with N >= 1, got {m.shape}")
    if P.shape != m.shape + m.shape[-1:]:
        raise JaxobsError(f"filtered_covs: expected shape {m.shape + m.shape[-1:]}, got {P.shape}")
