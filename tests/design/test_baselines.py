import numpy as np
import pytest

from jaxobs import JaxobsError
from jaxobs.design.baselines import design_dmvt, design_quasi_lpv
from jaxobs.design.certificate import check_certificate


def test_dmvt_as_printed_and_gain_bounded(arm_inputs):
    for k in (None, 100.0):
        d = design_dmvt(arm_inputs.embedding, arm_inputs.theta_bounds, arm_inputs.jacobian,
                        gain_bound=k, trajectory=arm_inputs.check_states)
        assert d.method == "dmvt" and d.feasible and d.verified, d.checks
        assert d.synthesis["n_vertices"] == 16 * 16
        assert d.M.shape == (0, 0)
        if k is not None:
            assert d.max_gain <= k


def test_dmvt_corrupted_gain_is_rejected(arm_inputs):
    d = design_dmvt(arm_inputs.embedding, arm_inputs.theta_bounds, arm_inputs.jacobian,
                    gain_bound=100.0, check=False)
    L = [a.copy() for a in d.L]
    L[0][3, 1] += 10.0 * d.max_gain
    rep = check_certificate(d.replace(L=tuple(L)), arm_inputs.embedding,
                            trajectory=arm_inputs.check_states)
    assert not rep["verified"] and not rep["vertices"]["ok"]


def test_dmvt_bad_jacobian_bounds(arm_inputs):
    lo, hi = arm_inputs.jacobian
    with pytest.raises(JaxobsError, match="jacobian_bounds"):
        design_dmvt(arm_inputs.embedding, arm_inputs.theta_bounds, (hi, lo), check=False)
    with pytest.raises(JaxobsError, match="jacobian_bounds"):
        design_dmvt(arm_inputs.embedding, arm_inputs.theta_bounds, (lo[:2], hi), check=False)


@pytest.mark.slow
def test_quasi_lpv_1024_vertices(arm_inputs):
    d = design_quasi_lpv(arm_inputs.quasi_lpv, arm_inputs.rho_bounds, gain_bound=100.0,
                         trajectory=arm_inputs.check_states)
    assert d.method == "qlpv" and d.synthesis["n_vertices"] == 1024
    assert d.feasible and all(d.checks[k]["ok"] for k in ("structure", "vertices", "random"))
    # the rho box of the nominal trajectory does not hold the noisy truth's rho (rho5, rho6,
    # rho9, rho10 move with the velocities): the strict trajectory check refuses it
    tr = d.checks["trajectory"]
    assert not d.verified and not tr["ok"] and tr["failed"] == 0
    assert tr["max_excursion"] > tr["box_tolerance"]  # the reason: outside by more than allowed
    assert len(d.L) == 11 and d.gamma.shape == (0, 4)
    assert d.max_gain <= 100.0
    assert np.all(np.isfinite(d.P))
