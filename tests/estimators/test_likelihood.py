"""What a Kalman-type filter's run returns (covariances, innovations, log-likelihood), its
parameters as pytree leaves (no recompilation, grad and vmap), and dynamax's pendulum demo."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs._validation import JaxobsError
from jaxobs.estimators import ekf as E
from jaxobs.estimators import iekf as IE
from jaxobs.estimators import ukf as UK
from jaxobs.estimators._batching.run import run_seeds_last
from jaxobs.estimators.base import Observation, run, run_batched
from jaxobs.smoothers import extended_rts
from jaxobs.systems.model import StateSpaceModel

# dynamax's EKF pendulum demo (as tests/test_smoothers.py): Euler pendulum, angle through sin
DT, G, R_STD, STEPS = 0.0125, 9.8, 0.3, 100
Q_PEND = np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])
X0, P0 = np.array([np.pi / 2, 0.0]), 0.1 * np.eye(2)


def pendulum(x, g=G):
    return jnp.array([x[0] + x[1] * DT, x[1] - g * jnp.sin(x[0]) * DT])


def pendulum_model(g=G):
    return StateSpaceModel(lambda x, u: pendulum(x, g), n_states=2,
                           measurement=lambda x, u: jnp.sin(x[:1]), time="discrete")


MODEL = pendulum_model()


def pendulum_data(seed=0):
    rng = np.random.default_rng(seed)
    x, ys = X0.copy(), []
    for _ in range(STEPS):
        ys.append([np.sin(x[0]) + R_STD * rng.standard_normal()])
        x = np.asarray(pendulum(x)) + rng.multivariate_normal(np.zeros(2), Q_PEND)
    return jnp.array(ys)


def config(Q=Q_PEND, R=R_STD**2):
    return E.EKFConfig(DT, jnp.asarray(Q), jnp.atleast_2d(jnp.asarray(R)), jnp.asarray(P0))


T = DT * np.arange(STEPS)
YS = pendulum_data()


def loglik(Q, R, g):
    model = MODEL if g is None else pendulum_model(g)
    return E.log_likelihood(E.ekf(model, config(Q, R)), YS, T, x0_hat=X0)


def test_likelihood_and_smoother_equal_dynamax_on_the_pendulum():
    nl = pytest.importorskip("dynamax.nonlinear_gaussian_ssm")
    ys = YS
    params = nl.ParamsNLGSSM(
        initial_mean=jnp.asarray(X0), initial_covariance=jnp.asarray(P0),
        dynamics_function=pendulum, dynamics_covariance=jnp.asarray(Q_PEND),
        emission_function=lambda x: jnp.sin(x[:1]), emission_covariance=R_STD**2 * jnp.eye(1))
    ref = jax.jit(lambda ys: nl.extended_kalman_filter(params, ys))(ys)
    res = run(E.ekf(MODEL, config()), ys, T, x0_hat=X0, outputs=("P", "loglik"))
    ll = float(jnp.sum(res.diagnostics["loglik"]))
    assert abs(ll - float(ref.marginal_loglik)) <= 1e-6 * abs(float(ref.marginal_loglik))
    np.testing.assert_allclose(res.x_hat, ref.filtered_means, rtol=0, atol=1e-8)
    smooth = jax.jit(lambda ys: nl.extended_kalman_smoother(params, ys, filtered_posterior=ref))(
        ys)
    # dynamax's psd_solve adds 1e-9 to the diagonal of P_{k+1|k} (tests/test_smoothers.py)
    ours = jax.jit(lambda m, P: extended_rts(m, P, lambda x, u: pendulum(x), Q_PEND,
                                             jitter=1e-9))(res.x_hat, res.diagnostics["P"])
    np.testing.assert_allclose(ours.means, smooth.smoothed_means, rtol=0, atol=1e-8)
    assert float(jnp.max(jnp.abs(ours.means - res.x_hat))) > 1e-3  # it smoothed


def test_gradient_of_the_likelihood_matches_central_differences():
    value = jax.jit(loglik)
    grad = jax.jit(jax.grad(loglik, argnums=(0, 1, 2)))
    Q, R, g = jnp.asarray(Q_PEND), jnp.array([[R_STD**2]]), jnp.asarray(G)
    gQ, gR, gg = grad(Q, R, g)
    for analytic, arg, base in ((gQ, 0, Q), (gR, 1, R), (gg, 2, g)):
        h = 1e-5 * jnp.max(jnp.abs(base))
        for idx in np.ndindex(base.shape):
            args = [Q, R, g]
            args[arg] = base.at[idx].add(h)
            up = value(*args)
            args[arg] = base.at[idx].add(-h)
            fd = (up - value(*args)) / (2 * h)
            scale = max(float(jnp.max(jnp.abs(analytic))), 1e-12)
            assert abs(float(analytic[idx]) - float(fd)) <= 1e-6 * scale, (arg, idx)
    assert float(jnp.abs(gg)) > 0 and float(jnp.max(jnp.abs(gQ))) > 0


def test_new_noise_values_do_not_recompile():
    traces = []

    def h(x, u):
        traces.append(1)  # runs once per trace of the step
        return jnp.sin(x[:1])

    model = StateSpaceModel(lambda x, u: pendulum(x), n_states=2, measurement=h,
                            time="discrete")
    ys = YS
    first = run(E.ekf(model, config()), ys, T, outputs="loglik")
    n = len(traces)
    for scale in (2.0, 3.0):
        again = run(E.ekf(model, config(scale * Q_PEND, scale * R_STD**2)), ys, T,
                    outputs="loglik")
    est = E.ekf(model, config()).with_config(R=jnp.array([[0.5]]))
    run(est, ys, T, outputs="loglik")
    assert len(traces) == n  # no new trace, so no new compilation
    assert float(jnp.sum(again.diagnostics["loglik"])) != float(
        jnp.sum(first.diagnostics["loglik"]))


def test_vmap_over_noise_values():
    scales = jnp.array([0.5, 1.0, 2.0])
    lls = jax.vmap(lambda s: loglik(s * Q_PEND, jnp.array([[R_STD**2]]), None))(scales)
    for s, ll in zip(scales, lls, strict=True):
        assert abs(float(loglik(float(s) * Q_PEND, R_STD**2, None)) - float(ll)) < 1e-10


def linear_model():
    A = np.array([[1.0, 0.1], [-0.2, 0.95]])
    return A, StateSpaceModel(lambda x, u: jnp.asarray(A) @ x, n_states=2, C=[[1.0, 0.5]],
                              time="discrete")


def textbook(y, A, C, Q, R, P0):
    """numpy Kalman filter: filtered P, predictions, S and the log-likelihood."""
    x, P, out = np.zeros(2), P0, []
    for yk in y:
        S = C @ P @ C.T + R
        r = yk - C @ x
        K = P @ C.T @ np.linalg.inv(S)
        ll = -0.5 * (r @ np.linalg.solve(S, r) + np.log(np.linalg.det(S)) + len(r) * np.log(
            2 * np.pi))
        xf, Pf = x + K @ r, P - K @ S @ K.T
        out.append((Pf, x, P, S, ll))
        x, P = A @ xf, A @ Pf @ A.T + Q
    return [np.array(v) for v in zip(*out, strict=True)]


KEYS = ("P", "x_pred", "P_pred", "S", "loglik")


def linear_case():
    rng = np.random.default_rng(1)
    return (*linear_model(), 0.01 * np.eye(2), np.array([[0.04]]),
            rng.standard_normal((3, 40, 1)), np.arange(40) * 0.1)


@pytest.mark.parametrize("build", [E.ekf, IE.iekf, UK.ukf])
def test_outputs_equal_the_textbook_kalman_filter(build):
    A, model, Q, R, y, t = linear_case()
    est = build(model, E.EKFConfig(0.1, Q, R, np.eye(2)))
    res = run_batched(est, y, t, outputs=KEYS)
    want = textbook(y[2], A, np.array([[1.0, 0.5]]), Q, R, np.eye(2))
    for k, ref in zip(KEYS, want, strict=True):
        np.testing.assert_allclose(res.diagnostics[k][2], ref, rtol=1e-9, atol=1e-12)
    assert set(run(est, y[0], t).diagnostics) == set(est.outputs)  # the defaults unchanged


def test_fast_path_outputs_and_gradient():
    """run_seeds_last: the same outputs and log-likelihood, and with traced parameters (under
    grad: vmap over the seeds) the same gradient as the per-seed run."""
    _, model, Q, R, y, t = linear_case()
    est = E.ekf(model, E.EKFConfig(0.1, Q, R, np.eye(2)))
    res = run_batched(est, y, t, outputs=KEYS)
    fast = run_seeds_last(E.ekf_seeds_last(model, est.config, outputs=KEYS), y, t, outputs=KEYS)
    for k in KEYS:
        np.testing.assert_allclose(fast.diagnostics[k], res.diagnostics[k], rtol=1e-9,
                                   atol=1e-12)
    np.testing.assert_allclose(E.log_likelihood(est, y, t),
                               jnp.sum(res.diagnostics["loglik"], axis=1), rtol=1e-12)

    def fast_ll(R):
        e = est.with_config(R=R).with_outputs(("loglik",))
        return jnp.sum(run_seeds_last(E.seeds_last_of(e), y, t, outputs="loglik")
                       .diagnostics["loglik"])

    def plain_ll(R):
        return jnp.sum(E.log_likelihood(est.with_config(R=R), y, t))

    np.testing.assert_allclose(jax.jit(jax.grad(fast_ll))(jnp.asarray(R)),
                               jax.jit(jax.grad(plain_ll))(jnp.asarray(R)), rtol=1e-9)


def test_unknown_outputs_are_refused():
    _, model = linear_model()
    est = E.ekf(model, E.EKFConfig(0.1, np.eye(2), np.eye(1), np.eye(2)))
    with pytest.raises(JaxobsError, match="outputs: expected distinct keys"):
        run(est, np.zeros((5, 1)), np.arange(5.0), outputs=("P", "gain"))
    with pytest.raises(JaxobsError, match="changes: expected EKFConfig fields"):
        est.with_config(Qd=np.eye(2))


def two_outputs(rows=(0, 1), linear=False):
    """The demo's pendulum measured through (sin angle, rate)[rows], or (angle, rate)[rows]
    as a linear output C x."""
    idx = jnp.asarray(rows)
    if linear:
        return StateSpaceModel(lambda x, u: pendulum(x), n_states=2,
                               C=np.eye(2)[list(rows)], time="discrete")
    return StateSpaceModel(lambda x, u: pendulum(x), n_states=2, time="discrete",
                           measurement=lambda x, u: jnp.array([jnp.sin(x[0]), x[1]])[idx])


@pytest.mark.parametrize("name, linear", [("ekf", False), ("ekf", True), ("ukf", False)])
def test_loglik_skips_a_missing_output(name, linear):
    """y_4's second output NaN: loglik_4 is the density of the first output alone (the step of
    the filter of the model measuring only it, from the same prediction); the other steps'
    increments are those of the run without the NaN up to step 4."""
    make = {"ekf": E.ekf, "ukf": UK.ukf}[name]
    R = np.array([[0.09, 0.01], [0.01, 0.04]])
    full = two_outputs(linear=linear)
    est = make(full, E.ekf_config(full, DT, Q_PEND, R, P0), outputs=("loglik", "x_pred",
                                                                      "P_pred"))
    rng = np.random.default_rng(3)
    t = np.arange(20) * DT
    y = np.stack([np.sin(np.pi / 2 - 0.5 * t), -0.5 + 0 * t], axis=1)
    y = y + 0.1 * rng.standard_normal(y.shape)
    y_nan = y.copy()
    y_nan[4, 1] = np.nan
    got = run(est, y_nan, t, x0_hat=X0).diagnostics
    clean = run(est, y, t, x0_hat=X0).diagnostics
    assert np.all(np.isfinite(got["loglik"]))
    np.testing.assert_allclose(got["loglik"][:4], clean["loglik"][:4], rtol=1e-12)
    one = two_outputs((0,), linear=linear)
    reduced = make(one, E.ekf_config(one, DT, Q_PEND, R[:1, :1], P0), outputs=("loglik",))
    _, out = reduced.step(E.EKFState(got["x_pred"][4], got["P_pred"][4]),
                          Observation(jnp.asarray(t[4]), jnp.asarray(y[4, :1]), jnp.zeros(0)))
    np.testing.assert_allclose(got["loglik"][4], out.diagnostics["loglik"], rtol=1e-12)
    assert abs(got["loglik"][4] - clean["loglik"][4]) > 1e-3  # the missing row did not count
    total = E.log_likelihood(est, y_nan, t, x0_hat=X0)
    np.testing.assert_allclose(total, np.sum(got["loglik"]), rtol=1e-12)
    per_sample = E.log_likelihood(est, y_nan, t, x0_hat=X0, R=np.broadcast_to(R, (20, 2, 2)))
    np.testing.assert_allclose(per_sample, total, rtol=1e-12)  # R_k = R: the same
