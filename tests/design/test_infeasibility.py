"""Certificates of infeasibility: found for an impossible gain bound, checked in numpy, and the
check fails for a feasible problem or a certificate that does not fit the problem."""

import numpy as np
import pytest

from jaxobs.design.certificate import check_infeasibility
from jaxobs.design.infeasibility import LMIData, prove_infeasible, search_certificate
from jaxobs.design.nlpv_lmi import as_box
from jaxobs.design.polytope import vertices


@pytest.fixture(scope="module")
def arm_lmi(arm_inputs):
    emb = arm_inputs.embedding
    verts = vertices(as_box(arm_inputs.theta_bounds, emb.theta_names, "theta_bounds"))
    W = np.hstack([np.ones((len(verts), 1)), verts[:, list(emb.gain_parameters)]])

    def data(gain_bound, gain_norm="column", sigma=0.01):
        return LMIData(emb.A.evaluate_numpy(verts), W, np.asarray(emb.system.C, float),
                       emb.G.evaluate_numpy(verts), arm_inputs.gamma, sigma, gain_bound,
                       gain_norm, 1.0, 1e-6)

    return data


@pytest.mark.parametrize("norm", ["column", "spectral"])
def test_gain_bound_two_is_proven_infeasible(arm_lmi, norm):
    report = prove_infeasible(arm_lmi(2.0, norm))
    assert report["verified"], report
    assert report["margin"] > 0 and report["relative_margin"] > 1e-3


def test_a_feasible_problem_gets_no_certificate(arm_lmi):
    report = prove_infeasible(arm_lmi(50.0))
    assert not report["verified"]


def test_the_check_rejects_a_certificate_of_another_problem(arm_lmi):
    cert = search_certificate(arm_lmi(2.0))
    assert check_infeasibility(arm_lmi(2.0), cert)["verified"]
    # the same multipliers do not prove the looser (feasible) K = 50 problem infeasible
    other = check_infeasibility(arm_lmi(50.0), cert)
    assert not other["verified"] and other["margin"] < 0
    # nor do multipliers that ignore the problem (Z = I / tr)
    eye = cert._replace(Z=np.broadcast_to(np.eye(cert.Z.shape[1]), cert.Z.shape).copy())
    assert not check_infeasibility(arm_lmi(2.0), eye)["verified"]
    # a malformed certificate is reported, not raised
    bad = cert._replace(Z=cert.Z[:3])
    assert not check_infeasibility(arm_lmi(2.0), bad)["verified"]
