"""The UKF: linear-system Kalman filter, paper scenario vs EKF (fast path: test_seeds_last_of)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs import JaxobsError
from jaxobs.estimators._batching.run import run_seeds_last
from jaxobs.estimators.base import Observation, run
from jaxobs.estimators.ekf import config_for, ekf_config, ekf_seeds_last
from jaxobs.estimators.ukf import (
    UKFParams,
    sigma_weights,
    ukf,
    ukf_seeds_last,
    unscented_transform,
)
from jaxobs.metrics import l2_error
from jaxobs.simulate import paper_scenario, simulate
from jaxobs.systems.base import ControlAffineSystem


def end_effector(x):
    """A nonlinear measurement: the tip of the arm for unit links, (4,) -> (2,)."""
    return jnp.stack([jnp.sin(x[0]) + jnp.sin(x[1]), jnp.cos(x[0]) + jnp.cos(x[1])])


def noisy_tip(tr, scale=0.05, seed=3):
    """Measurements h(x) + v of the truth in ``tr``: (S, N+1, 2)."""
    v = np.random.default_rng(seed).normal(size=tr.y.shape)
    return jax.vmap(jax.vmap(end_effector))(tr.x) + scale * v


# ---------------------------------------------------------------------------------------------
# sigma points


@pytest.mark.parametrize("params", [UKFParams(), UKFParams(1e-3, 2.0, 0.0),
                                    UKFParams(0.5, 0.0, 3.0)])
def test_sigma_points_reproduce_mean_and_covariance(params):
    w = sigma_weights(4, params)
    assert abs(sum(w.wm) - 1.0) < 1e-9
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 4))
    P = a @ a.T + 0.1 * np.eye(4)
    x = rng.normal(size=4)
    M = rng.normal(size=(3, 4))
    mean, cov, cross = unscented_transform(lambda z: M @ z, jnp.asarray(x), jnp.asarray(P), w)
    np.testing.assert_allclose(mean, M @ x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(cov, M @ P @ M.T, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(cross, P @ M.T, rtol=1e-8, atol=1e-8)


def test_bad_parameters_are_named():
    with pytest.raises(JaxobsError, match="alpha"):
        sigma_weights(4, UKFParams(alpha=0.0))
    with pytest.raises(JaxobsError, match="kappa"):
        sigma_weights(4, UKFParams(kappa=-4.0))
    with pytest.raises(JaxobsError, match="beta"):
        sigma_weights(4, UKFParams(beta=float("nan")))
    sc = paper_scenario(t_final=0.01)
    cfg = config_for(sc)
    with pytest.raises(JaxobsError, match=r"measurement: expected h\(x\) of shape \(2,\)"):
        ukf(sc.system, cfg, measurement=lambda x: x[:3])
    with pytest.raises(JaxobsError, match="measurement"):
        ukf_seeds_last(sc.system, cfg, measurement=lambda x: x @ np.ones((3, 2)))
    with pytest.raises(JaxobsError, match="y: expected shape"):
        run_seeds_last(ukf_seeds_last(sc.system, cfg), np.zeros((2, 5, 3)), np.arange(5) * 1e-3)


# ---------------------------------------------------------------------------------------------
# linear system: the UKF is the Kalman filter


def linear_problem(n_steps=400, seed=1):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(4, 4)) - 2.0 * np.eye(4)
    Bu = rng.normal(size=(4, 2))
    C = rng.normal(size=(2, 4))
    sysm = ControlAffineSystem(lambda x: jnp.asarray(A) @ x, lambda x: jnp.asarray(Bu), C,
                               n_inputs=2)
    dt = 0.01
    Ad, Bd = np.eye(4) + dt * A, dt * Bu
    Qd = np.diag([1e-4, 2e-4, 3e-4, 4e-4])
    R = np.array([[0.05, 0.01], [0.01, 0.08]])
    u = rng.normal(size=(n_steps + 1, 2))
    x = np.zeros((n_steps + 1, 4))
    x[0] = rng.normal(size=4)
    for k in range(n_steps):
        x[k + 1] = Ad @ x[k] + Bd @ u[k] + rng.multivariate_normal(np.zeros(4), Qd)
    y = x @ C.T + rng.multivariate_normal(np.zeros(2), R, size=n_steps + 1)
    return sysm, dt, Ad, Bd, C, Qd, R, u, y


def kalman_filter(Ad, Bd, C, Qd, R, P0, x0, u, y):
    """Reference (numpy): update with y_k, report x_{k|k}, predict with u_k."""
    x, P = x0.copy(), P0.copy()
    out = []
    for k in range(y.shape[0]):
        K = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
        x = x + K @ (y[k] - C @ x)
        P = (np.eye(len(x)) - K @ C) @ P
        out.append(x.copy())
        x = Ad @ x + Bd @ u[k]
        P = Ad @ P @ Ad.T + Qd
    return np.array(out)


@pytest.mark.parametrize("params", [UKFParams(), UKFParams(0.3, 2.0, 1.0)])
def test_ukf_equals_kalman_filter_on_linear_system(params):
    sysm, dt, Ad, Bd, C, Qd, R, u, y = linear_problem()
    P0 = np.diag([1.0, 0.5, 2.0, 1.5])
    x0 = np.array([0.1, -0.2, 0.3, 0.0])
    ref = kalman_filter(Ad, Bd, C, Qd, R, P0, x0, u, y)
    cfg = ekf_config(sysm, dt, Qd / dt, R, P0)  # Q is an intensity: Q dt per step
    t = np.arange(y.shape[0]) * dt
    plain = run(ukf(sysm, cfg, params), y, t, u, x0)
    np.testing.assert_allclose(plain.x_hat, ref, rtol=0, atol=1e-10)
    fast = run_seeds_last(ukf_seeds_last(sysm, cfg, params), y[None], t, u, x0)
    np.testing.assert_allclose(fast.x_hat[0], ref, rtol=0, atol=1e-10)


# ---------------------------------------------------------------------------------------------
# the paper's scenario


@pytest.fixture(scope="module")
def paper_runs():
    sc = paper_scenario()
    tr = simulate(sc, 4)
    cfg = config_for(sc)  # Q = 0.1 dt I (0.1 dt^2 I per step), R = 0.1 I, P0 = I
    u_est = run_seeds_last(ukf_seeds_last(sc.system, cfg), tr.y, tr.t, None)
    e_est = run_seeds_last(ekf_seeds_last(sc.system, cfg), tr.y, tr.t, None)
    return sc, tr, cfg, u_est, e_est


def test_ukf_matches_ekf_on_paper_scenario(paper_runs):
    sc, tr, cfg, u_est, e_est = paper_runs
    np.testing.assert_allclose(cfg.Q * sc.dt, 0.1 * sc.dt**2 * np.eye(4), rtol=1e-12)
    e_ukf = l2_error(tr.t, tr.x, u_est.x_hat, (5.0, 15.0))
    e_ekf = l2_error(tr.t, tr.x, e_est.x_hat, (5.0, 15.0))
    assert np.all(np.isfinite(e_ukf))
    rel = np.abs(e_ukf.mean(axis=0) - e_ekf.mean(axis=0)) / e_ekf.mean(axis=0)
    assert np.all(rel < 0.03), rel
    assert np.all(np.abs(e_ukf - e_ekf) < 6e-4)  # per seed, the peer's agreement on seed 0
    assert np.all((e_ukf > 0.005) & (e_ukf < 0.1))  # the paper's EKF row is 0.03..0.04


def assert_covariances_stay_positive_definite(est, t, y, u):
    """Every predicted P of a plain run (one seed, y (N+1, p)) is symmetric positive definite."""

    @jax.jit
    def covariances(obs):
        def body(state, o):
            state, _ = est.step(state, Observation(*o))
            return state, state.P

        return jax.lax.scan(body, est.init(jnp.zeros(est.n_states)), obs)[1]

    P = np.asarray(covariances((t, y, u)))
    assert P.shape == (t.shape[0], est.n_states, est.n_states)
    np.testing.assert_array_equal(P, np.swapaxes(P, 1, 2))
    assert np.min(np.linalg.eigvalsh(P)) > 0


def test_covariance_stays_positive_definite(paper_runs):
    sc, tr, cfg, _, _ = paper_runs
    assert tr.t.shape == (15001,)
    assert_covariances_stay_positive_definite(ukf(sc.system, cfg), tr.t, tr.y[0], tr.u)
