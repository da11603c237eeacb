"""Bad input over the CLI, table-driven: exit 2 and ONE line on stderr that names the flag or
study key as the user wrote it, before any work (a failed `reproduce` creates no --out)."""

import pytest

from jaxobs.cli import main

MC = ["montecarlo", "--out", "{tmp}/mc.json"]
TM = ["tune-mhe", "--out", "{tmp}/t.json"]
CLI_CASES = [
    (["simulate", "--dt", "0"], "--dt"),
    (["simulate", "--dt", "-1"], "--dt"),
    (["simulate", "--dt", "nan"], "--dt"),
    (["simulate", "--dt", "1e-300"], "--dt"),
    (["simulate", "--t-final", "1.0005"], "--t-final"),
    (["simulate", "--t-final", "0"], "--t-final"),
    (["simulate", "--noise", "white"], "--noise"),
    (["simulate", "--noise-maps", "both"], "--noise-maps"),
    (["simulate", "--seeds", "0"], "--seeds"),
    (["simulate", "--seeds", "x"], "--seeds"),
    (["simulate", "--variance", "-1"], "--variance"),
    (["simulate", "--out", "{tmp}"], "--out"),
    (["simulate", "--bogus"], "--bogus"),
    (["bounds", "--margin", "-0.1"], "--margin"),
    (["bounds", "--margin", "nan"], "--margin"),
    ([*MC, "--estimator", "foo"], "--estimator"),
    (MC, "--estimator"),
    ([*MC, "--estimator", "ekf", "--chunk", "0"], "--chunk"),
    ([*MC, "--estimator", "ekf", "--solver", "rk99"], "--solver"),
    ([*MC, "--estimator", "ekf", "--noise", "none"], "--noise"),
    ([*MC, "--estimator", "ekf", "--design", "{tmp}/d.json"], "--design"),
    ([*MC, "--estimator", "ekf", "--mhe-dt", "0.1"], "--mhe-dt"),
    ([*MC, "--estimator", "mhe", "--solver", "tsit5"], "--solver"),
    ([*MC, "--estimator", "ekf", "--variance", "0"], "--variance"),
    ([*MC, "--estimator", "nlpv", "--design", "{tmp}/missing.json"], "missing.json"),
    ([*MC, "--estimator", "mhe", "--mhe-dt", "0.0015"], "--mhe-dt"),
    ([*MC, "--estimator", "mhe", "--horizon", "0"], "--horizon"),
    (["simulate", "--variance", "nan"], "--variance"),
    (["design", "--sigma", "0"], "--sigma"),
    (["design", "--gain-bound", "-1"], "--gain-bound"),
    (["design", "--n-random", "5"], "--n-random"),
    (["design", "--table1", "--sweep"], "--table1"),
    (["design", "--sweep", "1,x"], "--sweep"),
    (["design", "--sweep", "0"], "--sweep"),
    (["design", "--check-seeds", "0"], "--check-seeds"),
    (["design", "--method", "foo"], "--method"),
    (["design", "--bounds", "{tmp}/missing.json"], "--bounds"),
    ([*TM, "--lr", "0"], "--lr"),
    ([*TM, "--steps", "0"], "--steps"),
    ([*TM, "--train-seeds", "0"], "--train-seeds"),
    ([*TM, "--test-seeds", "0"], "--test-seeds"),
    ([*TM, "--mhe-dt", "0.0015"], "--mhe-dt"),
    ([*TM, "--mhe-dt", "-1"], "--mhe-dt"),
    ([*TM, "--horizon", "0"], "--horizon"),
    (["tune-mhe"], "--out"),
    (["reproduce", "--seeds", "0", "--out", "{tmp}/r"], "--seeds"),
    (["reproduce", "--out", "{tmp}/file"], "--out"),
    (["reproduce", "--config", "{tmp}/missing.toml", "--out", "{tmp}/r"], "--config"),
    (["reproduce", "--config", "{tmp}", "--out", "{tmp}/r"], "--config"),
    (["reproduce", "--chunk", "0", "--out", "{tmp}/r"], "--chunk"),
    (["reproduce", "--coordinator", "localhost", "--num-processes", "2", "--process-id", "0",
      "--out", "{tmp}/r"], "--coordinator"),
    (["nonsense"], "nonsense"),
]
# study files (`reproduce --config`): the key as written in the file
STUDY_CASES = [
    ("[scenario]\nspeed = 3\n", "scenario.speed"),
    ("estimators = []\n", "estimators"),
    ('estimators = ["foo"]\n', "estimators"),
    ("[mhe]\narrival_weight = -100.0\n", "mhe.arrival_weight"),
    ('[mhe]\narrival_weight = -100.0\nweighting = "paper"\n', "mhe.arrival_weight"),
    ("[mhe]\nprocess_weight = 0\n", "mhe.process_weight"),
    ("[mhe]\ndts = [0.0015]\n", "mhe.dts[0]"),
    ("[mhe]\nhorizon = 0\n", "mhe.horizon"),
    ("[mhe]\nmax_iters = -1\n", "mhe.max_iters"),
    ('[mhe]\nweighting = "best"\n', "mhe.weighting"),
    ("[scenario]\nx0 = [1.0, 1.0]\n", "scenario.x0"),
    ("[scenario]\nx0 = [nan, 1.0, 1.0, 1.0]\n", "scenario.x0"),
    ("[scenario]\ndt = 0.0\n", "scenario.dt"),
    ("[scenario]\nt_final = 15.0005\n", "scenario.t_final"),
    ("[scenario]\nwindows = [[0.0, 20.0]]\n", "scenario.windows[0]"),
    ("[scenario]\nvariance = -1.0\n", "scenario.variance"),
    ('[scenario]\nnoise = "white"\n', "scenario.noise"),
    ('[seeds]\ncount = "8"\n', "seeds.count"),
    ("[seeds]\ncount = 0\n", "seeds.count"),
    ("[seeds]\nsingle_run = 5000\n", "seeds.single_run"),
    ("[bounds]\nmargin = -1.0\n", "bounds.margin"),
    ('[bounds]\nsource = "guess"\n', "bounds.source"),
    ("[design]\nsweep = [0.0]\n", "design.sweep[0]"),
    ("[design]\nsigma = 0.0\n", "design.sigma"),
    ('[design]\nmethods = ["lqr"]\n', "design.methods"),
    ("[ekf]\np0 = 0.0\n", "ekf.p0"),
    ("figures = 1\n", "figures"),
    ("[scenario\n", "not valid TOML"),
    (b"x0 = '\xff'\n", "not UTF-8"),
]


def _run(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    return code, capsys.readouterr().err


@pytest.mark.parametrize("argv, needle", CLI_CASES, ids=lambda v: " ".join(v)
                         if isinstance(v, list) else None)
def test_cli_bad_input(argv, needle, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    code, err = _run([a.format(tmp=tmp_path) for a in argv], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert needle in lines[0] and "Traceback" not in err, err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("text, needle", STUDY_CASES, ids=[n for _, n in STUDY_CASES])
def test_study_file_bad_input(text, needle, tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_bytes(text if isinstance(text, bytes) else text.encode())
    code, err = _run(["reproduce", "--config", str(cfg), "--out", str(tmp_path / "r")], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert needle in lines[0] and "bad.toml" in lines[0], err
    assert not (tmp_path / "r").exists()  # --out is created only after the config's checks


def test_a_truth_that_diverges_is_reported_as_such(tmp_path, capsys):
    cfg = tmp_path / "nan.toml"
    cfg.write_text('estimators = ["ekf"]\nfigures = false\n[seeds]\ncount = 2\nmhe_fine = 1\n'
                   "[design]\nmethods = []\nsweep = []\n"
                   "[scenario]\nx0 = [1e300, 1.0, 1.0, 1.0]\nt_final = 0.05\n"
                   "windows = [[0.0, 0.05]]\n")
    code, err = _run(["reproduce", "--quiet", "--config", str(cfg), "--out",
                      str(tmp_path / "r")], capsys)
    assert code == 2, err
    last = err.strip().splitlines()[-1]
    assert "the truth reaches |x| = 1e+300" in last and "scenario.x0" in last
    assert not (tmp_path / "r").exists()


def test_quick_says_what_it_changes(tmp_path, capsys):
    from jaxobs.study.config import config_changes, load_study, quick

    cfg = tmp_path / "s.toml"
    cfg.write_text("[seeds]\nsingle_run = 5\n")
    study = load_study(cfg)
    changes = config_changes(study, quick(study))
    assert "seeds.count 1000 -> 8" in changes and "seeds.mhe_fine 100 -> 2" in changes
    assert "design.sweep 10 items -> [2.0, 5.0, 10.0]" in changes
    assert not any(c.startswith("seeds.single_run") for c in changes)  # 5 < 8: kept
    cfg.write_text("[seeds]\nsingle_run = 9\n")
    assert "seeds.single_run 9 -> 0" in config_changes(load_study(cfg), quick(load_study(cfg)))


def test_api_numbers_given_as_strings_are_refused():
    from jaxobs import JaxobsError
    from jaxobs.simulate import paper_scenario

    with pytest.raises(JaxobsError, match="dt: expected a positive finite number, got '0.01'"):
        paper_scenario(dt="0.01")


def test_api_a_drift_of_the_wrong_shape_is_refused():
    import jax.numpy as jnp

    import jaxobs

    with pytest.raises(jaxobs.JaxobsError,
                       match=r"drift: expected it to return shape \(2,\) .* got \(1,\)"):
        jaxobs.ControlAffineSystem(lambda x: jnp.array([x[1]]), None, C=[[1.0, 0.0]])
    with pytest.raises(jaxobs.JaxobsError, match=r"input_matrix: expected .*\(2, 1\)"):
        jaxobs.ControlAffineSystem(lambda x: x, lambda x: jnp.zeros((2, 2)), C=[[1.0, 0.0]],
                                   n_inputs=1)
