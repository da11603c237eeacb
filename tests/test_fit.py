"""jaxobs.fit: Q and R of a linear-Gaussian random walk from 50 trajectories; parametrizations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.linalg import cho_solve

from jaxobs._validation import JaxobsError
from jaxobs.fit import fit, from_unconstrained, to_unconstrained

Q_TRUE = np.array([[0.50, 0.10], [0.10, 0.40]])
R_TRUE = np.array([[0.30, 0.00], [0.00, 0.20]])
TRAJ, STEPS = 50, 200


def simulate(seed=0):
    """x_{k+1} = x_k + w_k, y_k = x_k + v_k, x_0 ~ N(0, I): (TRAJ, STEPS, 2) measurements."""
    rng = np.random.default_rng(seed)
    x0 = rng.standard_normal((TRAJ, 1, 2))
    w = rng.multivariate_normal(np.zeros(2), Q_TRUE, (TRAJ, STEPS - 1))
    x = x0 + np.concatenate([np.zeros((TRAJ, 1, 2)), np.cumsum(w, axis=1)], axis=1)
    return jnp.asarray(x + rng.multivariate_normal(np.zeros(2), R_TRUE, (TRAJ, STEPS)))


def kalman_loglik(params, ys):
    """Sum over trajectories of the Kalman filter's Gaussian innovation log-densities."""
    Q, R = params["Q"], params["R"]

    def step(carry, y):
        m, P, ll = carry
        L = jnp.linalg.cholesky(P + R)
        v = y - m
        K = cho_solve((L, True), P).T
        ll = ll - 0.5 * (v @ cho_solve((L, True), v) + 2 * jnp.sum(jnp.log(jnp.diag(L)))
                         + 2 * jnp.log(2 * jnp.pi))
        return (m + K @ v, P - K @ P + Q, ll), None

    def one(y):
        return jax.lax.scan(step, (jnp.zeros(2), jnp.eye(2), 0.0), y)[0][2]

    return jnp.sum(jax.vmap(one)(ys))


def test_recovers_q_and_r_of_a_random_walk_within_ten_percent():
    ys = simulate()
    seen = []
    out = fit(kalman_loglik, {"Q": jnp.eye(2), "R": jnp.eye(2)}, ys,
              kinds={"Q": "covariance", "R": "covariance"}, learning_rate=0.1,
              max_iter=1000, rtol=1e-6, patience=10,
              callback=lambda i, loss, p: seen.append(loss))
    assert out.converged, out.reason
    assert out.iterations == len(out.losses) == len(seen) < 1000
    assert out.losses[-1] < out.losses[0]
    for name, truth in (("Q", Q_TRUE), ("R", R_TRUE)):
        est = np.asarray(out.params[name])
        np.testing.assert_allclose(np.diag(est), np.diag(truth), rtol=0.10)
        assert np.linalg.norm(est - truth) <= 0.10 * np.linalg.norm(truth)


def test_parametrizations_round_trip_and_give_spd_matrices():
    rng = np.random.default_rng(3)
    kinds = {"P": "covariance", "c": "positive", "b": "free"}
    to = jax.jit(lambda p: to_unconstrained(p, kinds))
    back_to = jax.jit(lambda z: from_unconstrained(z, kinds))
    for n in (1, 3):
        A = rng.standard_normal((n, n))
        params = {"P": A @ A.T + 0.1 * np.eye(n), "c": rng.uniform(0.1, 5, 3),
                  "b": rng.standard_normal(2)}
        z = to(params)
        assert z["P"].shape == (n * (n + 1) // 2,)
        back = back_to(z)
        for key, value in params.items():
            np.testing.assert_allclose(back[key], value, rtol=1e-12, atol=1e-12)
        for scale in (0.1, 3.0, 10.0):  # any real vector maps to an SPD matrix
            P = np.asarray(back_to({"P": scale * rng.standard_normal(n * (n + 1) // 2),
                                    "c": -scale * np.ones(3), "b": np.zeros(2)})["P"])
            np.testing.assert_array_equal(P, P.T)
            assert np.linalg.eigvalsh(P).min() > 0
    c = from_unconstrained({"c": jnp.array([-30.0, 30.0])}, {"c": "positive"})["c"]
    assert np.all(np.asarray(c) > 0)


def test_progress_line_user_optimizer_and_non_finite_stop(capsys):
    import optax

    def ll(p, d):
        return -p["a"] ** 2 + jnp.log(p["a"])  # SGD with step 1 from a = 1 jumps to a = 0

    out = fit(ll, {"a": jnp.array(1.0)}, None, optimizer=optax.sgd(1.0), print_every=1)
    assert not out.converged and out.reason == "non-finite loss at iteration 1"
    assert out.iterations == 1 and float(out.params["a"]) == 1.0  # the last finite iterate
    printed = capsys.readouterr().out
    assert "fit: iteration 0  loss 1" in printed and "stopped after 1 iterations" in printed
    assert fit(ll, {"a": jnp.array(1.0)}, None, max_iter=2).reason  # silent by default
    assert capsys.readouterr().out == ""


def test_bad_kinds_and_initial_values_name_the_key():
    ll = lambda p, d: -jnp.sum(p["a"] ** 2)  # noqa: E731
    with pytest.raises(JaxobsError, match=r"kinds\['a'\]: expected one of"):
        fit(ll, {"a": jnp.ones(2)}, None, kinds={"a": "spd"})
    with pytest.raises(JaxobsError, match=r"params\['a'\]: expected a positive definite"):
        fit(ll, {"a": -jnp.eye(2)}, None, kinds={"a": "covariance"})
    with pytest.raises(JaxobsError, match="kinds: expected one kind per parameter"):
        fit(ll, {"a": jnp.ones(2), "b": jnp.ones(1)}, None, kinds={"a": "free"})
    with pytest.raises(JaxobsError, match="patience: expected a positive integer, got 0"):
        fit(ll, {"a": jnp.ones(2)}, None, patience=0)
    out = fit(ll, {"a": jnp.ones(2)}, None, max_iter=3)
    assert not out.converged and out.iterations == 3 and "max_iter (3)" in out.reason


def test_forward_mode_gradient_equals_reverse_mode():
    from jaxobs.fit import forward_value_and_grad

    ys = simulate()[:4, :20]
    z = to_unconstrained({"Q": 2 * Q_TRUE, "R": R_TRUE}, {"Q": "covariance", "R": "covariance"})

    def loss(z, ys):
        return kalman_loglik(from_unconstrained(z, {"Q": "covariance", "R": "covariance"}), ys)

    v_rev, g_rev = jax.value_and_grad(loss)(z, ys)
    v_fwd, g_fwd = jax.jit(forward_value_and_grad(loss))(z, ys)
    assert abs(float(v_fwd) - float(v_rev)) <= 1e-12 * abs(float(v_rev))
    for key in z:
        np.testing.assert_allclose(g_fwd[key], g_rev[key], rtol=1e-10)
    with pytest.raises(JaxobsError, match="gradient"):
        fit(kalman_loglik, {"Q": Q_TRUE, "R": R_TRUE}, ys, gradient="backward")
