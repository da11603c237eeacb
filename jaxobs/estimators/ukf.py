"""Unscented Kalman filter (additive noise), with the EKF's noise configuration and step convention.

Sigma points (Van der Merwe's scaled set, 2n+1 points) with lambda = alpha^2 (n + kappa) - n:

    chi_0 = x,  chi_{+-i} = x +- sqrt(n + lambda) L[:, i]     (L L^T = P, lower Cholesky)
    Wm_0 = lambda / (n + lambda),  Wc_0 = Wm_0 + 1 - alpha^2 + beta,  W_i = 1 / (2 (n + lambda))

The configuration is the EKF's ``ekf.EKFConfig`` (``ekf.config_for(scenario)`` for a scenario):
Q the process-noise intensity (per step Q dt), R the measurement covariance per sample, P0, and
``use_input`` (False drops the model's input term, exact when the input is zero). The transition
is the EKF's (``ekf.transition_of``: Euler by default, F(x, u) = x + dt f(x, u)). A step (the
EKF's convention) takes the prediction (x_{k|k-1}, P_{k|k-1}), updates with y_k (sigma points
of the prediction through h, + R), reports the filtered estimate x_{k|k}, and predicts with
u_k (sigma points of the filtered estimate through F, + Q dt). h is the model's output (C x or
h(x, u)) unless ``measurement`` is given.

``ukf`` is the per-seed ``Estimator`` (``base.run`` / ``base.run_batched``); ``ukf_seeds_last``
its seeds-last layout for Monte Carlo, derived from the same step (``_batching.run.seeds_last_of``).
With the linear output C x the unscented transform of h is exact, so the update is the
(Joseph-form) Kalman update of the EKF (``linalg.joseph_update``); a nonlinear ``measurement``
runs the sigma points through h.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._validation import JaxobsError
from jaxobs.estimators._batching.run import SeedsLastEstimator, seeds_last_of
from jaxobs.estimators.ekf import (
    EKFConfig,
    KalmanFilter,
    kalman_filter,
    process_covariance,
    transition_of,
)
from jaxobs.estimators.linalg import (
    joseph_update,
    masked_rows,
    spd_inverse,
    stage,
    symmetric,
)
from jaxobs.estimators.updates import output_function


class UKFParams(NamedTuple):
    """Sigma-point parameters: spread alpha > 0, prior-knowledge beta (2 for Gaussians), kappa."""

    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0


class SigmaWeights(NamedTuple):
    """Mean weights wm (2n+1,), covariance weights wc (2n+1,), spread sqrt(n + lambda)."""

    wm: tuple[float, ...]
    wc: tuple[float, ...]
    spread: float


def sigma_weights(n: int, params: UKFParams = UKFParams()) -> SigmaWeights:
    """The scaled sigma-point weights for dimension n (trace-time constants)."""
    alpha, beta, kappa = (float(v) for v in params)
    for name, v in zip(UKFParams._fields, (alpha, beta, kappa), strict=True):
        if not np.isfinite(v):
            raise JaxobsError(f"{name}: expected a finite number, got {v!r}")
    if alpha <= 0:
        raise JaxobsError(f"alpha: expected a positive number, got {alpha!r}")
    lam = alpha**2 * (n + kappa) - n
    if n + lam <= 0:
        raise JaxobsError(f"kappa: expected n + kappa > 0 (n={n}), got {kappa!r}")
    w = 1.0 / (2.0 * (n + lam))
    wm = [w] * (2 * n + 1)
    wc = list(wm)
    wm[0] = lam / (n + lam)
    wc[0] = wm[0] + 1.0 - alpha**2 + beta
    return SigmaWeights(tuple(wm), tuple(wc), float(np.sqrt(n + lam)))


# ---------------------------------------------------------------------------------------------
# the filter (one seed; batched by vmap, or seeds last by ``_batching.run.seeds_last_of``)


def sigma_offsets(P, spread: float):
    """(2n, n) offsets of the outer sigma points of N(., P): +spread L[:, i], -spread L[:, i]."""
    d = spread * jnp.tril(jax.lax.linalg.cholesky(P, symmetrize_input=False)).T  # row i
    return jnp.concatenate([d, -d], axis=0)


def sigma_points(x, P, spread: float):
    """(2n+1, n) sigma points of N(x, P): x, x + spread L[:, i], x - spread L[:, i]."""
    return jnp.concatenate([x[None], x + sigma_offsets(P, spread)], axis=0)


def unscented_transform(fun: Callable, x, P, w: SigmaWeights):
    """Mean (m,), covariance (m, m) of fun over the sigma points of N(x, P), cross-cov (n, m).

    The 2n outer points share one weight: each sum is weight_0 term_0 + weight sum_k term_k
    (one multiply per distinct weight in the fast path)."""
    D = sigma_offsets(P, w.spread)
    Y = stage(jax.vmap(fun)(jnp.concatenate([x[None], x + D], axis=0)))  # each point feeds
    mean = w.wm[0] * Y[0] + w.wm[1] * jnp.sum(Y[1:], axis=0)  # the mean and every cov entry
    dY = stage(Y - mean)
    cov = w.wc[0] * jnp.outer(dY[0], dY[0]) + w.wc[1] * (dY[1:].T @ dY[1:])
    return mean, symmetric(cov), w.wc[1] * (D.T @ dY[1:])  # the centre point's offset is 0


def ukf_update(x, P, y, h: Callable, R, w: SigmaWeights, mask=None):
    """Measurement update through h(x) (one argument): filtered x (n,), P (n, n), innovation
    (p,), NIS (), innovation covariance S (p, p). ``mask`` (p,) bool leaves the missing outputs
    out (``linalg.masked_rows``: their innovation 0, their block of S the identity)."""
    y_hat, Shh, Pxy = unscented_transform(h, x, P, w)
    r, S = y - y_hat, Shh + R
    if mask is not None:
        m = mask.astype(r.dtype)
        r, Pxy = m * r, Pxy * m[None, :]
        S = m[:, None] * S * m[None, :] + jnp.diag(1.0 - m)
    Sinv = spd_inverse(S)
    K, r, Sinv = stage((Pxy @ Sinv, r, Sinv))
    return x + K @ r, symmetric(P - K @ Pxy.T), r, r @ Sinv @ r, S


def ukf_predict(x, P, u, F: Callable, Qd, w: SigmaWeights):
    """Time update through F(x, u): predicted x (n,), P (n, n) (+ Qd, the per-step Q; the sum
    mirrored from its upper triangle, so the fast path stores and computes the upper half only
    for any symmetric Qd, not just a diagonal one)."""
    x_p, P_p, _ = unscented_transform(lambda z: F(z, u), x, P, w)
    return x_p, symmetric(P_p + Qd)


def ukf_parts(system, config: EKFConfig, params: UKFParams, measurement: Callable | None):
    """The UKF's (update, predict): the Kalman update for a linear output C x (which the
    unscented transform of C x equals), else sigma points through h; sigma points of the
    filtered estimate through the EKF's transition (``ekf.transition_of``), + Q_d."""
    w = sigma_weights(system.n_states, params)
    h, C = output_function(system, measurement, config.use_input)
    F = transition_of(system, config)
    R, Qd = jnp.asarray(config.R), process_covariance(system, config)

    def update(x, P, y, u, R_k=None, mask=None):
        Rk = R if R_k is None else R_k
        if C is not None:
            return joseph_update(x, P, *masked_rows(mask, y, C, Rk))
        return ukf_update(x, P, y, lambda z: h(z, u), Rk, w, mask)

    def predict(x, P, u, Q_k=None):
        return ukf_predict(x, P, u, F, Qd if Q_k is None else
                           process_covariance(system, config, Q_k), w)

    return update, predict


def ukf(system, config: EKFConfig, params: UKFParams = UKFParams(), *,
        measurement: Callable | None = None, outputs=None) -> KalmanFilter:
    """The UKF as an ``ekf.KalmanFilter``: state ``ekf.EKFState``; diagnostics ``outputs``
    (``ekf.OUTPUTS``; default innovation (p,), NIS () as the EKF's). With a linear output (the
    model's C x, no ``measurement``) the update is the Kalman update
    (``linalg.joseph_update``), which the unscented transform of C x equals; a measurement
    function (the model's h(x, u), or ``measurement=h(x)`` overriding it) runs the sigma points
    through h. The transition is the EKF's (``ekf.transition_of``)."""
    params = UKFParams(*params)
    sigma_weights(system.n_states, params)  # checks the parameters
    output_function(system, measurement, config.use_input)  # checks h
    return kalman_filter(system, config, ukf_parts, "ukf", (params, measurement),
                         outputs=outputs)


def ukf_seeds_last(system, config: EKFConfig, params: UKFParams = UKFParams(), *,
                   measurement: Callable | None = None, outputs=None) -> SeedsLastEstimator:
    """``ukf`` in the seeds-last layout (run with ``_batching.run.run_seeds_last``), derived from
    its per-seed step (``_batching.run.seeds_last_of``)."""
    return seeds_last_of(ukf(system, config, params, measurement=measurement, outputs=outputs))
