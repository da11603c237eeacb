"""Filter consistency: NEES and NIS over seeds against their two-sided chi-square bands.

A filter whose covariance is right has e_k^T P_k^{-1} e_k ~ chi2(n) at every step; the average
over S independent seeds is then chi2(S n) / S, and the average over S seeds and N steps is
chi2(S N n) / (S N) (Bar-Shalom, Li and Kirubarajan, ch. 5.4). The quantities are JAX; the
bands are numpy (scipy.stats.chi2 quantiles), as they depend on the shapes only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve
from scipy.stats import chi2

from jaxobs._validation import JaxobsError


def normalized_squares(errors, covariances) -> jax.Array:
    """e^T P^{-1} e for errors (..., d) and covariances (..., d, d) (broadcast): shape (...)."""
    e, P = jnp.asarray(errors), jnp.asarray(covariances)
    if e.ndim < 1:
        raise JaxobsError(f"errors: expected shape (..., d), got {e.shape}")
    d = e.shape[-1]
    if P.ndim < 2 or P.shape[-2:] != (d, d):
        raise JaxobsError(f"covariances: expected shape (..., {d}, {d}) to match errors "
                          f"{e.shape}, got {P.shape}")
    P = jnp.broadcast_to(P, e.shape + e.shape[-1:])

    def one(ek, Pk):
        return ek @ cho_solve(cho_factor(Pk, lower=True), ek)

    flat = jax.vmap(one)(e.reshape(-1, e.shape[-1]), P.reshape(-1, *P.shape[-2:]))
    return flat.reshape(e.shape[:-1])


def nees(estimates, truths, covariances) -> jax.Array:
    """NEES per seed and step: estimates, truths (S, N, n), covariances (S, N, n, n) -> (S, N)."""
    return normalized_squares(jnp.asarray(estimates) - jnp.asarray(truths), covariances)


def nis(innovations, innovation_covs) -> jax.Array:
    """NIS per seed and step: innovations (S, N, p), their covariances (S, N, p, p) -> (S, N)."""
    return normalized_squares(innovations, innovation_covs)


def chi2_band(dof: int, n_samples: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the mean of ``n_samples`` independent chi2(dof) variables."""
    if not (0.0 < confidence < 1.0):
        raise JaxobsError(f"confidence: expected a number in (0, 1), got {confidence!r}")
    for name, value in (("dof", dof), ("n_samples", n_samples)):
        if int(value) != value or value < 1:
            raise JaxobsError(f"{name}: expected a positive integer, got {value!r}")
    k = int(dof) * int(n_samples)
    tail = 0.5 * (1.0 - confidence)
    return float(chi2.ppf(tail, k)) / n_samples, float(chi2.ppf(1.0 - tail, k)) / n_samples


def consistency_summary(values, dof: int, confidence: float = 0.95) -> dict:
    """Summary of NEES or NIS values (S, N) (S seeds, N steps) with d = ``dof`` for results.json.

    per step: the seed average against chi2_band(dof, S); time-averaged: the mean over seeds and
    steps against chi2_band(dof, S N). All entries are plain floats / ints / lists.
    """
    v = np.asarray(values, dtype=float)
    if v.ndim != 2:
        raise JaxobsError(f"values: expected shape (seeds, steps), got {v.shape}")
    n_seeds, n_steps = v.shape
    per_step = v.mean(axis=0)
    lo, hi = chi2_band(dof, n_seeds, confidence)
    lo_t, hi_t = chi2_band(dof, n_seeds * n_steps, confidence)
    mean = float(v.mean())
    inside = (per_step >= lo) & (per_step <= hi)
    return {
        "dof": int(dof), "seeds": int(n_seeds), "steps": int(n_steps),
        "confidence": float(confidence),
        "mean": mean,
        "band": [lo, hi],
        "fraction_inside": float(inside.mean()),
        "fraction_above": float((per_step > hi).mean()),
        "fraction_below": float((per_step < lo).mean()),
        "time_average_band": [lo_t, hi_t],
        "time_average_inside": bool(lo_t <= mean <= hi_t),
    }
