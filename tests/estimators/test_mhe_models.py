"""MHE on the models of the protocol (``systems.model``): a nonlinear measurement h(x, u), a
discrete-time map, integration substeps; each window's optimum against scipy, the batched run
against seed by seed, the warm linearization, an error on a tracker, the models it refuses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

import jaxobs
from jaxobs import JaxobsError
from jaxobs.estimators import mhe as M
from jaxobs.estimators._mhe_solvers import model_at_nodes
from jaxobs.simulate import Scenario, simulate
from jaxobs.study.montecarlo import montecarlo
from jaxobs.systems.model import StateSpaceModel

assert jaxobs  # float64

G, PEND_DT = 9.8, 0.0125


def pendulum():
    """x' = (x2, -g sin x1), y = sin x1 (dynamax's demo)."""
    return StateSpaceModel(lambda x, u: jnp.array([x[1], -G * jnp.sin(x[0])]), n_states=2,
                           measurement=lambda x, u: jnp.sin(x[:1]))


def pendulum_case(seeds=1, steps=10):
    """The pendulum from 1 rad, y = sin x1 + N(0, 0.1^2). (From dynamax's 1.5 rad with
    noise sd 0.3, where sin is flat and the residuals large, Gauss-Newton stalls: 100
    iterations without converging on 6 of 8 windows, the exact Hessian indefinite there.)"""
    sc = Scenario(pendulum(), [1.0, 0.0], PEND_DT, PEND_DT * steps, "paper",
                  np.diag([0.01, 4.0, 0.01]))
    cfg = M.noise_model_config(sc, PEND_DT, horizon=4, discretisation="rk4", substeps=2,
                               tol=1e-10, max_iters=100)
    return sc, simulate(sc, seeds), cfg, np.array([0.9, 0.1])


def ungm_case(seeds=1, steps=10):
    """The univariate nonstationary growth model: discrete, h = x^2 / 20, forcing u_k."""
    model = StateSpaceModel(lambda x, u: 0.5 * x + 25 * x / (1 + x**2) + u, n_states=1,
                            n_inputs=1, measurement=lambda x, u: x**2 / 20, time="discrete",
                            E=[[1.0, 0.0]], D=[[0.0, 1.0]])
    sc = Scenario(model, [0.1], 1.0, float(steps), "paper", np.diag([1.0, 1.0]),
                  input=lambda t: jnp.array([8 * jnp.cos(1.2 * t)]))
    cfg = M.noise_model_config(sc, 1.0, horizon=4, tol=1e-10, max_iters=100)
    return sc, simulate(sc, seeds), cfg, np.array([0.1])


def window_sequence(cfg, system, y, u, x0_hat):
    """Each sample's window, warm start, optimum, info, and the largest difference between the
    warm linearization (``warm_nodes``) and the model evaluated afresh at the warm start."""

    @jax.jit
    def scan(y, u):
        def body(st, inp):
            window, z0, _ = M.next_window(cfg, system, st, *inp)
            model = M.mhe_model(system, cfg)
            warm = M.warm_nodes(model, st, z0, window)
            fresh = model_at_nodes(model, z0, window.u)
            gap = jnp.max(jnp.stack([jnp.max(jnp.abs(a - b))
                                     for a, b in zip(warm, fresh, strict=True)]))
            st, _, info = M.mhe_step(cfg, system, st, *inp)
            return st, (window, z0, st.z, info, gap)

        return jax.lax.scan(body, M.mhe_init(cfg, system, x0_hat), (y, u))[1]

    return jax.tree.map(np.asarray, scan(y, u))


def scipy_solver(cfg, system, K):
    """solve(window, z0): the window by scipy's least_squares (MINPACK LM) on the weighted
    residual form, then two Newton steps on the exact Hessian of the window cost (dense):
    (states (K, n), cost). Compiled once for all windows."""
    model = M.mhe_model(system, cfg)

    def res(zf, window, chol):
        z = zf.reshape(K, -1)
        rw = (z[1:] - jax.vmap(model.transition)(z[:-1], window.u[:-1])) @ chol[1]
        rv = ((window.y - jax.vmap(system.output)(z, window.u)) @ chol[2]
              * jnp.sqrt(window.mask)[:, None])
        return jnp.concatenate([chol[0].T @ (z[0] - window.x_bar), rw.ravel(), rv.ravel()])

    def cost(zf, window):
        return M.window_objective(cfg, system, zf.reshape(K, -1), window)

    res_j, jac_j = jax.jit(res), jax.jit(jax.jacfwd(res))
    cost_j, grad_j, hess_j = jax.jit(cost), jax.jit(jax.grad(cost)), jax.jit(jax.hessian(cost))

    def solve(window, z0):
        chol = [jnp.linalg.cholesky(w) for w in (window.prior_weight, window.process_weight,
                                                 window.measurement_weight)]
        sol = least_squares(lambda v: np.asarray(res_j(v, window, chol)), z0.ravel(),
                            jac=lambda v: np.asarray(jac_j(v, window, chol)), method="lm",
                            x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=2000)
        z = sol.x
        for _ in range(2):
            z = z - np.linalg.solve(np.asarray(hess_j(z, window)),
                                    np.asarray(grad_j(z, window)))
        return z.reshape(z0.shape), float(cost_j(jnp.asarray(z), window))

    return solve


@pytest.mark.parametrize("case", [pendulum_case, ungm_case], ids=["pendulum-sin", "ungm"])
def test_every_window_optimum_matches_scipy(case):
    """Windows 0..7 (full information, then moving; horizon 4, the noise-model weights with the
    arrival EKF through h): states to 1e-8 and cost to 1e-12 (relative) of scipy's optimum; the
    warm linearization equals the model evaluated at the warm start."""
    sc, tr, cfg, x0_hat = case()
    idx = M.mhe_sample_indices(tr.t, cfg.mhe_dt)[:8]
    windows, z0, z_opt, info, gap = window_sequence(cfg, sc.system, tr.y[0, idx], tr.u[idx],
                                                    x0_hat)
    assert info.converged.all(), info
    assert np.max(gap) <= 1e-12, gap
    solve = scipy_solver(cfg, sc.system, cfg.horizon + 1)
    for k in range(idx.size):
        window = jax.tree.map(lambda a, k=k: jnp.asarray(a[k]), windows)
        ref_z, ref_cost = solve(window, z0[k])
        np.testing.assert_allclose(z_opt[k], ref_z, rtol=0, atol=1e-8, err_msg=f"window {k}")
        assert float(info.cost[k]) == pytest.approx(ref_cost, rel=1e-12, abs=1e-12), k


def test_batched_run_equals_seed_by_seed():
    """run_mhe_batched (seeds-last model evaluation under vmap) on the pendulum measured through
    sin: each seed's run alone (no vmap) to 1e-10."""
    sc, tr, cfg, x0_hat = pendulum_case(seeds=3, steps=12)
    cfg = M.noise_model_config(sc, PEND_DT, horizon=4)
    batched = M.run_mhe_batched(cfg, sc.system, tr.y, tr.t, tr.u, x0_hat=x0_hat)

    @jax.jit
    def one(y):
        def body(st, inp):
            st, x_hat, _ = M.mhe_step(cfg, sc.system, st, *inp)
            return st, x_hat

        return jax.lax.scan(body, M.mhe_init(cfg, sc.system, x0_hat), (y, tr.u))[1]

    for s in range(3):
        np.testing.assert_allclose(np.asarray(batched.x_hat[s]), np.asarray(one(tr.y[s])),
                                   rtol=0, atol=1e-10)


def test_mhe_tracks_two_stations_ranges_through_montecarlo():
    """The two-station range tracker of the IEKF test, started 50 off: MHE (horizon 5,
    noise-model weights, EKF arrival through the ranges) through montecarlo, 20 seeds over
    1 s. Its median position RMS is below 1 (the EKF's is 2.15 and 2.47 on these draws, the
    IEKF's 0.61 and 0.45: test_peer_problems)."""
    stations = jnp.array([[0.0, 0.0], [60.0, 0.0]])
    F = np.eye(4) + 0.1 * np.eye(4, k=2)
    model = StateSpaceModel(
        lambda x, u: jnp.asarray(F) @ x, n_states=4, time="discrete",
        measurement=lambda x, u: jnp.sqrt(jnp.sum((x[None, :2] - stations) ** 2, axis=1)),
        )
    sc = Scenario(model, [20.0, 40.0, 1.0, -1.0], 0.1, 1.0, "paper",
                  np.diag([1e-4, 1e-4, 0.01, 0.01, 1.0, 1.0]))
    out = montecarlo("mhe", scenario=sc, seeds=20, chunk=20, windows=[(0.0, 1.0)], horizon=5,
                     x0_hat=[-10.0, 70.0, 0.0, 0.0], P0=np.diag([40.0**2] * 2 + [4, 4]))
    assert out["mhe"]["mhe_dt"] == 0.1  # a discrete model's sample time
    assert out["diverged"] == 0 and out["solver"]["converged_fraction"] >= 0.99
    med = np.asarray(out["windows"]["0-1"]["median"])
    assert np.all(med[:2] < 1.0), med


def test_models_mhe_cannot_take():
    sc, tr, cfg, _ = ungm_case()
    with pytest.raises(JaxobsError, match="mhe_dt: a discrete-time model steps once"):
        M.run_mhe_batched(M.MHEConfig(mhe_dt=2.0), sc.system, tr.y, tr.t, tr.u)
    with pytest.raises(JaxobsError, match="discretisation, substeps: a discrete-time model"):
        M.make_mhe(sc.system, M.MHEConfig(mhe_dt=1.0, discretisation="rk4"), 1.0)
    with pytest.raises(JaxobsError, match="system: expected a model of the systems.model"):
        M.make_mhe(object(), M.MHEConfig(mhe_dt=1.0), 1.0)
    with pytest.raises(JaxobsError, match="substeps"):
        M.MHEConfig(substeps=0)
    with pytest.raises(JaxobsError, match="discretisation"):
        M.MHEConfig(discretisation="rk45")
