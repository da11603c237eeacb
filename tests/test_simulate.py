import jax
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jaxobs import JaxobsError, two_link_arm
from jaxobs.random import normal_block
from jaxobs.simulate import Scenario, paper_scenario, simulate


def test_none_matches_dop853_reference():
    sc = paper_scenario(noise="none")
    traj = simulate(sc, 1)
    f = jax.jit(lambda x: two_link_arm().vector_field(x, np.zeros(2)))
    ref = solve_ivp(lambda t, x: np.asarray(f(x)), (0.0, 15.0), [1.0, 1.0, 1.0, 1.0],
                    method="DOP853", rtol=1e-12, atol=1e-12, t_eval=np.asarray(traj.t))
    assert ref.success
    assert np.max(np.abs(ref.y.T - np.asarray(traj.x[0]))) < 1e-8
    np.testing.assert_array_equal(np.asarray(traj.y[0]), np.asarray(traj.x[0, :, :2]))


@pytest.mark.parametrize("generator", ["philox", "threefry"])
def test_paper_convention_is_euler_with_noise_on_the_derivative(generator):
    # 71 samples: one block of 64 steps and a last, partial one (the philox path)
    sc = paper_scenario(t_final=0.07, generator=generator)
    traj = simulate(sc, 2)
    sys = sc.system
    if generator == "threefry":  # the earlier generator, still selectable
        w = np.asarray(jax.random.normal(jax.random.PRNGKey(1), (71, 6))) * np.sqrt(0.1)
    else:
        w = np.asarray(normal_block([1], 71, 6))[0] * np.sqrt(0.1)
    xs = [np.array([1.0, 1.0, 1.0, 1.0])]
    for k in range(70):
        xs.append(xs[-1] + 0.001 * (np.asarray(sys.vector_field(xs[-1], np.zeros(2)))
                                    + w[k, :4]))
    np.testing.assert_allclose(np.asarray(traj.x[1]), np.array(xs), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(traj.y[1]), np.array(xs)[:, :2] + w[:, 4:],
                               rtol=0, atol=1e-14)


def test_same_seed_same_bits_whatever_the_batch():
    sc = paper_scenario(t_final=0.2)
    a = simulate(sc, 5)
    b = simulate(sc, [3, 4])
    np.testing.assert_array_equal(np.asarray(a.x[3:]), np.asarray(b.x))
    np.testing.assert_array_equal(np.asarray(a.y[3:]), np.asarray(b.y))
    assert not np.array_equal(np.asarray(a.x[0]), np.asarray(a.x[1]))


def test_sde_convention_shapes_and_statistics():
    # dx = E dW only (zero drift): x(T) - x(0) ~ N(0, cov * T)
    from jaxobs import ControlAffineSystem

    sys = ControlAffineSystem(lambda x: 0.0 * x, None, [[1.0, 0.0]], E=np.eye(2),
                              D=np.zeros((1, 2)))
    sc = Scenario(sys, [0.0, 0.0], 0.01, 1.0, noise="sde", noise_cov=0.5 * np.eye(2))
    traj = simulate(sc, 400)
    end = np.asarray(traj.x[:, -1])
    assert traj.x.shape == (400, 101, 2)
    assert abs(end.var(axis=0).mean() - 0.5) < 0.1
    full = simulate(paper_scenario(noise="sde", t_final=0.1), 2)
    assert np.all(np.isfinite(np.asarray(full.x)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(x0=[1.0, 1.0, 1.0]), r"x0: expected shape \(4,\)"),
        (dict(dt=0.0), "dt: expected a positive"),
        (dict(dt=-1e-3), "dt: expected a positive"),
        (dict(t_final=1.0005), "t_final: expected a whole number"),
        (dict(noise="brownian"), "noise: expected one of"),
        (dict(generator="mt19937"), "generator: expected one of"),
    ],
)
def test_bad_scenarios(kwargs, match):
    with pytest.raises(JaxobsError, match=match):
        paper_scenario(**kwargs)


def test_bad_seeds():
    sc = paper_scenario(t_final=0.01)
    with pytest.raises(JaxobsError, match="seeds"):
        simulate(sc, 0)
    with pytest.raises(JaxobsError, match="seeds"):
        simulate(sc, [0.5, 1.5])
