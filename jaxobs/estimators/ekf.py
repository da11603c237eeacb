"""Extended Kalman filters: the continuous-time (Kalman-Bucy) EKF and a continuous-discrete EKF.

Both filter x' = f(x, u) + w, y_k = C x_k + v_k with Jacobians F = df/dx from ``jax.jacfwd``.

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
samples the moment ODEs x' = f(x, u), P' = F P + P F^T + Q integrated by a fixed-step diffrax
solver (``EKFConfig.solver``, ``substeps`` steps per sample interval).

Each form comes as a plain ``Estimator`` (one seed; ``base.run`` / ``base.run_batched``) and as a
``SeedsLastEstimator`` (``ekf_seeds_last``, ``ekf_cd_seeds_last``; run with
``run_seeds_last``): the fast Monte Carlo layout, seeds as the last axis, the small products
unrolled with the structure of C, R, Q and of the Jacobian folded in at trace time, and XLA's
fusion staged (``_batch.staged``). It gives the same numbers to round-off; the seeds-last
continuous-discrete filter runs diffrax's tableau through ``_batch.rk_step`` (diffrax's own step
carries its stage loop and adjoint wrappers, which the fusion staging cannot see into).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._validation import JaxobsError, check_choice, check_pd, check_positive
from jaxobs.estimators import _batch as B
from jaxobs.estimators import _entrywise as EW
from jaxobs.estimators._batch_run import SeedsLastEstimator, staged_step
from jaxobs.estimators.base import Estimator, StepOutput

SOLVERS = {
    "euler": diffrax.Euler,
    "heun": diffrax.Heun,
    "midpoint": diffrax.Midpoint,
    "ralston": diffrax.Ralston,
    "bosh3": diffrax.Bosh3,
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
}


class EKFConfig(NamedTuple):
    """Filter settings.

    Attributes:
        dt: sample time.
        Q: (n, n) process-noise intensity (per unit time; per step Q dt), symmetric PSD.
        R: (p, p) measurement covariance per sample, symmetric PD.
        P0: (n, n) initial covariance, symmetric PD.
        solver: diffrax solver of the continuous-discrete prediction (``SOLVERS``).
        substeps: solver steps per sample interval (continuous-discrete form).
        use_input: False drops the model's input term (exact when the input is zero).
    """

    dt: float
    Q: np.ndarray
    R: np.ndarray
    P0: np.ndarray
    solver: str = "tsit5"
    substeps: int = 1
    use_input: bool = True


def ekf_config(system, dt: float, Q, R, P0=None, *, solver: str = "tsit5", substeps: int = 1,
               use_input: bool = True) -> EKFConfig:
    """A checked ``EKFConfig`` for ``system``: Q (n, n) PSD, R (p, p) PD, P0 (n, n) PD (default I).

    Q and R may be given as scalars (times the identity).
    """
    n, p = system.n_states, system.n_outputs
    check_positive("dt", dt)
    check_choice("solver", solver, tuple(SOLVERS))
    if int(substeps) != substeps or substeps < 1:
        raise JaxobsError(f"substeps: expected a positive integer, got {substeps!r}")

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
        bool(use_input),
    )


def noise_statistics(scenario) -> tuple[np.ndarray, np.ndarray]:
    """(Q intensity (n, n), R per sample (p, p)) consistent with how ``scenario`` draws noise.

    See the module docstring; a noise-free scenario has no statistics to match (give Q, R).
    """
    sys = scenario.system
    E, D = np.asarray(sys.E), np.asarray(sys.D)
    sigma = np.asarray(scenario.noise_cov)
    if scenario.noise == "paper":
        Q = scenario.dt * E @ sigma @ E.T
    elif scenario.noise == "sde":
        Q = E @ sigma @ E.T
    else:
        raise JaxobsError(f"scenario.noise: {scenario.noise!r} scenario has no noise statistics "
                          "to match; give Q and R to ekf_config")
    return Q, D @ sigma @ D.T


def config_for(scenario, *, P0=None, solver: str = "tsit5", substeps: int = 1,
               use_input: bool | None = None) -> EKFConfig:
    """``ekf_config`` with Q, R from ``noise_statistics(scenario)``, dt from the scenario and
    ``use_input`` = whether the scenario's input is nonzero somewhere on the grid."""
    Q, R = noise_statistics(scenario)
    if use_input is None:
        use_input = bool(np.any(np.asarray(scenario.inputs()) != 0))
    return ekf_config(scenario.system, scenario.dt, Q, R, P0, solver=solver, substeps=substeps,
                      use_input=use_input)


class EKFState(NamedTuple):
    """Predicted mean x (n,) and covariance P (n, n) for the next sample."""

    x: jax.Array
    P: jax.Array


def _model(system, use_input: bool):
    """f(x, u): the vector field, or the drift alone without input (u None or unused)."""

    def f(x, u):
        if use_input and system.n_inputs and u is not None:
            return system.vector_field(x, u)
        return system.drift(x)

    return f


def _sym(P):
    return 0.5 * (P + P.T)


def _update(x, P, y, C, R):
    """Joseph-form Kalman update: (x+, P+, innovation, NIS)."""
    r = y - C @ x
    PCt = P @ C.T
    S = C @ PCt + R
    K = jnp.linalg.solve(S, PCt.T).T
    L = jnp.eye(x.shape[0]) - K @ C
    P = _sym(L @ P @ L.T + K @ R @ K.T)
    return x + K @ r, P, r, r @ jnp.linalg.solve(S, r)


def _diagnostics(r, nis):
    return {"innovation": r, "nis": nis}


def ekf(system, config: EKFConfig) -> Estimator:
    """The continuous-time (Kalman-Bucy) EKF as a plain ``Estimator`` (module docstring).

    Step k: update with y_k, report the filtered estimate x(t_k), predict to t_{k+1}.
    Diagnostics: innovation (p,), NIS ().
    """
    C, R = jnp.asarray(system.C), jnp.asarray(config.R)
    Qd = jnp.asarray(config.Q) * config.dt
    f = _model(system, config.use_input)

    def transition(x, u):
        return x + config.dt * f(x, u)

    def init(x0):
        return EKFState(x0, jnp.asarray(config.P0))

    def step(state, obs):
        x, P, r, nis = _update(state.x, state.P, obs.y, C, R)
        A = jax.jacfwd(transition)(x, obs.u)
        return (EKFState(transition(x, obs.u), _sym(A @ P @ A.T + Qd)),
                StepOutput(x, _diagnostics(r, nis)))

    return Estimator(init, step, system.n_states, system.n_outputs, system.n_inputs, "ekf")


def ekf_cd(system, config: EKFConfig) -> Estimator:
    """The continuous-discrete EKF as a plain ``Estimator``: Joseph update at each sample, the
    moment ODEs integrated by diffrax between samples (``config.solver``, ``config.substeps``)."""
    C, R, Q = jnp.asarray(system.C), jnp.asarray(config.R), jnp.asarray(config.Q)
    f = _model(system, config.use_input)
    solver = SOLVERS[config.solver]()

    def moments(t, state, u):
        x, P = state
        F, fx = jax.jacfwd(lambda z: (f(z, u), f(z, u)), has_aux=True)(x)
        FP = F @ P
        return fx, FP + FP.T + Q

    term = diffrax.ODETerm(moments)

    def init(x0):
        return EKFState(x0, jnp.asarray(config.P0))

    def step(state, obs):
        x, P, r, nis = _update(state.x, state.P, obs.y, C, R)
        sol = diffrax.diffeqsolve(
            term, solver, 0.0, config.dt, config.dt / config.substeps, (x, P), args=obs.u,
            saveat=diffrax.SaveAt(t1=True), stepsize_controller=diffrax.ConstantStepSize(),
            max_steps=config.substeps, throw=False,
        )
        xn, Pn = (a[-1] for a in sol.ys)
        return EKFState(xn, _sym(Pn)), StepOutput(x, _diagnostics(r, nis))

    return Estimator(init, step, system.n_states, system.n_outputs, system.n_inputs, "ekf-cd")


# ---------------------------------------------------------------------------------------------
# seeds-last fast path


class EKFBatchState(NamedTuple):
    """Seeds last: x (n, S); P as ``_batch.sym_pack_rows`` chunks of its upper triangle."""

    x: jax.Array
    P: tuple


def model_jacobian(fun, n: int, args: tuple) -> Callable:
    """x (n entries) -> (fun(x) (m entries), its Jacobian (m x n entries)) for fun (n,) -> (m,)
    per seed, ``args`` shared by every seed; traced once here.

    Entry by entry (``_entrywise``: the Jacobian's zeros and constants folded while tracing,
    nothing guessed from samples); what ``_entrywise`` does not cover runs under ``vmap`` over
    the seeds, equation by equation (``jacobian_note`` names it).
    """
    ew = EW.value_and_jacobian_fn(fun, n, *args)
    return lambda x: ew(x, *args)


def jacobian_note(label: str, fun, n: int, *example_args) -> tuple[str, ...]:
    """() where ``model_jacobian(fun, n, args)`` runs entry by entry, else a one-line note of
    the fallback (for a run's diagnostics). Traces fun only: call it when building a filter."""
    why = EW.jacobian_uncovered(fun, n, *example_args)
    return () if why is None else (f"{label}: {why}",)


def model_args(system, config: EKFConfig) -> tuple:
    """Example input arguments of the model (u (s,), or none without the input term)."""
    return (jnp.zeros(system.n_inputs),) if config.use_input and system.n_inputs else ()


def euler_transition(f, dt: float) -> Callable:
    """The Euler transition z + dt f(z, u) as ``tr(z, *u)`` (u given, or none: no input term)."""

    def tr(z, *uu):
        return z + dt * f(z, uu[0] if uu else None)

    return tr


def euler_predict(system, config: EKFConfig, f) -> Callable:
    """The EKF's (and the IEKF's) time update on seeds-last entries: x+ = x + dt f(x, u),
    P+ = A P A^T + Q dt with A the Jacobian of the transition."""
    Qm = B.const(np.asarray(config.Q) * config.dt)
    tr = euler_transition(f, config.dt)

    def predict(xv, P, u):
        with_u = bool(config.use_input and system.n_inputs and u is not None)
        fx, A = model_jacobian(tr, len(xv), (u,) if with_u else ())(xv)
        return fx, B.madd(B.sandwich(B.barrier(A), P), Qm)

    return predict


def _batch_update(xv, P, Y, Cm, Rm):
    """Joseph update on seeds-last entries: (x+, P+ (symmetric), innovation, NIS)."""
    n = len(xv)
    r = B.vsub(Y, B.matvec(Cm, xv))
    PCt = B.matmul_t(P, Cm)
    S = B.madd(B.matmul_t_sym(Cm, B.transpose(PCt)), Rm)
    Sinv = B.inverse(S) if len(S) <= 3 else B.solve_spd(S, B.eye(len(S)))
    K, r, Sinv = B.barrier((B.matmul(PCt, Sinv), r, Sinv))
    nis = B.dot(r, B.matvec(Sinv, r))
    L = B.msub(B.eye(n), B.matmul(K, Cm))
    P = B.madd(B.sandwich(L, P), B.matmul_t_sym(B.matmul(K, Rm), K))
    return B.vadd(xv, B.matvec(K, r)), P, r, nis


_staged_step = staged_step  # the name the UKF and IEKF modules import


def _seeds_last(system, config: EKFConfig, predict, name: str,
                notes: tuple[str, ...] = ()) -> SeedsLastEstimator:
    Cm, Rm = B.const(np.asarray(system.C)), B.const(config.R)
    P0 = np.asarray(config.P0)

    def raw_step(x, Pc, y, u):
        xv, P, r, nis = _batch_update(B.vec(x), B.sym_unpack_rows(Pc), B.vec(y), Cm, Rm)
        xv, P = B.barrier((xv, P))
        xn, Pn = predict(xv, P, u)
        return (B.vec_to_array(xn), B.sym_pack_rows(Pn), B.vec_to_array(xv),
                B.vec_to_array(r), B.vec_to_array((nis,))[0])

    cache: dict = {}

    def init(x0, n_seeds):
        return EKFBatchState(jnp.broadcast_to(x0[:, None], (x0.shape[0], n_seeds)),
                             B.sym_pack_rows_numpy(P0, n_seeds))

    def step(state, obs):
        xn, Pn, xf, r, nis = staged_step(raw_step, cache, state.x, state.P, obs.y, obs.u)
        return EKFBatchState(xn, Pn), StepOutput(xf, _diagnostics(r, nis))

    return SeedsLastEstimator(init, step, system.n_states, system.n_outputs, system.n_inputs,
                              name, notes)


def ekf_seeds_last(system, config: EKFConfig) -> SeedsLastEstimator:
    """``ekf`` in the seeds-last layout (run with ``_batch_run.run_seeds_last``)."""
    f = _model(system, config.use_input)
    notes = jacobian_note("transition", euler_transition(f, config.dt), system.n_states,
                          *model_args(system, config))
    return _seeds_last(system, config, euler_predict(system, config, f), "ekf", notes)


def ekf_cd_seeds_last(system, config: EKFConfig) -> SeedsLastEstimator:
    """``ekf_cd`` in the seeds-last layout: the same diffrax tableau, stage by stage."""
    f = _model(system, config.use_input)
    Qm = B.const(config.Q)
    tab = B.tableau_of(SOLVERS[config.solver]())
    h = config.dt / config.substeps

    def fz(z, *uu):
        return f(z, uu[0] if uu else None)

    def predict(xv, P, u):
        with_u = bool(config.use_input and system.n_inputs and u is not None)
        args = (u,) if with_u else ()
        n = len(xv)
        jac = model_jacobian(fz, n, args)

        def moments(state):
            x, Pu = state  # Pu: the upper triangle of P, in _batch.sym_index order
            Pm = B.sym_from_upper(Pu)
            fx, F = jac(x)
            F = B.barrier(F)
            FP = B.matmul(F, Pm)
            dP = tuple(B.add(B.add(FP[i][j], FP[j][i]), Qm[i][j]) for i, j in B.sym_index(n))
            return fx, dP

        state = (xv, B.sym_upper(P))
        for _ in range(config.substeps):
            state = B.rk_step(moments, state, h, tab)
        return state[0], B.sym_from_upper(state[1])

    notes = jacobian_note("vector field", fz, system.n_states, *model_args(system, config))
    return _seeds_last(system, config, predict, "ekf-cd", notes)
