"""The one shape every estimator has: a pure ``init`` and ``step``, and a run with one ``lax.scan``.

    state = estimator.init(x0_hat)                       # x0_hat: (n,)
    state, out = estimator.step(state, Observation(t_k, y_k, u_k))
    out.x_hat                                            # (n,) the estimate of x(t_k)
    out.diagnostics                                      # a pytree of per-step scalars/arrays

``step`` consumes the measurement taken at t_k, returns the method's estimate of x(t_k) and the
state carried to t_{k+1}. ``run`` scans it over a measurement sequence (N+1 samples) and returns
x_hat (N+1, n); ``run_batched`` does the same for a batch of seeds, (S, N+1, n), by ``vmap``.
Estimators with a faster batch layout provide their own batched runner, checked against this one.

**Time axis.** ``t`` must be strictly increasing; an estimator built with a sample time
(``Estimator.dt``: the Kalman-type filters and the NLPV observer) also refuses ``t`` whose steps
differ from it (relative 1e-6): its transition is built for that step, so a non-uniform ``t``
would be silently misread. (The check runs on concrete ``t``; under ``jax.jit`` it is skipped.)

**Per-sample extras** (the Kalman-type filters, ``Estimator.accepts``): a NaN in y skips that
output's update at that sample (``mask`` in the ``Observation``: the update equals one with the
missing rows of y, h and R removed), and ``R`` (N+1, p, p), ``Q`` (N+1, n, n) give a
covariance per sample (R_k updates with y_k; Q_k the step from t_k to t_{k+1}). Without them the
step is traced exactly as before (the extra fields are None).

``ekf.KalmanFilter`` (EKF, IEKF, UKF) has the same shape with ``init``/``step`` as methods, its
parameters (Q, R, P0, the model's arrays) pytree leaves; ``run(..., outputs=(...))`` asks an
estimator for diagnostics keys (computed only when asked, for a ``KalmanFilter``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxobs._fastpath.compile_options import cpu_jit
from jaxobs._validation import JaxobsError


class Observation(NamedTuple):
    """One sample: time t (), measurement y (p,), input u (s,); optional per-sample extras
    (None when absent): mask (p,) bool (False: y's entry is missing, skip it), R (p, p) the
    measurement covariance of y_k, Q (n, n) the process covariance of the step to t_{k+1}."""

    t: Array
    y: Array
    u: Array
    mask: Array | None = None
    R: Array | None = None
    Q: Array | None = None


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
        dt: the sample time the step is built for (None: not checked against ``t``).
        accepts: the per-sample extras its step reads (of "mask", "R", "Q"; module docstring).
        compile_options: XLA options, as (name, value) pairs, that ``run`` and ``run_batched``
            compile its programs with on the CPU backend (``_fastpath.compile_options``; the
            MHE's: ``ELEMENTAL_EMITTERS``, half the compile time); () none.
    """

    init: Callable = eqx.field(static=True)
    step: Callable = eqx.field(static=True)
    n_states: int = eqx.field(static=True)
    n_outputs: int = eqx.field(static=True)
    n_inputs: int = eqx.field(static=True)
    name: str = eqx.field(static=True, default="estimator")
    dt: float | None = eqx.field(static=True, default=None)
    accepts: tuple[str, ...] = eqx.field(static=True, default=())
    compile_options: tuple[tuple[str, Any], ...] = eqx.field(static=True, default=())


#: the per-sample extras a step may read (``Observation`` fields)
EXTRAS = ("mask", "R", "Q")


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
    check_times(estimator, t)
    if u is None:
        u = jnp.zeros((n1, estimator.n_inputs))
    u = jnp.asarray(u, dtype=jnp.float64)
    if u.shape != (n1, estimator.n_inputs):
        raise JaxobsError(
            f"u: expected shape ({n1}, {estimator.n_inputs}), got {tuple(u.shape)}"
        )
    return y, u, t


def check_times(estimator: Estimator, t) -> None:
    """``t`` (N+1,) strictly increasing and, when ``estimator.dt`` is set, in steps of dt
    (relative 1e-6); skipped for a traced ``t`` (module docstring)."""
    if isinstance(t, jax.core.Tracer):
        return
    t = np.asarray(t)
    if not np.all(np.isfinite(t)):
        raise JaxobsError(f"t: expected finite sample times, got {t[~np.isfinite(t)][0]!r}")
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0))
        raise JaxobsError(f"t: expected strictly increasing sample times, got t[{k + 1}] = "
                          f"{t[k + 1]!r} after t[{k}] = {t[k]!r}")
    dt = getattr(estimator, "dt", None)
    if dt is not None and steps.size:
        bad = np.abs(steps - dt) > 1e-6 * dt
        if np.any(bad):
            k = int(np.argmax(bad))
            raise JaxobsError(
                f"t: expected samples every dt = {dt!r} (the sample time {estimator.name} is "
                f"built for; non-uniform t is not supported), got a step of {steps[k]!r} from "
                f"t[{k}] = {t[k]!r}")


def extras_for(estimator: Estimator, y, n1: int, *, R=None, Q=None):
    """The per-sample extras of a run and y with its NaNs zeroed: (y, mask or None, R or None,
    Q or None). A NaN in a concrete y gives the mask (refused by an estimator that cannot skip
    samples); R (N+1, p, p) and Q (N+1, n, n) are checked symmetric (R positive definite)."""
    accepts = getattr(estimator, "accepts", ())
    mask = None
    if not isinstance(y, jax.core.Tracer):
        missing = np.isnan(np.asarray(y))
        if missing.any():
            if "mask" not in accepts:
                idx = tuple(int(i) for i in np.argwhere(missing)[0])
                raise JaxobsError(f"y: NaN at index {idx}; {estimator.name} cannot skip missing "
                                  "samples (the Kalman-type filters can)")
            mask = jnp.asarray(~missing)
            y = jnp.where(mask, y, 0.0)
    out = [y, mask]
    for name, value, size in (("R", R, estimator.n_outputs), ("Q", Q, estimator.n_states)):
        if value is not None and name not in accepts:
            raise JaxobsError(f"{name}: {estimator.name} takes no per-sample {name}")
        out.append(None if value is None
                   else per_sample_covariances(name, value, n1, size, definite=name == "R"))
    return tuple(out)


def per_sample_covariances(name: str, value, n1: int, size: int, *, definite: bool = True):
    """``value`` (n1, size, size), one covariance per sample, as a float64 JAX array: checked
    symmetric and positive definite (``definite``; else semidefinite) where it is concrete;
    ``name`` heads the one-line error."""
    shape = tuple(np.shape(value))
    if shape != (n1, size, size):
        raise JaxobsError(f"{name}: expected shape ({n1}, {size}, {size}) (one per sample), "
                          f"got {shape}")
    if isinstance(value, jax.core.Tracer):
        return jnp.asarray(value, dtype=jnp.float64)
    m = np.asarray(value, dtype=float)
    if not np.allclose(m, np.swapaxes(m, 1, 2), rtol=1e-10, atol=1e-14):
        raise JaxobsError(f"{name}: expected symmetric matrices, got an asymmetric one")
    low = np.linalg.eigvalsh(m).min(axis=1)
    scale = np.maximum(1.0, np.abs(m).max(axis=(1, 2)))
    bad = low <= 0 if definite else low < -1e-12 * scale
    if np.any(bad):
        k = int(np.argmax(bad))
        kind = "positive definite" if definite else "positive semidefinite"
        raise JaxobsError(f"{name}: expected {kind} matrices, got {name}[{k}] with "
                          f"eigenvalue {low[k]!r}")
    return jnp.asarray(m)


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


def _scan_run(estimator: Estimator, x0_hat, y, u, t, mask=None, R=None, Q=None, keys=None):
    def body(state, obs):
        state, out = estimator.step(state, obs)
        return state, StepOutput(out.x_hat, pick(out.diagnostics, keys, estimator.name))

    _, out = jax.lax.scan(body, estimator.init(x0_hat), Observation(t, y, u, mask, R, Q))
    return EstimateResult(out.x_hat, out.diagnostics)


_run = eqx.filter_jit(_scan_run)


@functools.cache
def _jit_with_options(fun: Callable, options: tuple[tuple[str, Any], ...]) -> Callable:
    """``eqx.filter_jit(fun)`` whose programs compile with ``options`` on the CPU backend
    (``cpu_jit``): the array leaves of the arguments traced, everything else static."""
    jitted = cpu_jit(lambda dynamic, static: fun(*eqx.combine(dynamic, static)), dict(options),
                     static_argnums=1)

    def call(*args):
        return jitted(*eqx.partition(args, eqx.is_array))

    return call


def _compiled(fun: Callable, jitted: Callable, estimator) -> Callable:
    """``fun`` jitted for ``estimator``: ``jitted`` (its ``eqx.filter_jit``), or compiled with
    the estimator's ``compile_options`` where it has some."""
    options = tuple(getattr(estimator, "compile_options", ()))
    return _jit_with_options(fun, options) if options else jitted


def run(
    estimator: Estimator,
    y: Float[Array, "N1 p"],
    t: Float[Array, " N1"],
    u: Float[Array, "N1 s"] | None = None,
    x0_hat: Float[Array, " n"] | None = None,
    *,
    R=None,
    Q=None,
    outputs=None,
) -> EstimateResult:
    """Run ``estimator`` over one measurement sequence: x_hat (N+1, n). NaNs in y are skipped,
    ``R`` (N+1, p, p) / ``Q`` (N+1, n, n) are per-sample covariances (module docstring).

    ``outputs``: the diagnostics keys to return (e.g. ("P", "loglik") of a Kalman-type filter,
    ``ekf.OUTPUTS``); None: the estimator's defaults. What is not asked for is not computed."""
    estimator, keys = select_outputs(estimator, outputs)
    y, u, t = check_measurements(estimator, y, u, t, batched=False)
    x0 = check_x0(estimator, np.zeros(estimator.n_states) if x0_hat is None else x0_hat)
    y, mask, R, Q = extras_for(estimator, y, t.shape[0], R=R, Q=Q)
    return _compiled(_scan_run, _run, estimator)(estimator, x0, y, u, t, mask, R, Q, keys)


def _vmap_run(estimator: Estimator, x0_hat, y, u, t, mask=None, R=None, Q=None, keys=None):
    if mask is None:
        return jax.vmap(lambda yy: _run(estimator, x0_hat, yy, u, t, None, R, Q, keys))(y)
    return jax.vmap(lambda yy, mm: _run(estimator, x0_hat, yy, u, t, mm, R, Q, keys))(y, mask)


_run_batched = eqx.filter_jit(_vmap_run)


def run_batched(
    estimator: Estimator,
    y: Float[Array, "S N1 p"],
    t: Float[Array, " N1"],
    u: Float[Array, "N1 s"] | None = None,
    x0_hat: Float[Array, " n"] | None = None,
    *,
    R=None,
    Q=None,
    outputs=None,
) -> EstimateResult:
    """Run over a batch of seeds with ``vmap``: x_hat (S, N+1, n); one input sequence (and one
    ``R``, ``Q`` sequence, as ``run``) for all. ``outputs`` as in ``run``."""
    estimator, keys = select_outputs(estimator, outputs)
    y, u, t = check_measurements(estimator, y, u, t, batched=True)
    x0 = check_x0(estimator, np.zeros(estimator.n_states) if x0_hat is None else x0_hat)
    y, mask, R, Q = extras_for(estimator, y, t.shape[0], R=R, Q=Q)
    return _compiled(_vmap_run, _run_batched, estimator)(estimator, x0, y, u, t, mask, R, Q,
                                                         keys)
