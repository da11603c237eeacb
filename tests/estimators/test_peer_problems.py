"""Standard problems from the peers' own tests and demos, through jaxobs's public API, each
compared with filterpy or dynamax on the same measurements (issue 17's Must show):

- the radar slant-range tracker of filterpy's EKF and UKF tests (discrete model, h = range);
- the pendulum measured through sin(angle) of dynamax's EKF demo;
- the univariate nonstationary growth model (discrete, h = x^2 / 20, forcing 8 cos(1.2 k));
- Lorenz-63 observed every 0.25 s, the filters' transition by RK4 substeps;
- a forced Van der Pol oscillator (the forcing as the input u(t)).

Conventions where the peers differ (each shown by the comparison that accounts for it):
dynamax's predict from t_k to t_{k+1} reads inputs[k + 1], jaxobs's reads u_k (the input held
over [t_k, t_{k+1})): dynamax gets the inputs shifted by one. filterpy's UKF updates with the
sigma points it propagated in ``predict`` (not redrawn from the predicted mean and covariance,
which also hold Q); jaxobs (and dynamax) redraw them: filterpy's are redrawn here before each
update. Horizons are short (tens of steps) to keep the suite fast.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

from jaxobs.estimators import ekf as E
from jaxobs.estimators import iekf as IE
from jaxobs.estimators import ukf as UK
from jaxobs.estimators.base import run, run_batched
from jaxobs.simulate import Scenario, simulate
from jaxobs.study.montecarlo import montecarlo
from jaxobs.systems.model import StateSpaceModel

# ------------------------------------------------------------------ the radar tracker (filterpy)

RADAR_DT = 0.05
RADAR_F = np.eye(3) + RADAR_DT * np.array([[0.0, 1, 0], [0, 0, 0], [0, 0, 0]])


def slant_range(x, u=None):
    return jnp.sqrt(x[0] ** 2 + x[2] ** 2)[None]


def radar(E_map=None, D_map=None):
    """x = (horizontal distance, velocity, altitude), constant velocity; y = slant range."""
    return StateSpaceModel(lambda x, u: jnp.asarray(RADAR_F) @ x, n_states=3,
                           measurement=slant_range, time="discrete", E=E_map, D=D_map,
                           state_names=("distance", "velocity", "altitude"))


def radar_data(n1=40, seed=0):
    """filterpy's DummyRadar: velocity 100 + N(0, 5^2), altitude 1000 + N(0, 10^2), range error
    proportional to the range."""
    rng = np.random.default_rng(seed)
    vel, alt = 100 + 5 * rng.normal(), 1000 + 10 * rng.normal()
    pos = vel * RADAR_DT * np.arange(n1)
    rng_true = np.sqrt(pos**2 + alt**2)
    return np.arange(n1) * RADAR_DT, (rng_true + rng_true * 0.05 * rng.normal(size=n1))[:, None]


def test_radar_ekf_equals_filterpy():
    t, y = radar_data()
    Q, R, P0, x0 = np.diag([0.0, 1, 1]) * 0.001, 10.0, 50 * np.eye(3), np.array([-10.0, 90, 1100])
    model = radar()
    got = run(E.ekf(model, E.ekf_config(model, RADAR_DT, Q, R, P0)), y, t, x0_hat=x0).x_hat

    def jac(x):
        d = np.hypot(x[0], x[2])
        return np.array([[x[0] / d, 0.0, x[2] / d]])

    kf = ExtendedKalmanFilter(dim_x=3, dim_z=1)
    kf.x, kf.P, kf.R, kf.Q, kf.F = x0.copy(), P0.copy(), np.array([[R]]), Q, RADAR_F
    want = []
    for z in y:
        kf.update(z, jac, lambda x: np.array([np.hypot(x[0], x[2])]))
        want.append(kf.x.copy())
        kf.predict()
    assert np.max(np.abs(got - np.array(want))) <= 1e-8


def test_radar_ukf_equals_filterpy():
    t, y = radar_data(seed=1)
    Q, R, P0, x0 = 0.01 * np.eye(3), 10.0, 100 * np.eye(3), np.array([0.0, 90, 1100])
    model = radar()
    got = run(UK.ukf(model, E.ekf_config(model, RADAR_DT, Q, R, P0)), y, t, x0_hat=x0).x_hat

    points = MerweScaledSigmaPoints(3, alpha=1.0, beta=2.0, kappa=0.0)  # UKFParams()'s set
    kf = UnscentedKalmanFilter(3, 1, RADAR_DT, fx=lambda x, dt: RADAR_F @ x,
                               hx=lambda x: np.array([np.hypot(x[0], x[2])]), points=points)
    kf.x, kf.P, kf.Q, kf.R = x0.copy(), P0.copy(), Q, np.array([[R]])
    want = []
    for k, z in enumerate(y):
        if k:
            kf.predict()
        kf.sigmas_f = points.sigma_points(kf.x, kf.P)  # redrawn (module docstring)
        kf.update(z)
        want.append(kf.x.copy())
    assert np.max(np.abs(got - np.array(want))) <= 1e-8


def test_iekf_beats_ekf_on_the_range_tracker_started_far_from_the_truth():
    """A target at constant velocity in the plane, ranged (sd 1) by two stations 60 apart,
    the start 50 off with a wide prior: over 200 seeds (10 steps) the EKF's first updates
    follow the range linearized at the far start, the IEKF's (5 Gauss-Newton steps) reach the
    ranges' intersection. Measured through montecarlo (same seeds, RMS over 0..1 s, median):
    EKF (2.15, 2.47), IEKF (0.61, 0.45); here the per-seed filters under vmap (cheaper to
    compile)."""
    stations = jnp.array([[0.0, 0.0], [60.0, 0.0]])
    F = np.eye(4) + 0.1 * np.eye(4, k=2)
    model = StateSpaceModel(
        lambda x, u: jnp.asarray(F) @ x, n_states=4, time="discrete",
        measurement=lambda x, u: jnp.sqrt(jnp.sum((x[None, :2] - stations) ** 2, axis=1)),
        E=np.hstack([np.diag([0, 0, 1.0, 1.0]), np.zeros((4, 2))]),
        D=np.hstack([np.zeros((2, 4)), np.eye(2)]))
    sc = Scenario(model, [20.0, 40.0, 1.0, -1.0], 0.1, 1.0, "paper",
                  np.diag([0, 0, 0.01, 0.01, 1.0, 1.0]))
    tr = simulate(sc, 200)
    cfg = E.config_for(sc, P0=np.diag([40.0**2] * 2 + [4, 4]))
    x0_hat = np.array([-10.0, 70.0, 0, 0])
    med = {}
    for name, est in (("ekf", E.ekf(model, cfg)), ("iekf", IE.iekf(model, cfg, 5))):
        x_hat = run_batched(est, tr.y, tr.t, x0_hat=x0_hat).x_hat
        assert np.all(np.isfinite(x_hat))
        med[name] = np.median(np.sqrt(np.mean((x_hat - tr.x) ** 2, axis=1)), axis=0)
    assert np.all(med["iekf"][:2] < 0.5 * med["ekf"][:2]), med


# --------------------------------------------------------------- dynamax's problems

#: dynamax's psd_solve adds 1e-9 I to every innovation covariance it solves with: jaxobs is
#: given R + 1e-9 I where it is compared with dynamax (measured without it: the UNGM's slope of
#: up to 25 grows that 1e-9 to 2.5e-7 over 31 steps)
BOOST = 1e-9


def dynamax_filter(f, h, Qd, R, m0, P0, y, inputs=None, ukf=False):
    nl = pytest.importorskip("dynamax.nonlinear_gaussian_ssm")
    inputs = None if inputs is None else jnp.asarray(inputs)
    params = nl.ParamsNLGSSM(initial_mean=jnp.asarray(m0), initial_covariance=jnp.asarray(P0),
                             dynamics_function=f, dynamics_covariance=jnp.asarray(Qd),
                             emission_function=h, emission_covariance=jnp.asarray(R))
    if ukf:
        post = nl.unscented_kalman_filter(params, jnp.asarray(y), nl.UKFHyperParams(1.0, 2.0, 0.0),
                                          inputs=inputs)
    else:
        post = nl.extended_kalman_filter(params, jnp.asarray(y), inputs=inputs)
    return np.asarray(post.filtered_means)


PEND_DT, G = 0.0125, 9.8
PEND_QD = np.array([[PEND_DT**3 / 3, PEND_DT**2 / 2], [PEND_DT**2 / 2, PEND_DT]])


def pendulum_data(n1=80, seed=0):
    rng = np.random.default_rng(seed)
    x, xs = np.array([1.5, 0.0]), []
    L = np.linalg.cholesky(PEND_QD)
    for _ in range(n1):
        xs.append(x)
        x = (np.array([x[0] + x[1] * PEND_DT, x[1] - G * np.sin(x[0]) * PEND_DT])
             + L @ rng.normal(size=2))
    xs = np.array(xs)
    return np.arange(n1) * PEND_DT, xs, np.sin(xs[:, :1]) + 0.3 * rng.normal(size=(n1, 1))


@pytest.mark.parametrize("form", ["ekf", "ukf"])
def test_pendulum_sin_measurement_equals_dynamax(form):
    """dynamax's demo: the Euler map of x' = (x2, -g sin x1), y = sin x1; jaxobs's continuous
    model with its default Euler transition and the intensity Q = Q_d / dt."""
    t, _, y = pendulum_data()
    model = StateSpaceModel(lambda x, u: jnp.array([x[1], -G * jnp.sin(x[0])]), n_states=2,
                            measurement=lambda x, u: jnp.sin(x[:1]))
    cfg = E.ekf_config(model, PEND_DT, PEND_QD / PEND_DT, 0.09 + BOOST, 0.1 * np.eye(2))
    est = UK.ukf(model, cfg) if form == "ukf" else E.ekf(model, cfg)
    got = run(est, y, t, x0_hat=np.array([1.5, 0.0])).x_hat
    want = dynamax_filter(lambda x: jnp.array([x[0] + x[1] * PEND_DT,
                                               x[1] - G * jnp.sin(x[0]) * PEND_DT]),
                          lambda x: jnp.sin(x[:1]), PEND_QD, 0.09 * np.eye(1), [1.5, 0.0],
                          0.1 * np.eye(2), y, ukf=form == "ukf")
    assert np.max(np.abs(got - want)) <= 1e-8


def ungm(E_map=None, D_map=None):
    """x_{k+1} = x/2 + 25 x / (1 + x^2) + u_k (u_k = 8 cos(1.2 k), the forcing), y = x^2 / 20."""
    return StateSpaceModel(lambda x, u: 0.5 * x + 25 * x / (1 + x**2) + u, n_states=1,
                           n_inputs=1, measurement=lambda x, u: x**2 / 20, time="discrete",
                           E=E_map, D=D_map)


def test_ungm_equals_dynamax_with_its_input_convention():
    sc = Scenario(ungm([[1.0, 0.0]], [[0.0, 1.0]]), [0.1], 1.0, 30.0, "paper",
                  np.diag([10.0, 1.0]), input=lambda t: jnp.array([8 * jnp.cos(1.2 * t)]))
    tr = simulate(sc, 1)
    y, u = np.asarray(tr.y[0]), np.asarray(tr.u)
    model = sc.system
    cfg = E.config_for(sc, P0=np.eye(1))
    got = run(E.ekf(model, cfg._replace(R=cfg.R + BOOST)), y, tr.t, u,
              x0_hat=np.array([0.1])).x_hat
    shifted = np.concatenate([u[:1], u[:-1]])  # dynamax's step k -> k+1 reads inputs[k + 1]
    want = dynamax_filter(lambda x, uu: 0.5 * x + 25 * x / (1 + x**2) + uu,
                          lambda x, uu: x**2 / 20, 10 * np.eye(1), np.eye(1), [0.1], np.eye(1),
                          y, inputs=shifted)
    assert np.max(np.abs(got - want)) <= 1e-8
    unshifted = dynamax_filter(lambda x, uu: 0.5 * x + 25 * x / (1 + x**2) + uu,
                               lambda x, uu: x**2 / 20, 10 * np.eye(1), np.eye(1), [0.1],
                               np.eye(1), y, inputs=u)
    assert np.max(np.abs(got - unshifted)) > 1e-3  # the convention matters


LORENZ_DT, LORENZ_SUB = 0.25, 5


def lorenz(x, u=None):
    return jnp.array([10.0 * (x[1] - x[0]), x[0] * (28.0 - x[2]) - x[1],
                      x[0] * x[1] - 8.0 / 3.0 * x[2]])


def rk4_map(x, dt=LORENZ_DT, n=LORENZ_SUB, field=lorenz):
    """n classical RK4 steps over dt (the weights as 1/6, 1/3: jaxobs's "rk4" tableau's
    arithmetic, so that the chaotic system does not grow a rounding difference)."""
    h = dt / n
    for _ in range(n):
        k1 = field(x)
        k2 = field(x + h * (0.5 * k1))
        k3 = field(x + h * (0.5 * k2))
        k4 = field(x + h * k3)
        x = x + h * ((1 / 6) * k1 + (1 / 3) * k2 + (1 / 3) * k3 + (1 / 6) * k4)
    return x


def lorenz_np(x):
    return np.array([10.0 * (x[1] - x[0]), x[0] * (28.0 - x[2]) - x[1],
                     x[0] * x[1] - 8.0 / 3.0 * x[2]])


def test_lorenz63_every_quarter_second_with_rk4_substeps():
    """Truth by RK4 at 2.5 ms plus N(0, 0.01 I) per interval, y = x + N(0, 1 I): jaxobs's EKF
    with the rk4 scheme and 5 substeps follows dynamax's EKF on the RK4 map (RMSE within
    10%), and one Euler step per sample is far worse (the issue's 8.8 against 0.95)."""
    rng = np.random.default_rng(3)
    n1, x = 41, np.array([1.0, 1.0, 25.0])
    xs = []
    for _ in range(n1):
        xs.append(x)
        x = rk4_map(x, LORENZ_DT, 100, lorenz_np) + 0.1 * rng.normal(size=3)
    xs = np.array(xs)
    y = xs + rng.normal(size=xs.shape)
    t = np.arange(n1) * LORENZ_DT
    model = StateSpaceModel(lorenz, n_states=3, C=np.eye(3))
    # the filters' Q_d = I, not the truth's 0.01 I: it also covers the linearization error over
    # 0.25 s (with 0.01 I both jaxobs and dynamax lose the track, RMSE 8.9 against 0.60)
    x0, P0, Qd = np.array([1.0, 1.0, 25.0]), np.eye(3), np.eye(3)

    def rmse(x_hat):
        return float(np.sqrt(np.mean((x_hat[5:] - xs[5:]) ** 2)))

    got = run(E.ekf(model, E.ekf_config(model, LORENZ_DT, Qd / LORENZ_DT, 1.0 + BOOST, P0,
                                        scheme="rk4", substeps=LORENZ_SUB)),
              y, t, x0_hat=x0).x_hat
    want = dynamax_filter(rk4_map, lambda z: z, Qd, np.eye(3), x0, P0, y)
    # 3e-10 measured: dynamax solves with S + 1e-9 I but updates P - K S K^T with S itself
    # (its covariance off by K 1e-9 K^T a step; jaxobs's Joseph form with R + 1e-9 I is not)
    assert np.max(np.abs(got - want)) <= 1e-8
    assert abs(rmse(got) / rmse(want) - 1) <= 0.10
    euler = run(E.ekf(model, E.ekf_config(model, LORENZ_DT, Qd / LORENZ_DT, 1.0, P0)),
                y, t, x0_hat=x0).x_hat
    print(f"lorenz RMSE: rk4 {rmse(got):.3f}, dynamax {rmse(want):.3f}, euler {rmse(euler):.3f}")
    assert rmse(euler) > 2 * rmse(got), (rmse(euler), rmse(got))


def test_forced_van_der_pol_equals_filterpy():
    """x' = (x2, (1 - x1^2) x2 - x1 + u), u(t) = 1.2 cos(0.6 t), y = x1: the EKF with two RK4
    substeps; filterpy's EKF with that map as its predict_x and its Jacobian as F."""
    dt, n1 = 0.1, 60
    model = StateSpaceModel(lambda x, u: jnp.array([x[1], (1 - x[0] ** 2) * x[1] - x[0] + u[0]]),
                            n_states=2, n_inputs=1, C=[[1.0, 0.0]], E=np.eye(3)[:2],
                            D=np.eye(3)[2:])
    sc = Scenario(model, [2.0, 0.0], dt, dt * (n1 - 1), "paper", np.diag([0.01, 0.01, 0.04]),
                  input=lambda t: jnp.array([1.2 * jnp.cos(0.6 * t)]), scheme="rk4", substeps=2)
    tr = simulate(sc, 1)
    cfg = E.config_for(sc, P0=np.eye(2))
    assert (cfg.scheme, cfg.substeps) == ("rk4", 2)  # the truth's scheme
    got = run(E.ekf(model, cfg), tr.y[0], tr.t, tr.u, x0_hat=np.array([1.0, 0.5])).x_hat
    F = jax.jit(E.transition_of(model, cfg))
    A = jax.jit(jax.jacfwd(F))
    kf = ExtendedKalmanFilter(dim_x=2, dim_z=1)
    kf.x, kf.P, kf.R, kf.Q = np.array([1.0, 0.5]), np.eye(2), np.asarray(cfg.R), cfg.Q * dt
    want = []
    for k in range(n1):
        kf.update(np.asarray(tr.y[0, k]), lambda x: np.array([[1.0, 0.0]]), lambda x: x[:1])
        want.append(kf.x.copy())
        uk = tr.u[k]
        kf.F = np.asarray(A(kf.x, uk))

        def predict_x(u=0, uk=uk):  # filterpy's hook for a nonlinear x_{k+1} = F(x_k, u_k)
            kf.x = np.asarray(F(kf.x, uk))

        kf.predict_x = predict_x
        kf.predict()
    assert np.max(np.abs(got - np.array(want))) <= 1e-8
    err = np.sqrt(np.mean((np.asarray(got) - np.asarray(tr.x[0])) ** 2))
    assert err < 0.3, err


# ------------------------------------------------ every problem through montecarlo, 200 seeds


def radar_scenario():
    """The radar tracker as a truth: velocity and altitude random walks, range sd 10."""
    E_map = np.hstack([np.diag([0.0, 1.0, 1.0]), np.zeros((3, 1))])
    D_map = np.hstack([np.zeros((1, 3)), np.eye(1)])
    return Scenario(radar(E_map, D_map), [0.0, 100.0, 1000.0], RADAR_DT, 20 * RADAR_DT, "paper",
                    np.diag([0.0, 0.01, 0.01, 100.0]))


def pendulum_scenario():
    model = StateSpaceModel(lambda x, u: jnp.array([x[1], -G * jnp.sin(x[0])]), n_states=2,
                            measurement=lambda x, u: jnp.sin(x[:1]))
    return Scenario(model, [1.5, 0.0], PEND_DT, 40 * PEND_DT, "paper", np.diag([0.0, 0.1, 0.09]))


def ungm_scenario():
    return Scenario(ungm([[1.0, 0.0]], [[0.0, 1.0]]), [0.1], 1.0, 20.0, "paper",
                    np.diag([1.0, 1.0]), input=lambda t: jnp.array([8 * jnp.cos(1.2 * t)]))


def lorenz_scenario():
    """Lorenz-63 sampled every 0.25 s for 2 s, truth and filters by 2 RK4 substeps (5, as in the
    dynamax comparison, compiles 4x longer here)."""
    return Scenario(StateSpaceModel(lorenz, n_states=3, C=np.eye(3)), [1.0, 1.0, 25.0],
                    LORENZ_DT, 2.0, "paper", np.diag([0.04] * 3 + [1.0] * 3), scheme="rk4",
                    substeps=2)


def van_der_pol_scenario():
    model = StateSpaceModel(lambda x, u: jnp.array([x[1], (1 - x[0] ** 2) * x[1] - x[0] + u[0]]),
                            n_states=2, n_inputs=1, C=[[1.0, 0.0]], E=np.eye(3)[:2],
                            D=np.eye(3)[2:])
    return Scenario(model, [2.0, 0.0], 0.1, 3.0, "paper", np.diag([0.01, 0.01, 0.04]),
                    input=lambda t: jnp.array([1.2 * jnp.cos(0.6 * t)]), scheme="rk4",
                    substeps=2)


@pytest.mark.parametrize("problem, estimator, x0_hat, P0, ratio", [
    ("radar", "ekf", [-10.0, 90.0, 1100.0], np.diag([50.0, 50.0, 2500.0]), 0.5),
    ("pendulum", "ukf", [1.0, 0.0], np.diag([0.5, 1.0]), 0.5),
    ("ungm", "ekf", [0.1], np.eye(1), 0.95),
    ("ungm", "ukf", [0.1], np.eye(1), 0.8),
    ("lorenz", "ekf", [3.0, 3.0, 20.0], 10 * np.eye(3), 0.5),
    ("van der pol", "iekf", [1.0, 0.5], np.eye(2), 0.5),
])
def test_problem_through_montecarlo(problem, estimator, x0_hat, P0, ratio):
    """200 seeds of each problem (8 to 40 steps) through montecarlo, started off the truth: no
    seed diverges, and the median L2 error (the norm over the states) is below ``ratio`` times
    that of the prior mean x0_hat held for the whole run, on the same seeds. Measured: radar 18
    against 120, pendulum 0.28 / 1.9, Lorenz 2.1 / 20, Van der Pol 0.27 / 2.1; the UNGM's
    y = x^2 / 20 does not tell the sign of x, and the Gaussian filters do little better than
    the prior there (ekf 38, ukf 31 against 43: the UKF ahead, as in the literature)."""
    from jaxobs.metrics import window_weights

    sc = {"radar": radar_scenario, "pendulum": pendulum_scenario, "ungm": ungm_scenario,
          "lorenz": lorenz_scenario, "van der pol": van_der_pol_scenario}[problem]()
    seeds = 200
    out = montecarlo(estimator, scenario=sc, seeds=seeds, windows=[(0.0, sc.t_final)],
                     chunk=seeds, x0_hat=np.asarray(x0_hat), P0=P0,
                     trajectories=range(seeds))
    assert out["diverged"] == 0 and out["seeds"] == seeds
    assert out["filter"]["P0"] == np.asarray(P0).tolist()
    t, _, _ = out["trajectories"][0]
    w = window_weights(t, [(0.0, sc.t_final)])[0]
    x = np.stack([out["trajectories"][s][1] for s in range(seeds)])
    prior = np.sqrt(np.einsum("smn,m->sn", (x - np.asarray(x0_hat)) ** 2, w))
    got = np.linalg.norm(out["windows"][f"0-{sc.t_final:g}"]["median"])
    want = np.linalg.norm(np.median(prior, axis=0))
    assert got < ratio * want, (got, want)
