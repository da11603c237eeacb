import subprocess
import sys

import jax
import jax.numpy as jnp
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


def test_two_cpu_devices_each_simulate_half_the_seeds_with_the_same_bits(tmp_path):
    """On two CPU devices the fast path runs one shard of the seeds per device (shard_map); the
    result is split over both and equal bit for bit to one device's (201 samples: three whole
    blocks and the overlapping last one)."""
    code = ("import sys, jaxobs, jax, numpy as np\n"
            "jax.config.update('jax_num_cpu_devices', 2)\n"
            "from jaxobs.simulate import paper_scenario, simulate\n"
            "tr = simulate(paper_scenario(t_final=0.2), [3, 4])\n"
            "assert len(tr.x.sharding.device_set) == 2, tr.x.sharding\n"
            "np.savez(sys.argv[1], x=tr.x, y=tr.y)\n")
    out = tmp_path / "two.npz"
    proc = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    one = simulate(paper_scenario(t_final=0.2), [3, 4])
    two = np.load(out)
    np.testing.assert_array_equal(two["x"], np.asarray(one.x))
    np.testing.assert_array_equal(two["y"], np.asarray(one.y))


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


# ------------------------------------------------------- general models (issue 17)


def test_a_state_space_model_of_the_arm_simulates_as_the_arm():
    """The per-seed path of a StateSpaceModel (same f, C, E, D) gives the arm's seeds-last
    Philox truth: the same draws (random.normal_block), the same Euler recursion."""
    from jaxobs.systems.model import StateSpaceModel

    sc = paper_scenario(t_final=0.03)
    s = sc.system
    model = StateSpaceModel(lambda x, u: s.vector_field(x, u), n_states=4, n_inputs=2, C=s.C,
                            E=s.E, D=s.D)
    a = simulate(sc, 3)
    b = simulate(Scenario(model, sc.x0, sc.dt, sc.t_final, "paper", sc.noise_cov), 3)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_allclose(a.y, b.y, rtol=0, atol=1e-15)


def test_discrete_and_nonlinear_output_models_simulate():
    from jaxobs.systems.model import StateSpaceModel

    model = StateSpaceModel(lambda x, u: 0.9 * x + u, n_states=1, n_inputs=1, time="discrete",
                            measurement=lambda x, u: x**2, E=[[1.0, 0.0]], D=[[0.0, 1.0]])
    sc = Scenario(model, [1.0], 1.0, 3.0, "paper", np.diag([0.0, 0.0]),
                  input=lambda t: jnp.array([t]))
    tr = simulate(sc, 1)
    np.testing.assert_allclose(tr.x[0, :, 0], [1.0, 0.9, 1.81, 3.629], rtol=1e-14)
    np.testing.assert_allclose(tr.y[0, :, 0], np.asarray(tr.x[0, :, 0]) ** 2, rtol=1e-14)
    with pytest.raises(JaxobsError, match="^noise: 'sde' needs a continuous-time model"):
        Scenario(model, [1.0], 1.0, 3.0, "sde")


def test_a_continuous_model_with_rk4_substeps():
    """x' = -x, noise-free paper convention with RK4 and 4 substeps: x_k = g^(4k), g = RK4's
    amplification factor 1 - h + h^2/2 - h^3/6 + h^4/24 (h = 0.025)."""
    from jaxobs.systems.model import StateSpaceModel

    model = StateSpaceModel(lambda x, u: -x, n_states=1, C=[[1.0]])
    sc = Scenario(model, [1.0], 0.1, 1.0, "paper", 0.0, scheme="rk4", substeps=4)
    x = np.asarray(simulate(sc, 1).x[0, :, 0])
    h = 0.025
    g = 1 - h + h**2 / 2 - h**3 / 6 + h**4 / 24
    np.testing.assert_allclose(x, g ** (4 * np.arange(11)), rtol=1e-13)
    np.testing.assert_allclose(x, np.exp(-np.arange(11) * 0.1), rtol=1e-8)
