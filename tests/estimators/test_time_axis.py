"""The time axis, missing samples and per-sample covariances of a run (``base.run``,
``base.run_batched``, ``run_seeds_last``): reversed or non-uniform t refused; a NaN output skipped
(equal to the update without that row); R_k, Q_k equal to a loop of constant-covariance steps."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs._validation import JaxobsError
from jaxobs.estimators import ekf as E
from jaxobs.estimators import iekf as IE
from jaxobs.estimators import run_seeds_last
from jaxobs.estimators import ukf as UK
from jaxobs.estimators._batching.run import seeds_last_of
from jaxobs.estimators.base import Observation, run, run_batched
from jaxobs.systems.model import StateSpaceModel

DT, N1 = 0.05, 12
FILTERS = {"ekf": E.ekf, "iekf": IE.iekf, "ukf": UK.ukf}


def pendulum(rows=(0, 1)):
    """x = (angle, rate); y = (sin angle, rate)[rows]."""
    rows = jnp.asarray(rows)

    def h(x, u):
        return jnp.array([jnp.sin(x[0]), x[1]])[rows]

    return StateSpaceModel(lambda x, u: jnp.array([x[1], -9.8 * jnp.sin(x[0]) + u[0]]),
                           n_states=2, n_inputs=1, measurement=h)


def data(seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(N1) * DT
    y = np.stack([np.sin(1.0 - 0.3 * t), -0.3 + 0 * t], axis=1) + 0.05 * rng.normal(size=(N1, 2))
    u = 0.1 * rng.normal(size=(N1, 1))
    return t, y, u


def config(model, R=None):
    p = model.n_outputs
    R = 0.01 * np.eye(p) + 0.002 * (p > 1) * (1 - np.eye(p)) if R is None else R
    return E.ekf_config(model, DT, 0.02 * np.eye(2), R, 0.5 * np.eye(2), scheme="rk4")


@pytest.mark.parametrize("bad, why", [("reversed", "strictly increasing"),
                                      ("scaled", "non-uniform"), ("squared", "non-uniform"),
                                      ("repeated", "strictly increasing")])
def test_bad_time_axes_are_refused(bad, why):
    model = pendulum()
    est = E.ekf(model, config(model))
    t, y, u = data()
    tt = {"reversed": t[::-1], "scaled": 10 * t, "squared": t**2,
          "repeated": np.r_[t[:3], t[2], t[4:]]}[bad]
    with pytest.raises(JaxobsError, match=f"^t: .*{why}"):
        run(est, y, tt, u)
    with pytest.raises(JaxobsError, match=f"^t: .*{why}"):
        run_seeds_last(seeds_last_of(est), y[None], tt, u)
    run(est, y, t + 3.0, u)  # a shifted uniform axis is fine


@pytest.mark.parametrize("name", ["iekf", "ukf"])
def test_a_nan_output_is_skipped(name):
    """y_3's second output and y_7's first missing: each of those steps equals the step of the
    filter of the model that only measures the other output (same state in, same out)."""
    full = pendulum()
    cfg = config(full)
    t, y, u = data()
    y_nan = y.copy()
    y_nan[3, 1] = np.nan
    y_nan[7, 0] = np.nan
    got = run(FILTERS[name](full, cfg), y_nan, t, u, x0_hat=np.array([0.8, 0.0]))
    assert np.all(np.isfinite(got.x_hat))

    steps = {k: eqx.filter_jit(FILTERS[name](pendulum((k,)), config(pendulum((k,)),
                                                             cfg.R[k:k + 1, k:k + 1])).step)
             for k in (0, 1)}
    est = FILTERS[name](full, cfg)
    state, want = est.init(jnp.array([0.8, 0.0])), []
    for k in range(N1):
        step, yk = eqx.filter_jit(est.step), y[k]
        if k in (3, 7):
            keep = 0 if k == 3 else 1
            step, yk = steps[keep], y[k, keep:keep + 1]
        state, out = step(state, Observation(t[k], jnp.asarray(yk), jnp.asarray(u[k])))
        want.append(out.x_hat)
    np.testing.assert_allclose(got.x_hat, np.stack(want), rtol=0, atol=1e-12)
    assert got.diagnostics["innovation"][3, 1] == 0.0


def test_a_missing_sample_is_a_prediction():
    """Every output of y_4 missing: x_hat_4 is the prediction of step 3 and the next step
    predicts from it (no update at all)."""
    model = pendulum()
    cfg = config(model)
    t, y, u = data()
    y_nan = y.copy()
    y_nan[4] = np.nan
    est = E.ekf(model, cfg)
    got = run(est, y_nan, t, u).x_hat
    predict = E.discrete_predict(model, cfg)
    state, step = est.init(jnp.zeros(2)), eqx.filter_jit(est.step)
    for k in range(4):
        state, out = step(state, Observation(t[k], jnp.asarray(y[k]), jnp.asarray(u[k])))
        np.testing.assert_allclose(got[k], out.x_hat, rtol=0, atol=1e-14)
    np.testing.assert_allclose(got[4], state.x, rtol=0, atol=1e-14)
    state = type(state)(*predict(state.x, state.P, jnp.asarray(u[4])))
    state, out = step(state, Observation(t[5], jnp.asarray(y[5]), jnp.asarray(u[5])))
    np.testing.assert_allclose(got[5], out.x_hat, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["ekf", "ukf"])
def test_time_varying_covariances_equal_a_loop_of_constant_steps(name):
    model = pendulum()
    t, y, u = data()
    rng = np.random.default_rng(1)
    Rs = np.stack([np.diag(rng.uniform(0.005, 0.05, 2)) for _ in range(N1)])
    Qs = np.stack([np.diag(rng.uniform(0.0, 0.05, 2)) for _ in range(N1)])
    cfg = config(model)
    got = run(FILTERS[name](model, cfg), y, t, u, R=Rs, Q=Qs).x_hat
    state = FILTERS[name](model, cfg).init(jnp.zeros(2))
    step = jax.jit(lambda R, Q, s, o: FILTERS[name](model, cfg._replace(R=R, Q=Q)).step(s, o))
    want = []
    for k in range(N1):  # a filter of constant R = R_k, Q = Q_k for step k
        state, out = step(Rs[k], Qs[k], state,
                          Observation(t[k], jnp.asarray(y[k]), jnp.asarray(u[k])))
        want.append(out.x_hat)
    np.testing.assert_allclose(got, np.stack(want), rtol=0, atol=1e-12)
    assert np.max(np.abs(got - run(FILTERS[name](model, cfg), y, t, u).x_hat)) > 1e-4


@pytest.mark.parametrize("form", ["ekf-cd"])
def test_seeds_last_takes_nans_and_per_sample_covariances(form):
    model = pendulum()
    cfg = config(model)._replace(substeps=2)
    build = {"ekf": E.ekf, "ekf-cd": E.ekf_cd, "ukf": UK.ukf}[form]
    t, y, u = data()
    ys = np.stack([data(s)[1] for s in range(3)])
    ys[1, 5, 0] = np.nan
    ys[2, 2] = np.nan
    Rs = np.stack([(0.01 + 0.002 * k) * np.eye(2) for k in range(N1)])
    Qs = np.stack([(0.01 + 0.003 * k) * np.eye(2) for k in range(N1)])
    est = build(model, cfg)
    want = run_batched(est, ys, t, u, R=Rs, Q=Qs).x_hat
    got = run_seeds_last(seeds_last_of(est), ys, t, u, R=Rs, Q=Qs).x_hat
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_bad_extras_are_refused():
    model = pendulum()
    est = E.ekf(model, config(model))
    t, y, u = data()
    with pytest.raises(JaxobsError, match=r"^R: expected shape \(12, 2, 2\)"):
        run(est, y, t, u, R=np.eye(2))
    with pytest.raises(JaxobsError, match="^R: expected positive definite"):
        run(est, y, t, u, R=np.zeros((N1, 2, 2)))
    with pytest.raises(JaxobsError, match="^Q: expected positive semidefinite"):
        run(est, y, t, u, Q=-np.ones((N1, 2, 2)) * np.eye(2))
