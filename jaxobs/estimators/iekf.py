"""Iterated extended Kalman filter: the EKF with a fixed number of Gauss-Newton steps in the update.

The update minimises |y - h(x)|^2_{R^-1} + |x - x_pred|^2_{P^-1} by Gauss-Newton from
x_0 = x_pred (Bell & Cathey 1993): with H_i = dh/dx(x_i) (``jax.jacfwd``),

    x_{i+1} = x_pred + K_i (y - h(x_i) - H_i (x_pred - x_i)),   K_i = P H_i^T (H_i P H_i^T + R)^-1

for i = 0 .. iterations-1. Each step is the EKF's (Joseph-form) Kalman update ``ekf._update`` of
the prediction with the linearised measurement y_i = y - h(x_i) + H_i x_i and matrix H_i, and the
covariance is the last one's. One iteration is the EKF's update. Everything else is the EKF's
(``ekf.EKFConfig``, the Euler transition, update then predict, the filtered estimate reported,
P = A P A^T + Q dt with A = jacfwd of the transition).

With the linear output y = C x (the default h, ``measurement=None``) the linearised measurement
is y itself at every iterate, so every iteration count gives the EKF; the iterations change the
estimate for a nonlinear ``measurement`` h.

``iekf`` is the plain ``Estimator``; ``iekf_seeds_last`` the fast Monte Carlo layout (seeds
last, run with ``_batch_run.run_seeds_last``), the same numbers up to round-off.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._validation import JaxobsError
from jaxobs.estimators import _batch as B
from jaxobs.estimators._batch_run import SeedsLastEstimator
from jaxobs.estimators.base import Estimator, StepOutput
from jaxobs.estimators.ekf import (
    EKFConfig,
    EKFState,
    _batch_update,
    _model,
    _sym,
    _update,
    euler_predict,
    euler_transition,
    jacobian_note,
    model_args,
    model_jacobian,
)
from jaxobs.estimators.ekf import _diagnostics as _ekf_diagnostics
from jaxobs.estimators.ukf import check_measurement, seeds_last_filter, transition


def check_iterations(iterations) -> int:
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) \
            or iterations < 1:
        raise JaxobsError(f"iterations: expected an integer >= 1, got {iterations!r}")
    return int(iterations)


def _diagnostics(r, nis, gn_step):
    """The EKF's innovation (p,) and NIS () at the prediction, and max |x_N - x_{N-1}| ()."""
    return {**_ekf_diagnostics(r, nis), "gn_step": gn_step}


def iekf_update(x, P, y, h: Callable | None, C, R, iterations: int):
    """Iterated update: filtered x (n,), P (n, n), innovation (p,), NIS (), last step size ().

    h None: the linear output C x (each iteration is the EKF's update of the prediction).
    """
    x_i = x
    for i in range(iterations):
        if h is None:
            H, y_i = C, y
        else:
            hx, H = h(x_i), jax.jacfwd(h)(x_i)
            y_i = y - hx + H @ x_i
        x_next, P_i, r_i, nis_i = _update(x, P, y_i, H, R)
        if i == 0:
            r, nis = r_i, nis_i
        step = jnp.max(jnp.abs(x_next - x_i))
        x_i = x_next
    return x_i, P_i, r, nis, step


def iekf(system, config: EKFConfig, iterations: int = 2, *,
         measurement: Callable | None = None) -> Estimator:
    """The iterated EKF as a plain ``Estimator``: state ``ekf.EKFState``; diagnostics
    innovation (p,), NIS () (at the prediction, as the EKF's) and gn_step ()."""
    iterations = check_iterations(iterations)
    h = check_measurement(system, measurement)
    F = transition(system, config)
    C, R = jnp.asarray(system.C), jnp.asarray(config.R)
    Qd = jnp.asarray(config.Q) * config.dt

    def init(x0):
        return EKFState(x0, jnp.asarray(config.P0))

    def step(state, obs):
        x, P, r, nis, gn = iekf_update(state.x, state.P, obs.y, h, C, R, iterations)
        A = jax.jacfwd(F)(x, obs.u)
        return (EKFState(F(x, obs.u), _sym(A @ P @ A.T + Qd)),
                StepOutput(x, _diagnostics(r, nis, gn)))

    return Estimator(init, step, system.n_states, system.n_outputs, system.n_inputs, "iekf")


# ---------------------------------------------------------------------------------------------
# fast Monte Carlo layout: seeds last (jaxobs.estimators._batch)


def iekf_seeds_last(system, config: EKFConfig, iterations: int = 2, *,
                    measurement: Callable | None = None) -> SeedsLastEstimator:
    """``iekf`` in the seeds-last layout (run with ``_batch_run.run_seeds_last``)."""
    iterations = check_iterations(iterations)
    h = check_measurement(system, measurement)
    n = system.n_states
    Cm, Rm = B.const(np.asarray(system.C)), B.const(config.R)
    h_jac = None if h is None else model_jacobian(h, n, ())
    f = _model(system, config.use_input)
    predict = euler_predict(system, config, f)
    notes = jacobian_note("transition", euler_transition(f, config.dt), n,
                          *model_args(system, config))
    if h is not None:
        notes += jacobian_note("measurement", h, n)

    def linearise(x_i: B.Vec, Y: B.Vec):
        """(H_i, y_i): the measurement matrix and the linearised measurement at x_i."""
        if h_jac is None:
            return Cm, Y
        hx, H = h_jac(x_i)
        H = B.barrier(H)
        return H, B.vadd(B.vsub(Y, hx), B.matvec(H, x_i))

    def update(xv, P, Y):
        x_i = xv
        for i in range(iterations):
            H, y_i = linearise(x_i, Y)
            x_next, P_i, r_i, nis_i = _batch_update(xv, P, y_i, H, Rm)
            if i == 0:
                r, nis = r_i, nis_i
            gn = jnp.max(jnp.abs(B.vec_to_array(B.vsub(x_next, x_i))), axis=0)
            x_i = x_next
        return x_i, P_i, r, nis, gn

    return seeds_last_filter(system, config, update, predict, "iekf", _diagnostics, notes)
