"""Unscented Kalman filter (additive noise), with the EKF's noise configuration and step convention.

Sigma points (Van der Merwe's scaled set, 2n+1 points) with lambda = alpha^2 (n + kappa) - n:

    chi_0 = x,  chi_{+-i} = x +- sqrt(n + lambda) L[:, i]     (L L^T = P, lower Cholesky)
    Wm_0 = lambda / (n + lambda),  Wc_0 = Wm_0 + 1 - alpha^2 + beta,  W_i = 1 / (2 (n + lambda))

The configuration is the EKF's ``ekf.EKFConfig`` (``ekf.config_for(scenario)`` for a scenario):
Q the process-noise intensity (per step Q dt), R the measurement covariance per sample, P0, and
``use_input`` (False drops the model's input term, exact when the input is zero). The transition
is the EKF's Euler step F(x, u) = x + dt f(x, u). A step (the EKF's convention) takes the
prediction (x_{k|k-1}, P_{k|k-1}), updates with y_k (sigma points of the prediction through h,
+ R), reports the filtered estimate x_{k|k}, and predicts with u_k (sigma points of the filtered
estimate through F, + Q dt). h is the system's output C x unless ``measurement`` is given.

``ukf`` is the plain ``Estimator`` (one seed; ``base.run`` / ``base.run_batched``);
``ukf_seeds_last`` the fast Monte Carlo layout (seeds last, small products unrolled, fusion
staged; run with ``_batch_run.run_seeds_last``), the same numbers up to round-off. With the
linear output C x the unscented transform of h is exact, so the seeds-last update is the
(Joseph-form) Kalman update of ``ekf``; the plain update runs the sigma points through h.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._validation import JaxobsError
from jaxobs.estimators import _batch as B
from jaxobs.estimators import _entrywise as EW
from jaxobs.estimators._batch_run import SeedsLastEstimator
from jaxobs.estimators.base import Estimator, StepOutput
from jaxobs.estimators.ekf import (
    EKFBatchState,
    EKFConfig,
    EKFState,
    _batch_update,
    _diagnostics,
    _model,
    _staged_step,
    _sym,
    euler_transition,
    model_args,
)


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


def check_measurement(system, measurement: Callable | None) -> Callable | None:
    """Raise unless ``measurement`` maps (n,) to (p,); returns it (None = the output C x)."""
    if measurement is None:
        return None
    n, p = system.n_states, system.n_outputs
    try:
        shape = jax.eval_shape(measurement, jax.ShapeDtypeStruct((n,), jnp.float64)).shape
    except Exception as exc:  # noqa: BLE001 - report any failure to trace h as bad input
        raise JaxobsError(f"measurement: h(x) fails on a ({n},) state: {exc}") from None
    if tuple(shape) != (p,):
        raise JaxobsError(f"measurement: expected h(x) of shape ({p},), got {tuple(shape)}")
    return measurement


def transition(system, config: EKFConfig) -> Callable:
    """The EKF's Euler transition F(x, u) = x + dt f(x, u) (f without input if not use_input)."""
    f = _model(system, config.use_input)
    return lambda x, u: x + config.dt * f(x, u)


# ---------------------------------------------------------------------------------------------
# plain filter (one seed; batched by vmap)


def sigma_points(x, P, spread: float):
    """(2n+1, n) sigma points of N(x, P): x, x + spread L[:, i], x - spread L[:, i]."""
    d = spread * jnp.linalg.cholesky(P).T  # row i is spread * L[:, i]
    return jnp.concatenate([x[None], x + d, x - d], axis=0)


def unscented_transform(fun: Callable, x, P, w: SigmaWeights):
    """Mean (m,), covariance (m, m) of fun over the sigma points of N(x, P), cross-cov (n, m)."""
    chi = sigma_points(x, P, w.spread)
    Y = jax.vmap(fun)(chi)
    mean = jnp.asarray(w.wm) @ Y
    dY = Y - mean
    wdY = jnp.asarray(w.wc)[:, None] * dY
    return mean, _sym(dY.T @ wdY), (chi - x).T @ wdY


def ukf_update(x, P, y, h: Callable, R, w: SigmaWeights):
    """Measurement update: filtered x (n,), P (n, n), innovation (p,), NIS ()."""
    y_hat, S, Pxy = unscented_transform(h, x, P, w)
    S = S + R
    r = y - y_hat
    sol = jnp.linalg.solve(S, jnp.concatenate([Pxy.T, r[:, None]], axis=1))  # S^-1 [Pxy^T r]
    K = sol[:, :-1].T
    return x + K @ r, _sym(P - K @ Pxy.T), r, r @ sol[:, -1]


def ukf_predict(x, P, u, F: Callable, Qd, w: SigmaWeights):
    """Time update through F(x, u): predicted x (n,), P (n, n) (+ Qd, the per-step Q)."""
    x_p, P_p, _ = unscented_transform(lambda z: F(z, u), x, P, w)
    return x_p, P_p + Qd


def ukf(system, config: EKFConfig, params: UKFParams = UKFParams(), *,
        measurement: Callable | None = None) -> Estimator:
    """The UKF as a plain ``Estimator``: state ``ekf.EKFState``; diagnostics innovation (p,),
    NIS () as the EKF's."""
    w = sigma_weights(system.n_states, params)
    h = check_measurement(system, measurement) or system.output
    F = transition(system, config)
    R, Qd = jnp.asarray(config.R), jnp.asarray(config.Q) * config.dt

    def init(x0):
        return EKFState(x0, jnp.asarray(config.P0))

    def step(state, obs):
        x, P, r, nis = ukf_update(state.x, state.P, obs.y, h, R, w)
        x_p, P_p = ukf_predict(x, P, obs.u, F, Qd, w)
        return EKFState(x_p, P_p), StepOutput(x, _diagnostics(r, nis))

    return Estimator(init, step, system.n_states, system.n_outputs, system.n_inputs, "ukf")


# ---------------------------------------------------------------------------------------------
# fast Monte Carlo layout: seeds last (jaxobs.estimators._batch)


def _sigma_entries(xv: B.Vec, P: B.Mat, spread: float):
    """The 2n+1 sigma points (vectors of (S,) entries) and their offsets from x."""
    L = B.cholesky(P)
    n = len(xv)
    offsets = [tuple(B.mul(spread, L[r][i]) for r in range(n)) for i in range(n)]
    offsets = [B.const_vec(np.zeros(n))] + offsets + [B.vscale(-1.0, d) for d in offsets]
    return [B.vadd(xv, d) for d in offsets], offsets


def _through(fun: Callable, points, *args):
    """fun (per-seed (n,) -> (m,)) at each sigma point, seeds last: K vectors of (S,) entries.

    Each point is evaluated entry by entry (``_entrywise``: every per-seed intermediate array
    is held as its entries, constants folded; what it does not cover runs under ``vmap`` over
    the seeds, equation by equation). Points that share a coordinate share its entry, and
    ``_batch.staged`` computes what depends only on shared coordinates once (the Cholesky
    factor is lower triangular, so the two points along its column i keep coordinates 0..i-1
    of x) and stacks the transcendentals of all points into one operation per kind.
    """
    n = len(points[0])
    ew = EW.seeds_last(fun, jnp.zeros(n), *args)
    n_seeds = _seeds_shape(points[0])[0]
    shared = [EW.shared_entries(a, n_seeds) for a in args]
    return [tuple(ew(EW.entries_of(list(v)), *shared)) for v in points]


def _seeds_shape(v: B.Vec) -> tuple:
    return next(e.shape for e in v if not B.is_const(e))


def _weighted_sum(weights, terms):
    """sum_k weights[k] terms[k], one multiply per distinct weight (the 2n points share one)."""
    groups: dict = {}
    for wk, t in zip(weights, terms, strict=True):
        groups.setdefault(wk, []).append(t)
    return B.sum_entries([B.mul(wk, B.sum_entries(ts)) for wk, ts in groups.items()])


def _moments(values, w: SigmaWeights, offsets=None):
    """Weighted mean, covariance (upper triangle, mirrored) and cross-covariance with offsets."""
    m = len(values[0])
    values = B.barrier(values)  # each feeds the mean and every covariance entry
    mean = tuple(_weighted_sum(w.wm, [v[r] for v in values]) for r in range(m))
    d = B.barrier([B.vsub(v, mean) for v in values])

    def wsum(xs, a, ys, b):  # sum_k wc_k xs[k][a] ys[k][b]
        return _weighted_sum(w.wc, [B.mul(x[a], y[b]) for x, y in zip(xs, ys, strict=True)])

    cov = [[None] * m for _ in range(m)]
    for i in range(m):
        for j in range(i, m):
            cov[i][j] = cov[j][i] = wsum(d, i, d, j)
    cov = tuple(tuple(r) for r in cov)
    if offsets is None:
        return mean, cov, None
    cross = tuple(tuple(wsum(offsets, a, d, b) for b in range(m)) for a in range(len(offsets[0])))
    return mean, cov, cross


def ukf_seeds_last(system, config: EKFConfig, params: UKFParams = UKFParams(), *,
                   measurement: Callable | None = None) -> SeedsLastEstimator:
    """``ukf`` in the seeds-last layout (run with ``_batch_run.run_seeds_last``)."""
    w = sigma_weights(system.n_states, params)
    h = check_measurement(system, measurement)
    f = _model(system, config.use_input)
    Cm, Rm = B.const(np.asarray(system.C)), B.const(config.R)
    Qm = B.const(np.asarray(config.Q) * config.dt)

    F = euler_transition(f, config.dt)
    n = system.n_states
    notes = through_note("transition", F, n, *model_args(system, config))
    if h is not None:
        notes += through_note("measurement", h, n)

    def update(xv, P, Y):
        if h is None:  # linear output: the unscented transform of C x is exact
            return _batch_update(xv, P, Y, Cm, Rm)
        pts, offsets = _sigma_entries(xv, P, w.spread)
        y_hat, S, Pxy = _moments(_through(h, pts), w, offsets)
        S = B.madd(S, Rm)
        Sinv = B.inverse(S) if len(S) <= 3 else B.solve_spd(S, B.eye(len(S)))
        r = B.vsub(Y, y_hat)
        K, r, Sinv = B.barrier((B.matmul(Pxy, Sinv), r, Sinv))
        P = B.msub(P, B.matmul_t_sym(K, Pxy))
        return B.vadd(xv, B.matvec(K, r)), P, r, B.dot(r, B.matvec(Sinv, r))

    def predict(xv, P, u):
        pts, _ = _sigma_entries(xv, P, w.spread)
        args = (u,) if (config.use_input and system.n_inputs and u is not None) else ()
        xn, Pn, _ = _moments(_through(F, pts, *args), w)
        return xn, B.madd(Pn, Qm)

    return seeds_last_filter(system, config, update, predict, "ukf", notes=notes)


def through_note(label: str, fun: Callable, n: int, *example_args) -> tuple[str, ...]:
    """() where ``_through`` evaluates fun at the sigma points entry by entry, else a one-line
    note of its fallback (``vmap`` over the seeds)."""
    why = EW.uncovered(fun, jnp.zeros(n), *example_args)
    return () if why is None else (f"{label}: {why}",)


def seeds_last_filter(system, config: EKFConfig, update: Callable, predict: Callable,
                      name: str, diagnostics: Callable = _diagnostics,
                      notes: tuple[str, ...] = ()) -> SeedsLastEstimator:
    """A seeds-last filter from its update and predict on ``_batch`` entries (the shell of
    ``ekf._seeds_last``, whose update is fixed to the EKF's).

    update(x (n entries), P (n x n), y (p entries)) -> (x_f, P_f, innovation, NIS, *extra);
    predict(x_f, P_f, u (s,) or None) -> (x, P) for the next sample; diagnostics(innovation,
    NIS, *extra) -> the per-step dict. The state is ``ekf.EKFBatchState``; the step is staged
    (``ekf._staged_step``) with a barrier between update and predict.
    """
    P0 = np.asarray(config.P0)

    def raw_step(x, Pc, y, u):
        xv, P, r, nis, *extra = update(B.vec(x), B.sym_unpack_rows(Pc), B.vec(y))
        xv, P = B.barrier((xv, P))
        xn, Pn = predict(xv, P, u)
        return (B.vec_to_array(xn), B.sym_pack_rows(Pn), B.vec_to_array(xv),
                B.vec_to_array(r), B.vec_to_array((nis,))[0], *extra)

    cache: dict = {}

    def init(x0, n_seeds):
        return EKFBatchState(jnp.broadcast_to(x0[:, None], (x0.shape[0], n_seeds)),
                             B.sym_pack_rows_numpy(P0, n_seeds))

    def step(state, obs):
        xn, Pn, xf, *diag = _staged_step(raw_step, cache, state.x, state.P, obs.y, obs.u)
        return EKFBatchState(xn, Pn), StepOutput(xf, diagnostics(*diag))

    return SeedsLastEstimator(init, step, system.n_states, system.n_outputs, system.n_inputs,
                              name, notes)
