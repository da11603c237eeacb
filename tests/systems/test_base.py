"""The generic path: a user's own system (a damped pendulum) built from functions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs import ControlAffineSystem, JaxobsError, NLPVEmbedding, ParameterMatrix
from jaxobs.bounds import empirical_bounds
from jaxobs.simulate import Scenario, simulate

G_L, DAMP = 9.81, 0.3


def pendulum():
    def drift(x):
        return jnp.array([x[1], -G_L * jnp.sin(x[0]) - DAMP * x[1]])

    def input_matrix(x):
        return jnp.array([[0.0], [1.0]])

    return ControlAffineSystem(drift, input_matrix, [[1.0, 0.0]], n_inputs=1,
                               state_names=("phi", "omega"), name="pendulum")


def pendulum_nlpv(sys):
    # x' = A x + G f(x) + B u with f = sin(x1): no scheduling needed but one dummy parameter
    # theta = cos(x1) multiplying nothing, to exercise the machinery.
    A = ParameterMatrix([()], [[[0.0, 1.0], [0.0, -DAMP]]])
    G = ParameterMatrix([()], [[[0.0], [-G_L]]])
    B = ParameterMatrix([(), (0,)], [[[0.0], [1.0]], [[0.0], [0.0]]])
    return NLPVEmbedding(sys, ("c1",), lambda x: jnp.cos(x[:1]), A, G, B,
                         lambda x: jnp.sin(x[:1]),
                         scheduling_from_output=lambda y: jnp.cos(y[:1]))


def test_user_system_simulates_and_embeds():
    sys = pendulum()
    assert (sys.n_states, sys.n_outputs, sys.n_inputs, sys.n_noises) == (2, 1, 1, 3)
    emb = pendulum_nlpv(sys)
    # f_dependence read off the Jacobian: sin(x1) depends on x1 only
    assert emb.f_dependence == ((True, False),)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(500, 2)) * 3)
    u = jnp.asarray(rng.normal(size=(500, 1)))
    np.testing.assert_allclose(jax.vmap(emb.vector_field)(x, u),
                               jax.vmap(sys.vector_field)(x, u), rtol=1e-13, atol=1e-13)
    sc = Scenario(sys, [1.0, 0.0], 0.01, 2.0, noise="paper", noise_cov=0.01,
                  input=lambda t: jnp.array([jnp.sin(t)]))
    traj = simulate(sc, 3)
    assert traj.x.shape == (3, 201, 2) and traj.y.shape == (3, 201, 1)
    assert traj.u.shape == (201, 1)
    b = empirical_bounds(traj.x, emb, state_names=sys.state_names)
    assert set(b) == {"c1", "phi", "omega"}
    assert b["c1"][0] <= b["c1"][1] <= 1.0


def test_parameter_matrix_validation():
    with pytest.raises(JaxobsError, match="repeats"):
        ParameterMatrix([(0, 0)], np.zeros((1, 2, 2)))
    with pytest.raises(JaxobsError, match="terms"):
        ParameterMatrix([(), (0,)], np.zeros((1, 2, 2)))
    sys = pendulum()
    A = ParameterMatrix([()], np.zeros((1, 3, 3)))
    G = ParameterMatrix([()], np.zeros((1, 2, 1)))
    B = ParameterMatrix([()], np.zeros((1, 2, 1)))
    with pytest.raises(JaxobsError, match=r"A: expected shape \(2, 2\)"):
        NLPVEmbedding(sys, ("c",), lambda x: x[:1], A, G, B, lambda x: x[:1])


def test_system_validation():
    with pytest.raises(JaxobsError, match="C"):
        ControlAffineSystem(lambda x: x, None, [1.0, 0.0])
    with pytest.raises(JaxobsError, match="E"):
        ControlAffineSystem(lambda x: x, None, [[1.0, 0.0]], E=np.eye(3), D=np.zeros((1, 3)))
    with pytest.raises(JaxobsError, match="both"):
        ControlAffineSystem(lambda x: x, None, [[1.0, 0.0]], E=np.eye(2))


def test_device_array_copies_host_values_and_keeps_tracers():
    from jaxobs._validation import device_array

    host = np.arange(6.0).reshape(2, 3)
    dev = device_array(host)
    host[0, 0] = 99.0  # the device copy is not a view of the caller's array
    assert dev.dtype == jnp.float64 and float(dev[0, 0]) == 0.0
    assert device_array([1, 2], np.uint32).dtype == jnp.uint32
    same = jnp.ones(3)
    assert device_array(same) is same
    assert jax.jit(lambda v: device_array(v) * 2)(jnp.ones(2, jnp.float32)).dtype == jnp.float64
