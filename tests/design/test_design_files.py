import json

import numpy as np

from jaxobs.design.io import load_design, save_design

REQUIRED = ("method", "status", "feasible", "verified", "mu", "sigma", "theta_names",
            "theta_bounds", "gamma", "E", "D", "C", "P", "M", "R", "L", "max_vertex_eig",
            "solve_seconds")


def test_saved_design_round_trip(bounded_design, tmp_path):
    path = tmp_path / "design.json"
    save_design(bounded_design, path)
    raw = json.loads(path.read_text())
    for key in REQUIRED:
        assert key in raw, key
    assert raw["theta_bounds"]["inv_h"] == [0.098, 0.125]
    d = load_design(path)
    assert d.verified and d.method == "nlpv" and d.gain_parameters == ("theta1", "theta2",
                                                                       "theta3")
    assert d.gain_indices() == (0, 1, 2)
    for a, b in zip(d.L, bounded_design.L, strict=True):
        np.testing.assert_array_equal(a, b)
    assert d.synthesis["formulation"].startswith("gain-bounded")
    assert d.checks["verified"] is True


def test_design_without_nonlinearity_round_trip(bounded_design, tmp_path):
    d0 = bounded_design.replace(method="qlpv", gamma=np.zeros((0, 4)), M=np.zeros((0, 0)))
    path = tmp_path / "q.json"
    save_design(d0, path)
    d = load_design(path)
    assert d.gamma.shape == (0, 4) and d.M.shape == (0, 0)


def test_the_file_records_its_noise_maps_and_they_must_match_E_and_D(bounded_design, tmp_path):
    import pytest

    from jaxobs import JaxobsError

    path = tmp_path / "design.json"
    save_design(bounded_design, path)
    raw = json.loads(path.read_text())
    assert raw["noise_maps"] == "shared" and np.shape(raw["E"]) == (4, 1)
    path.write_text(json.dumps(dict(raw, noise_maps="separate")))
    with pytest.raises(JaxobsError, match="'noise_maps' says 'separate' but E, D are the "
                                          "'shared'"):
        load_design(path)
