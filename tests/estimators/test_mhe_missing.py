"""MHE with missing outputs (NaN in y): every window's optimum equals scipy's least squares of
the window cost with the missing residual rows removed, the arrival EKF skips the same outputs,
and the implicit gradient stays right. (The batched runner on gapped y equals the per-seed
``make_mhe``: tests/commands/test_estimate.py::test_estimate_mhe_skips_missing_samples.)"""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

from jaxobs.estimators.mhe import (
    MHEConfig,
    discretise,
    mhe_init,
    mhe_jit,
    mhe_sample_indices,
    mhe_step,
    next_window,
    run_mhe_batched,
    window_objective,
)
from jaxobs.simulate import paper_scenario, simulate
from tests.estimators.differences import central_differences

WV = np.array([[10.0, 3.0], [3.0, 5.0]])  # correlated: removing a row is not zeroing it
GAPS = ((2, 1), (4, 0), (4, 1), (6, 0))  # (MHE sample, output): sample 4 has neither
# a measurement covariance per MHE sample (time-varying R), correlated as Wv^-1
RS = np.linalg.inv(WV)[None] * (1.0 + 0.6 * np.sin(np.arange(10)))[:, None, None]
# and a process covariance per step (time-varying Q; the config's Ww = 200 I otherwise)
QS = np.eye(4)[None] / 200.0 * (1.0 + 0.5 * np.cos(np.arange(10)))[:, None, None]


@pytest.fixture(scope="module")
def gapped():
    sc = paper_scenario(dt=0.025, t_final=0.45)
    tr = simulate(sc, 1)
    idx = mhe_sample_indices(tr.t, 0.05)
    y = np.array(tr.y[0, idx])
    for k, j in GAPS:
        y[k, j] = np.nan
    return sc, tr, idx, y


def _sequence(cfg, system, y, u, R=None, Q=None):
    """Each MHE sample's window, warm start, optimum, estimate and arrival EKF (x_a, P) over
    y (M, p) with NaN, run by ``mhe_step`` with the mask (and R (M, p, p), Q (M, n, n) per
    sample)."""
    mask = ~np.isnan(y)

    @mhe_jit  # as the package compiles the MHE
    def scan(y, u, mask):
        def body(st, inp):
            window, z_warm, arrival = next_window(cfg, system, st, *inp)
            st, x_hat, info = mhe_step(cfg, system, st, *inp)
            return st, (window, z_warm, st.z, x_hat, info, arrival)

        data = (y, u, mask, *(None if c is None else jnp.asarray(c) for c in (R, Q)))
        return jax.lax.scan(body, mhe_init(cfg, system, jnp.zeros(4), missing=True), data)[1]

    return jax.tree.map(np.asarray, scan(jnp.asarray(np.nan_to_num(y, nan=7.0)), u, mask))


def _present_whitening(cfg, y, k, Rs=None):
    """Per node of MHE sample k's window: the whitening of its present outputs, (K, p, p) with
    Lv_i Lv_i^T = (R_j[P, P])^-1 in the present rows P (R_j = Rs[j], the node's sample j, or
    Wv^-1), zero elsewhere (built here in numpy from the gap pattern, not from the window)."""
    N, p = cfg.horizon, WV.shape[0]
    out = np.zeros((N + 1, p, p))
    for i in range(N + 1):
        j = i if k <= N else k - N + i
        if j > k:
            continue  # a node without a measurement yet (full information)
        P = np.flatnonzero(~np.isnan(y[j]))
        R = np.linalg.inv(WV) if Rs is None else Rs[j]
        if P.size:
            out[i][np.ix_(P, P)] = np.linalg.cholesky(np.linalg.inv(R[np.ix_(P, P)]))
    return out


def _residual(zf, window, L0, Lw, Lv):
    """The reference window residual r (|r|^2 = the cost without the missing rows)."""
    from jaxobs.systems.two_link_arm import two_link_arm

    system = two_link_arm()
    F = discretise(system, 0.05)
    z = zf.reshape(window.y.shape[0], 4)
    r0 = L0.T @ (z[0] - window.x_bar)
    rw = jnp.einsum("ka,kab->kb", z[1:] - jax.vmap(F)(z[:-1], window.u[:-1]), Lw)
    rv = jnp.einsum("ka,kab->kb", window.y - z @ system.C.T, Lv)
    return jnp.concatenate([r0, rw.ravel(), rv.ravel()])


def _reference_cost(zf, *args):
    return jnp.sum(_residual(zf, *args) ** 2)


# compiled once for every window
RES, JAC = jax.jit(_residual), jax.jit(jax.jacfwd(_residual))
COST, GRAD, HESS = (jax.jit(f) for f in (_reference_cost, jax.grad(_reference_cost),
                                         jax.hessian(_reference_cost)))


def _config(solver: str = "gauss-newton") -> MHEConfig:
    return MHEConfig(mhe_dt=0.05, horizon=3, measurement_weight=WV, solver=solver, tol=1e-10,
                     step_tol=0.0 if solver == "lbfgs" else 1e-12)


@pytest.fixture(scope="module")
def gauss_newton_run(gapped):
    """``_sequence`` of the Gauss-Newton MHE (horizon 3) over the gapped y, run once."""
    sc, tr, idx, y = gapped
    return _sequence(_config(), sc.system, y, tr.u[idx])


@pytest.fixture(scope="module")
def per_sample_R_run(gapped):
    """``_sequence`` of the Gauss-Newton MHE with the per-sample R ``RS``, run once."""
    sc, tr, idx, y = gapped
    return _sequence(_config(), sc.system, y, tr.u[idx], RS)


def _interval_whitening(cfg, k, Qs=None):
    """Per interval of MHE sample k's window: Lw_i (K-1, n, n) with Lw_i Lw_i^T = Q_j^-1,
    j the sample of the interval's first node (Qs[j] once it has come, else Ww^-1 = I/200)."""
    N = cfg.horizon
    out = np.zeros((N, 4, 4))
    for i in range(N):
        j = i if k <= N else k - N + i
        Q = np.eye(4) / 200.0 if Qs is None or j > k else Qs[j]
        out[i] = np.linalg.cholesky(np.linalg.inv(Q))
    return out


@pytest.mark.parametrize("solver, per_sample", [("gauss-newton", ""), ("lbfgs", ""),
                                                ("gauss-newton", "R"), ("gauss-newton", "RQ")])
def test_every_window_with_gaps_matches_scipy(gapped, gauss_newton_run, per_sample_R_run, solver,
                                              per_sample):
    """Windows 0..9 (horizon 3: growing, then moving) over a gap of one output (samples 2, 6)
    and of a whole sample (4), with a correlated measurement weight, or a time-varying
    correlated R per sample (each node weighted by its own R_j^-1), and a time-varying Q
    (each interval by its first node's Q_j^-1): the optimum equals
    scipy's LM solution (polished by two Newton steps of the reference cost) to 1e-8, and the
    window cost at it equals the reference |r|^2 to 1e-12. The missing entries are fed as 7.0
    (with the mask): read, they would move the optimum far from the reference."""
    sc, tr, idx, y = gapped
    cfg = _config(solver)
    Rs = RS if "R" in per_sample else None
    Qs = QS if "Q" in per_sample else None
    windows, z_warm, z_opt, x_hat, info, _ = (
        _sequence(cfg, sc.system, y, tr.u[idx], RS, QS) if Qs is not None
        else per_sample_R_run if Rs is not None
        else gauss_newton_run if solver == "gauss-newton"
        else _sequence(cfg, sc.system, y, tr.u[idx]))
    assert info.converged.all(), info
    L0 = np.linalg.cholesky(np.eye(4) * 100.0)
    for k in range(y.shape[0]):
        window = jax.tree.map(lambda a, k=k: jnp.asarray(a[k]), windows)
        L0k = np.eye(4) if k <= cfg.horizon else L0  # full information: l0 = I
        args = (window, jnp.asarray(L0k), jnp.asarray(_interval_whitening(cfg, k, Qs)),
                jnp.asarray(_present_whitening(cfg, y, k, Rs)))
        sol = least_squares(lambda v, args=args: np.asarray(RES(v, *args)), z_warm[k].ravel(),
                            jac=lambda v, args=args: np.asarray(JAC(v, *args)), method="lm",
                            x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=2000)
        ref = sol.x
        for _ in range(2):
            ref = ref - np.linalg.solve(np.asarray(HESS(ref, *args)),
                                        np.asarray(GRAD(ref, *args)))
        np.testing.assert_allclose(z_opt[k].ravel(), ref, rtol=0, atol=1e-8,
                                   err_msg=f"window {k}")
        np.testing.assert_allclose(x_hat[k], ref.reshape(-1, 4)[min(k, 3)], rtol=0, atol=1e-8)
        ours = float(window_objective(cfg, sc.system, jnp.asarray(z_opt[k]), window))
        assert ours == pytest.approx(float(COST(z_opt[k].ravel(), *args)), rel=1e-12)



@pytest.mark.parametrize("per_sample", [False, True])
def test_arrival_ekf_skips_the_missing_outputs(gapped, per_sample):
    """arrival "ekf", horizon 1: the arrival EKF's (x_a, P) of each moving window equals a
    numpy EKF over the leaving samples with the missing rows removed (C, y, R = Wv^-1 rows),
    1e-10; it passes samples 2 (one output), 4 (none) and 6 (one output). With a per-sample
    R and Q, each update uses the leaving sample's R_j, each prediction its Q_j."""
    sc, tr, idx, y = gapped
    cfg = MHEConfig(mhe_dt=0.05, horizon=1, measurement_weight=WV, arrival="ekf", tol=1e-12)
    Rs, Qs = (RS, QS) if per_sample else (None, None)
    _, _, _, _, _, (x_a, P_a) = _sequence(cfg, sc.system, y, tr.u[idx], Rs, Qs)
    F = discretise(sc.system, 0.05)
    dF = jax.jacfwd(F)
    C, R, Q = np.asarray(sc.system.C), np.linalg.inv(WV), np.eye(4) / 200.0
    x, P = np.zeros(4), np.eye(4)
    for k in range(2, y.shape[0]):  # window k (moving from k = 2) has left sample k - 2
        j = k - 2
        rows = np.flatnonzero(~np.isnan(y[j]))
        if rows.size:
            Cj = C[rows]
            Rj = (R if Rs is None else Rs[j])[np.ix_(rows, rows)]
            K = P @ Cj.T @ np.linalg.inv(Cj @ P @ Cj.T + Rj)
            x = x + K @ (y[j, rows] - Cj @ x)
            P = (np.eye(4) - K @ Cj) @ P
        u = np.asarray(tr.u[idx[j]])
        A = np.asarray(dF(jnp.asarray(x), jnp.asarray(u)))
        Qj = Q if Qs is None else Qs[j]
        x, P = np.asarray(F(jnp.asarray(x), jnp.asarray(u))), A @ P @ A.T + Qj
        np.testing.assert_allclose(x_a[k], x, rtol=0, atol=1e-10, err_msg=f"window {k}")
        np.testing.assert_allclose(P_a[k], P, rtol=1e-10, atol=1e-12, err_msg=f"window {k}")


def test_implicit_gradient_with_gaps_matches_finite_differences(gapped, gauss_newton_run):
    """d x*/d(process weight, measurement weight, y_6) of the moving window of sample 6 (nodes 3..6:
    sample 4 missing, sample 6's first output; the weight per node through
    ``node_measurement_weights``, the window's own at p = 0) by
    the implicit derivative == central differences of the solver's optimum."""
    from jaxobs.estimators._mhe_solvers import Model, node_measurement_weights
    from jaxobs.estimators.mhe_optax import SolverSpec, solve_window

    sc, tr, idx, y = gapped
    windows, z_warm = gauss_newton_run[:2]
    window = jax.tree.map(lambda a: jnp.asarray(a[6]), windows)
    present = jnp.asarray(~np.isnan(y[3:7]), dtype=float)
    model = Model(discretise(sc.system, 0.05), np.asarray(sc.system.C))
    spec = SolverSpec("gauss-newton", 200, 1e-13, 0.0, 0.0)

    def x_star_fn(p):
        d = window._replace(process_weight=window.process_weight * jnp.exp(p[0]),
                            measurement_weight=node_measurement_weights(WV * jnp.exp(p[1]),
                                                                        present),
                            y=window.y.at[-1].add(p[2:]))
        return solve_window(model, spec, jnp.asarray(z_warm[6]), d)[0][-1]

    np.testing.assert_allclose(window.measurement_weight,
                               node_measurement_weights(jnp.asarray(WV), present), atol=1e-12)
    x_star = mhe_jit(x_star_fn)  # compiled as the package compiles the MHE
    p0 = jnp.zeros(4)
    jac = np.asarray(mhe_jit(jax.jacfwd(x_star_fn))(p0))
    fd = central_differences(x_star, p0)
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-8)
    assert np.all(np.abs(fd[:, [0, 1, 3]]).max(axis=0) > 1e-4)  # they move the estimate
    assert np.all(jac[:, 2] == 0.0) and np.all(fd[:, 2] == 0.0)  # the missing y_6,0 does not


@pytest.mark.parametrize("bad", ["reversed", "scaled"])
def test_the_estimator_refuses_a_time_axis_it_is_not_built_for(gapped, bad):
    """``make_mhe`` is built for meas_dt: reversed or rescaled t is refused in one line (before
    this it was read as meas_dt steps whatever it said)."""
    from jaxobs import JaxobsError
    from jaxobs.estimators.base import run
    from jaxobs.estimators.mhe import make_mhe

    sc, tr, _, _ = gapped
    t = np.asarray(tr.t)
    t = t[::-1] if bad == "reversed" else 10 * t
    why = "strictly increasing" if bad == "reversed" else "samples every dt = 0.025"
    with pytest.raises(JaxobsError, match=f"^t: expected {why}"):
        run(make_mhe(sc.system, MHEConfig(mhe_dt=0.05, horizon=3), sc.dt), tr.y[0], t, tr.u)


def test_the_estimator_takes_per_sample_R_and_gaps(gapped, per_sample_R_run):
    """``make_mhe`` through ``base.run`` on the measurement grid (every 2nd sample an MHE one)
    with NaN at the gaps and ``R=`` (N+1, p, p): its estimates at the MHE samples equal the
    ``mhe_step`` scan given the MHE samples' R (1e-10); the R between them is never read."""
    from jaxobs.estimators.base import run
    from jaxobs.estimators.mhe import make_mhe

    sc, tr, idx, y = gapped
    y_meas = np.array(tr.y[0])
    y_meas[idx] = y
    R = np.broadcast_to(5.0 * np.eye(2), (y_meas.shape[0], 2, 2)).copy()
    R[idx] = RS
    got = np.asarray(run(make_mhe(sc.system, _config(), sc.dt), y_meas, tr.t, tr.u,
                         R=R).x_hat)[idx]
    np.testing.assert_allclose(got, per_sample_R_run[3], rtol=0, atol=1e-10)
    with pytest.raises(Exception, match="^Q: a per-sample Q needs an MHE step of one sample"):
        run(make_mhe(sc.system, _config(), sc.dt), y_meas, tr.t, tr.u,
            Q=np.broadcast_to(np.eye(4), (y_meas.shape[0], 4, 4)))
    with pytest.raises(Exception, match="^R: expected positive definite"):
        run_mhe_batched(_config(), sc.system, y_meas[None], tr.t, tr.u, R=-R)
