"""MHE: optimum against scipy, the two run paths, derivatives w.r.t. weights, bad input, errors."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

import jaxobs
from jaxobs import JaxobsError
from jaxobs.estimators import base
from jaxobs.estimators.mhe import (
    MHEConfig,
    MHEDiagnostics,
    convergence_statistics,
    discretise,
    make_mhe,
    mhe_init,
    mhe_jit,
    mhe_sample_indices,
    mhe_step,
    next_window,
    noise_model_config,
    run_mhe_batched,
    samples_per_mhe_step,
    window_objective,
)
from jaxobs.metrics import error_summary
from jaxobs.simulate import paper_scenario, simulate
from jaxobs.systems.two_link_arm import two_link_arm
from tests.estimators.differences import central_differences

assert jaxobs  # float64


@pytest.fixture(scope="module")
def short_truth():
    """The paper's scenario (dt = 1e-3, paper noise), 2 s, 2 seeds."""
    sc = paper_scenario(t_final=2.0)
    return sc, simulate(sc, 2)


@functools.partial(jax.jit, static_argnames=("dt", "scheme"))
def _residual(zf, window, chol, dt, scheme):
    """The window's weighted residual vector r with |r|^2 = V (the paper's arm)."""
    system = two_link_arm()
    F = discretise(system, dt, scheme)
    K, n = window.y.shape[0], system.n_states
    z = zf.reshape(K, n)
    L0, Lw, Lv = chol
    r0 = L0.T @ (z[0] - window.x_bar)
    rw = (z[1:] - jax.vmap(F)(z[:-1], window.u[:-1])) @ Lw
    rv = (window.y - z @ system.C.T) @ Lv * jnp.sqrt(window.mask)[:, None]
    return jnp.concatenate([r0, rw.ravel(), rv.ravel()])


_residual_jac = jax.jit(jax.jacfwd(_residual), static_argnames=("dt", "scheme"))


def _scipy_window_cost(config, window, z0):
    """Solve the window with scipy's least_squares (MINPACK LM, tight tolerances) on the residual
    form: (cost, z)."""
    chol = [jnp.linalg.cholesky(w) for w in (
        window.prior_weight, window.process_weight, window.measurement_weight)]
    args = (window, chol, config.mhe_dt, config.discretisation)
    sol = least_squares(lambda v: np.asarray(_residual(v, *args)), np.asarray(z0).ravel(),
                        jac=lambda v: np.asarray(_residual_jac(v, *args)), method="lm",
                        x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=2000)
    return 2.0 * sol.cost, sol.x.reshape(z0.shape)  # scipy's cost is half the sum of squares


def _window_sequence(cfg, system, y, u):
    """Run the MHE over (y (M, p), u (M, s)): each sample's window, warm start, optimum, info."""

    @mhe_jit  # as the package compiles the MHE
    def scan(y, u):
        def body(st, inp):
            window, z_warm, _ = next_window(cfg, system, st, *inp)
            st, x_hat, info = mhe_step(cfg, system, st, *inp)
            return st, (window, z_warm, st.z, x_hat, info)

        return jax.lax.scan(body, mhe_init(cfg, system, jnp.zeros(4)), (y, u))[1]

    return jax.tree.map(np.asarray, scan(y, u))


@pytest.mark.parametrize("solver", ["gauss-newton", "lbfgs"])
@pytest.mark.parametrize("weighting", ["paper", "noise-model"])
def test_every_window_optimum_matches_scipy(short_truth, solver, weighting):
    """Every window of a run (full information, then moving) is solved to scipy's optimum:
    states to 1e-8, cost to 1e-12 (relative), our gradient no larger than at scipy's solution,
    with the paper's weights and the noise-model weights (process weight 2e5, measurement 10,
    EKF arrival). tol 1e-10: at the default 1e-6 the states agree to about 1e-6 (the
    Gauss-Newton rate is linear on these residuals), the costs to 1e-12. L-BFGS runs with
    step_tol 0 (to the gradient test alone): its steps on the noise-model weights fall below the
    default 1e-12 |z| while |grad J| is still 8e-9 (window 4, since the arm's parameters became
    array leaves and the drift's rounding changed), above the 1e-9 J asked of it here."""
    sc, tr = short_truth
    stop = dict(solver=solver, tol=1e-10, step_tol=0.0 if solver == "lbfgs" else 1e-12)
    cfg = (MHEConfig(mhe_dt=0.05, **stop) if weighting == "paper"
           else noise_model_config(sc, 0.05, **stop))
    idx = mhe_sample_indices(tr.t, cfg.mhe_dt)[:16]  # windows 0..10 grow, 11.. move
    windows, z_warm, z_opt, x_hat, info = _window_sequence(cfg, sc.system, tr.y[0, idx],
                                                           tr.u[idx])
    assert info.converged.all(), info
    # scipy stops on cost changes, which resolve the states only to about sqrt(eps J / lambda_min)
    # (up to 3e-8 here): its solution is polished by two Newton steps on the exact Hessian
    # (dense, an independent method) before the states are compared to 1e-8
    atol = 1e-8
    objective = lambda z, w: window_objective(cfg, sc.system, z, w)  # noqa: E731
    grad = jax.jit(jax.grad(objective))
    hess = jax.jit(jax.hessian(objective))
    for k in range(idx.size):
        window = jax.tree.map(lambda a, k=k: a[k], windows)
        ref_cost, ref_z = _scipy_window_cost(cfg, window, z_warm[k])
        for _ in range(2):
            zz = jnp.asarray(ref_z)
            step = np.linalg.solve(np.asarray(hess(zz, window)).reshape(zz.size, zz.size),
                                   np.asarray(grad(zz, window)).ravel())
            ref_z = np.asarray(ref_z) - step.reshape(np.shape(ref_z))
        ours = float(window_objective(cfg, sc.system, jnp.asarray(z_opt[k]), window))
        assert ours == pytest.approx(float(info.cost[k]), rel=1e-12)
        assert ours == pytest.approx(ref_cost, rel=1e-12, abs=1e-12), (k, ours, ref_cost)
        np.testing.assert_allclose(z_opt[k], ref_z, rtol=0, atol=atol, err_msg=f"window {k}")
        np.testing.assert_allclose(x_hat[k], ref_z[min(k, cfg.horizon)], rtol=0, atol=atol)
        g_ours, g_ref = (np.max(np.abs(np.asarray(grad(z, window)))) for z in (z_opt[k], ref_z))
        assert g_ours <= max(g_ref, 1e-9 * max(1.0, ours)), (k, g_ours, g_ref)


def test_estimator_shape_matches_batched_runner():
    """make_mhe on the measurement grid (one seed, ``base.run``) == run_mhe_batched on the MHE
    grid at MHE samples (that seed of three, vmapped)."""
    sc = paper_scenario(dt=0.01, t_final=1.0)
    tr = simulate(sc, 3)
    cfg = MHEConfig(mhe_dt=0.05, horizon=4)
    est = make_mhe(sc.system, cfg, sc.dt, outputs=("window",))
    one = base.run(est, tr.y[1], tr.t, tr.u)
    fast = run_mhe_batched(cfg, sc.system, tr.y, tr.t, tr.u)
    idx = mhe_sample_indices(tr.t, cfg.mhe_dt)
    assert idx.tolist() == list(range(0, 101, 5))
    np.testing.assert_allclose(one.x_hat[idx], fast.x_hat[1], atol=1e-10)
    # the window trajectory on request: (N+1, n) per step, its row min(k, N) the estimate of
    # MHE sample k, its row 0 the smoothed estimate of sample k - N (once k >= N)
    win = np.asarray(one.diagnostics.window)
    assert win.shape == (101, 5, 4) and fast.diagnostics.window is None
    k = np.arange(idx.size)
    np.testing.assert_array_equal(win[idx, np.minimum(k, 4)], np.asarray(one.x_hat)[idx])
    np.testing.assert_array_equal(win[idx[:-1] + 1], win[idx[:-1]])  # kept between samples
    smoothed = np.linalg.norm(win[idx[4:], 0] - tr.x[1, idx[:-4]], axis=1)
    filtered = np.linalg.norm(np.asarray(one.x_hat)[idx[:-4]] - tr.x[1, idx[:-4]], axis=1)
    assert np.mean(smoothed) < np.mean(filtered)  # 1.21 against 1.30 (still converging)
    with pytest.raises(JaxobsError, match=r"^outputs: expected a subset of \('window',\)"):
        make_mhe(sc.system, cfg, sc.dt, outputs=("P",))
    solved = np.asarray(one.diagnostics.solved)
    assert solved.sum() == idx.size and solved[idx].all()
    assert np.isnan(np.asarray(one.diagnostics.cost)[~solved]).all()
    # between MHE samples: the model's Euler prediction at dt from the previous estimate
    x = np.asarray(one.x_hat)
    f = jax.vmap(lambda xx: sc.system.vector_field(xx, jnp.zeros(2)))
    np.testing.assert_allclose(x[1:5], x[0:4] + sc.dt * np.asarray(f(x[0:4])), atol=1e-12)
    stats = convergence_statistics(fast.diagnostics)
    assert stats["solves"] == 3 * idx.size
    assert stats["converged_share"] == 1.0 and stats["unconverged_steps"] == 0


def test_convergence_statistics_count_unconverged_steps():
    it = np.array([[2, 3, 20, 0], [1, 2, 2, 0]])
    conv = np.array([[True, True, False, False], [True, True, True, False]])
    solved = np.array([[True, True, True, False], [True, True, True, False]])
    cost = np.array([[1.0, 2.0, np.nan, np.nan], [1.0, 1.0, 1.0, np.nan]])
    stats = convergence_statistics(MHEDiagnostics(it, cost, cost, conv, solved))
    assert stats["solves"] == 6 and stats["unconverged_steps"] == 1
    assert stats["converged_share"] == pytest.approx(5 / 6)
    assert stats["unconverged_seeds"] == [0] and stats["iterations_max"] == 20
    assert stats["iterations_mean"] == pytest.approx(30 / 6)
    assert stats["nonfinite_cost_steps"] == 1


@pytest.mark.parametrize("arrival", ["fixed", "ekf"])
def test_gradient_wrt_log_weights_matches_finite_differences(arrival):
    """d(loss of a whole MHE run)/d(log-weights) by the implicit derivative == central FD.

    The run is one seed's scan of ``mhe_step`` (what ``run_mhe_batched`` runs per seed, without
    the vmap over seeds: the batched path equals it, test_estimator_shape_matches_batched_runner
    and test_mhe_models), jitted once with the weights as arguments: the 8 FD runs reuse one
    compilation, and the derivative compiles without the seeds-last batching."""
    sc = paper_scenario(dt=0.01, t_final=0.6)
    tr = simulate(sc, 1)
    idx = mhe_sample_indices(tr.t, 0.05)
    x_true, y, u = tr.x[0, idx], tr.y[0, idx], tr.u[idx]

    def loss_fn(logw):
        cfg = MHEConfig.from_log_weights(logw[0], logw[1], logw[2], logw[3], mhe_dt=0.05,
                                         horizon=3, tol=1e-12, max_iters=50, arrival=arrival)

        def body(st, inp):
            st, x_hat, _ = mhe_step(cfg, sc.system, st, *inp)
            return st, x_hat

        x_hat = jax.lax.scan(body, mhe_init(cfg, sc.system, jnp.zeros(4)), (y, u))[1]
        return jnp.sum((x_hat - x_true) ** 2)

    loss = mhe_jit(loss_fn)  # compiled as the package compiles the MHE
    logw = jnp.log(jnp.array([100.0, 200.0, 1.0, 1.0]))
    g = mhe_jit(jax.grad(loss_fn))(logw)
    fd = central_differences(loss, logw)
    if arrival == "ekf":  # the arrival weight is unused there
        assert float(g[0]) == 0.0 and abs(fd[0]) < 1e-8
    np.testing.assert_allclose(np.asarray(g), fd, rtol=2e-5, atol=1e-9)
    assert np.all(np.abs(fd[1:]) > 1e-6)  # the weights do matter


@pytest.mark.slow
def test_errors_paper_weights_and_finer_grid():
    """Paper weights at dt = 0.05 on the EKF's truth: L2 on 5..15 s within 3x of the paper's
    row. Noise-model weights (EKF arrival): positions at dt = 0.005 clearly beat dt = 0.05.
    Medians over 8 seeds (2 seeds left the x2 comparison to the draws of those seeds)."""
    sc = paper_scenario()
    tr = simulate(sc, 8)
    t, x = np.asarray(tr.t), np.asarray(tr.x)

    def errors(cfg):
        res = run_mhe_batched(cfg, sc.system, tr.y, tr.t, tr.u)
        assert convergence_statistics(res.diagnostics)["converged_share"] == 1.0
        idx = mhe_sample_indices(tr.t, cfg.mhe_dt)
        summ = error_summary(t[idx], x[:, idx], np.asarray(res.x_hat))
        assert summ["diverged"] == 0
        return np.asarray(summ["windows"]["5-15"]["median"])

    med = errors(MHEConfig(mhe_dt=0.05))
    paper = np.array([0.0812, 0.0759, 0.0941, 0.1012])
    assert np.all(med < 3 * paper) and np.all(med > paper / 3), med
    coarse = errors(noise_model_config(sc, 0.05))
    fine = errors(noise_model_config(sc, 0.005))
    assert np.all(fine[:2] < 0.7 * coarse[:2]), (fine, coarse)
    assert np.all(fine < 1.5 * coarse), (fine, coarse)


def test_noise_model_config_weights():
    sc = paper_scenario()
    cfg = noise_model_config(sc, 0.05)
    np.testing.assert_allclose(np.asarray(cfg.process_weight), np.eye(4) / (50 * 1e-6 * 0.1))
    np.testing.assert_allclose(np.asarray(cfg.measurement_weight), np.eye(2) * 10.0)
    assert cfg.arrival == "ekf"
    with pytest.raises(JaxobsError, match="singular"):
        noise_model_config(paper_scenario(noise_maps="shared"), 0.05)


def test_bad_input():
    sc = paper_scenario(dt=0.01, t_final=0.5)
    tr = simulate(sc, 1)
    with pytest.raises(JaxobsError, match="horizon"):
        MHEConfig(horizon=0)
    with pytest.raises(JaxobsError, match="process_weight"):
        MHEConfig(process_weight=-1.0)
    with pytest.raises(JaxobsError, match="arrival_weight.*positive definite"):
        MHEConfig(arrival_weight=np.diag([1.0, 1.0, 0.0, 1.0]))
    with pytest.raises(JaxobsError, match="measurement_weight.*positive definite"):
        MHEConfig(measurement_weight=np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(JaxobsError, match="solver"):
        MHEConfig(solver="newton")
    with pytest.raises(JaxobsError, match="discretisation"):
        MHEConfig(discretisation="rk45")
    with pytest.raises(JaxobsError, match="measurement_weight.*shape"):
        make_mhe(sc.system, MHEConfig(measurement_weight=np.ones(4)), sc.dt)
    with pytest.raises(JaxobsError, match="mhe_dt.*whole multiple.*0.01"):
        make_mhe(sc.system, MHEConfig(mhe_dt=0.025), sc.dt)
    with pytest.raises(JaxobsError, match="mhe_dt.*whole multiple"):
        run_mhe_batched(MHEConfig(mhe_dt=0.015), sc.system, tr.y, tr.t, tr.u)
    with pytest.raises(JaxobsError, match="mhe_dt"):
        samples_per_mhe_step(0.01, 0.005)
    assert samples_per_mhe_step(0.001, 0.05) == 50
    with pytest.raises(JaxobsError, match="y: expected shape"):
        run_mhe_batched(MHEConfig(mhe_dt=0.05), sc.system, tr.y[0], tr.t, tr.u)
    with pytest.raises(JaxobsError, match="t: expected a uniform"):
        run_mhe_batched(MHEConfig(mhe_dt=0.05), sc.system, tr.y, tr.t ** 2, tr.u)


def test_chunked_vmap_equals_vmap():
    from jaxobs.estimators.mhe import _chunked_vmap

    a = jnp.arange(7.0 * 3).reshape(7, 3)
    b = jnp.arange(7.0)

    def fn(x, s):
        return x * s, jnp.sum(x)

    want = jax.vmap(fn)(a, b)
    for chunk in (2, 3, 7, 10):
        got = _chunked_vmap(fn, (a, b), chunk)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)


@pytest.fixture(scope="module")
def moving_window(short_truth):
    """The 8th window (horizon 4: a moving one) of seed 0 and its warm start."""
    sc, tr = short_truth
    cfg = MHEConfig(mhe_dt=0.05, horizon=4)
    idx = mhe_sample_indices(tr.t, cfg.mhe_dt)[:8]
    windows, z_warm, _, _, _ = _window_sequence(cfg, sc.system, tr.y[0, idx], tr.u[idx])
    return sc, cfg, jax.tree.map(lambda a: jnp.asarray(a[-1]), windows), jnp.asarray(z_warm[-1])


@pytest.mark.parametrize("solver", ["gauss-newton", "lbfgs", "lbfgs-plain"])
def test_implicit_gradient_for_every_solver(moving_window, solver):
    """d chi*/d(weights, prior, data) of one moving window through ``solve_window`` (the implicit
    derivative at the optimum) == central finite differences of the solver's own optimum."""
    from jaxobs.estimators._mhe_solvers import Model
    from jaxobs.estimators.mhe_optax import SolverSpec, solve_window

    sc, cfg, window, z_warm = moving_window
    model = Model(discretise(sc.system, cfg.mhe_dt, cfg.discretisation), np.asarray(sc.system.C))
    spec = SolverSpec(solver, 2000, 1e-13, 0.0, 0.0)

    def x_star_fn(p):  # (log process scale, log measurement scale, prior mean shift, y shift)
        d = window._replace(process_weight=window.process_weight * jnp.exp(p[0]),
                            measurement_weight=window.measurement_weight * jnp.exp(p[1]),
                            x_bar=window.x_bar + p[2], y=window.y.at[-1, 0].add(p[3]))
        return solve_window(model, spec, z_warm, d)[0][-1]

    x_star = mhe_jit(x_star_fn)  # compiled as the package compiles the MHE
    p0 = jnp.zeros(4)
    jac = np.asarray(mhe_jit(jax.jacfwd(x_star_fn))(p0))
    fd = central_differences(x_star, p0)
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-8)
    assert np.all(np.abs(fd).max(axis=0) > 1e-4)  # every parameter moves the estimate


def test_montecarlo_json_reports_the_solver():
    """The Monte Carlo entry's extra: solver name and chain, converged fraction, iterations."""
    import json

    from jaxobs.study import montecarlo as MC

    sc = paper_scenario(dt=0.01, t_final=1.0)
    tr = simulate(sc, 2)
    _, x_hat, extra = MC.run_estimator_on_truth("mhe", sc, tr.t, tr.y, tr.u, chunk=2,
                                                horizon=4)
    summary = extra["solver"]
    assert summary["name"] == "gauss-newton" and "scale_by_block_gauss_newton" in summary["chain"]
    assert summary["windows"] == 2 * 21 and summary["converged_fraction"] == 1.0
    assert summary["unconverged_windows"] == 0 and summary["unconverged_seeds"] == []
    assert 1 <= summary["iterations_median"] <= summary["iterations_max"] <= 20
    assert 0 <= summary["grad_norm_max"] <= 1e-6 * 100
    json.dumps(extra["solver"])
