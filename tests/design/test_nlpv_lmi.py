import numpy as np
import pytest

from jaxobs import JaxobsError
from jaxobs.design.certificate import lmi_blocks
from jaxobs.design.io import Design
from jaxobs.design.nlpv_lmi import (
    InfeasibleDesign,
    _build,
    design_nlpv,
    gain_tradeoff,
)
from jaxobs.design.polytope import box_from_bounds, vertices
from jaxobs.systems.base import NLPVEmbedding


def test_theorem1_as_printed_lands_in_the_papers_regime(printed_design):
    d = printed_design
    assert d.method == "nlpv" and d.feasible
    # the status is the solver's word, which rounding can change (a CPU may need the mu
    # bisection); the evidence is the independent certificate check
    assert d.status in ("optimal", "optimal_inaccurate", "bisection")
    assert d.checks["vertices"]["ok"] and d.checks["random"]["ok"], d.checks
    # tiny mu, huge gains, the shared noise cancelled: L0 D = E (paper: sqrt(mu) = 3.6e-5,
    # gains ~1.4e4)
    assert d.mu < 1e-8
    assert d.max_gain > 1e4
    np.testing.assert_allclose(d.L[0] @ d.D, d.E, rtol=1e-3)
    for Lj in d.L[1:]:
        assert np.abs(Lj @ d.D).max() < 1e-3 * d.max_gain
    assert d.synthesis["n_vertices"] == 16


def test_gain_bounded_design_is_feasible_and_verified(bounded_design):
    d = bounded_design
    assert d.feasible and d.verified, d.checks
    assert d.gain_bound == 100.0
    assert d.max_gain <= 100.0
    assert np.linalg.eigvalsh(d.P)[0] >= 1.0 - 1e-6  # P >= I, the premise of the entry bound
    assert 0.1 < d.mu < 100.0  # no longer the degenerate regime
    assert d.checks["random"]["count"] >= 10_000
    assert d.checks["trajectory"]["count"] > 1000


def test_spectral_gain_bound_also_bounds_every_entry(arm_inputs):
    d = design_nlpv(arm_inputs.embedding, arm_inputs.theta_bounds, arm_inputs.gamma,
                    gain_bound=30.0, gain_norm="spectral", check=False)
    assert d.max_gain <= 30.0
    for Rj in d.R:
        assert np.linalg.norm(Rj, 2) <= 30.0 * (1 + 1e-6)


def test_cvxpy_blocks_match_the_numpy_certificate(arm_inputs):
    # the two independent implementations of the block agree at arbitrary variable values
    emb = arm_inputs.embedding
    box = box_from_bounds(arm_inputs.theta_bounds, emb.theta_names)
    V = vertices(box)
    W = np.hstack([np.ones((16, 1)), V[:, list(emb.gain_parameters)]])
    C, E, D = (np.asarray(a) for a in (emb.system.C, emb.system.E, emb.system.D))
    model = _build(emb.A.evaluate_numpy(V), W, C, E, D, 0.3, emb.G.evaluate_numpy(V),
                   arm_inputs.gamma, None, "column", 1e-6, 1e-6, fixed_mu=False)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 4))
    P = a @ a.T + np.eye(4)
    R = rng.normal(size=(4, 4, 2))
    M = np.abs(rng.normal(size=4)) + 0.1
    model.P.value, model.R.value, model.M.value, model.mu.value = P, R, M, 0.7
    design = Design(
        method="nlpv", status="test", feasible=True, verified=False, mu=0.7, sigma=0.3,
        theta_names=emb.theta_names, theta_bounds=arm_inputs.theta_bounds,
        gain_parameters=("theta1", "theta2", "theta3"), gamma=arm_inputs.gamma, E=E, D=D,
        C=C, P=P, M=np.diag(M), R=tuple(R), L=tuple(np.linalg.solve(P, r) for r in R),
        max_vertex_eig=0.0, solve_seconds=0.0)
    np.testing.assert_allclose(model.block.value, lmi_blocks(design, emb, V), atol=1e-9)


def test_impossible_sigma_is_reported_infeasible(arm_inputs):
    with pytest.raises(InfeasibleDesign) as info:
        design_nlpv(arm_inputs.embedding, arm_inputs.theta_bounds, arm_inputs.gamma,
                    sigma=1000.0, gain_bound=100.0, check=False)
    exc = info.value
    assert exc.status == "infeasible" and exc.evidence["verified"], exc.evidence
    assert exc.evidence["margin"] > 0
    msg = str(exc)
    assert "nlpv" in msg and "'infeasible'" in msg and "loosen" in msg and "--sigma" in msg


def test_theorem1_needs_single_state_nonlinearities(arm_inputs):
    emb = arm_inputs.embedding
    dep = np.eye(4, dtype=bool)
    dep[3, 2] = True
    coupled = NLPVEmbedding(emb.system, emb.theta_names, emb.scheduling, emb.A, emb.G, emb.B,
                            emb.nonlinearity, dep, gain_parameters=emb.gain_parameters)
    with pytest.raises(JaxobsError, match="f_dependence"):
        design_nlpv(coupled, arm_inputs.theta_bounds, arm_inputs.gamma, check=False)


def test_bad_inputs_name_the_argument(arm_inputs):
    emb = arm_inputs.embedding
    with pytest.raises(JaxobsError, match="gamma"):
        design_nlpv(emb, arm_inputs.theta_bounds, np.eye(3), check=False)
    with pytest.raises(JaxobsError, match="theta_bounds"):
        design_nlpv(emb, {"theta1": [0, 1]}, arm_inputs.gamma, check=False)
    with pytest.raises(JaxobsError, match="sigma"):
        design_nlpv(emb, arm_inputs.theta_bounds, arm_inputs.gamma, sigma=-1, check=False)
    with pytest.raises(JaxobsError, match="gain_bound"):
        design_nlpv(emb, arm_inputs.theta_bounds, arm_inputs.gamma, gain_bound=0, check=False)
    with pytest.raises(JaxobsError, match="D"):
        design_nlpv(emb, arm_inputs.theta_bounds, arm_inputs.gamma, E=np.ones((4, 1)),
                    D=np.ones((3, 1)), check=False)


def test_noise_maps_are_inputs(arm_inputs):
    E, D = 0.5 * np.ones((4, 1)), np.array([[1.0], [0.2]])
    d = design_nlpv(arm_inputs.embedding, arm_inputs.theta_bounds, arm_inputs.gamma,
                    gain_bound=100.0, E=E, D=D, trajectory=arm_inputs.check_states)
    np.testing.assert_array_equal(d.E, E)
    np.testing.assert_array_equal(d.D, D)
    assert d.verified, d.checks


def test_gain_tradeoff_curve(arm_inputs):
    pts = gain_tradeoff(arm_inputs.embedding, arm_inputs.theta_bounds, arm_inputs.gamma,
                        gain_bounds=(2.0, 10.0, 50.0), trajectory=arm_inputs.check_states)
    assert [p.gain_bound for p in pts] == [2.0, 10.0, 50.0]
    assert not pts[0].feasible and pts[0].design is None
    # K = 2 is infeasible on the evidence of a dual certificate re-checked in numpy, not on the
    # solver's last iterates (which differ between processors)
    ev = pts[0].evidence
    assert pts[0].status == "infeasible" and ev["verified"], ev
    assert ev["margin"] > 0 and ev["min_eig_Y"] >= 0 and ev["min_zeta"] >= 0
    ok = [p for p in pts if p.feasible]
    assert len(ok) == 2 and all(p.verified for p in ok)
    assert ok[0].mu > ok[1].mu  # a larger gain buys a smaller mu
    for p in ok:
        assert p.max_gain <= p.gain_bound
