"""Online estimation in JAX: each estimator an init + step + one ``lax.scan``, batched over seeds.

``base`` holds the shared shape (``Estimator``, ``run``, ``run_batched``); ``_batching`` the
seeds-last fast Monte Carlo path (``SeedsLastEstimator``, ``seeds_last_of``, ``run_seeds_last``),
derived from each filter's per-seed step; ``linalg`` and ``integrate`` the building blocks.
The Kalman-Bucy EKF is ``jaxobs.estimators.ekf.ekf`` (not re-exported here: the name is its
module's); every Kalman-type filter is a ``KalmanFilter`` (its Q, R, P0 and model arrays pytree
leaves), whose runs report ``OUTPUTS`` on request and whose ``log_likelihood`` is differentiable.
"""

from jaxobs.estimators._batching.run import SeedsLastEstimator, run_seeds_last, seeds_last_of
from jaxobs.estimators.base import (
    EstimateResult,
    Estimator,
    Observation,
    StepOutput,
    run,
    run_batched,
)
from jaxobs.estimators.ekf import (
    OUTPUTS,
    EKFConfig,
    KalmanFilter,
    config_for,
    ekf_cd,
    ekf_cd_seeds_last,
    ekf_config,
    ekf_seeds_last,
    log_likelihood,
    noise_statistics,
)
from jaxobs.estimators.nlpv import (
    NLPVConfig,
    check_design,
    nlpv_config,
    nlpv_observer,
    nlpv_observer_seeds_last,
    paper_gains_design,
)

__all__ = [
    "OUTPUTS",
    "EKFConfig",
    "EstimateResult",
    "Estimator",
    "KalmanFilter",
    "NLPVConfig",
    "Observation",
    "SeedsLastEstimator",
    "StepOutput",
    "check_design",
    "config_for",
    "ekf_cd",
    "ekf_cd_seeds_last",
    "ekf_config",
    "ekf_seeds_last",
    "log_likelihood",
    "nlpv_config",
    "nlpv_observer",
    "nlpv_observer_seeds_last",
    "noise_statistics",
    "paper_gains_design",
    "run",
    "run_batched",
    "run_seeds_last",
    "seeds_last_of",
]
