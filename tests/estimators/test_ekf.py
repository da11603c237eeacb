"""The EKFs: a linear Kalman filter on a linear system, autodiff Jacobians, covariance over 15000
steps, the paper scenario, and bad input (seeds-last vs plain: test_seeds_last_of.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxobs import JaxobsError
from jaxobs.estimators import ekf as E
from jaxobs.estimators._batching import entrywise as EW
from jaxobs.estimators._batching.run import run_seeds_last
from jaxobs.estimators.base import Observation, run
from jaxobs.metrics import error_summary
from jaxobs.simulate import paper_scenario, simulate
from jaxobs.systems.base import ControlAffineSystem

A_LIN = np.array([[0.0, 1.0], [-4.0, -0.6]])
C_LIN = np.array([[1.0, 0.0]])


def linear_system():
    return ControlAffineSystem(lambda x: jnp.asarray(A_LIN) @ x, None, C_LIN, name="oscillator")


def linear_data(n_seeds=3, n_steps=400, dt=0.01, seed=0):
    """Noisy measurements of the oscillator: y (S, N+1, 1)."""
    rng = np.random.default_rng(seed)
    Phi = np.eye(2) + dt * A_LIN
    x = np.zeros((n_seeds, n_steps + 1, 2))
    x[:, 0] = [1.0, -0.5]
    for k in range(n_steps):
        x[:, k + 1] = x[:, k] @ Phi.T + 0.05 * np.sqrt(dt) * rng.standard_normal((n_seeds, 2))
    y = x[..., :1] + 0.1 * rng.standard_normal((n_seeds, n_steps + 1, 1))
    return np.arange(n_steps + 1) * dt, x, y


def kalman_filter(y, Phi, Qd, R, P0, x0):
    """Textbook linear Kalman filter (update, report, predict) in numpy: (N+1, n)."""
    x, P, out = x0.copy(), P0.copy(), []
    C = C_LIN
    for yk in y:
        S = C @ P @ C.T + R
        K = P @ C.T @ np.linalg.inv(S)
        x = x + K @ (yk - C @ x)
        P = (np.eye(2) - K @ C) @ P
        out.append(x.copy())
        x, P = Phi @ x, Phi @ P @ Phi.T + Qd
    return np.array(out)


def test_ekf_on_a_linear_system_is_the_kalman_filter():
    sys = linear_system()
    dt, Q, R = 0.01, 0.05**2 * np.eye(2), np.array([[0.01]])
    t, _, y = linear_data(dt=dt)
    cfg = E.ekf_config(sys, dt, Q, R, np.eye(2))
    kf = kalman_filter(y[0], np.eye(2) + dt * A_LIN, Q * dt, R, np.eye(2), np.zeros(2))
    np.testing.assert_allclose(run(E.ekf(sys, cfg), y[0], t).x_hat, kf, atol=1e-12)
    fast = run_seeds_last(E.ekf_seeds_last(sys, cfg), y, t)
    np.testing.assert_allclose(fast.x_hat[0], kf, atol=1e-12)


def test_continuous_discrete_ekf_on_a_linear_system_is_the_exact_discretization():
    # Phi = expm(A dt), Qd = int_0^dt e^{As} Q e^{A^T s} ds (Van Loan); Tsit5 with 4 substeps
    sys = linear_system()
    dt, Q, R = 0.01, 0.05**2 * np.eye(2), np.array([[0.01]])
    t, _, y = linear_data(dt=dt)
    M = scipy.linalg.expm(np.block([[-A_LIN, Q], [np.zeros((2, 2)), A_LIN.T]]) * dt)
    Phi = M[2:, 2:].T
    Qd = Phi @ M[:2, 2:]
    kf = kalman_filter(y[0], Phi, Qd, R, np.eye(2), np.zeros(2))
    cfg = E.ekf_config(sys, dt, Q, R, solver="tsit5", substeps=4)
    np.testing.assert_allclose(run(E.ekf_cd(sys, cfg), y[0], t).x_hat, kf, atol=1e-10)


def test_entrywise_jacobian_matches_finite_differences():
    """The Jacobian of the arm's transition as the fast path computes it (entry by entry)."""
    sys = paper_scenario().system
    dt = 1e-3

    def transition(x, u):
        return x + dt * sys.vector_field(x, u)

    rng = np.random.default_rng(4)
    X = rng.uniform(-2, 2, size=(4, 6))  # (n, S): six states, seeds last
    u = jnp.asarray([0.3, -0.7])
    fx, J = EW.value_and_jacobian_fn(transition, 4, u)(tuple(jnp.asarray(X)), u)
    assert J[0] == (1.0, 0.0, dt, 0.0)  # kinematic rows: constants, nothing computed
    J = np.stack([np.stack([np.broadcast_to(e, (6,)) for e in row]) for row in J])
    h = 1e-6
    for s in range(X.shape[1]):
        fd = np.stack([(np.asarray(transition(jnp.asarray(X[:, s] + h * e), u))
                        - np.asarray(transition(jnp.asarray(X[:, s] - h * e), u))) / (2 * h)
                       for e in np.eye(4)], axis=1)
        np.testing.assert_allclose(J[:, :, s], fd, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(np.asarray([f[s] for f in fx]),
                                   transition(jnp.asarray(X[:, s]), u), rtol=0, atol=1e-15)


def _scan_states(est_step, state0, y, u, t, state_of=lambda s: s):
    def body(state, obs):
        state, out = est_step(state, obs)
        return state, (out.x_hat, state_of(state).P)

    return jax.lax.scan(body, state0, Observation(t, y, u))[1]


def test_paper_scenario_15000_steps_covariance_and_errors():
    """P stays symmetric positive definite over 15000 steps (the upper triangle mirrored, in the
    plain and the derived fast path), the fast path follows the plain one, and the
    errors over 5..15 s are of the order of the paper's EKF row."""
    sc = paper_scenario()
    tr = simulate(sc, 16)
    cfg = E.config_for(sc)
    plain = E.ekf(sc.system, cfg)
    x0, P0 = jax.jit(lambda y: _scan_states(plain.step, plain.init(jnp.zeros(4)), y, tr.u,
                                            tr.t))(tr.y[0])
    P0 = np.asarray(P0)
    assert P0.shape == (15001, 4, 4)
    assert np.max(np.abs(P0 - np.swapaxes(P0, 1, 2))) == 0.0
    assert np.linalg.eigvalsh(P0).min() > 0
    fast = E.ekf_seeds_last(sc.system, cfg)

    def fast_scan(y):
        state0 = fast.init(jnp.zeros(4), y.shape[0])
        xs, Ps = _scan_states(fast.step, state0, jnp.moveaxis(y, 0, -1), None, tr.t,
                              fast.state_of)
        return jnp.moveaxis(xs, -1, 0), Ps  # Ps (N+1, 4, 4, S)

    x_hat, Ps = jax.jit(fast_scan)(tr.y)
    full = np.moveaxis(np.asarray(Ps), -1, 1)  # (N+1, S, 4, 4)
    assert np.max(np.abs(full - np.swapaxes(full, 2, 3))) == 0.0
    assert np.linalg.eigvalsh(full.reshape(-1, 4, 4)).min() > 0
    np.testing.assert_allclose(full[:, 0], P0, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(x_hat[0], x0, rtol=0, atol=1e-10)
    s = error_summary(tr.t, tr.x, x_hat)
    med = np.asarray(s["windows"]["5-15"]["median"])
    paper = np.array([0.0307, 0.0311, 0.0361, 0.0378])  # Table 2, EKF, 5 <= t <= 15
    assert s["diverged"] == 0
    assert np.all(med > paper / 2) and np.all(med < paper * 2), med


def test_noise_statistics_follow_the_convention():
    dt = 1e-3
    Q, R = E.noise_statistics(paper_scenario(dt=dt))
    np.testing.assert_allclose(Q, 0.1 * dt * np.eye(4))
    np.testing.assert_allclose(R, 0.1 * np.eye(2))
    Q, R = E.noise_statistics(paper_scenario(noise="sde", dt=dt))
    np.testing.assert_allclose(Q, 0.1 * np.eye(4))
    with pytest.raises(JaxobsError, match="noise"):
        E.noise_statistics(paper_scenario(noise="none"))
    # one shared noise: Q = dt 0.1 11^T is rank one, accepted as PSD; R = 0.1 11^T is singular
    Qs, Rs = E.noise_statistics(paper_scenario(noise_maps="shared"))
    cfg = E.ekf_config(paper_scenario().system, dt, Qs, np.eye(2))
    np.testing.assert_allclose(cfg.Q, 0.1 * dt * np.ones((4, 4)))
    with pytest.raises(JaxobsError, match="R: expected a positive definite"):
        E.ekf_config(paper_scenario().system, dt, Qs, Rs)


def test_bad_input_is_named():
    sys = paper_scenario().system
    with pytest.raises(JaxobsError, match="Q: expected a positive semidefinite"):
        E.ekf_config(sys, 1e-3, -np.eye(4), np.eye(2))
    with pytest.raises(JaxobsError, match="R: expected a positive definite"):
        E.ekf_config(sys, 1e-3, np.eye(4), np.diag([1.0, -1.0]))
    with pytest.raises(JaxobsError, match=r"Q: expected shape \(4, 4\)"):
        E.ekf_config(sys, 1e-3, np.eye(3), np.eye(2))
    with pytest.raises(JaxobsError, match="R: expected a symmetric"):
        E.ekf_config(sys, 1e-3, np.eye(4), np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(JaxobsError, match="P0: expected a positive definite"):
        E.ekf_config(sys, 1e-3, np.eye(4), np.eye(2), np.zeros((4, 4)))
    with pytest.raises(JaxobsError, match="solver"):
        E.ekf_config(sys, 1e-3, np.eye(4), np.eye(2), solver="rk45")
    cfg = E.ekf_config(sys, 1e-3, np.eye(4), np.eye(2))
    t = np.arange(11) * 1e-3
    with pytest.raises(JaxobsError, match=r"y: expected shape \(S, N\+1, p\) with p=2"):
        run_seeds_last(E.ekf_seeds_last(sys, cfg), np.zeros((3, 11, 3)), t)
    with pytest.raises(JaxobsError, match=r"y: expected shape \(N\+1, p\)"):
        run(E.ekf(sys, cfg), np.zeros((3, 11, 2)), t)
    with pytest.raises(JaxobsError, match=r"t: expected shape \(11,\)"):
        run_seeds_last(E.ekf_seeds_last(sys, cfg), np.zeros((3, 11, 2)), t[:5])
