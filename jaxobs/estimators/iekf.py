"""Iterated extended Kalman filter: the EKF with a fixed number of Gauss-Newton steps in the update.

The update minimises |y - h(x)|^2_{R^-1} + |x - x_pred|^2_{P^-1} by Gauss-Newton from
x_0 = x_pred (Bell & Cathey 1993): with H_i = dh/dx(x_i) (``jax.jacfwd``),

    x_{i+1} = x_pred + K_i (y - h(x_i) - H_i (x_pred - x_i)),   K_i = P H_i^T (H_i P H_i^T + R)^-1

for i = 0 .. iterations-1. Each step is the (Joseph-form) Kalman update ``linalg.joseph_update`` of
the prediction with the linearised measurement y_i = y - h(x_i) + H_i x_i and matrix H_i, and the
covariance is the last one's. One iteration is the EKF's update. Everything else is the EKF's
(``ekf.EKFConfig``, the Euler transition, update then predict, the filtered estimate reported,
P = A P A^T + Q dt with A = jacfwd of the transition).

With the linear output y = C x (the default h, ``measurement=None``) the linearised measurement
is y itself at every iterate, so every iteration count gives the EKF; the iterations change the
estimate for a nonlinear ``measurement`` h.

``iekf`` is the plain ``Estimator``; ``iekf_seeds_last`` its seeds-last layout for Monte Carlo,
derived from the same step (``_batching.run.seeds_last_of``).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._validation import JaxobsError
from jaxobs.estimators._batching.run import SeedsLastEstimator, seeds_last_of
from jaxobs.estimators.base import Estimator
from jaxobs.estimators.ekf import EKFConfig, euler_predict, kalman_filter
from jaxobs.estimators.ekf import _diagnostics as _ekf_diagnostics
from jaxobs.estimators.integrate import check_positive_int
from jaxobs.estimators.linalg import joseph_update, stage
from jaxobs.estimators.ukf import check_measurement


def check_iterations(iterations) -> int:
    """The number of Gauss-Newton iterations, an integer >= 1 (``JaxobsError`` otherwise)."""
    if not isinstance(iterations, (int, np.integer)):
        raise JaxobsError(f"iterations: expected a positive integer, got {iterations!r}")
    return check_positive_int("iterations", iterations)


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
            hx, H = h(x_i), stage(jax.jacfwd(h)(x_i))
            y_i = y - hx + H @ x_i
        x_next, P_i, r_i, nis_i = joseph_update(x, P, y_i, H, R)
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
    C, R = jnp.asarray(system.C), jnp.asarray(config.R)

    def update(x, P, y):
        return iekf_update(x, P, y, h, C, R, iterations)

    return kalman_filter(system, config, update, euler_predict(system, config), "iekf",
                         _diagnostics)


def iekf_seeds_last(system, config: EKFConfig, iterations: int = 2, *,
                    measurement: Callable | None = None) -> SeedsLastEstimator:
    """``iekf`` in the seeds-last layout (run with ``_batching.run.run_seeds_last``), derived from
    its per-seed step (``_batching.run.seeds_last_of``)."""
    return seeds_last_of(iekf(system, config, iterations, measurement=measurement))
