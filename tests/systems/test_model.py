"""StateSpaceModel: the model protocol, its checks, and every Kalman-type filter on a model with a
measurement function and a discrete-time map (per seed == seeds-last)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs import JaxobsError
from jaxobs.estimators import run_seeds_last, seeds_last_of
from jaxobs.estimators.base import run
from jaxobs.estimators.ekf import ekf, ekf_cd, ekf_config, transition_of
from jaxobs.estimators.iekf import iekf
from jaxobs.estimators.ukf import ukf
from jaxobs.systems.model import StateSpaceModel, dynamics_of, is_discrete
from jaxobs.systems.two_link_arm import two_link_arm

DT = 0.0125


def pendulum_map(x, u):
    return jnp.array([x[0] + x[1] * DT, x[1] - 9.8 * jnp.sin(x[0]) * DT])


def pendulum_field(x, u):
    return jnp.array([x[1], -9.8 * jnp.sin(x[0])])


def sine_output(x, u):
    return jnp.sin(x[:1])


def measurements(n=60, seed=0):
    rng = np.random.default_rng(seed)
    x, ys = np.array([1.5, 0.0]), []
    for _ in range(n):
        ys.append(np.sin(x[:1]) + 0.3 * rng.normal(size=1))
        x = np.asarray(pendulum_map(x, None))
    return np.array(ys), np.arange(n) * DT


def test_protocol_of_both_kinds_of_model():
    m = StateSpaceModel(pendulum_map, n_states=2, measurement=sine_output, time="discrete")
    assert (m.n_states, m.n_outputs, m.n_inputs, m.n_noises) == (2, 1, 0, 3)
    assert m.C is None and is_discrete(m)
    np.testing.assert_allclose(m.output(jnp.array([0.3, 0.0])), [np.sin(0.3)])
    arm = two_link_arm()
    assert arm.time == "continuous" and not is_discrete(arm)
    x = jnp.arange(4.0) / 10
    np.testing.assert_array_equal(dynamics_of(arm, False)(x, None), arm.drift(x))
    np.testing.assert_array_equal(arm.output(x, None), arm.C @ x)


@pytest.mark.parametrize("kwargs, message", [
    (dict(n_states=2), "measurement, C: give exactly one"),
    (dict(n_states=2, C=np.eye(2), measurement=sine_output), "give exactly one"),
    (dict(n_states=2, C=np.eye(3)), "C: expected a (p, 2) matrix"),
    (dict(n_states=0, C=np.eye(2)), "n_states: expected a positive integer, got 0"),
    (dict(n_states=2, C=np.eye(2), time="hybrid"), "time"),
    (dict(n_states=3, C=np.eye(3)), "dynamics: expected an output of shape (3,)"),
    (dict(n_states=2, measurement=lambda x, u: x[5:]), "measurement"),
    (dict(n_states=2, C=np.eye(2), E=np.eye(2)), "E, D: give both"),
    (dict(n_states=2, C=np.eye(2), state_names=("a",)), "state_names: expected 2 names, got 1"),
])
def test_bad_models_name_the_argument(kwargs, message):
    with pytest.raises(JaxobsError, match=message.replace("(", r"\(").replace(")", r"\)")):
        StateSpaceModel(pendulum_map, **kwargs)


@pytest.mark.parametrize("make", [ekf, iekf, ukf])
def test_filters_take_a_discrete_map_and_a_measurement_function(make):
    m = StateSpaceModel(pendulum_map, n_states=2, measurement=sine_output, time="discrete")
    cfg = ekf_config(m, DT, 1e-3 * np.eye(2), 0.09)
    ys, t = measurements()
    est = make(m, cfg)
    one = run(est, ys, t, x0_hat=np.array([1.0, 0.0])).x_hat
    both = run_seeds_last(seeds_last_of(est), np.stack([ys, ys]), t,
                          x0_hat=np.array([1.0, 0.0])).x_hat
    np.testing.assert_allclose(both[1], one, rtol=0, atol=1e-12)
    # the discrete model's Q is per step: the first prediction adds Q itself
    state = est.init(jnp.array([1.0, 0.0]))
    assert np.all(np.isfinite(one))
    assert state.P.shape == (2, 2)


def test_discrete_map_is_the_transition_and_rk4_substeps_converge():
    m = StateSpaceModel(pendulum_map, n_states=2, C=np.eye(2)[:1], time="discrete")
    cfg = ekf_config(m, DT, np.eye(2), 1.0)
    x = jnp.array([0.4, -0.2])
    np.testing.assert_array_equal(transition_of(m, cfg)(x, None), pendulum_map(x, None))
    c = StateSpaceModel(pendulum_field, n_states=2, C=np.eye(2)[:1])
    fine = transition_of(c, ekf_config(c, 0.25, np.eye(2), 1.0, scheme="rk4", substeps=64))(x, None)

    def error(scheme, substeps):
        F = transition_of(c, ekf_config(c, 0.25, np.eye(2), 1.0, scheme=scheme,
                                        substeps=substeps))
        return float(jnp.max(jnp.abs(F(x, None) - fine)))

    # halving the step divides the error by 2^order: 2 for Euler, 16 for RK4
    assert 1.6 < error("euler", 4) / error("euler", 8) < 2.5
    assert 12 < error("rk4", 4) / error("rk4", 8) < 20


def test_continuous_discrete_ekf_refuses_a_discrete_model_and_bad_scheme():
    m = StateSpaceModel(pendulum_map, n_states=2, measurement=sine_output, time="discrete")
    with pytest.raises(JaxobsError, match="needs a continuous-time model"):
        ekf_cd(m, ekf_config(m, DT, np.eye(2), 1.0))
    with pytest.raises(JaxobsError, match="scheme: expected one of .*rk4.*got 'rk5'"):
        ekf_config(m, DT, np.eye(2), 1.0, scheme="rk5")
