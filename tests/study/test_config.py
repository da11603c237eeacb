import pytest

from jaxobs import JaxobsError
from jaxobs.study.config import StudyConfig, default_study_path, load_study, quick


def test_default_study_is_the_paper():
    cfg = load_study()
    assert cfg.scenario.dt == 0.001 and cfg.scenario.t_final == 15.0
    assert cfg.scenario.x0 == [1.0, 1.0, 1.0, 1.0]
    assert cfg.scenario.noise == "paper"
    assert cfg.seeds.count >= 1000 and cfg.seeds.mhe_fine >= 100
    assert cfg.mhe.dts == [0.1, 0.05, 0.001] and cfg.mhe.horizon == 10
    assert default_study_path().is_file()
    q = quick(cfg)
    assert q.seeds.count < cfg.seeds.count and q.scenario == cfg.scenario
    assert "ukf" in cfg.estimators and "iekf" in cfg.estimators
    assert cfg == StudyConfig()  # the shipped file and the defaults in code say the same


def test_user_file_overrides_some_keys(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('estimators = ["ekf"]\n[seeds]\ncount = 12\n[scenario]\nnoise = "sde"\n')
    cfg = load_study(p)
    assert cfg.estimators == ["ekf"] and cfg.seeds.count == 12
    assert cfg.scenario.noise == "sde" and cfg.scenario.dt == 0.001  # kept from the default


@pytest.mark.parametrize(
    "text, needle",
    [
        ("[scenario]\nbogus = 1\n", "unknown key 'scenario.bogus'"),
        ("colour = 1\n", "unknown key 'colour'"),
        ('[scenario]\ndt = "fast"\n', "key 'scenario.dt' expected a number"),
        ("[seeds]\ncount = 1.5\n", "key 'seeds.count' expected an integer"),
        ('estimators = ["kalman"]\n', "key 'estimators' has 'kalman'"),
        ("[mhe]\ndts = [0.0015]\n", "mhe.dts[0]"),
        ("[scenario]\nwindows = [[5.0, 20.0]]\n", "scenario.windows[0]"),
        ("[scenario]\nt_final = 1.0005\n", "scenario.t_final"),
        ('[scenario]\nnoise = "pink"\n', "key 'scenario.noise' expected one of"),
        ("[seeds\n", "not valid TOML"),
        ("[scenario]\nx0_hat = [1.0, 2.0]\n", "key 'scenario.x0_hat' expected [] or 4 finite"),
        ("[scenario]\nP0 = [1.0, 2.0]\n", "key 'scenario.P0': expected 1 or 4 or 16 finite"),
        ("[scenario]\nP0 = [1.0, 1.0, -1.0, 1.0]\n", "key 'scenario.P0': expected a positive "
                                                      "definite"),
        ('[system]\nfactory = "m:f"\n[design]\nmethods = []\nsweep = []\n',
         "key 'estimators' has 'nlpv', which needs the two-link arm's NLPV embedding"),
        ('estimators = ["ekf", "nlpv-dmvt"]\n[system]\nfactory = "m:f"\n[design]\nmethods = []\n'
         'sweep = []\n', "key 'estimators' has 'nlpv-dmvt', which needs the two-link arm's"),
    ],
)
def test_bad_study_files_name_the_key_and_file(tmp_path, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(JaxobsError) as exc:
        load_study(p)
    assert needle in str(exc.value) and "bad.toml" in str(exc.value)


def test_missing_file():
    with pytest.raises(JaxobsError, match="does not exist"):
        load_study("/nonexistent/study.toml")


def test_initial_options_of_a_row(tmp_path):
    import numpy as np

    from jaxobs.study.config import initial_options

    p = tmp_path / "s.toml"
    p.write_text("[scenario]\nx0_hat = [0.5, 0, 0, 0]\nP0 = [1, 2, 3, 4]\n")
    cfg = load_study(p)
    got = initial_options(cfg, "ekf")
    np.testing.assert_array_equal(got["x0_hat"], [0.5, 0, 0, 0])
    np.testing.assert_array_equal(got["P0"], np.diag([1.0, 2, 3, 4]))
    assert set(initial_options(cfg, "nlpv")) == {"x0_hat"}
    assert initial_options(load_study(), "ekf") == {}
