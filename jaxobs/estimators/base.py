"""The one shape every estimator has: a pure ``init`` and ``step``, and a run with one ``lax.scan``.

    state = estimator.init(x0_hat)                       # x0_hat: (n,)
    state, out = estimator.step(state, Observation(t_k, y_k, u_k))
    out.x_hat                                            # (n,) the estimate of x(t_k)
    out.diagnostics                                      # a pytree of per-step scalars/arrays

``step`` consumes the measurement taken at t_k, returns the method's estimate of x(t_k) and the
state carried to t_{k+1}. ``run`` scans it over a measurement sequence (N+1 samples) and returns
x_hat (N+1, n); ``run_batched`` does the same for a batch of seeds, (S, N+1, n), by ``vmap``.
Estimators with a faster batch layout provide their own batched runner, checked against this one.
``ekf.KalmanFilter`` (EKF, IEKF, UKF) has the same shape with ``init``/``step`` as methods, its
parameters (Q, R, P0, the model's arrays) pytree leaves; ``run(..., outputs=(...))`` asks an
estimator for diagnostics keys (computed only when asked, for a ``KalmanFilter``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxobs._validation import JaxobsError


class Observation(NamedTuple):
    """One sample: time t (), measurement y (p,), input u (s,)."""

    t: Array
    y: Array
    u: Array


class StepOutput(NamedTuple):
    """What a step reports: the estimate x_hat (n,) at t_k and per-step diagnostics."""

    x_hat: Array
    diagnostics: Any


class EstimateResult(NamedTuple):
    """x_hat (..., N+1, n) and diagnostics with the same leading axes."""

    x_hat: Array
    diagnostics: Any


class Estimator(eqx.Module):
    """A pair of pure functions: ``init(x0_hat) -> state`` and ``step(state, obs)``.

    Attributes:
        init: (n,) -> state pytree.
        step: (state, Observation) -> (state, StepOutput).
        n_states, n_outputs, n_inputs: sizes used to check the inputs of a run.
        name: a label ("ekf", "nlpv", ...).
    """

    init: Callable = eqx.field(static=True)
    step: Callable = eqx.field(static=True)
    n_states: int = eqx.field(static=True)
    n_outputs: int = eqx.field(static=True)
    n_inputs: int = eqx.field(static=True)
    name: str = eqx.field(static=True, default="estimator")


def check_measurements(estimator: Estimator, y, u, t, *, batched: bool):
    """Validate shapes: y (S?, N+1, p), u (N+1, s) or None, t (N+1,); returns arrays."""
    y = jnp.asarray(y, dtype=jnp.float64)
    lead = 2 if batched else 1
    label = "(S, N+1, p)" if batched else "(N+1, p)"
    if y.ndim != lead + 1 or y.shape[-1] != estimator.n_outputs:
        raise JaxobsError(
            f"y: expected shape {label} with p={estimator.n_outputs}, got {tuple(y.shape)}"
        )
    n1 = y.shape[-2]
    t = jnp.asarray(t, dtype=jnp.float64)
    if t.shape != (n1,):
        raise JaxobsError(f"t: expected shape ({n1},) to match y, got {tuple(t.shape)}")
    if u is None:
        u = jnp.zeros((n1, estimator.n_inputs))
    u = jnp.asarray(u, dtype=jnp.float64)
    if u.shape != (n1, estimator.n_inputs):
        raise JaxobsError(
            f"u: expected shape ({n1}, {estimator.n_inputs}), got {tuple(u.shape)}"
        )
    return y, u, t


def check_x0(estimator: Estimator, x0_hat):
    x0_hat = jnp.asarray(x0_hat, dtype=jnp.float64)
    if x0_hat.shape != (estimator.n_states,):
        raise JaxobsError(
            f"x0_hat: expected shape ({estimator.n_states},), got {tuple(x0_hat.shape)}"
        )
    return x0_hat


def select_outputs(estimator, outputs):
    """(estimator, keys): an estimator that computes ``outputs`` (its ``with_outputs`` when it
    has one, e.g. ``ekf.KalmanFilter``) and the diagnostics keys to keep (None: all)."""
    if outputs is None:
        return estimator, None
    keys = (outputs,) if isinstance(outputs, str) else tuple(outputs)
    if hasattr(estimator, "with_outputs"):
        estimator = estimator.with_outputs(keys)
    return estimator, keys


def pick(diagnostics, keys, name: str):
    """The ``keys`` of a diagnostics dict (all of it for keys None)."""
    if keys is None:
        return diagnostics
    missing = [k for k in keys if not isinstance(diagnostics, dict) or k not in diagnostics]
    if missing:
        have = tuple(diagnostics) if isinstance(diagnostics, dict) else ()
        raise JaxobsError(f"outputs: expected keys of {name}'s diagnostics {have}, got {missing}")
    return {k: diagnostics[k] for k in keys}


@eqx.filter_jit
def _run(estimator: Estimator, x0_hat, y, u, t, keys=None):
    def body(state, obs):
        state, out = estimator.step(state, obs)
        return state, StepOutput(out.x_hat, pick(out.diagnostics, keys, estimator.name))

    _, out = jax.lax.scan(body, estimator.init(x0_hat), Observation(t, y, u))
    return EstimateResult(out.x_hat, out.diagnostics)


def run(
    estimator: Estimator,
    y: Float[Array, "N1 p"],
    t: Float[Array, " N1"],
    u: Float[Array, "N1 s"] | None = None,
    x0_hat: Float[Array, " n"] | None = None,
    *,
    outputs=None,
) -> EstimateResult:
    """Run ``estimator`` over one measurement sequence: x_hat (N+1, n).

    ``outputs``: the diagnostics keys to return (e.g. ("P", "loglik") of a Kalman-type filter,
    ``ekf.OUTPUTS``); None: the estimator's defaults. What is not asked for is not computed."""
    estimator, keys = select_outputs(estimator, outputs)
    y, u, t = check_measurements(estimator, y, u, t, batched=False)
    x0 = check_x0(estimator, np.zeros(estimator.n_states) if x0_hat is None else x0_hat)
    return _run(estimator, x0, y, u, t, keys)


@eqx.filter_jit
def _run_batched(estimator: Estimator, x0_hat, y, u, t, keys=None):
    return jax.vmap(lambda yy: _run(estimator, x0_hat, yy, u, t, keys))(y)


def run_batched(
    estimator: Estimator,
    y: Float[Array, "S N1 p"],
    t: Float[Array, " N1"],
    u: Float[Array, "N1 s"] | None = None,
    x0_hat: Float[Array, " n"] | None = None,
    *,
    outputs=None,
) -> EstimateResult:
    """Run over a batch of seeds with ``vmap``: x_hat (S, N+1, n); one input sequence for all.
    ``outputs`` as in ``run``."""
    estimator, keys = select_outputs(estimator, outputs)
    y, u, t = check_measurements(estimator, y, u, t, batched=True)
    x0 = check_x0(estimator, np.zeros(estimator.n_states) if x0_hat is None else x0_hat)
    return _run_batched(estimator, x0, y, u, t, keys)
