"""The NLPV observer: convergence to round-off on the noise-free scenario with Theorem 1 designs
(as printed and gain-bounded, from ``jaxobs.design.nlpv_lmi``), stiff gains, seeds-last vs
plain, and designs or measurements that do not fit."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs import JaxobsError
from jaxobs.design.defaults import arm_design_inputs
from jaxobs.design.nlpv_lmi import design_nlpv
from jaxobs.estimators import nlpv as NL
from jaxobs.estimators._batching.run import run_seeds_last
from jaxobs.estimators.base import run, run_batched
from jaxobs.simulate import Scenario, paper_scenario, simulate
from jaxobs.systems.two_link_arm import arm_nlpv


@pytest.fixture(scope="module")
def designs():
    a = arm_design_inputs()
    return {
        "printed": design_nlpv(a.embedding, a.theta_bounds, a.gamma, check=False),
        "bounded": design_nlpv(a.embedding, a.theta_bounds, a.gamma, gain_bound=100.0,
                               check=False),
    }


@pytest.mark.parametrize("which", ["printed", "bounded"])
def test_converges_to_round_off_on_the_noise_free_scenario(designs, which):
    """From x^(0) = 0 the error decays to round-off. The designs decay slowly along the
    output's common mode (their gains cancel the shared noise, L D ~ E), so the run is 40 s;
    dt = 5 ms keeps it short (Tsit5's truncation is still ~1e-14 per step)."""
    d = designs[which]
    emb = arm_nlpv()
    sc = paper_scenario(noise="none", noise_maps="shared", dt=0.005, t_final=40.0)
    tr = simulate(sc, 1)
    obs = NL.nlpv_observer(emb, d, NL.nlpv_config(sc.dt), use_input=False)
    err = np.abs(np.asarray(run(obs, tr.y[0], tr.t, tr.u).x_hat - tr.x[0]))
    assert err[0].max() > 0.9  # started at 0, truth at 1
    assert err[-1000:].max() < 1e-10, err[-1000:].max(axis=0)
    if which == "printed":
        assert d.max_gain * 1e-3 > 100  # dt |L| >> 1 at the paper's dt


def test_paper_printed_gains_converge_on_the_papers_trajectory():
    """The gains as printed in the paper converge on its trajectory at its dt = 1e-3 (they
    are not stabilizing over the whole theta box: A - L C has eigenvalues with real part ~1e3
    at some vertices of it, and at dt = 5 ms the discrete observer diverges)."""
    emb = arm_nlpv()
    sc = paper_scenario(noise="none", noise_maps="shared", t_final=10.0)
    tr = simulate(sc, 1)
    obs = NL.nlpv_observer(emb, NL.paper_gains_design(emb), NL.nlpv_config(sc.dt),
                           use_input=False)
    err = np.abs(np.asarray(run(obs, tr.y[0], tr.t, tr.u).x_hat - tr.x[0]))
    assert err[-1].max() < 1e-2 * err[0].max(), err[-1]


def test_stiff_gains_backward_euler_converges_where_forward_euler_explodes(designs):
    """The design as printed has gains ~4e5 and an output-error mode at dt lambda = -1.65 for
    dt = 1 ms (forward Euler's limit is -2); at dt = 2 ms forward Euler of the observer ODE
    amplifies it 2.3x per step, the split step with the backward-Euler injection converges."""
    d = designs["printed"]
    emb = arm_nlpv()
    sc = paper_scenario(noise="none", noise_maps="shared", dt=0.002, t_final=2.0)
    tr = simulate(sc, 1)
    obs = NL.nlpv_observer(emb, d, NL.nlpv_config(sc.dt), use_input=False)
    err = np.abs(np.asarray(run(obs, tr.y[0], tr.t, tr.u).x_hat - tr.x[0]))
    assert np.all(np.isfinite(err)) and err[-1].max() < 0.5 * err[0].max()
    C, Ls, g = jnp.asarray(emb.system.C), jnp.asarray(d.gain_stack()), list(d.gain_indices())

    def forward_euler(x, y):
        th = emb.scheduling_from_output(y)
        L = Ls[0] + jnp.tensordot(th[jnp.asarray(g)], Ls[1:], axes=1)
        f = emb.A(th) @ x + emb.G(th) @ emb.nonlinearity(x)
        x = x + sc.dt * (f + L @ (y - C @ x))
        return x, x

    xs = np.asarray(jax.lax.scan(forward_euler, jnp.zeros(4), tr.y[0])[1])
    assert not np.all(np.abs(xs) < 1e6)


@pytest.mark.parametrize("scheduling,solver,seeds", [("propagated", "tsit5", 4),
                                                    ("hold", "heun", 2)])
def test_seeds_last_equals_plain(designs, scheduling, solver, seeds):
    emb = arm_nlpv()
    sc = paper_scenario(noise_maps="shared", t_final=0.2)
    tr = simulate(sc, seeds)
    cfg = NL.nlpv_config(sc.dt, scheduling=scheduling, solver=solver)
    d = designs["bounded"]
    fast = run_seeds_last(NL.nlpv_observer_seeds_last(emb, d, cfg), tr.y, tr.t,
                          diagnostics=True)
    plain = run_batched(NL.nlpv_observer(emb, d, cfg), tr.y, tr.t, tr.u)
    np.testing.assert_allclose(fast.x_hat, plain.x_hat, rtol=0, atol=1e-10)
    np.testing.assert_allclose(fast.diagnostics["theta"], plain.diagnostics["theta"], rtol=0,
                               atol=1e-12)
    np.testing.assert_allclose(fast.diagnostics["innovation"], plain.diagnostics["innovation"],
                               rtol=0, atol=1e-10)


def test_seeds_last_with_an_input_equals_plain(designs):
    """A nonzero input: B(theta) u enters the model part (entry by entry on the fast path)."""
    emb = arm_nlpv()
    sc = paper_scenario(noise_maps="shared", t_final=0.2,
                        input=lambda t: jnp.stack([jnp.sin(7.0 * t), 0.5 * jnp.cos(3.0 * t)]))
    tr = simulate(sc, 3)
    assert np.max(np.abs(tr.u)) > 0.4
    cfg = NL.nlpv_config(sc.dt)
    d = designs["bounded"]
    fast = run_seeds_last(NL.nlpv_observer_seeds_last(emb, d, cfg), tr.y, tr.t, tr.u)
    plain = run_batched(NL.nlpv_observer(emb, d, cfg), tr.y, tr.t, tr.u)
    without = run_batched(NL.nlpv_observer(emb, d, cfg, use_input=False), tr.y, tr.t, tr.u)
    np.testing.assert_allclose(fast.x_hat, plain.x_hat, rtol=0, atol=1e-10)
    assert np.max(np.abs(np.asarray(plain.x_hat) - np.asarray(without.x_hat))) > 1e-4


def test_designs_and_measurements_that_do_not_fit(designs):
    emb = arm_nlpv()
    d = designs["bounded"]
    cfg = NL.nlpv_config(1e-3)
    with pytest.raises(JaxobsError, match="C has shape"):
        NL.nlpv_observer(emb, d.replace(C=np.eye(3), L=tuple(np.zeros((3, 3)) for _ in d.L)),
                         cfg)
    with pytest.raises(JaxobsError, match="C differs"):
        NL.nlpv_observer(emb, d.replace(C=np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])), cfg)
    with pytest.raises(JaxobsError, match="theta_names"):
        NL.nlpv_observer(emb, d.replace(theta_names=("a", "b", "c", "d")), cfg)
    with pytest.raises(JaxobsError, match="gain_parameters"):
        NL.nlpv_observer_seeds_last(emb, d.replace(gain_parameters=("theta1", "theta2")), cfg)
    with pytest.raises(JaxobsError, match="not feasible"):
        NL.nlpv_observer(emb, d.replace(feasible=False, status="infeasible"), cfg)
    with pytest.raises(JaxobsError, match=r"L\[1\] holds NaN"):
        NL.nlpv_observer(emb, d.replace(L=(d.L[0], d.L[1] * np.nan, *d.L[2:])), cfg)
    with pytest.raises(JaxobsError, match="expected a jaxobs.design.io.Design"):
        NL.nlpv_observer(emb, {"L": d.L}, cfg)
    blind = dataclasses.replace(emb, scheduling_from_output=None)
    with pytest.raises(JaxobsError, match="scheduling_from_output is None"):
        NL.nlpv_observer(blind, d, cfg)
    with pytest.raises(JaxobsError, match="scheduling"):
        NL.nlpv_config(1e-3, scheduling="state")
    t = np.arange(11) * 1e-3
    with pytest.raises(JaxobsError, match=r"y: expected shape \(S, N\+1, p\) with p=2"):
        run_seeds_last(NL.nlpv_observer_seeds_last(emb, d, cfg), np.zeros((2, 11, 4)), t)
    with pytest.raises(JaxobsError, match=r"u: expected shape \(11, 2\)"):
        run(NL.nlpv_observer(emb, d, cfg), np.zeros((11, 2)), t, np.zeros((11, 3)))


def _gapped(seeds: int = 1):
    sc = paper_scenario(noise_maps="shared", t_final=0.015)
    tr = simulate(sc, seeds)
    return sc, tr, np.array(tr.y)


def test_a_missing_sample_is_a_zero_innovation_sample(designs):
    """Every output of y_5 missing: the run equals the run on y with y_5 replaced by the
    observer's own prediction C x^_5 (zero innovation, theta(C x^)): the step is open loop."""
    emb, d = arm_nlpv(), designs["bounded"]
    sc, tr, y = _gapped()
    obs = NL.nlpv_observer(emb, d, NL.nlpv_config(sc.dt))
    y_nan = y[0].copy()
    y_nan[5] = np.nan
    got = np.asarray(run(obs, y_nan, tr.t, tr.u).x_hat)
    y_ref = y[0].copy()
    y_ref[5] = np.asarray(emb.system.C) @ got[5]
    ref = np.asarray(run(obs, y_ref, tr.t, tr.u).x_hat)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    full = np.asarray(run(obs, y[0], tr.t, tr.u).x_hat)
    assert np.abs(full[5:] - got[5:]).max() > 1e-3  # the gap changed the estimate


def test_a_missing_output_drops_its_injection_rows(designs):
    """y_5's second output missing: x^_5 = x^- + delta with delta the backward-Euler step of
    x' = L M (y - C x) solved as an n x n system, (I + dt L M C) delta = dt L M (y - C x^-),
    M = diag(1, 0), theta and L at y with the prediction C x^- in the missing row (x^- the
    prediction: the run with all of y_5 missing)."""
    emb, d = arm_nlpv(), designs["bounded"]
    sc, tr, y = _gapped()
    obs = NL.nlpv_observer(emb, d, NL.nlpv_config(sc.dt))
    C = np.asarray(emb.system.C)
    y_all = y[0].copy()
    y_all[5] = np.nan
    x_pred = np.asarray(run(obs, y_all, tr.t, tr.u).x_hat)[5]
    y_one = y[0].copy()
    y_one[5, 1] = np.nan
    got = np.asarray(run(obs, y_one, tr.t, tr.u).x_hat)[5]
    y_eff = np.array([y[0, 5, 0], (C @ x_pred)[1]])
    L = d.gain(np.asarray(emb.scheduling_from_output(jnp.asarray(y_eff))))
    M = np.diag([1.0, 0.0])
    delta = np.linalg.solve(np.eye(4) + sc.dt * L @ M @ C, sc.dt * L @ M @ (y_eff - C @ x_pred))
    np.testing.assert_allclose(got, x_pred + delta, rtol=0, atol=1e-10)
    assert np.abs(delta).max() > 1e-4


def test_seeds_last_with_missing_outputs_equals_per_seed(designs):
    emb, d = arm_nlpv(), designs["bounded"]
    sc, tr, ys = _gapped(3)
    ys[0, 4, 1] = ys[1, 7] = ys[2, 2, 0] = np.nan
    cfg = NL.nlpv_config(sc.dt)
    fast = run_seeds_last(NL.nlpv_observer_seeds_last(emb, d, cfg), ys, tr.t)
    obs = NL.nlpv_observer(emb, d, cfg)
    plain = np.stack([np.asarray(run(obs, ys[s], tr.t, tr.u).x_hat) for s in range(3)])
    assert np.all(np.isfinite(plain))
    np.testing.assert_allclose(fast.x_hat, plain, rtol=0, atol=1e-10)


def test_models_that_are_not_control_affine_are_refused(designs):
    """A StateSpaceModel (here the arm's own vector field, a general model) in the embedding or
    the scenario: the observer and the montecarlo entry refuse it in one line."""
    from jaxobs.study.montecarlo import run_estimator_on_truth
    from jaxobs.systems.model import StateSpaceModel

    emb = arm_nlpv()
    sysm = emb.system
    general = StateSpaceModel(lambda x, u: sysm.vector_field(x, u), n_states=4,
                              n_inputs=sysm.n_inputs, C=np.asarray(sysm.C))
    with pytest.raises(JaxobsError, match="^embedding: the NLPV observer needs a control-affine "
                                          "system .*got a StateSpaceModel$"):
        NL.nlpv_observer(dataclasses.replace(emb, system=general), designs["bounded"],
                         NL.nlpv_config(1e-3))
    sc = Scenario(general, np.zeros(4), 1e-3, 0.01, "none")
    with pytest.raises(JaxobsError, match="^nlpv: the NLPV observer needs a control-affine"):
        run_estimator_on_truth("nlpv", sc, np.arange(11) * 1e-3, np.zeros((1, 11, 2)),
                               design=designs["bounded"])
