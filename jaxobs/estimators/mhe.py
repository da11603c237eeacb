"""Moving horizon estimation (the paper's MHE), jitted, batched over seeds and differentiable.

At MHE sample k the window holds the nodes k-N..k (N = ``horizon``); the decision variables are
the window's states chi (N+1, n) (multiple shooting; the process noises are
omega_i = chi_{i+1} - F(chi_i, u_i) with F the model discretised at ``mhe_dt``) and

    V_k = |chi_0 - x_bar|^2_W0 + sum_{i<N} |omega_i|^2_Ww + sum_{i<=N} |y_i - h(chi_i)|^2_Wv.

The estimate of x(t_k) is the window's last node (the filtering form: y_k is used).

Models: any of ``systems.model``'s protocol (a ``StateSpaceModel`` or a ``ControlAffineSystem``).
F is a discrete-time model's own map (then mhe_dt is its sample time) or a continuous model
propagated over mhe_dt by ``integrate.transition`` (``discretisation``, ``substeps``); h is the
model's output h(x, u) (u_i at node i): a linear output with a constant C keeps the fast path
(C's zeros skipped in the Gauss-Newton blocks), any other h enters with its Jacobian at each
node (and, in the implicit gradient, its curvature); the arrival EKF updates through h
(``updates.measurement_update``).

- k <= N: full information from t = 0 with prior x_bar = x0_hat and weight ``prior_weight``
  (the paper's l0 = I); the window's unused trailing nodes carry no measurement.
- k > N: the arrival prior is propagated from the previous window's solution as the paper says,
  x_bar = F(chi_{0|k-1}), with weight ``arrival_weight`` (the paper's 100 I; arrival "fixed").
  arrival "ekf" replaces it by an EKF running N samples behind (the usual arrival-cost update).
- warm start: the previous solution shifted by one node, the new node predicted by F.
- missing outputs (a NaN in y: ``make_mhe`` through ``Observation.mask``, ``run_mhe_batched``
  from y or its ``mask``): a node's measurement term keeps only its present outputs, with
  weight (R_present)^-1, R = Wv^-1 (for a diagonal Wv its present rows and columns;
  ``_mhe_solvers.node_measurement_weights``), in every window that holds the node, and the
  arrival EKF skips them in its update. A run without NaN is traced as before (the shared Wv).

Defaults are the paper's: Euler discretisation, l0 = I, arrival 100 I, and its stage weight
200 I on the process noise. The paper prints the stage weight as 200 I_4 (a 4x4, the size of
omega) and gives no measurement weight; jaxobs reads it as Ww = 200 I4 and Wv = I2 (the
measurement weight left at one). With 200 on both the estimate follows the noisy measurements
(errors several times the paper's). ``noise_model_config`` weights by the scenario's noise
instead (Ww = Q^-1 per MHE step, Wv = R^-1, arrival "ekf"): the setting that profits from a
finer MHE grid.

The MHE sees every k-th measurement, k = mhe_dt / meas_dt (a whole number). ``make_mhe`` gives
the shared ``Estimator`` (init/step on the measurement grid, the model's prediction between MHE
samples); ``run_mhe_batched`` runs on the MHE grid directly for a batch of seeds (one
``lax.scan`` over time, ``vmap`` over seeds). Weights are array leaves of ``MHEConfig``:
``jax.grad`` through a whole run w.r.t. them (or ``MHEConfig.from_log_weights``) gives the
derivative of the optimal estimates (implicit function theorem at each window's optimum).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from jaxobs._fastpath.compile_options import ELEMENTAL_EMITTERS, cpu_jit
from jaxobs._validation import JaxobsError, check_choice, check_pd, check_shape
from jaxobs.estimators._mhe_solvers import (
    Model,
    NodeModel,
    WindowData,
    is_linear_output,
    model_at_nodes,
    node_measurement_weights,
    point_nodes,
    window_cost,
)
from jaxobs.estimators.base import (
    EstimateResult,
    Estimator,
    Observation,
    StepOutput,
    per_sample_covariances,
)
from jaxobs.estimators.integrate import SCHEMES, check_positive_int, tableau_for, transition
from jaxobs.estimators.mhe_optax import SOLVERS, SolveInfo, SolverSpec, solve_window_warm
from jaxobs.estimators.updates import measurement_update, output_function
from jaxobs.systems.model import dynamics_of, is_discrete

#: the schemes of a continuous model's F over one MHE step (``integrate``: Euler, "rk4",
#: diffrax's explicit Runge-Kutta tableaux), each with ``substeps`` steps
DISCRETISATIONS = SCHEMES
SOLVER_NAMES = tuple(SOLVERS)
ARRIVALS = ("fixed", "ekf")


#: The XLA:CPU options every MHE program compiles with (``_fastpath.compile_options``: half
#: the compile time of its thousands of small fusions, the same run time and estimates).
COMPILE_OPTIONS = ELEMENTAL_EMITTERS


def mhe_jit(fun, **jit_kwargs):
    """``jax.jit(fun, **jit_kwargs)`` compiled as the MHE's own programs are (``COMPILE_OPTIONS``
    on the CPU backend): for a program around ``run_mhe_batched`` or ``mhe_step``."""
    return cpu_jit(fun, COMPILE_OPTIONS, **jit_kwargs)


class MHEConfig(eqx.Module):
    """MHE settings. Weights are array leaves (differentiable); the rest is static.

    Each weight is a scalar (times I), a vector (the diagonal) or a matrix, and must be
    positive definite: arrival_weight W0 (n), process_weight Ww (n), measurement_weight Wv (p),
    prior_weight l0 (n, the full-information prior of the first N samples).

    Attributes:
        horizon: N >= 1, the number of process-noise intervals in a window (N+1 nodes).
        mhe_dt: the MHE sample time, a whole multiple of the measurement sample time.
        discretisation: the scheme of F over mhe_dt for a continuous-time model
            (``integrate.SCHEMES``: "euler", the paper's, "rk4", or a diffrax tableau such as
            "tsit5"); unused for a discrete-time model (F is its map).
        substeps: integration steps of ``discretisation`` per MHE step (continuous models).
        solver: the window solver (``mhe_optax``): "gauss-newton" (the block-tridiagonal
            Gauss-Newton direction chained with optax's backtracking line search), "lbfgs"
            (optax.lbfgs preconditioned by the same block-tridiagonal Hessian) or
            "lbfgs-plain" (optax.lbfgs on the states, no preconditioning).
        max_iters, tol, step_tol: converged when |grad V|_inf <= tol * max(1, V) or when a step
            moves the window by at most step_tol * max(1, |chi|_inf); else stop after
            max_iters (default 20 for gauss-newton, 500 for the L-BFGS solvers), unconverged.
        damping: a Levenberg-Marquardt damping lambda (diag H scaled by 1 + lambda) of the
            Gauss-Newton direction (gauss-newton only).
        arrival: "fixed" (the paper: weight arrival_weight in every window) or "ekf" (the
            arrival prior is an EKF that runs N samples behind, on the data before the
            window: mean x_a and covariance P, started at (x0_hat, prior_weight^-1), at each
            shift updated with the leaving node's measurement (R = Wv^-1) and propagated
            through F (Q = Ww^-1); the arrival term is |chi_0 - x_a|^2_{P^-1} and
            arrival_weight is unused).
    """

    arrival_weight: Array
    process_weight: Array
    measurement_weight: Array
    prior_weight: Array
    horizon: int = eqx.field(static=True)
    mhe_dt: float = eqx.field(static=True)
    discretisation: str = eqx.field(static=True)
    solver: str = eqx.field(static=True)
    max_iters: int = eqx.field(static=True)
    tol: float = eqx.field(static=True)
    damping: float = eqx.field(static=True)
    arrival: str = eqx.field(static=True)
    step_tol: float = eqx.field(static=True)
    substeps: int = eqx.field(static=True)

    def __init__(
        self,
        *,
        horizon: int = 10,
        mhe_dt: float = 0.05,
        discretisation: str = "euler",
        arrival_weight=100.0,
        process_weight=200.0,
        measurement_weight=1.0,
        prior_weight=1.0,
        solver: str = "gauss-newton",
        max_iters: int | None = None,
        tol: float = 1e-6,
        damping: float = 0.0,
        arrival: str = "fixed",
        step_tol: float = 1e-12,
        substeps: int = 1,
    ):
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise JaxobsError(f"horizon: expected an integer >= 1, got {horizon!r}")
        if not (np.isfinite(mhe_dt) and mhe_dt > 0):
            raise JaxobsError(f"mhe_dt: expected a positive finite number, got {mhe_dt!r}")
        check_choice("discretisation", discretisation, DISCRETISATIONS)
        substeps = check_positive_int("substeps", substeps)
        check_choice("solver", solver, SOLVER_NAMES)
        check_choice("arrival", arrival, ARRIVALS)
        if max_iters is None:
            max_iters = 20 if solver == "gauss-newton" else 500
        if isinstance(max_iters, bool) or not isinstance(max_iters, (int, np.integer)) \
                or max_iters < 1:
            raise JaxobsError(f"max_iters: expected an integer >= 1, got {max_iters!r}")
        if not (np.isfinite(tol) and tol >= 0):
            raise JaxobsError(f"tol: expected a non-negative number, got {tol!r}")
        if not (np.isfinite(step_tol) and step_tol >= 0):
            raise JaxobsError(f"step_tol: expected a non-negative number, got {step_tol!r}")
        if not (np.isfinite(damping) and damping >= 0):
            raise JaxobsError(f"damping: expected a non-negative number, got {damping!r}")
        for name, w in (("arrival_weight", arrival_weight), ("process_weight", process_weight),
                        ("measurement_weight", measurement_weight),
                        ("prior_weight", prior_weight)):
            _check_weight(name, w)
        self.arrival_weight = jnp.asarray(arrival_weight, dtype=jnp.float64)
        self.process_weight = jnp.asarray(process_weight, dtype=jnp.float64)
        self.measurement_weight = jnp.asarray(measurement_weight, dtype=jnp.float64)
        self.prior_weight = jnp.asarray(prior_weight, dtype=jnp.float64)
        self.horizon = int(horizon)
        self.mhe_dt = float(mhe_dt)
        self.discretisation = discretisation
        self.solver = solver
        self.max_iters = int(max_iters)
        self.tol = float(tol)
        self.damping = float(damping)
        self.arrival = arrival
        self.step_tol = float(step_tol)
        self.substeps = substeps

    @classmethod
    def from_log_weights(cls, log_arrival, log_process, log_measurement, log_prior=0.0, **kw):
        """Diagonal weights exp(log_*) (scalars or vectors): the parametrisation to tune."""
        return cls(arrival_weight=jnp.exp(log_arrival), process_weight=jnp.exp(log_process),
                   measurement_weight=jnp.exp(log_measurement), prior_weight=jnp.exp(log_prior),
                   **kw)

    def log_weights(self) -> dict:
        """The diagonal log-weights {arrival, process, measurement, prior} (diagonal weights)."""
        out = {}
        for key in ("arrival", "process", "measurement", "prior"):
            w = getattr(self, f"{key}_weight")
            out[key] = jnp.log(jnp.diagonal(w) if w.ndim == 2 else w)
        return out


def _is_concrete(w) -> bool:
    return not isinstance(w, jax.core.Tracer)


def _check_weight(name: str, w, size: int | None = None):
    """Raise unless w is a positive scalar, a positive vector or a PD matrix (if concrete)."""
    if not _is_concrete(w):
        if size is not None and jnp.ndim(w) > 0 and jnp.shape(w)[0] != size:
            raise JaxobsError(f"{name}: expected size {size}, got shape {jnp.shape(w)}")
        return
    a = np.asarray(w, dtype=float)
    if a.ndim > 2:
        raise JaxobsError(f"{name}: expected a scalar, a vector or a matrix, got shape {a.shape}")
    if size is not None and a.ndim >= 1:
        check_shape(name, a, (size,) * a.ndim)
    if a.ndim == 2:
        check_pd(name, a)
    elif not (np.all(np.isfinite(a)) and np.all(a > 0)):
        raise JaxobsError(
            f"{name}: expected positive definite weights (all entries > 0), got {a.tolist()!r}"
        )


def _weight_matrix(w, size: int):
    w = jnp.asarray(w, dtype=jnp.float64)
    if w.ndim == 0:
        return w * jnp.eye(size)
    if w.ndim == 1:
        return jnp.diag(w)
    return w


class MHEState(NamedTuple):
    """What a step carries: the last window's solution z (N+1, n) and its data, the number of
    MHE samples consumed ``count`` (), the full-information prior mean x_bar0 (n,), and the
    arrival EKF's mean x_a (n,) and covariance P (n, n) at the window's first node (used by
    arrival "ekf"; else left at x0_hat, prior_weight^-1), the model at z's nodes
    (``NodeModel``, the Gauss-Newton solver's last evaluation: the next window's first
    linearization reuses it, ``warm_nodes``; None for the L-BFGS solvers), ``present``
    (K, p): 1.0 where the window's output was measured, 0.0 where it is missing, ``R``
    (K, p, p) the nodes' measurement covariances (Wv^-1, or a run's per-sample R) and ``Q``
    (K, n, n) the process covariances of the steps from the nodes (Ww^-1, or a run's
    per-sample Q); carried for a run with per-sample extras, ``mhe_init(..., missing=True)``,
    else None."""

    z: Array
    window: WindowData
    count: Array
    x_bar0: Array
    x_a: Array
    P: Array
    nodes: NodeModel | None = None
    present: Array | None = None
    R: Array | None = None
    Q: Array | None = None


class MHEDiagnostics(NamedTuple):
    """Per step: iterations (int), cost V at the solution, |grad V|_inf, converged (bool),
    solved (bool; False on measurement samples between MHE samples, where the others are
    0 / NaN / NaN / False); on request (``make_mhe(..., outputs=("window",))``) ``window``
    (N+1, n): the last solved window's trajectory z, the smoothed estimates of the last N+1
    MHE samples given the measurements so far (oldest first; while fewer than N+1 samples
    have come, rows 0..k are the k+1 samples so far and the rest their model prediction);
    None otherwise."""

    iterations: Array
    cost: Array
    grad_norm: Array
    converged: Array
    solved: Array
    window: Array | None = None


def discretise(system, dt: float, scheme: str = "euler", substeps: int = 1):
    """The model F(x, u) -> x over one step dt (the input held over the step): a discrete-time
    model's own map (dt is then its sample time), a continuous one's x' = f(x, u) propagated by
    ``integrate.transition`` with the scheme ``scheme`` ("euler", "rk4", ...) and ``substeps``
    steps."""
    f = dynamics_of(system)
    if is_discrete(system):
        return f
    return transition(f, dt, tableau_for(scheme, "discretisation"), substeps)


def mhe_model(system, config: MHEConfig) -> Model:
    """The window's ``Model`` of ``system`` (any model of ``systems.model``'s protocol): F at
    mhe_dt; a linear output y = C x with a concrete C as the constant C (the fast path), any
    other output as its function h(x, u)."""
    F = discretise(system, config.mhe_dt, config.discretisation, config.substeps)
    h, C = output_function(system)
    if C is not None and _is_concrete(C):
        return Model(F, np.asarray(C))
    return Model(F, None, h)


def _spec(config: MHEConfig) -> SolverSpec:
    return SolverSpec(config.solver, config.max_iters, config.tol, config.damping,
                      config.step_tol)


def check_system(system) -> None:
    """Raise unless ``system`` is a model of the protocol MHE reads (``systems.model``):
    ``time``, ``dynamics``, ``output`` and the sizes."""
    needed = ("dynamics", "output", "n_states", "n_outputs", "n_inputs")
    missing = [a for a in needed if not hasattr(system, a)]
    if missing or getattr(system, "time", "continuous") not in ("continuous", "discrete"):
        raise JaxobsError(
            "system: expected a model of the systems.model protocol (a StateSpaceModel or a "
            f"ControlAffineSystem), got {type(system).__name__}"
            + (f" (no {', '.join(missing)})" if missing else ""))


def check_config(config: MHEConfig, system) -> MHEConfig:
    """Check the system against the protocol and the weights' sizes against it (n states,
    p outputs); a discrete-time model takes neither a scheme nor substeps."""
    if not isinstance(config, MHEConfig):
        raise JaxobsError(f"config: expected an MHEConfig, got {type(config).__name__}")
    check_system(system)
    if is_discrete(system) and (config.discretisation, config.substeps) != ("euler", 1):
        raise JaxobsError(
            "discretisation, substeps: a discrete-time model's map is its transition; expected "
            f"the defaults ('euler', 1), got ({config.discretisation!r}, {config.substeps})")
    n, p = system.n_states, system.n_outputs
    _check_weight("arrival_weight", config.arrival_weight, n)
    _check_weight("process_weight", config.process_weight, n)
    _check_weight("measurement_weight", config.measurement_weight, p)
    _check_weight("prior_weight", config.prior_weight, n)
    return config


def check_sample_time(system, config: MHEConfig, meas_dt: float) -> int:
    """k = mhe_dt / meas_dt (``samples_per_mhe_step``); a discrete-time model steps once per
    sample, so it needs mhe_dt = meas_dt."""
    k = samples_per_mhe_step(meas_dt, config.mhe_dt)
    if is_discrete(system) and k != 1:
        raise JaxobsError(
            f"mhe_dt: a discrete-time model steps once per sample; expected mhe_dt = the "
            f"sample time {meas_dt:g}, got {config.mhe_dt:g}")
    return k


def samples_per_mhe_step(meas_dt: float, mhe_dt: float) -> int:
    """k = mhe_dt / meas_dt; raise unless it is a whole number >= 1."""
    if not (np.isfinite(meas_dt) and meas_dt > 0):
        raise JaxobsError(f"meas_dt: expected a positive finite number, got {meas_dt!r}")
    ratio = mhe_dt / meas_dt
    k = int(round(ratio))
    if k < 1 or abs(ratio - k) > 1e-6:
        raise JaxobsError(
            f"mhe_dt: expected a whole multiple of the measurement sample time {meas_dt:g}, "
            f"got {mhe_dt:g} ({ratio:.6g} samples)"
        )
    return k


def _meas_dt(t) -> float:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise JaxobsError(f"t: expected a 1-d time grid of at least 2 samples, got {t.shape}")
    d = np.diff(t)
    if not (np.all(d > 0) and np.allclose(d, d[0], rtol=1e-6, atol=1e-12)):
        raise JaxobsError("t: expected a uniform, increasing time grid")
    return float(d[0])


def mhe_sample_indices(t, mhe_dt: float) -> np.ndarray:
    """Indices into the measurement grid t (N+1,) of the MHE samples: 0, k, 2k, ..."""
    k = samples_per_mhe_step(_meas_dt(t), mhe_dt)
    return np.arange(0, np.asarray(t).shape[0], k)


# ---------------------------------------------------------------------------------------------
# the step on the MHE grid


def mhe_init(config: MHEConfig, system, x0_hat, missing: bool = False) -> MHEState:
    """The state before the first sample: z the model's free run from x0_hat (u = 0).
    ``missing``: the run's samples may have missing outputs or their own R, Q (``mhe_step``'s
    ``mask_k``, ``R_k``, ``Q_k``): the state carries them (``MHEState.present``, ``.R``,
    ``.Q``)."""
    n, p, s = system.n_states, system.n_outputs, system.n_inputs
    K = config.horizon + 1
    F = mhe_model(system, config).transition
    x0_hat = jnp.asarray(x0_hat, dtype=jnp.float64)

    def roll(x, _):
        return F(x, jnp.zeros(s)), x

    _, z = jax.lax.scan(roll, x0_hat, None, length=K)
    window = WindowData(
        x_bar=x0_hat,
        prior_weight=_weight_matrix(config.prior_weight, n),
        process_weight=_weight_matrix(config.process_weight, n),
        measurement_weight=_weight_matrix(config.measurement_weight, p),
        y=jnp.zeros((K, p)),
        u=jnp.zeros((K, s)),
        mask=jnp.zeros(K),
    )
    P0 = jnp.linalg.inv(window.prior_weight)
    nodes = (model_at_nodes(mhe_model(system, config), z, window.u, seeds_last=False)
             if config.solver == "gauss-newton" else None)
    present = R = Q = None
    if missing:  # the per-node weights of next_window's windows (all measured so far)
        present = jnp.ones((K, p))
        R = jnp.broadcast_to(jnp.linalg.inv(window.measurement_weight), (K, p, p))
        Q = jnp.broadcast_to(jnp.linalg.inv(window.process_weight), (K, n, n))
        window = per_node_weights(window)
    return MHEState(z, window, jnp.asarray(0, jnp.int32), x0_hat, x0_hat, P0, nodes, present,
                    R, Q)


def per_node_weights(window: WindowData) -> WindowData:
    """``window`` with its shared measurement and process weights broadcast to one per node
    (K, p, p) and one per interval (K-1, n, n), as a state with per-sample extras carries
    them (weights already per node stay)."""
    K = window.y.shape[0]
    Wv, Ww = window.measurement_weight, window.process_weight
    return window._replace(
        measurement_weight=Wv if Wv.ndim == 3 else jnp.broadcast_to(Wv, (K, *Wv.shape)),
        process_weight=Ww if Ww.ndim == 3 else jnp.broadcast_to(Ww, (K - 1, *Ww.shape)))


def _arrival_ekf(config: MHEConfig, system, state: MHEState, missing: bool = False):
    """The arrival EKF's step over the leaving node: update with its measurement (the model's
    output, ``updates.measurement_update``: linear or extended; ``missing``: skipping the
    outputs missing there, ``state.present[0]``, with its covariance ``state.R[0]``), predict
    through F (with ``state.Q[0]`` then)."""
    n, p = system.n_states, system.n_outputs
    F = mhe_model(system, config).transition
    u0, y0 = state.window.u[0], state.window.y[0]
    Q = jnp.linalg.inv(_weight_matrix(config.process_weight, n))
    R = jnp.linalg.inv(_weight_matrix(config.measurement_weight, p))
    mask, R_0 = (state.present[0] > 0.5, state.R[0]) if missing else (None, None)
    Q = state.Q[0] if missing else Q
    x, P = measurement_update(system, R)(state.x_a, state.P, y0, u0, R_k=R_0, mask=mask)[:2]
    A = jax.jacfwd(F)(x, u0)
    x = F(x, u0)
    P = A @ P @ A.T + Q
    return x, 0.5 * (P + P.T)


def next_extras(config: MHEConfig, state: MHEState, mask_k, R_k, Q_k=None):
    """The next window's (``MHEState.present`` (K, p), ``.R`` (K, p, p), ``.Q`` (K, n, n))
    with the new sample's ``mask_k`` (p,) (True: measured; None: all), ``R_k`` (p, p) (None:
    Wv^-1) and ``Q_k`` (n, n) (None: Ww^-1) in its slot; the state's as they are when all
    are None."""
    if mask_k is None and R_k is None and Q_k is None:
        return state.present, state.R, state.Q
    if state.present is None:
        raise JaxobsError("mask_k, R_k, Q_k: a sample with a mask or its own R or Q needs a "
                          "state that carries them; expected mhe_init(..., missing=True)")
    N, k = config.horizon, state.count
    p, n = state.present.shape[-1], state.Q.shape[-1]
    m = jnp.ones(p) if mask_k is None else jnp.asarray(mask_k).astype(jnp.float64)
    R = (jnp.linalg.inv(_weight_matrix(config.measurement_weight, p)) if R_k is None
         else jnp.asarray(R_k, dtype=jnp.float64))
    Q = (jnp.linalg.inv(_weight_matrix(config.process_weight, n)) if Q_k is None
         else jnp.asarray(Q_k, dtype=jnp.float64))

    def slot_in(old, new):
        fi = old.at[jnp.minimum(k, N)].set(new)
        return jnp.where(k <= N, fi, jnp.concatenate([old[1:], new[None]], axis=0))

    return slot_in(state.present, m), slot_in(state.R, R), slot_in(state.Q, Q)


def next_window(config: MHEConfig, system, state: MHEState, y_k, u_k, mask_k=None, R_k=None,
                Q_k=None):
    """The next sample's window (WindowData), warm start z (N+1, n), arrival EKF (x_a, P).
    ``mask_k`` (p,) bool, False where y_k's output is missing (its entry of y_k then ignored),
    ``R_k`` (p, p) y_k's measurement covariance: the window's measurement weight is per node,
    (R_i[P, P])^-1 in the present rows P, zero elsewhere (``node_measurement_weights``), and
    the arrival EKF updates with the same rows and R. ``Q_k`` (n, n): the process covariance
    of the step from y_k's sample, interval i weighted by Q_j^-1 of its first node's sample j
    (one weight per interval, (K-1, n, n)). All None: every output measured, Wv and Ww shared
    (the run traced as without extras)."""
    n, p = system.n_states, system.n_outputs
    N = config.horizon
    K = N + 1
    F = mhe_model(system, config).transition
    k = state.count
    old = state.window
    full = k <= N
    slot = jnp.minimum(k, N)
    if mask_k is not None:  # a missing entry's value is never read (weight 0), NaN or not
        y_k = jnp.where(mask_k, y_k, 0.0)
    # full information (left-aligned, nodes 0..k active)
    y_fi = old.y.at[slot].set(y_k)
    u_fi = old.u.at[slot].set(u_k)
    mask_fi = (jnp.arange(K) <= k).astype(jnp.float64)
    # moving window: shift by one node
    y_mw = jnp.concatenate([old.y[1:], y_k[None]], axis=0)
    u_mw = jnp.concatenate([old.u[1:], u_k[None]], axis=0)
    z_mw = jnp.concatenate([state.z[1:], F(state.z[-1], old.u[-1])[None]], axis=0)
    arrival = F(state.z[0], old.u[0])

    def pick(a, b):
        return jnp.where(full, a, b)

    if config.arrival == "ekf":
        x_a, P = _arrival_ekf(config, system, state, state.present is not None)
        x_a, P = pick(state.x_a, x_a), pick(state.P, P)
        arrival = x_a
        W_arrival = jnp.linalg.inv(P)
        W_arrival = 0.5 * (W_arrival + W_arrival.T)
    else:
        x_a, P = state.x_a, state.P
        W_arrival = _weight_matrix(config.arrival_weight, n)
    Wv = _weight_matrix(config.measurement_weight, p)
    Ww = _weight_matrix(config.process_weight, n)
    if mask_k is not None or R_k is not None or Q_k is not None:
        present, R_nodes, Q_nodes = next_extras(config, state, mask_k, R_k, Q_k)
        Wv = node_measurement_weights(Wv, present, R_nodes)
        if Q_k is not None:
            Ww = jnp.linalg.inv(Q_nodes[:-1])
            Ww = 0.5 * (Ww + jnp.swapaxes(Ww, -1, -2))
    window = WindowData(
        x_bar=pick(state.x_bar0, arrival),
        prior_weight=pick(_weight_matrix(config.prior_weight, n), W_arrival),
        process_weight=Ww,
        measurement_weight=Wv,
        y=pick(y_fi, y_mw),
        u=pick(u_fi, u_mw),
        mask=pick(mask_fi, jnp.ones(K)),
    )
    return window, pick(state.z, z_mw), (x_a, P)


def warm_nodes(model: Model, state: MHEState, z0, window: WindowData) -> NodeModel:
    """The model at the warm start z0's nodes from the previous window's (``state.nodes``, at
    ``state.z``): shifted by one node in a moving window, as it was in the full-information
    phase; F and dF/dx evaluated afresh at the one interval whose node or input is new (the
    last, or the new sample's slot) and h, dh/dx at the one new node. The same values as
    ``model_at_nodes(model, z0, window.u)`` (up to the last ulps of sin and cos), at the cost
    of one node instead of K; that node by the plain evaluation (not seeds-last: at
    dt = 0.001, 100 seeds x 15 s, one run each at load 4-5, the seeds-last node took 2.5 s
    more CPU time to run and 1.3 s more to compile)."""
    old, K = state.nodes, z0.shape[0]
    full = state.count <= K - 1
    slot = jnp.minimum(state.count, K - 1)

    def shift(a):
        return None if a is None else jnp.where(full, a, jnp.roll(a, -1, axis=0))

    base = jax.tree.map(shift, old)
    z0, u = jax.lax.stop_gradient(z0), jax.lax.stop_gradient(window.u)

    def fresh(fn, j):
        return jax.tree.map(lambda a: a[0], point_nodes(fn, z0[j][None], u[j][None], True, False))

    jt = jnp.where(full, jnp.minimum(slot, K - 2), K - 2)
    f, A = fresh(model.transition, jt)
    nodes = NodeModel(base.fz.at[jt].set(f), base.A.at[jt].set(A), base.hz, base.H)
    if is_linear_output(model):
        return nodes
    h, H = fresh(model.output, slot)  # the new node: the slot, or the last (K - 1)
    return nodes._replace(hz=base.hz.at[slot].set(h), H=base.H.at[slot].set(H))


def mhe_step(config: MHEConfig, system, state: MHEState, y_k, u_k, mask_k=None, R_k=None,
             Q_k=None):
    """Consume the MHE sample (y_k (p,), u_k (s,)): (new state, x_hat (n,), SolveInfo).
    ``mask_k`` (p,) bool: False where y_k's output is missing; ``R_k`` (p, p) its covariance,
    ``Q_k`` (n, n) that of the step from it (``next_window``; the state from
    ``mhe_init(..., missing=True)``)."""
    window, z0, (x_a, P) = next_window(config, system, state, y_k, u_k, mask_k, R_k, Q_k)
    model = mhe_model(system, config)
    nodes0 = None if state.nodes is None else warm_nodes(model, state, z0, window)
    z, info, nodes = solve_window_warm(model, _spec(config), z0, window, nodes0)
    x_hat = z[jnp.minimum(state.count, config.horizon)]
    present, R, Q = next_extras(config, state, mask_k, R_k, Q_k)
    kept = window if present is None else per_node_weights(window)
    return (MHEState(z, kept, state.count + 1, state.x_bar0, x_a, P, nodes, present, R, Q),
            x_hat, info)


def window_objective(config: MHEConfig, system, z, window: WindowData):
    """The window cost V(z) for z (N+1, n) (what the solver minimises)."""
    return window_cost(mhe_model(system, config), z, window)


# ---------------------------------------------------------------------------------------------
# the shared estimator shape (measurement grid)


class _EstState(NamedTuple):
    mhe: MHEState
    tick: Array
    x_hat: Array
    u_prev: Array


def make_mhe(system, config: MHEConfig, meas_dt: float, outputs=()) -> Estimator:
    """The MHE as an ``Estimator`` on the measurement grid (sample time meas_dt).

    Every k-th step (k = mhe_dt / meas_dt) solves a window; between MHE samples the estimate
    is the model's prediction (the same discretisation at meas_dt) from the last one.
    Diagnostics: ``MHEDiagnostics`` per measurement sample; ``outputs=("window",)`` adds each
    step's window trajectory (N+1, n) (the smoothed estimates; N+1 n floats per step, so off
    by default). A NaN in y (``Observation.mask``) is a missing output: it drops out of every
    window that holds its node and out of the arrival EKF (``next_window``); a per-sample ``R``
    (N+1, p, p) of ``base.run`` weights each node by its own R^-1 (the MHE samples' R; those of
    the samples between them are not read), a per-sample ``Q`` (N+1, n, n) the process
    weight of each interval (mhe_dt = meas_dt only). A run's ``t`` must step by meas_dt
    (``base.check_times``: its model steps are built for it).
    """
    check_config(config, system)
    outputs = (outputs,) if isinstance(outputs, str) else tuple(outputs)
    if set(outputs) - {"window"}:
        raise JaxobsError(f"outputs: expected a subset of ('window',), got {outputs!r}")
    keep_window = "window" in outputs
    kk = check_sample_time(system, config, meas_dt)
    F_meas = discretise(system, float(meas_dt), config.discretisation, config.substeps)
    nan = jnp.asarray(jnp.nan)

    def init(x0_hat):
        x0_hat = jnp.asarray(x0_hat, dtype=jnp.float64)
        return _EstState(mhe_init(config, system, x0_hat, missing=True),
                         jnp.asarray(0, jnp.int32), x0_hat, jnp.zeros(system.n_inputs))

    def solve(st: _EstState, obs: Observation):
        if obs.Q is not None:
            check_per_sample_q(config, meas_dt, kk == 1)
        mhe, x_hat, info = mhe_step(config, system, st.mhe, obs.y, obs.u, obs.mask, obs.R,
                                    obs.Q)
        return mhe, x_hat, MHEDiagnostics(info.iterations, info.cost, info.grad_norm,
                                          info.converged, jnp.asarray(True),
                                          mhe.z if keep_window else None)

    def predict(st: _EstState, obs: Observation):
        x_hat = F_meas(st.x_hat, st.u_prev)
        return st.mhe, x_hat, MHEDiagnostics(jnp.asarray(0, jnp.int32), nan, nan,
                                             jnp.asarray(False), jnp.asarray(False),
                                             st.mhe.z if keep_window else None)

    def step(st: _EstState, obs: Observation):
        mhe, x_hat, diag = jax.lax.cond(st.tick % kk == 0, solve, predict, st, obs)
        return _EstState(mhe, st.tick + 1, x_hat, obs.u), StepOutput(x_hat, diag)

    return Estimator(init, step, system.n_states, system.n_outputs, system.n_inputs, "mhe",
                     dt=float(meas_dt), accepts=("mask", "R", "Q"),
                     compile_options=tuple(COMPILE_OPTIONS.items()))


# ---------------------------------------------------------------------------------------------
# batched runner on the MHE grid


SEED_CHUNK = 128  # seeds per vmapped chunk: on CPU, larger batches run slower per seed


def _chunked_vmap(fn, args, chunk: int):
    """vmap ``fn`` over the leading axis of ``args``, ``chunk`` seeds at a time (lax.map)."""
    S = jax.tree.leaves(args)[0].shape[0]
    if S <= chunk:
        return jax.vmap(fn)(*args)
    n_chunks = -(-S // chunk)
    pad = n_chunks * chunk - S

    def split(a):  # pad with copies of the last seed, then (n_chunks, chunk, ...)
        a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)], axis=0) if pad else a
        return a.reshape((n_chunks, chunk) + a.shape[1:])

    out = jax.lax.map(lambda c: jax.vmap(fn)(*c), jax.tree.map(split, args))
    return jax.tree.map(lambda a: a.reshape((n_chunks * chunk,) + a.shape[2:])[:S], out)


class _ByIdentity:
    """A static jit argument hashed by identity (keeps the system's arrays constants)."""

    def __init__(self, obj):
        self.obj = obj

    def __hash__(self):
        return id(self.obj)

    def __eq__(self, other):
        return isinstance(other, _ByIdentity) and other.obj is self.obj


def _run_core(config: MHEConfig, system_box: _ByIdentity, y, u, x0, mask=None, R=None, Q=None):
    system = system_box.obj
    missing = mask is not None or R is not None or Q is not None
    if missing and mask is None:
        mask = jnp.ones(y.shape, dtype=bool)

    def one(yy, x00, mm=None):
        def body(st, inp):
            st, x_hat, info = mhe_step(config, system, st, *inp)
            return st, (x_hat, info)

        data = (yy, u, mm, R, Q) if missing else (yy, u)
        _, (xs, infos) = jax.lax.scan(body, mhe_init(config, system, x00, missing), data)
        return xs, infos

    xs, infos = _chunked_vmap(one, (y, x0, mask) if missing else (y, x0), SEED_CHUNK)
    diag = MHEDiagnostics(infos.iterations, infos.cost, infos.grad_norm, infos.converged,
                          jnp.ones_like(infos.converged))
    return EstimateResult(xs, diag)


_run_core = mhe_jit(_run_core, static_argnames=("system_box",))


def run_mhe_batched(
    config: MHEConfig,
    system,
    y,
    t,
    u=None,
    x0_hat=None,
    mask=None,
    R=None,
    Q=None,
) -> EstimateResult:
    """Run the MHE for a batch of seeds on the MHE grid.

    y (S, N+1, p) measurements on the grid t (N+1,), u (N+1, s) or None (zero), x0_hat (n,) or
    (S, n) (default zero). The MHE sees samples ``mhe_sample_indices(t, config.mhe_dt)``
    (M+1 of them) and returns x_hat (S, M+1, n) with ``MHEDiagnostics`` (S, M+1) per step.
    Missing outputs: ``mask`` (S, N+1, p) bool, False where y's entry is missing, or a NaN in
    a concrete y (``make_mhe``); None with no NaN: the run traced without masks. ``R``
    (N+1, p, p): a measurement covariance per sample (shared by the seeds), node weights
    R_k^-1 (``next_window``); its MHE samples' entries are read. ``Q`` (N+1, n, n): the
    process covariance of each step (mhe_dt = the sample time only).
    Seeds run ``SEED_CHUNK`` at a time (vmap within, lax.map across chunks).
    Differentiable w.r.t. the weights in ``config`` (and y, x0_hat).
    """
    check_config(config, system)
    n, p, s = system.n_states, system.n_outputs, system.n_inputs
    if jnp.ndim(y) != 3 or jnp.shape(y)[-1] != p:
        raise JaxobsError(f"y: expected shape (S, N+1, p) with p={p}, got {jnp.shape(y)}")
    t = np.asarray(t, dtype=float)
    if t.shape != (jnp.shape(y)[1],):
        raise JaxobsError(f"t: expected shape ({jnp.shape(y)[1]},) to match y, got {t.shape}")
    check_sample_time(system, config, _meas_dt(t))
    idx = mhe_sample_indices(t, config.mhe_dt)
    S = jnp.shape(y)[0]
    if u is None:
        u = jnp.zeros((t.shape[0], s))
    check_shape("u", u, (t.shape[0], s))
    if x0_hat is None:
        x0_hat = jnp.zeros(n)
    x0_hat = jnp.asarray(x0_hat, dtype=jnp.float64)
    if x0_hat.shape == (n,):
        x0_hat = jnp.broadcast_to(x0_hat, (S, n))
    check_shape("x0_hat", x0_hat, (S, n))
    if mask is None and not isinstance(y, jax.core.Tracer) and np.isnan(np.asarray(y)).any():
        mask = ~np.isnan(np.asarray(y))
    if mask is not None:
        check_shape("mask", mask, jnp.shape(y))
        mask = jnp.asarray(mask, dtype=bool)
        y = jnp.where(mask, jnp.asarray(y, dtype=jnp.float64), 0.0)[:, idx]
        mask = mask[:, idx]
    else:
        y = jnp.asarray(y, dtype=jnp.float64)[:, idx]
    u = jnp.asarray(u, dtype=jnp.float64)[idx]
    if Q is not None:
        check_per_sample_q(config, _meas_dt(t), idx.size == t.shape[0])
    R, Q = (None if c is None else per_sample_covariances(name, c, t.shape[0], m)[idx]
            for name, c, m in (("R", R, p), ("Q", Q, n)))
    return _run_core(config, _ByIdentity(system), y, u, x0_hat, mask, R, Q)


def check_per_sample_q(config: MHEConfig, meas_dt: float, one_sample: bool) -> None:
    """Raise unless a per-sample Q can weight the MHE's intervals: ``one_sample``, each MHE
    step one sample of ``meas_dt`` (Q_j is the covariance of the step from sample j)."""
    if not one_sample:
        raise JaxobsError(f"Q: a per-sample Q needs an MHE step of one sample (mhe_dt = the "
                          f"sample time {meas_dt:g}), got mhe_dt {config.mhe_dt:g}")


def noise_model_config(scenario, mhe_dt: float, **kw) -> MHEConfig:
    """An MHE weighted by the scenario's own noise, with the EKF arrival cost.

    Ww = Q^-1 with Q the process noise accumulated over one MHE interval (k = mhe_dt / dt
    simulation steps: k dt^2 E Sigma E^T under the paper convention, k dt E Sigma E^T for the
    SDE, E Sigma E^T per step of a discrete-time model), Wv = (D Sigma D^T)^-1, prior
    l0 = I (P0 = I) and arrival "ekf". ``kw`` overrides any MHEConfig field. Raises if Q or R
    is singular (e.g. the shared-noise maps).
    """
    k = samples_per_mhe_step(scenario.dt, mhe_dt)
    sys_ = scenario.system
    cov = np.asarray(scenario.noise_cov)
    E, D = np.asarray(sys_.E), np.asarray(sys_.D)
    if scenario.noise == "paper" and is_discrete(sys_):  # x_{k+1} = F + E w_k (k = 1)
        Q = k * E @ cov @ E.T
    elif scenario.noise == "paper":
        Q = k * scenario.dt**2 * E @ cov @ E.T
    elif scenario.noise == "sde":
        Q = k * scenario.dt * E @ cov @ E.T
    else:
        raise JaxobsError("scenario.noise: 'none' has no noise model to weight an MHE by")
    R = D @ cov @ D.T
    for name, m in (("process noise covariance", Q), ("measurement noise covariance", R)):
        if np.min(np.linalg.eigvalsh(m)) <= 1e-12 * max(1.0, np.max(np.abs(m))):
            raise JaxobsError(f"scenario: the {name} per MHE step is singular ({m.tolist()}); "
                              "give the weights explicitly")
    args = dict(mhe_dt=mhe_dt, process_weight=np.linalg.inv(Q), measurement_weight=np.linalg.inv(R),
                prior_weight=1.0, arrival="ekf")
    args.update(kw)
    return MHEConfig(**args)


def convergence_statistics(diagnostics: MHEDiagnostics) -> dict:
    """Share of solved steps that converged and iteration statistics, JSON-ready.

    Takes the ``MHEDiagnostics`` of a run (any leading shape, e.g. (S, M+1)); only steps that
    solved a window count. Unconverged steps are counted and their seeds listed (axis 0).
    """
    solved = np.asarray(diagnostics.solved, dtype=bool)
    conv = np.asarray(diagnostics.converged, dtype=bool) & solved
    it = np.asarray(diagnostics.iterations)[solved]
    cost = np.asarray(diagnostics.cost)[solved]
    n = int(solved.sum())
    bad = solved & ~conv
    seeds_bad = np.flatnonzero(bad.reshape(bad.shape[0], -1).any(axis=1)) if bad.ndim > 1 \
        else np.array([], dtype=int)
    return {
        "solves": n,
        "converged_share": float(conv.sum() / n) if n else float("nan"),
        "unconverged_steps": int(bad.sum()),
        "unconverged_seeds": seeds_bad.tolist(),
        "iterations_mean": float(it.mean()) if n else float("nan"),
        "iterations_median": float(np.median(it)) if n else float("nan"),
        "iterations_max": int(it.max()) if n else 0,
        "nonfinite_cost_steps": int((~np.isfinite(cost)).sum()),
        "grad_norm_max": float(np.max(np.asarray(diagnostics.grad_norm)[solved])) if n
        else float("nan"),
    }


SOLVER_CHAINS = {
    "gauss-newton": "optax.chain(scale_by_block_gauss_newton, "
                    "scale_by_backtracking_linesearch)",
    "lbfgs": "optax.lbfgs on z = z0 + L^-T w (L L^T the block-tridiagonal Gauss-Newton Hessian)",
    "lbfgs-plain": "optax.lbfgs on z",
}


def solver_summary(config: MHEConfig, stats: dict) -> dict:
    """The window solver and how its windows went (``convergence_statistics``), JSON-ready:
    name, chain, tol, max_iters, converged_fraction, iterations median / max, the unconverged
    windows and their seeds (reported, never averaged away)."""
    return {
        "name": config.solver,
        "chain": SOLVER_CHAINS[config.solver],
        "tol": config.tol,
        "max_iters": config.max_iters,
        "windows": stats["solves"],
        "converged_fraction": stats["converged_share"],
        "iterations_median": stats["iterations_median"],
        "iterations_max": stats["iterations_max"],
        "unconverged_windows": stats["unconverged_steps"],
        "unconverged_seeds": stats["unconverged_seeds"],
        "grad_norm_max": stats["grad_norm_max"],
    }


__all__ = [
    "MHEConfig",
    "MHEDiagnostics",
    "MHEState",
    "SolveInfo",
    "check_config",
    "convergence_statistics",
    "discretise",
    "make_mhe",
    "mhe_init",
    "mhe_sample_indices",
    "mhe_step",
    "noise_model_config",
    "next_window",
    "run_mhe_batched",
    "samples_per_mhe_step",
    "solver_summary",
    "window_objective",
]
