"""The iterated EKF: one iteration is the EKF, the iterations reach the MAP update, SPD covariance,
seeds-last vs plain vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from jaxobs import JaxobsError
from jaxobs.estimators._batching.run import run_seeds_last
from jaxobs.estimators.base import run, run_batched
from jaxobs.estimators.ekf import config_for, ekf, ekf_seeds_last, transition_of
from jaxobs.estimators.iekf import iekf, iekf_seeds_last
from jaxobs.estimators.updates import extended_update
from jaxobs.simulate import paper_scenario, simulate
from tests.estimators.test_ukf import (
    assert_covariances_stay_positive_definite,
    end_effector,
    noisy_tip,
)


@pytest.fixture(scope="module")
def paper():
    sc = paper_scenario()
    return sc, simulate(sc, 4), config_for(sc)


def test_one_iteration_is_the_ekf(paper):
    sc, tr, cfg = paper
    ekf_plain = run_batched(ekf(sc.system, cfg), tr.y, tr.t, tr.u)
    ekf_fast = run_seeds_last(ekf_seeds_last(sc.system, cfg), tr.y, tr.t, None)
    plain = run_batched(iekf(sc.system, cfg, 1), tr.y, tr.t, tr.u)
    fast = run_seeds_last(iekf_seeds_last(sc.system, cfg, 1), tr.y, tr.t, None)
    np.testing.assert_allclose(plain.x_hat, ekf_plain.x_hat, rtol=0, atol=1e-10)
    np.testing.assert_allclose(plain.diagnostics["nis"], ekf_plain.diagnostics["nis"],
                               rtol=1e-10)
    np.testing.assert_allclose(fast.x_hat, ekf_fast.x_hat, rtol=0, atol=1e-10)
    np.testing.assert_allclose(fast.x_hat, plain.x_hat, rtol=0, atol=1e-10)
    # with the linear output every iteration count is the EKF (the Gauss-Newton fixed point)
    three = run_seeds_last(iekf_seeds_last(sc.system, cfg, 3), tr.y, tr.t, None)
    np.testing.assert_allclose(three.x_hat, ekf_fast.x_hat, rtol=0, atol=1e-10)


def reference_ekf(F, h, Qd, R, P0, x0, u, y):
    """A textbook EKF with a nonlinear h (numpy, Jacobians by jacfwd): update, report, predict."""
    Hf, Af = jax.jit(jax.jacfwd(h)), jax.jit(jax.jacfwd(F))
    hj, Fj = jax.jit(h), jax.jit(F)
    x, P = np.asarray(x0, float), np.asarray(P0, float)
    out = []
    for k in range(y.shape[0]):
        H = np.asarray(Hf(x))
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (y[k] - np.asarray(hj(x)))
        L = np.eye(4) - K @ H
        P = L @ P @ L.T + K @ R @ K.T
        out.append(x.copy())
        A = np.asarray(Af(x, u[k]))
        x = np.asarray(Fj(x, u[k]))
        P = A @ P @ A.T + Qd
    return np.array(out)


def test_one_iteration_is_the_ekf_with_nonlinear_measurement():
    sc = paper_scenario(t_final=0.3)
    tr = simulate(sc, 1)
    cfg = config_for(sc)
    y = np.asarray(noisy_tip(tr))[0]
    ref = reference_ekf(transition_of(sc.system, cfg), end_effector, cfg.Q * sc.dt,
                        np.asarray(cfg.R), np.asarray(cfg.P0), np.zeros(4), tr.u, y)
    got = run(iekf(sc.system, cfg, 1, measurement=end_effector), y, tr.t, tr.u)
    np.testing.assert_allclose(got.x_hat, ref, rtol=0, atol=1e-10)


def test_iterations_reach_the_map_update():
    """With a nonlinear h the iterations converge to the minimiser of the update's objective."""
    rng = np.random.default_rng(5)
    x_pred = np.array([0.8, -0.4, 0.1, 0.2])
    a = rng.normal(size=(4, 4))
    P = 0.3 * (a @ a.T) + 0.05 * np.eye(4)
    R = 0.01 * np.eye(2)
    y = np.asarray(end_effector(jnp.asarray(x_pred + np.array([0.5, -0.4, 0.0, 0.0]))))
    Pi, Ri = np.linalg.inv(P), np.linalg.inv(R)

    def objective(x):
        e = y - np.asarray(end_effector(jnp.asarray(x)))
        d = x - x_pred
        return e @ Ri @ e + d @ Pi @ d

    best = minimize(objective, x_pred, method="BFGS", options={"gtol": 1e-12}).x
    upd = jax.jit(lambda it: extended_update(jnp.asarray(x_pred), jnp.asarray(P),
                                             jnp.asarray(y), None, lambda x, u: end_effector(x),
                                             jnp.asarray(R), it),
                  static_argnums=0)
    x1, *_ = upd(1)
    x12, *_, last = upd(12)  # (x+, P+, r, NIS, S, step)
    np.testing.assert_allclose(x12, best, atol=1e-6)
    assert float(last) < 1e-10  # the Gauss-Newton steps have converged
    assert np.max(np.abs(np.asarray(x1) - best)) > 1e-2  # one step (the EKF) is far from it
    assert objective(np.asarray(x12)) < objective(np.asarray(x1))


def test_covariance_stays_positive_definite_over_15000_steps(paper):
    sc, tr, cfg = paper
    assert tr.t.shape == (15001,)
    assert_covariances_stay_positive_definite(iekf(sc.system, cfg, 2), tr.t, tr.y[0], tr.u)


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_bad_iterations_are_named(bad):
    sc = paper_scenario(t_final=0.01)
    with pytest.raises(JaxobsError, match="iterations"):
        iekf(sc.system, config_for(sc), bad)
    with pytest.raises(JaxobsError, match="iterations"):
        iekf_seeds_last(sc.system, config_for(sc), bad)
