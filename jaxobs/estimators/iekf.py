"""Iterated extended Kalman filter: the EKF with a fixed number of Gauss-Newton steps in the update.

The update minimises |y - h(x, u)|^2_{R^-1} + |x - x_pred|^2_{P^-1} by Gauss-Newton from
x_0 = x_pred (Bell & Cathey 1993): with H_i = dh/dx(x_i) (``jax.jacfwd``),

    x_{i+1} = x_pred + K_i (y - h(x_i) - H_i (x_pred - x_i)),   K_i = P H_i^T (H_i P H_i^T + R)^-1

for i = 0 .. iterations-1 (``updates.extended_update``). One iteration is the EKF's update.
Everything else is the EKF's (``ekf.EKFConfig``, the transition ``ekf.transition_of``, update
then predict, the filtered estimate reported, P = A P A^T + Q_d with A = jacfwd of the
transition).

With a linear output y = C x the linearised measurement is y itself at every iterate, so every
iteration count gives the EKF; the iterations change the estimate for a measurement function h
(the model's, or ``measurement=h(x)`` overriding it).

``iekf`` is the plain ``Estimator``; ``iekf_seeds_last`` its seeds-last layout for Monte Carlo,
derived from the same step (``_batching.run.seeds_last_of``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from jaxobs._validation import JaxobsError
from jaxobs.estimators._batching.run import SeedsLastEstimator, seeds_last_of
from jaxobs.estimators.ekf import EKFConfig, KalmanFilter, discrete_predict, kalman_filter
from jaxobs.estimators.integrate import check_positive_int
from jaxobs.estimators.updates import measurement_update


def check_iterations(iterations) -> int:
    """The number of Gauss-Newton iterations, an integer >= 1 (``JaxobsError`` otherwise)."""
    if not isinstance(iterations, (int, np.integer)):
        raise JaxobsError(f"iterations: expected a positive integer, got {iterations!r}")
    return check_positive_int("iterations", iterations)


def iekf_parts(system, config: EKFConfig, iterations: int, measurement: Callable | None):
    """The IEKF's (update, predict): ``measurement_update`` with ``iterations`` Gauss-Newton
    steps, the EKF's ``discrete_predict``."""
    return (measurement_update(system, config.R, iterations, measurement=measurement,
                               use_input=config.use_input),
            discrete_predict(system, config))


def iekf(system, config: EKFConfig, iterations: int = 2, *,
         measurement: Callable | None = None, outputs=None) -> KalmanFilter:
    """The iterated EKF as an ``ekf.KalmanFilter``: state ``ekf.EKFState``; diagnostics
    ``outputs`` (``ekf.OUTPUTS`` and "gn_step", max |x_N - x_{N-1}| (); default innovation
    (p,), NIS () (at the prediction, as the EKF's) and gn_step)."""
    iterations = check_iterations(iterations)
    measurement_update(system, config.R, iterations, measurement=measurement)  # checks h
    return kalman_filter(system, config, iekf_parts, "iekf", (iterations, measurement),
                         extras=("gn_step",), outputs=outputs)


def iekf_seeds_last(system, config: EKFConfig, iterations: int = 2, *,
                    measurement: Callable | None = None, outputs=None) -> SeedsLastEstimator:
    """``iekf`` in the seeds-last layout (run with ``_batching.run.run_seeds_last``), derived from
    its per-seed step (``_batching.run.seeds_last_of``)."""
    return seeds_last_of(iekf(system, config, iterations, measurement=measurement,
                              outputs=outputs))
