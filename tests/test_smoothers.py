"""RTS smoothers: dynamax's pendulum demo (EKS and UKS) and the exact linear-Gaussian RTS."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs._validation import JaxobsError
from jaxobs.smoothers import SigmaParams, extended_rts, rts_from_predictions, unscented_rts

# dynamax's EKF/UKF pendulum demo: Euler pendulum, angle measured through sin.
DT, G, QC, R_STD, STEPS = 0.0125, 9.8, 1.0, 0.3, 100
Q_PEND = QC * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])


def pendulum(x, u=None):
    return jnp.array([x[0] + x[1] * DT, x[1] - G * jnp.sin(x[0]) * DT])


def pendulum_data(seed=0):
    rng = np.random.default_rng(seed)
    x, ys = np.array([np.pi / 2, 0.0]), []
    for _ in range(STEPS):
        ys.append([np.sin(x[0]) + R_STD * rng.standard_normal()])
        x = np.array([x[0] + x[1] * DT, x[1] - G * np.sin(x[0]) * DT]) + rng.multivariate_normal(
            np.zeros(2), Q_PEND)
    return jnp.array(ys)


@pytest.fixture(scope="module")
def dynamax_pendulum():
    nl = pytest.importorskip("dynamax.nonlinear_gaussian_ssm")
    params = nl.ParamsNLGSSM(
        initial_mean=jnp.array([np.pi / 2, 0.0]), initial_covariance=0.1 * jnp.eye(2),
        dynamics_function=pendulum, dynamics_covariance=jnp.asarray(Q_PEND),
        emission_function=lambda x: jnp.sin(x[:1]), emission_covariance=R_STD**2 * jnp.eye(1))
    return nl, params, pendulum_data()


def test_extended_rts_equals_dynamax_on_pendulum(dynamax_pendulum):
    nl, params, ys = dynamax_pendulum
    filt = nl.extended_kalman_filter(params, ys)
    ref = nl.extended_kalman_smoother(params, ys, filtered_posterior=filt)
    # dynamax's psd_solve adds 1e-9 to the diagonal of P_{k+1|k} (entries ~1e-4 here): with
    # that jitter the recursions agree to rounding; the exact one (jitter 0) differs by ~1e-7
    smooth = jax.jit(jax.vmap(lambda jitter: extended_rts(
        filt.filtered_means, filt.filtered_covariances, pendulum, params.dynamics_covariance,
        jitter=jitter)))
    both = smooth(jnp.array([1e-9, 0.0]))
    np.testing.assert_allclose(both.means[0], ref.smoothed_means, rtol=0, atol=1e-8)
    np.testing.assert_allclose(both.covariances[0], ref.smoothed_covariances, rtol=0, atol=1e-8)
    assert float(jnp.max(jnp.abs(both.means[0] - filt.filtered_means))) > 1e-3  # it smoothed
    assert float(jnp.max(jnp.abs(both.means[1] - ref.smoothed_means))) < 1e-6


def test_unscented_rts_equals_dynamax_on_pendulum(dynamax_pendulum):
    nl, params, ys = dynamax_pendulum
    hyper = nl.UKFHyperParams()  # alpha sqrt(3), beta 2, kappa 1
    ref = nl.unscented_kalman_smoother(params, ys, hyper)
    sigma = SigmaParams(float(hyper.alpha), hyper.beta, hyper.kappa)
    out = jax.jit(lambda m, P: unscented_rts(m, P, pendulum, params.dynamics_covariance,
                                             sigma=sigma, jitter=1e-9))(  # dynamax's boost
        ref.filtered_means, ref.filtered_covariances)
    np.testing.assert_allclose(out.means, ref.smoothed_means, rtol=0, atol=1e-8)
    np.testing.assert_allclose(out.covariances, ref.smoothed_covariances, rtol=0, atol=1e-8)


def numpy_kalman_rts(A, B, Q, H, R, m0, P0, us, ys):
    """Textbook Kalman filter + RTS smoother in numpy; Q is (N, n, n)."""
    ms, Ps, mp, Pp = [], [], [], []
    m, P = m0, P0
    for k, y in enumerate(ys):
        if k:
            m, P = A @ ms[-1] + B @ us[k - 1], A @ Ps[-1] @ A.T + Q[k - 1]
            mp.append(m)
            Pp.append(P)
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        ms.append(m + K @ (y - H @ m))
        Ps.append(P - K @ S @ K.T)
    sm, sP = [ms[-1]], [Ps[-1]]
    for k in range(len(ys) - 2, -1, -1):
        Gk = Ps[k] @ A.T @ np.linalg.inv(Pp[k])
        sm.insert(0, ms[k] + Gk @ (sm[0] - mp[k]))
        sP.insert(0, Ps[k] + Gk @ (sP[0] - Pp[k]) @ Gk.T)
    return np.array(ms), np.array(Ps), np.array(sm), np.array(sP)


def linear_case(seed, n_steps=30):
    rng = np.random.default_rng(seed)
    A = np.array([[1.0, 0.1, 0.0], [-0.2, 0.9, 0.1], [0.0, 0.05, 0.95]])
    B = np.array([[0.0], [0.1], [0.2]])
    H = np.array([[1.0, 0.0, 0.5]])
    Q = np.array([np.diag([0.01, 0.02, 0.01]) * (1 + 0.5 * np.sin(k)) for k in range(n_steps)])
    us = rng.standard_normal((n_steps, 1))
    ys = rng.standard_normal((n_steps + 1, 1))
    return A, B, Q, H, 0.1 * np.eye(1), np.zeros(3), np.eye(3), us, ys


def test_linear_gaussian_equals_exact_rts_also_under_vmap():
    cases = [linear_case(s) for s in range(3)]
    refs = [numpy_kalman_rts(*c) for c in cases]
    A, B = cases[0][0], cases[0][1]

    def f(x, u):
        return A @ x + B @ u

    mf = jnp.array([r[0] for r in refs])
    Pf = jnp.array([r[1] for r in refs])
    Qs = jnp.array([c[2] for c in cases])
    us = jnp.array([c[7] for c in cases])
    FA = np.broadcast_to(A, (us.shape[1], 3, 3))

    def all_forms(m, P, Q, u):
        """EKS, UKS, EKS with given Jacobians, and the bare recursion on the predictions."""
        low = rts_from_predictions(m, P, m[:-1] @ A.T + u @ B.T, A @ P[:-1] @ A.T + Q,
                                   P[:-1] @ A.T)
        return (extended_rts(m, P, f, Q, u), unscented_rts(m, P, f, Q, u),
                extended_rts(m, P, f, Q, u, jacobian=FA), low)

    outs = jax.jit(jax.vmap(all_forms))(mf, Pf, Qs, us)  # one compile, batched over 3 cases
    for i, (_, _, sm, sP) in enumerate(refs):
        for out in outs:
            np.testing.assert_allclose(out.means[i], sm, rtol=0, atol=1e-10)
            np.testing.assert_allclose(out.covariances[i], sP, rtol=0, atol=1e-10)


def test_shape_errors_name_the_argument():
    m, P = jnp.zeros((5, 2)), jnp.broadcast_to(jnp.eye(2), (5, 2, 2))
    with pytest.raises(JaxobsError, match=r"Q: expected shape \(2, 2\) or \(4, 2, 2\)"):
        extended_rts(m, P, pendulum, jnp.eye(3))
    with pytest.raises(JaxobsError, match=r"jacobian: expected a function or shape \(4, 2, 2\)"):
        extended_rts(m, P, pendulum, jnp.eye(2), jacobian=jnp.eye(2))
    with pytest.raises(JaxobsError, match=r"sigma: expected alpha\^2 \(n \+ kappa\) > 0"):
        unscented_rts(m, P, pendulum, jnp.eye(2), sigma=SigmaParams(1.0, 2.0, -2.0))
    with pytest.raises(JaxobsError, match="filtered_covs"):
        extended_rts(m, P[:, :1], pendulum, jnp.eye(2))
    with pytest.raises(JaxobsError, match="inputs: expected 4 rows"):
        extended_rts(m, P, lambda x, u: x, jnp.eye(2), jnp.zeros((5, 1)))
