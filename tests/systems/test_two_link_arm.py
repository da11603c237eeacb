import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs import ArmParams, arm_nlpv, arm_quasi_lpv, two_link_arm


@pytest.fixture(scope="module")
def samples():
    rng = np.random.default_rng(1)
    x = rng.uniform(-4, 4, size=(2000, 4))
    u = rng.uniform(-3, 3, size=(2000, 2))
    return jnp.asarray(x), jnp.asarray(u)


def _rel_err(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / (1.0 + np.abs(np.asarray(b)))))


@pytest.mark.parametrize("params", [ArmParams(), ArmParams(p2=0.9, p6=0.5, p7=1.7)])
def test_factorizations_reproduce_vector_field(samples, params):
    x, u = samples
    sys = two_link_arm(params)
    ref = jax.vmap(sys.vector_field)(x, u)
    nlpv = jax.vmap(arm_nlpv(params).vector_field)(x, u)
    qlpv = jax.vmap(arm_quasi_lpv(params).vector_field)(x, u)
    assert _rel_err(nlpv, ref) < 1e-12
    assert _rel_err(qlpv, ref) < 1e-12


def test_nonlinear_model_against_equations_of_motion(samples):
    # M(q) ddq + c(q, dq) + g~(q) = p7 tau with the state-space sign convention (+g).
    p = ArmParams()
    x, u = samples
    f = jax.vmap(two_link_arm().vector_field)(x, u)
    q1, q2, dq1, dq2 = np.asarray(x).T
    d = q1 - q2
    M = np.array([[np.full_like(d, p.p1), p.p2 * np.cos(d)],
                  [p.p2 * np.cos(d), np.full_like(d, p.p3)]])
    ddq = np.asarray(f)[:, 2:].T
    lhs = np.einsum("ijs,js->is", M, ddq)
    g = np.array([-p.p4 * np.sin(q1), -p.p5 * np.sin(q2)])
    c = np.array([p.p2 * np.sin(d) * dq2**2 + p.p6 * dq1,
                  -p.p2 * np.sin(d) * dq1**2 + p.p6 * (dq2 - dq1)])
    rhs = g - c + p.p7 * np.asarray(u).T
    assert np.max(np.abs(lhs - rhs)) < 1e-11
    np.testing.assert_array_equal(np.asarray(f)[:, :2], np.asarray(x)[:, 2:])


def test_nlpv_structure():
    emb = arm_nlpv()
    assert emb.theta_names == ("theta1", "theta2", "theta3", "inv_h")
    assert emb.gain_parameters == (0, 1, 2)
    np.testing.assert_array_equal(np.asarray(emb.f_dependence), np.eye(4, dtype=bool))
    # every monomial is a product of distinct parameters: multi-affine
    for mat in (emb.A, emb.G, emb.B):
        assert all(len(set(m)) == len(m) for m in mat.monomials)
    # the corrected entries of PAPER-NOTES.md
    p = ArmParams()
    theta = np.array([0.3, -0.2, -0.06, 0.11])
    A = np.asarray(emb.A(jnp.asarray(theta)))
    B = np.asarray(emb.B(jnp.asarray(theta)))
    assert A[2, 3] == pytest.approx(p.p2 * p.p6 * theta[0] * theta[3])
    assert B[3, 1] == pytest.approx(p.p1 * theta[3])
    np.testing.assert_allclose(emb.A.evaluate_numpy(theta), A, rtol=1e-14)


def test_theta_from_output_equals_theta_from_state(samples):
    x, _ = samples
    emb = arm_nlpv()
    a = jax.vmap(emb.scheduling)(x)
    b = jax.vmap(emb.scheduling_from_output)(x[:, :2])
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    inv_h = np.asarray(a[:, 3])
    assert inv_h.min() >= 1 / (5.6794 * 1.7985) - 1e-12  # h <= p1 p3
    assert inv_h.max() <= 1 / (5.6794 * 1.7985 - 1.473**2) + 1e-12


def test_quasi_lpv_has_ten_affine_parameters():
    emb = arm_quasi_lpv()
    assert emb.n_rho == 10
    assert all(len(m) <= 1 for m in emb.A.monomials + emb.B.monomials)
    rho0 = np.asarray(emb.scheduling(jnp.zeros(4)))  # sin(q)/q continuous at 0
    assert np.all(np.isfinite(rho0))


def test_noise_maps():
    sep = two_link_arm()
    assert sep.E.shape == (4, 6) and sep.D.shape == (2, 6)
    sh = two_link_arm(noise="shared")
    np.testing.assert_array_equal(np.asarray(sh.E), np.ones((4, 1)))
    np.testing.assert_array_equal(np.asarray(sh.D), np.ones((2, 1)))
    with pytest.raises(ValueError, match="noise"):
        two_link_arm(noise="bogus")


def arm_loglik_case():
    """A short arm run (0.1 s, 2 seeds, a torque input) and the EKF's log-likelihood as a
    function of the arm's parameters (the system built from them inside)."""
    from jaxobs.estimators import ekf as E
    from jaxobs.simulate import Scenario, simulate

    def torque(t):
        return jnp.stack([2.0 * jnp.sin(2.0 * t), 1.5 * jnp.cos(3.0 * t)])

    sigma = np.diag([1.0] * 4 + [1e-4] * 2)
    sc = Scenario(two_link_arm(), (1.0, 1.0, 1.0, 1.0), 1e-3, 0.1, "paper", sigma, torque)
    tr = simulate(sc, 2)
    cfg = E.config_for(sc, P0=0.01 * np.eye(4))

    def loglik(params):
        est = E.ekf(two_link_arm(params), cfg)
        return jnp.sum(E.log_likelihood(est, tr.y, tr.t, tr.u, x0_hat=jnp.ones(4)))

    return loglik


def test_arm_parameters_are_leaves_new_values_do_not_recompile():
    from jaxobs.systems.two_link_arm import arm_params_of

    loglik = arm_loglik_case()
    a, b = two_link_arm(ArmParams(p6=1.0)), two_link_arm(ArmParams(p6=3.0))
    assert jax.tree.structure(a) == jax.tree.structure(b)  # the values are leaves
    assert float(arm_params_of(b).p6) == 3.0
    compiles = []

    def count(event, seconds, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        first = float(loglik(ArmParams(p6=1.0, p7=1.25)))  # a first shape: compiles
        n = len(compiles)
        values = [float(loglik(ArmParams(p6=p6, p1=p1))) for p6, p1 in ((3.0, 5.0), (2.5, 6.0))]
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    assert n > 0 and len(compiles) == n and len({first, *values}) == 3


def test_arm_parameter_gradient_and_vmap():
    loglik = arm_loglik_case()

    def of_p6(p6):
        return loglik(ArmParams()._replace(p6=p6))

    p6s, h = jnp.array([1.5, 2.0, 2.5]), 1e-4
    values, grads = jax.jit(jax.vmap(jax.value_and_grad(of_p6)))(p6s)  # one compilation
    np.testing.assert_allclose(values, [float(of_p6(float(v))) for v in p6s], rtol=1e-12)
    fd = (float(of_p6(2.0 + h)) - float(of_p6(2.0 - h))) / (2 * h)
    assert abs(float(grads[1]) - fd) <= 1e-6 * abs(fd), (grads, fd)
    assert len({float(g) for g in grads}) == 3
