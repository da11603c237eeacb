"""Extended Kalman filters: the continuous-time (Kalman-Bucy) EKF and a continuous-discrete EKF.

Both filter x' = f(x, u) + w, y_k = h(x_k, u_k) + v_k (any model of the ``systems.model``
protocol: a linear output C x updates in Joseph form, a measurement function by the extended
update, ``updates.measurement_update``) with Jacobians from ``jax.jacfwd``. ``ekf`` also takes a
discrete-time model x_{k+1} = F(x_k, u_k) (its Q then the per-step covariance); ``ekf_cd``
needs a continuous one.

**Noise statistics** (``EKFConfig``): ``Q`` is the process-noise *intensity* (covariance per unit
time) and ``R`` the measurement covariance *per sample*. How they map between conventions
(``noise_statistics`` does this for a ``Scenario``, w ~ N(0, Sigma) of dimension q):

- paper convention, x_{k+1} = x_k + dt (f + E w_k), y_k = C x_k + D w_k: the per-step process
  covariance is Q_d = dt^2 E Sigma E^T, i.e. Q = Q_d / dt = dt E Sigma E^T, and R = D Sigma D^T.
  The paper's scenario (Sigma = 0.1 I, E = [I 0], D = [0 I]): Q_d = 0.1 dt^2 I4, Q = 0.1 dt I4,
  R = 0.1 I2;
- sde convention, dx = f dt + E dW, E[dW dW^T] = Sigma dt: Q = E Sigma E^T, Q_d ~ Q dt,
  R = D Sigma D^T;
- a continuous measurement intensity R_c (Kalman-Bucy) belongs to samples of covariance
  R = R_c / dt: the filter here takes the per-sample R.
With one shared noise (E = 1_4, D = 1_2) the process and measurement noises are correlated; the
filters ignore that cross covariance.

**Kalman-Bucy form** (``ekf``): the filter ODE with the measurement held over a sample interval,

    x^' = f(x^, u) + K (y_k - C x^),  K = P C^T R_c^-1,
    P'  = F P + P F^T + Q - P C^T R_c^-1 C P,   R_c = R dt,

is stepped by splitting it into its measurement part and its prediction part. Forward Euler of
the whole ODE is unstable here: dt K C = P C^T R^-1 C is about 10 I at P0 = I. The measurement
part (x^' = K (y_k - C x^), P' = -P C^T R_c^-1 C P) has an exact flow over dt: with Z = P^-1,
Z' = C^T R_c^-1 C and (Z x^)' = C^T R_c^-1 y_k, so after dt P+ = (P^-1 + C^T R^-1 C)^-1 and
x+ = P+ (P^-1 x^ + C^T R^-1 y_k): exactly the discrete Kalman update with R, computed here in
Joseph form, stable for any gain. The prediction part (x' = f, P' = F P + P F^T + Q) is taken as
one step of the Euler transition, x+ = x + dt f(x, u), P+ = A P A^T + Q dt with A = I + dt F =
``jacfwd`` of the transition (the Euler step of P' plus dt^2 F P F^T, which keeps P positive
definite). This is the EKF of the peers (update then predict, Euler transition, filtered estimate).

**Continuous-discrete form** (``ekf_cd``): the same Joseph update at each sample, and between
samples the moment ODEs x' = f(x, u), P' = F P + P F^T + Q integrated by the tableau of a diffrax
fixed-step solver (``EKFConfig.solver``, ``substeps`` steps per sample interval;
``integrate.propagate``: diffrax's arithmetic up to the order of the additions).

**Parameters and outputs.** Each form (and the IEKF, the UKF) is a ``KalmanFilter``: data whose
Q, R, P0 and the model's arrays are pytree leaves, so a filter with new values of the same
shapes reuses the compiled run, and ``jax.grad`` / ``jax.vmap`` reach them (``log_likelihood``,
``KalmanFilter.with_config``). A run reports the diagnostics asked for (``OUTPUTS``: filtered
and predicted covariances, innovations and their covariances, NIS, the log-likelihood
increments; ``run(est, y, t, outputs=("P", "loglik"))``), and computes nothing else.

Each form is one per-seed estimator (``base.run`` / ``base.run_batched``); its seeds-last
layout (``ekf_seeds_last``, ``ekf_cd_seeds_last``; run with ``run_seeds_last``), the fast Monte
Carlo path, is derived from that step (``_batching.run.seeds_last_of``): the same numbers to
round-off.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._validation import JaxobsError, check_choice, check_pd, check_positive
from jaxobs.estimators._batching.run import SeedsLastEstimator, seeds_last_of
from jaxobs.estimators.base import StepOutput, run, run_batched
from jaxobs.estimators.integrate import (
    SCHEMES,
    check_positive_int,
    propagate,
    tableau_for,
    transition,
)
from jaxobs.estimators.linalg import gaussian_log_density, stage, symmetric
from jaxobs.estimators.updates import measurement_update
from jaxobs.systems.model import dynamics_of, is_discrete


class EKFConfig(NamedTuple):
    """Filter settings.

    Attributes:
        dt: sample time.
        Q: (n, n) process-noise intensity (per unit time; per step Q dt), symmetric PSD.
        R: (p, p) measurement covariance per sample, symmetric PD.
        P0: (n, n) initial covariance, symmetric PD.
        solver: the scheme of the continuous-discrete form's moment ODEs (``SCHEMES``).
        substeps: integration steps per sample interval (both the moment ODEs and ``scheme``).
        use_input: False drops the model's input term (exact when the input is zero).
        scheme: the scheme of the sample-to-sample transition x_{k+1} = F(x_k, u_k) that the
            EKF, IEKF and UKF propagate a continuous-time model with ("euler", "rk4" or a
            diffrax solver's name, ``SCHEMES``); unused for a discrete-time model.

    For a discrete-time model Q is the per-step covariance of the process noise (the
    transition is the model's map), for a continuous one an intensity (per step Q dt).
    """

    dt: float
    Q: np.ndarray
    R: np.ndarray
    P0: np.ndarray
    solver: str = "tsit5"
    substeps: int = 1
    use_input: bool = True
    scheme: str = "euler"


def ekf_config(system, dt: float, Q, R, P0=None, *, solver: str = "tsit5", substeps: int = 1,
               use_input: bool = True, scheme: str = "euler") -> EKFConfig:
    """A checked ``EKFConfig`` for ``system``: Q (n, n) PSD, R (p, p) PD, P0 (n, n) PD (default I).

    Q and R may be given as scalars (times the identity).
    """
    n, p = system.n_states, system.n_outputs
    check_positive("dt", dt)
    check_choice("solver", solver, SCHEMES)
    check_choice("scheme", scheme, SCHEMES)
    substeps = check_positive_int("substeps", substeps)

    def mat(name, value, size, semidefinite):
        m = np.asarray(value, dtype=float)
        if m.ndim == 0:
            m = float(m) * np.eye(size)
        if m.shape != (size, size):
            raise JaxobsError(f"{name}: expected shape ({size}, {size}), got {m.shape}")
        if not semidefinite:
            return check_pd(name, m)
        # PSD up to round-off (a rank-deficient Q such as dt E Sigma E^T with one shared noise
        # has eigenvalues of -1e-22 in floating point)
        check_pd(name, m + 1e-12 * max(1.0, float(np.max(np.abs(m)))) * np.eye(size),
                 semidefinite=True)
        return 0.5 * (m + m.T)

    return EKFConfig(
        float(dt), mat("Q", Q, n, True), mat("R", R, p, False),
        mat("P0", np.eye(n) if P0 is None else P0, n, False), solver, int(substeps),
        bool(use_input), scheme,
    )


def noise_statistics(scenario) -> tuple[np.ndarray, np.ndarray]:
    """(Q intensity (n, n), R per sample (p, p)) consistent with how ``scenario`` draws noise.

    See the module docstring; a noise-free scenario has no statistics to match (give Q, R).
    For a discrete-time model Q is the per-step covariance E Sigma E^T (``EKFConfig``).
    """
    sys = scenario.system
    E, D = np.asarray(sys.E), np.asarray(sys.D)
    sigma = np.asarray(scenario.noise_cov)
    if scenario.noise == "paper" and is_discrete(sys):  # x_{k+1} = F + E w_k: Q per step
        Q = E @ sigma @ E.T
    elif scenario.noise == "paper":
        Q = scenario.dt * E @ sigma @ E.T
    elif scenario.noise == "sde":
        Q = E @ sigma @ E.T
    else:
        raise JaxobsError(f"scenario.noise: {scenario.noise!r} scenario has no noise statistics "
                          "to match; give Q and R to ekf_config")
    return Q, D @ sigma @ D.T


def config_for(scenario, *, P0=None, solver: str = "tsit5", substeps: int | None = None,
               use_input: bool | None = None, scheme: str | None = None) -> EKFConfig:
    """``ekf_config`` with Q, R from ``noise_statistics(scenario)``, dt from the scenario,
    ``use_input`` = whether the scenario's input is nonzero somewhere on the grid, and the
    scenario's ``scheme`` and ``substeps`` (those of its truth) unless given."""
    Q, R = noise_statistics(scenario)
    scheme = getattr(scenario, "scheme", "euler") if scheme is None else scheme
    substeps = getattr(scenario, "substeps", 1) if substeps is None else substeps
    if use_input is None:
        use_input = bool(np.any(np.asarray(scenario.inputs()) != 0))
    return ekf_config(scenario.system, scenario.dt, Q, R, P0, solver=solver, substeps=substeps,
                      use_input=use_input, scheme=scheme)


class EKFState(NamedTuple):
    """Predicted mean x (n,) and covariance P (n, n) for the next sample."""

    x: jax.Array
    P: jax.Array


def transition_of(system, config: EKFConfig) -> Callable:
    """F(x, u): the state after one sample interval. A discrete-time model's own map; a
    continuous one propagated by ``config.scheme`` with ``config.substeps`` steps (Euler by
    default: x + dt f(x, u)). Without input (``use_input`` False, u None) f is taken at u = 0."""
    f = dynamics_of(system, config.use_input)
    if is_discrete(system):
        return f
    return transition(f, config.dt, tableau_for(config.scheme, "scheme"), config.substeps)


def process_covariance(system, config: EKFConfig, Q=None):
    """The per-step process covariance the prediction adds: Q dt (continuous), Q (discrete);
    ``Q`` (n, n) a sample's own in place of ``config.Q``."""
    Q = jnp.asarray(config.Q if Q is None else Q)
    return Q if is_discrete(system) else Q * config.dt


OUTPUTS = ("innovation", "nis", "S", "loglik", "P", "x_pred", "P_pred")
"""The per-step outputs every Kalman-type filter can report (``KalmanFilter.outputs``):
innovation r_k (p,) = y_k - h(x_{k|k-1}), NIS r_k^T S_k^-1 r_k (), innovation covariance S_k
(p, p), loglik log N(r_k; 0, S_k) () (its sum over k is the log-likelihood), the filtered
covariance P = P_{k|k} (n, n), and the prediction x_pred = x_{k|k-1} (n,), P_pred = P_{k|k-1}
(n, n) (k = 0: x0_hat, P0). The filtered mean x_{k|k} is the run's x_hat."""

DEFAULT_OUTPUTS = ("innovation", "nis")


class KalmanFilter(eqx.Module):
    """A Kalman-type filter (EKF both forms, IEKF, UKF) as data: an estimator of the
    ``base.Estimator`` shape (``init(x0_hat)``, ``step(state, obs)``, n_states, n_outputs,
    n_inputs, name) whose parameters are pytree leaves.

    Attributes:
        model: the model (a pytree: its arrays, e.g. C, E, D, are leaves).
        config: ``EKFConfig``; Q, R, P0 are array leaves (dt, solver, ... static), so a new
            Q/R/P0 of the same shapes reuses the compiled run, and ``jax.grad``/``jax.vmap``
            reach them.
        parts: a module-level function ``(model, config, *options) -> (update, predict)``:
            ``update(x, P, y, u) -> (x+, P+, r, NIS, S, *extra)``, ``predict(x, P, u) ->
            (x, P)``; built inside the trace from the leaves.
        options: static options of ``parts`` (iterations, sigma-point parameters, h(x)).
        name: a label; outputs: the diagnostics keys a step reports (``OUTPUTS`` and
            ``extras``; default innovation, NIS), nothing else is computed;
        extras: names of the update's extra outputs (the IEKF's "gn_step").

    Step k: update with y_k, report x_{k|k}, predict to t_{k+1}; state ``EKFState``.
    """

    model: Any
    config: EKFConfig
    parts: Callable = eqx.field(static=True)
    options: tuple = eqx.field(static=True, default=())
    name: str = eqx.field(static=True, default="ekf")
    outputs: tuple[str, ...] = eqx.field(static=True, default=DEFAULT_OUTPUTS)
    extras: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def n_states(self) -> int:
        return self.model.n_states

    @property
    def n_outputs(self) -> int:
        return self.model.n_outputs

    @property
    def n_inputs(self) -> int:
        return self.model.n_inputs

    @property
    def dt(self) -> float:
        """The sample time the step is built for (``base.Estimator.dt``)."""
        return self.config.dt

    @property
    def accepts(self) -> tuple[str, ...]:
        """The per-sample extras the step reads (``base.Estimator.accepts``)."""
        return ("mask", "R", "Q")

    def init(self, x0):
        return EKFState(x0, jnp.asarray(self.config.P0))

    def step(self, state, obs):
        """Update with y_k (the per-sample R_k, mask_k of ``obs`` when not None), report
        x_{k|k}, predict with Q_k. A masked output's innovation is 0, its block of S the
        identity, and loglik the density of the present outputs only."""
        update, predict = self.parts(self.model, self.config, *self.options)
        x, P, r, nis, S, *extra = update(state.x, state.P, obs.y, obs.u, obs.R, obs.mask)
        x, P, r, nis, *extra = stage((x, P, r, nis, *extra))
        found = {"innovation": r, "nis": nis, "S": S, "P": P, "x_pred": state.x,
                 "P_pred": state.P, **dict(zip(self.extras, extra, strict=False))}
        diagnostics = {k: gaussian_log_density(nis, S, obs.mask) if k == "loglik" else found[k]
                       for k in self.outputs}
        return EKFState(*predict(x, P, obs.u, obs.Q)), StepOutput(x, diagnostics)

    def with_outputs(self, outputs) -> KalmanFilter:
        """The same filter reporting ``outputs`` (a sequence of ``OUTPUTS`` / ``extras`` keys)."""
        return dataclasses.replace(self, outputs=check_outputs(outputs, self.extras))

    def with_config(self, **changes) -> KalmanFilter:
        """The same filter with config fields replaced (e.g. Q=..., R=..., P0=...: arrays of the
        same shapes reuse the compiled run). Values are not checked (they may be traced)."""
        bad = sorted(set(changes) - set(EKFConfig._fields))
        if bad:
            raise JaxobsError(f"changes: expected EKFConfig fields {EKFConfig._fields}, got {bad}")
        return dataclasses.replace(self, config=array_leaves(self.config._replace(**changes)))


def check_outputs(outputs, extras: tuple[str, ...] = ()) -> tuple[str, ...]:
    """``outputs`` as a tuple of known keys (``OUTPUTS`` + ``extras``), in the given order."""
    known = OUTPUTS + tuple(extras)
    if isinstance(outputs, str):
        outputs = (outputs,)
    outputs = tuple(outputs)
    bad = [k for k in outputs if k not in known]
    if bad or len(set(outputs)) != len(outputs):
        raise JaxobsError(f"outputs: expected distinct keys of {known}, got {outputs}")
    return outputs


def array_leaves(config: EKFConfig) -> EKFConfig:
    """``config`` with Q, R, P0 as JAX arrays (leaves: traced, not folded into the compiled run)."""
    return config._replace(Q=jnp.asarray(config.Q, dtype=jnp.float64),
                           R=jnp.asarray(config.R, dtype=jnp.float64),
                           P0=jnp.asarray(config.P0, dtype=jnp.float64))


def kalman_filter(system, config: EKFConfig, parts: Callable, name: str, options: tuple = (),
                  *, extras: tuple[str, ...] = (), outputs=None) -> KalmanFilter:
    """The ``KalmanFilter`` for ``system`` with ``parts(model, config, *options)``; ``outputs``
    None gives the defaults (innovation, NIS, and ``extras``)."""
    outputs = DEFAULT_OUTPUTS + tuple(extras) if outputs is None else outputs
    return KalmanFilter(system, array_leaves(config), parts, tuple(options), name,
                        check_outputs(outputs, extras), tuple(extras))


def ekf_parts(system, config: EKFConfig):
    """The EKF's (update, predict): ``updates.measurement_update``, ``discrete_predict``."""
    return (measurement_update(system, config.R, use_input=config.use_input),
            discrete_predict(system, config))


def ekf(system, config: EKFConfig, *, outputs=None) -> KalmanFilter:
    """The continuous-time (Kalman-Bucy) EKF as a ``KalmanFilter`` (module docstring).

    Step k: update with y_k, report the filtered estimate x(t_k), predict to t_{k+1}. Any
    model of the ``systems.model`` protocol: a linear output updates in Joseph form, a
    measurement function h(x, u) by the extended update (``updates.measurement_update``); a
    discrete-time model predicts through its map, a continuous one through ``transition_of``.
    Diagnostics: ``outputs`` (keys of ``OUTPUTS``; default innovation (p,), NIS ()).
    """
    return kalman_filter(system, config, ekf_parts, "ekf", outputs=outputs)


def discrete_predict(system, config: EKFConfig) -> Callable:
    """predict(x, P, u, Q_k=None): x+ = F(x, u) (``transition_of``), P+ = A P A^T + Q_d with
    A = jacfwd(F) and Q_d = ``process_covariance`` (of Q_k when given)."""
    F = transition_of(system, config)
    Qd = process_covariance(system, config)

    def predict(x, P, u, Q_k=None):
        A = stage(jax.jacfwd(F)(x, u))
        Q = Qd if Q_k is None else process_covariance(system, config, Q_k)
        return F(x, u), symmetric(A @ P @ A.T + Q)

    return predict


def moment_predict(system, config: EKFConfig) -> Callable:
    """predict(x, P, u): the moment ODEs x' = f, P' = F P + P F^T + Q over one sample interval
    by the tableau of ``config.solver`` with ``config.substeps`` steps; P mirrored from its
    upper triangle (``linalg.symmetric``)."""
    Q = jnp.asarray(config.Q)
    f = dynamics_of(system, config.use_input)
    tab = tableau_for(config.solver)

    def predict(x, P, u, Q_k=None):
        Qc = Q if Q_k is None else Q_k

        def moments(state):
            z, Pz = state
            F, fx = jax.jacfwd(lambda v: (f(v, u),) * 2, has_aux=True)(z)
            FP = stage(F) @ Pz
            return fx, symmetric(FP + FP.T + Qc)

        x, P = propagate(moments, (x, P), config.dt, tab, config.substeps)
        return x, symmetric(P)  # without: a full Q left P's lower half apart (n=2: 6 rows, not 5)

    return predict


def ekf_cd_parts(system, config: EKFConfig):
    """The continuous-discrete EKF's (update, predict): ``measurement_update``,
    ``moment_predict``."""
    return (measurement_update(system, config.R, use_input=config.use_input),
            moment_predict(system, config))


def ekf_cd(system, config: EKFConfig, *, outputs=None) -> KalmanFilter:
    """The continuous-discrete EKF as a ``KalmanFilter``: Joseph update at each sample, the
    moment ODEs x' = f, P' = F P + P F^T + Q integrated between samples by the tableau of
    ``config.solver`` with ``config.substeps`` steps (``integrate.propagate``)."""
    if is_discrete(system):
        raise JaxobsError("system: the continuous-discrete EKF integrates moment ODEs and needs "
                          "a continuous-time model, got a discrete-time one (use ekf)")
    return kalman_filter(system, config, ekf_cd_parts, "ekf-cd", outputs=outputs)


def log_likelihood(estimator: KalmanFilter, y, t, u=None, x0_hat=None, *, R=None, Q=None):
    """The log-likelihood sum_k log N(r_k; 0, S_k) of y (N+1, p) -> (), or of a batch y
    (S, N+1, p) -> (S,) (one input sequence u (N+1, s) for all), under a Kalman-type filter
    (``KalmanFilter``); differentiable in its leaves (Q, R, P0, the model's arrays) and x0_hat.
    A NaN in a concrete y is a missing output (its density left out); ``R`` (N+1, p, p), ``Q``
    (N+1, n, n) per-sample covariances, as ``base.run``."""
    est = estimator.with_outputs(("loglik",))
    batched = jnp.ndim(y) == 3
    res = (run_batched if batched else run)(est, y, t, u, x0_hat, R=R, Q=Q)
    return jnp.sum(res.diagnostics["loglik"], axis=-1)


# ---------------------------------------------------------------------------------------------
# seeds-last fast path: derived from the per-seed steps


def ekf_seeds_last(system, config: EKFConfig, *, outputs=None) -> SeedsLastEstimator:
    """``ekf`` in the seeds-last layout (run with ``_batching.run.run_seeds_last``), derived from
    its per-seed step (``_batching.run.seeds_last_of``)."""
    return seeds_last_of(ekf(system, config, outputs=outputs))


def ekf_cd_seeds_last(system, config: EKFConfig, *, outputs=None) -> SeedsLastEstimator:
    """``ekf_cd`` in the seeds-last layout, derived from its per-seed step."""
    return seeds_last_of(ekf_cd(system, config, outputs=outputs))
