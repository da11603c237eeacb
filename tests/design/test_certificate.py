import numpy as np
import pytest

import jaxobs
from jaxobs import JaxobsError
from jaxobs.design.certificate import DEFAULT_TOL, check_certificate


def _corrupt(design, j, i, k, value):
    L = [a.copy() for a in design.L]
    L[j][i, k] = value
    return design.replace(L=tuple(L))


def test_verified_design_report(bounded_design):
    rep = bounded_design.checks
    assert rep["verified"] and rep["tolerance"] == DEFAULT_TOL
    for part in ("structure", "consistency", "vertices", "random", "trajectory", "gain_bound"):
        assert rep[part]["ok"], part
    assert rep["vertices"]["count"] == 16
    assert rep["vertices"]["max_rel_eig"] <= DEFAULT_TOL
    assert bounded_design.max_vertex_eig == rep["vertices"]["max_eig"]


def test_a_corrupted_gain_entry_is_rejected(bounded_design, arm_inputs):
    d = bounded_design
    # one entry of L0 (velocity row, output q1) moved by a tenth of the largest gain
    bad = _corrupt(d, 0, 2, 0, d.L[0][2, 0] + 0.1 * d.max_gain)
    rep = check_certificate(bad, arm_inputs.embedding, trajectory=arm_inputs.check_states)
    assert not rep["verified"]
    assert not rep["vertices"]["ok"] and rep["vertices"]["max_rel_eig"] > DEFAULT_TOL
    assert not rep["consistency"]["ok"]


def test_a_tiny_corruption_is_caught_by_the_consistency_check(bounded_design, arm_inputs):
    d = bounded_design
    bad = _corrupt(d, 3, 1, 1, d.L[3][1, 1] * (1 + 1e-4) + 1e-6)
    rep = check_certificate(bad, arm_inputs.embedding, trajectory=arm_inputs.check_states)
    assert not rep["verified"] and not rep["consistency"]["ok"]


def test_an_exceeded_gain_bound_is_rejected(bounded_design, arm_inputs):
    bad = bounded_design.replace(gain_bound=0.5 * bounded_design.max_gain)
    rep = check_certificate(bad, arm_inputs.embedding, trajectory=arm_inputs.check_states)
    assert not rep["verified"] and not rep["gain_bound"]["ok"]


def test_mu_too_small_is_rejected(bounded_design, arm_inputs):
    bad = bounded_design.replace(mu=0.5 * bounded_design.mu)
    rep = check_certificate(bad, arm_inputs.embedding, trajectory=arm_inputs.check_states)
    assert not rep["verified"] and not rep["vertices"]["ok"]


def test_without_a_trajectory_nothing_is_verified(bounded_design, arm_inputs):
    rep = check_certificate(bounded_design, arm_inputs.embedding)
    assert rep["vertices"]["ok"] and not rep["trajectory"]["ok"] and not rep["verified"]


def test_trajectory_leaving_the_printed_box_is_reported(bounded_design, arm_inputs):
    # 1/h reaches 1/(p1 p3) = 0.09790 < 0.098 whenever cos(q1 - q2) = 0: a simulated trajectory
    # with one such state appended (whether a noise seed gets there depends on its draws)
    x = np.asarray(arm_inputs.check_states).reshape(-1, 4)[:2000]
    x = np.vstack([x, [[0.0, np.pi / 2, 0.0, 0.0]]])  # q1 - q2 = -pi/2: theta2 = -1 (in box)
    tr = check_certificate(bounded_design, arm_inputs.embedding, trajectory=x)["trajectory"]
    assert tr["outside_box"] >= 1 and 0 < tr["max_excursion"] < 0.01


def test_check_arguments(bounded_design, arm_inputs):
    with pytest.raises(JaxobsError, match="n_random"):
        check_certificate(bounded_design, arm_inputs.embedding, n_random=100)
    with pytest.raises(JaxobsError, match="parameters"):
        check_certificate(bounded_design, jaxobs.arm_quasi_lpv())
    with pytest.raises(JaxobsError, match="trajectory"):
        check_certificate(bounded_design, arm_inputs.embedding, trajectory=np.zeros((5, 3)))


def test_non_positive_P_fails_structure(bounded_design, arm_inputs):
    P = bounded_design.P.copy()
    P[0, 0] = -1.0
    rep = check_certificate(bounded_design.replace(P=P), arm_inputs.embedding,
                            trajectory=arm_inputs.check_states)
    assert not rep["structure"]["ok"] and not rep["verified"]


def test_a_block_at_plus_1e7_of_its_norm_is_not_verified(bounded_design, arm_inputs):
    """The strict check: lambda_max = +1e-7 ||B|| at the worst vertex (the old tolerance)."""
    from jaxobs.design.certificate import lmi_blocks
    from jaxobs.design.polytope import vertices

    d = bounded_design
    verts = vertices(np.array([d.theta_bounds[n] for n in d.theta_names]))

    def worst(sigma):
        eig = np.linalg.eigvalsh(lmi_blocks(d.replace(sigma=sigma), arm_inputs.embedding, verts))
        return (eig[:, -1] / np.abs(eig).max(axis=1)).max()

    lo, hi = d.sigma, d.sigma + 1.0  # raise sigma until the worst block is +1e-7 ||B||
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if worst(mid) < 1e-7 else (lo, mid)
    bad = d.replace(sigma=hi)
    assert 0.9e-7 < worst(hi) < 1.1e-7
    rep = check_certificate(bad, arm_inputs.embedding, trajectory=arm_inputs.check_trajectory)
    assert not rep["vertices"]["ok"] and not rep["verified"]
    assert rep["structure"]["ok"] and rep["consistency"]["ok"]


def test_the_trajectory_check_schedules_on_theta_of_y(bounded_design, arm_inputs):
    """theta(y) of separate-noise measurements leaves the printed box (theta1 reaches -1):
    refused beyond the box tolerance; theta(x) of the same states stays inside it."""
    from jaxobs.simulate import paper_scenario, simulate

    tr = simulate(paper_scenario(noise_maps="separate", t_final=5.0), 1)
    x, y = np.asarray(tr.x), np.asarray(tr.y)
    by_y = check_certificate(bounded_design, arm_inputs.embedding, trajectory=(x, y))["trajectory"]
    assert by_y["theta_from"].startswith("theta(y)") and not by_y["ok"]
    assert by_y["max_excursion"] > 0.1 and "leaves the box" in by_y["reason"]
    by_x = check_certificate(bounded_design, arm_inputs.embedding, trajectory=x)["trajectory"]
    assert by_x["theta_from"].startswith("theta(x)") and by_x["max_excursion"] < 0.01
    loose = check_certificate(bounded_design, arm_inputs.embedding, trajectory=(x, y),
                              box_tolerance=10.0)["trajectory"]
    assert loose["max_excursion"] == by_y["max_excursion"] and "reason" not in loose
