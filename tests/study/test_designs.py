"""The study's NLPV designs: the default design, and a design re-verified where it runs (noise
maps, system, certificate on theta(y)), refused unless explicitly allowed."""

import json

import pytest

from jaxobs import JaxobsError
from jaxobs.cli import main
from jaxobs.design.io import save_design
from jaxobs.simulate import paper_scenario
from jaxobs.study import designs as D
from jaxobs.systems.two_link_arm import arm_nlpv


@pytest.fixture(scope="module")
def separate_design():
    """Theorem 1, K = 100, solved for the separate noise maps (clipped theta(y))."""
    return D.default_design(kind="theorem1")


def test_a_design_is_refused_for_other_noise_maps_unless_allowed(tmp_path, capsys,
                                                                 separate_design):
    path, out = tmp_path / "d.json", tmp_path / "mc.json"
    save_design(separate_design, path)
    args = ["montecarlo", "--estimator", "nlpv", "--seeds", "1", "--t-final", "1", "--design",
            str(path), "--out", str(out)]
    assert main(args) == 0
    data = json.loads(out.read_text())
    rec = data["design"]
    assert data["noise_maps"] == rec["noise_maps"] == "separate" and rec["verified"]
    assert rec["trajectory_check"]["theta_from"].startswith("theta(y)") and not rec["warnings"]
    capsys.readouterr()
    assert main(args + ["--noise-maps", "shared"]) == 2
    err = capsys.readouterr().err
    assert "noise maps 'separate', the run's truth has 'shared'" in err and "refused" in err
    shared = paper_scenario(noise_maps="shared", t_final=1.0)
    emb = arm_nlpv(noise="shared")
    design, rec = D.verify_design_for_run(separate_design, emb, shared, allow_unverified=True)
    assert rec["allowed_unverified"] and not design.verified and "noise maps" in rec["warnings"][0]


def test_edited_design_files_are_re_verified(separate_design):
    from jaxobs.design.io import design_from_json

    sc = paper_scenario(t_final=1.0)
    emb = D.embedding_for(sc.system, clip_box=[separate_design.theta_bounds[n]
                                                for n in separate_design.theta_names])
    good = separate_design.to_json()
    big = json.loads(json.dumps(good))
    big["L"][0][2][0] = 1e100  # "verified": true stays in the file
    neg = separate_design.replace(P=-separate_design.P).to_json()
    for data, words in ((big, "consistency"), (neg, "structure"),
                        (dict(good, system="pendulum"), "system 'pendulum'")):
        with pytest.raises(JaxobsError, match=words):
            D.verify_design_for_run(design_from_json(data), emb, sc)
    # a file saying "verified": false is re-checked: the verdict replaces it
    design, rec = D.verify_design_for_run(design_from_json(dict(good, verified=False)), emb, sc)
    assert design.verified and rec["verified"] and not rec["file_verified"]
