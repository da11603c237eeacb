"""The H2 (error-covariance) variant of the vertex LMIs: solved, strictly certified, refused
when its bound is tampered with."""

import numpy as np

from jaxobs.design.certificate import check_certificate
from jaxobs.design.h2 import design_h2, noise_intensity_weights
from jaxobs.simulate import paper_scenario
from jaxobs.systems.two_link_arm import arm_nlpv


def test_h2_design_is_certified_and_its_bound_checked(arm_inputs):
    emb = arm_nlpv(noise="separate")
    sc = paper_scenario(noise_maps="separate")
    nw = noise_intensity_weights(sc)
    np.testing.assert_allclose(nw, np.sqrt(0.1 * 1e-3) * np.ones(6))
    d = design_h2(emb, arm_inputs.theta_bounds, arm_inputs.gamma, noise_weights=nw,
                  trajectory=arm_inputs.check_states)
    assert d.method == "nlpv-h2" and d.noise_maps == "separate" and d.verified, d.checks
    assert d.checks["vertices"]["max_rel_eig"] <= 0 and d.mu == d.synthesis["mse_bound"] > 0
    # a smaller W than the gains need: block 2 fails at the vertices
    W = 0.5 * np.asarray(d.synthesis["W"])
    bad = d.replace(synthesis={**d.synthesis, "W": W.tolist()})
    rep = check_certificate(bad, emb, trajectory=arm_inputs.check_states)
    assert not rep["vertices"]["ok"] and not rep["verified"]
