"""`jaxobs estimate` on a CSV written for a user's own system module, and `montecarlo --system`."""

import json
import re

import numpy as np
import pytest

from jaxobs.cli import main
from jaxobs.data import read_measurements
from jaxobs.simulate import simulate
from jaxobs.study.montecarlo import run_estimator_on_truth
from jaxobs.systems.loading import load_factory, user_scenario

_RUN = {}


def write_csv(module, tmp_path, with_input=False):
    """One noisy run of the user's pendulum, its clock starting at t = 2 s, as y.csv."""
    if not _RUN:  # simulated once per session
        truth = simulate(load_factory(f"{module}:scenario"), 1)
        _RUN.update(t=2.0 + np.asarray(truth.t), y=np.asarray(truth.y)[0, :, 0])
    rows = ["t,angle_meas"] + [f"{float(a)!r},{float(b)!r}"
                               for a, b in zip(_RUN["t"], _RUN["y"], strict=True)]
    if with_input:  # a torque column, named as the system names its input
        rows = ["t,torque,angle_meas"] + [f"{a},{float(np.sin(10 * k))!r},{b}" for k, (a, b) in
                                          enumerate(r.split(",") for r in rows[1:])]
    (tmp_path / "y.csv").write_text("\n".join(rows) + "\n")
    return module, tmp_path / "y.csv"


@pytest.fixture
def pendulum_csv(user_module, tmp_path):
    return write_csv(user_module, tmp_path)


def test_estimate_csv_equals_the_python_run(user_module, tmp_path):
    module, data = write_csv(user_module, tmp_path, with_input=True)
    rc = main(["estimate", "--system", f"{module}:scenario", "--data", str(data), "--estimator",
               "ekf", "--x0-hat", "0.4,0", "--P0", "0.5,2", "--out", "x.csv"])
    assert rc == 0
    lines = (tmp_path / "x.csv").read_text().splitlines()
    assert lines[0] == "t,angle,rate"
    got = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])
    scenario = user_scenario(load_factory(f"{module}:scenario"), dt=0.01, t_final=0.5)
    d = read_measurements(data, scenario.system)
    assert d.input_names == ("torque",) and d.output_names == ("angle_meas",)
    _, x_hat, _ = run_estimator_on_truth("ekf", scenario, d.t - 2.0, d.y, d.u,
                                         x0_hat=[0.4, 0.0], P0=np.diag([0.5, 2.0]))
    _, x_free, _ = run_estimator_on_truth("ekf", scenario, d.t - 2.0, d.y, x0_hat=[0.4, 0.0],
                                          P0=np.diag([0.5, 2.0]))
    assert np.abs(x_hat - x_free).max() > 1e-3  # the torque column was used
    np.testing.assert_allclose(got[:, 0], d.t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[:, 1:], x_hat[0], rtol=0, atol=1e-12)
    assert np.abs(got[-1, 1:] - got[0, 1:]).max() > 0.1  # the filter did move


@pytest.mark.parametrize("change, message", [
    (lambda t: t.replace("2.04,", "2.045,", 1), "--data '.*': t is not uniform .*--estimator "
                                                "ekf needs a uniform sample time"),
    (lambda t: "\n".join(["t,a,b"] + [ln + ",0" for ln in t.splitlines()[1:]]),
     "the system has 1 output\\(s\\), the file has 2"),
])
def test_estimate_refuses_bad_data(pendulum_csv, capsys, change, message):
    module, data = pendulum_csv
    data.write_text(change(data.read_text()))
    rc = main(["estimate", "--system", f"{module}:system", "--data", str(data), "--estimator",
               "ekf", "--out", "x.csv"])
    assert rc == 2
    assert re.search(message, capsys.readouterr().err)


@pytest.mark.parametrize("extra, message", [
    (["--estimator", "nlpv"], "--estimator: nlpv needs the two-link arm's NLPV embedding"),
    (["--estimator", "ekf", "--x0-hat", "1,2,3"], "--x0-hat: expected 2 finite number"),
    (["--estimator", "ekf", "--P0", "1,-1"], "--P0: expected a positive definite matrix"),
    (["--estimator", "ukf", "--solver", "tsit5"], "--solver: applies to nlpv and ekf-cd"),
    (["--estimator", "ekf", "--system", "nope"], "--system: expected MODULE:FACTORY"),
    (["--estimator", "mhe", "--mhe-dt", "0.015"],
     "--mhe-dt: expected a whole multiple of the data's sample time 0.01, got 0.015"),
    (["--estimator", "ekf", "--out", "x.txt"], "--out: expected a .csv or .npz file"),
])
def test_estimate_refuses_bad_flags(pendulum_csv, capsys, extra, message):
    module, data = pendulum_csv
    argv = ["estimate", "--system", f"{module}:system", "--data", str(data), "--out", "x.csv"]
    assert main(argv + extra) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_montecarlo_runs_a_user_system(user_module, tmp_path):
    argv = ["montecarlo", "--system", f"{user_module}:scenario", "--estimator", "ekf",
            "--seeds", "3", "--dt", "0.01", "--t-final", "0.2", "--out", "mc.json"]
    assert main(argv) == 0
    got = json.loads((tmp_path / "mc.json").read_text())
    assert got["state_names"] == ["angle", "rate"] and got["seeds"] == 3
    assert got["dt"] == 0.01 and got["noise_maps"] == "separate" and got["diverged"] == 0
    # the EKF tracks the measured angle (R = 0.1): a wrong system or grid would not
    assert 0 < got["windows"]["0-0.2"]["median"][0] < 0.2


SIN_PENDULUM = '''
import jax.numpy as jnp
import numpy as np
from jaxobs.simulate import Scenario
from jaxobs.systems.model import StateSpaceModel


def scenario():
    model = StateSpaceModel(lambda x, u: jnp.array([x[1], -9.8 * jnp.sin(x[0])]), n_states=2,
                            measurement=lambda x, u: jnp.sin(x[:1]), state_names=("angle", "rate"))
    return Scenario(model, [0.5, 0.0], 0.01, 1.0, "paper", np.diag([0.01, 0.01, 0.01]),
                    scheme="rk4", substeps=2)
'''


@pytest.mark.parametrize("estimator", ["ekf", "ekf-cd", "ukf"])
def test_montecarlo_runs_a_general_model(estimator, tmp_path, monkeypatch, capsys):
    """A StateSpaceModel (y = sin(angle), RK4 substeps) through `montecarlo --system` (iekf:
    tests/estimators/test_peer_problems.py's Van der Pol through montecarlo)."""
    import sys

    name = "jaxobs_test_sin_pendulum"
    (tmp_path / f"{name}.py").write_text(SIN_PENDULUM)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(sys.modules, name, raising=False)
    argv = ["montecarlo", "--system", f"{name}:scenario", "--estimator", estimator,
            "--seeds", "3", "--dt", "0.01", "--t-final", "0.2", "--x0-hat", "0.5,0",
            "--P0", "0.01,1", "--out", "mc.json"]
    assert main(argv) == 0
    got = json.loads((tmp_path / "mc.json").read_text())
    assert got["state_names"] == ["angle", "rate"] and got["diverged"] == 0
    assert got["filter"]["P0"] == [[0.01, 0.0], [0.0, 1.0]]
    # started at the truth's angle with a small variance: angle error 0.050 (ekf) to 0.051
    # (ukf); from the default x0_hat = 0, P0 = I the ekf's is 0.082
    assert 0 < got["windows"]["0-0.2"]["median"][0] < 0.065
    if estimator != "ekf-cd":  # the filters' transition: the truth's scheme
        assert (got["filter"]["scheme"], got["filter"]["substeps"]) == ("rk4", 2)
    assert main(argv[:4] + ["nlpv"] + argv[5:]) == 2
    assert "nlpv" in capsys.readouterr().err


def test_estimate_runs_a_general_model(tmp_path, monkeypatch):
    """`jaxobs estimate` with a StateSpaceModel factory (y = sin(angle)) on a user's CSV."""
    import sys

    name = "jaxobs_test_sin_pendulum"
    (tmp_path / f"{name}.py").write_text(SIN_PENDULUM)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(sys.modules, name, raising=False)
    t = np.arange(21) * 0.01
    y = np.sin(0.5 * np.cos(3.13 * t)) + 0.01 * np.random.default_rng(0).normal(size=21)
    (tmp_path / "y.csv").write_text("t,s\n" + "".join(f"{a!r},{b!r}\n" for a, b in
                                                      zip(t.tolist(), y.tolist(), strict=True)))
    argv = ["estimate", "--system", f"{name}:scenario", "--data", "y.csv", "--estimator", "iekf",
            "--x0-hat", "0.5,0", "--out", "x.csv"]
    assert main(argv) == 0
    lines = (tmp_path / "x.csv").read_text().splitlines()
    assert lines[0] == "t,angle,rate" and len(lines) == 22
    angle = np.array([float(r.split(",")[1]) for r in lines[1:]])
    assert np.max(np.abs(angle - 0.5 * np.cos(3.13 * t))) < 0.05


TWO_OUTPUTS = '''
import jax.numpy as jnp
import numpy as np
from jaxobs.simulate import Scenario
from jaxobs.systems.model import StateSpaceModel


def scenario():
    model = StateSpaceModel(lambda x, u: jnp.array([x[1], -9.8 * jnp.sin(x[0])]), n_states=2,
                            measurement=lambda x, u: jnp.array([jnp.sin(x[0]), x[1]]),
                            state_names=("angle", "rate"))
    return Scenario(model, [0.5, 0.0], 0.01, 1.0, "paper", np.diag([0.01] * 4), scheme="rk4")
'''


def test_estimate_skips_missing_samples(tmp_path, monkeypatch, capsys):
    """Empty and nan output cells: the estimates equal the per-seed run (``base.run``) of the
    same filter on y with NaN there (which skips exactly those outputs' updates:
    tests/estimators/test_time_axis.py); the seeds-last runner gets the mask, not NaN."""
    import sys

    from jaxobs.estimators import ekf as E
    from jaxobs.estimators import run as run_one

    name = "jaxobs_test_two_outputs"
    (tmp_path / f"{name}.py").write_text(TWO_OUTPUTS)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(sys.modules, name, raising=False)
    t = np.arange(16) * 0.01
    rng = np.random.default_rng(1)
    y = np.stack([np.sin(0.5 * np.cos(3.13 * t)), -1.5 * np.sin(3.13 * t)], 1)
    y += 0.05 * rng.normal(size=y.shape)
    y[3, 1] = y[9, 0] = y[6] = np.nan
    cell = [[("" if (k, j) == (3, 1) else "nan" if np.isnan(v) else repr(v))
             for j, v in enumerate(row)] for k, row in enumerate(y.tolist())]
    (tmp_path / "y.csv").write_text("t,s,r\n" + "".join(
        f"{a!r},{b},{c}\n" for a, (b, c) in zip(t.tolist(), cell, strict=True)))
    argv = ["estimate", "--system", f"{name}:scenario", "--data", "y.csv", "--estimator",
            "ekf", "--x0-hat", "0.3,0", "--out", "x.csv"]
    assert main(argv) == 0
    assert "4 missing output sample(s) skipped" in capsys.readouterr().out
    got = np.loadtxt(tmp_path / "x.csv", delimiter=",", skiprows=1)[:, 1:]
    scenario = user_scenario(load_factory(f"{name}:scenario"), dt=0.01, t_final=0.15)
    est = E.ekf(scenario.system, E.config_for(scenario))
    want = run_one(est, y, t, x0_hat=np.array([0.3, 0.0])).x_hat
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_estimate_mhe_skips_missing_samples(tmp_path, monkeypatch, capsys):
    """`--estimator mhe` on a CSV with empty and nan cells (y = (sin angle, rate), rk4): the
    estimates on the MHE grid equal the per-seed ``make_mhe`` run (``base.run``, the mask from
    the NaN) with the command's weights (the scenario's noise model, EKF arrival), 1e-10: the
    batched runner (``run_mhe_batched`` with the mask) equals the per-seed estimator, and the
    NaN between MHE samples (row 12) is never read."""
    import sys

    from jaxobs.estimators import run as run_one
    from jaxobs.estimators.mhe import make_mhe, mhe_sample_indices, noise_model_config

    name = "jaxobs_test_two_outputs_mhe"
    (tmp_path / f"{name}.py").write_text(TWO_OUTPUTS)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(sys.modules, name, raising=False)
    t = np.arange(31) * 0.01
    y = np.stack([np.sin(0.5 * np.cos(3.13 * t)), -1.5 * np.sin(3.13 * t)], 1)
    y += 0.05 * np.random.default_rng(2).normal(size=y.shape)
    y[5, 1] = y[10] = y[12, 0] = y[20, 0] = np.nan  # rows 5, 10, 20 are MHE samples
    cell = [[("" if (k, j) == (5, 1) else "nan" if np.isnan(v) else repr(v))
             for j, v in enumerate(row)] for k, row in enumerate(y.tolist())]
    (tmp_path / "y.csv").write_text("t,s,r\n" + "".join(
        f"{a!r},{b},{c}\n" for a, (b, c) in zip(t.tolist(), cell, strict=True)))
    argv = ["estimate", "--system", f"{name}:scenario", "--data", "y.csv", "--estimator",
            "mhe", "--horizon", "3", "--x0-hat", "0.3,0", "--out", "x.csv"]
    assert main(argv) == 0
    assert "5 missing output sample(s) skipped" in capsys.readouterr().out
    got = np.loadtxt(tmp_path / "x.csv", delimiter=",", skiprows=1)
    idx = mhe_sample_indices(t, 0.05)
    np.testing.assert_allclose(got[:, 0], t[idx], rtol=0, atol=1e-12)
    scenario = user_scenario(load_factory(f"{name}:scenario"), dt=0.01, t_final=0.3)
    est = make_mhe(scenario.system, noise_model_config(scenario, 0.05, horizon=3), 0.01)
    want = np.asarray(run_one(est, y, t, x0_hat=np.array([0.3, 0.0])).x_hat)[idx]
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got[:, 1:], want, rtol=0, atol=1e-10)


def test_estimate_nlpv_skips_missing_samples(tmp_path, capsys):
    """`--estimator nlpv` (the arm, a saved design) on a CSV with an empty cell and a nan row:
    the estimates equal the registry's run of the same design on y with NaN there (the
    seeds-last observer with the mask; that the gaps are skipped right:
    tests/estimators/test_nlpv.py)."""
    from jaxobs.design.io import save_design
    from jaxobs.simulate import paper_scenario
    from jaxobs.study.montecarlo import default_design

    sc = paper_scenario(t_final=0.02)
    tr = simulate(sc, 1)
    t, y = np.asarray(tr.t), np.array(tr.y[0])
    y[4, 0] = y[9] = np.nan
    cell = [["" if (k, j) == (4, 0) else "nan" if np.isnan(v) else repr(v) for j, v in
             enumerate(row)] for k, row in enumerate(y.tolist())]
    (tmp_path / "y.csv").write_text("t,q1_meas,q2_meas\n" + "".join(
        f"{a!r},{b},{c}\n" for a, (b, c) in zip(t.tolist(), cell, strict=True)))
    design = default_design(gain_bound=100.0)
    save_design(design, tmp_path / "design.json")
    argv = ["estimate", "--data", str(tmp_path / "y.csv"), "--estimator", "nlpv", "--design",
            str(tmp_path / "design.json"), "--out", str(tmp_path / "x.csv")]
    assert main(argv) == 0
    assert "3 missing output sample(s) skipped" in capsys.readouterr().out
    got = np.loadtxt(tmp_path / "x.csv", delimiter=",", skiprows=1)[:, 1:]
    _, want, _ = run_estimator_on_truth("nlpv", sc, t, y[None], design=design)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, want[0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("text, flags, message", [
    ("t,angle_meas\n0,\n0.01,\n0.02,nan\n", [],
     "output 'angle_meas' is missing \\(NaN\\) at every sample"),
    ("t,angle_meas\n0,1\nnan,2\n0.02,3\n", [], "t at sample 1 is not a finite number"),
])
def test_estimate_refuses_unusable_gaps(user_module, tmp_path, capsys, text, flags, message):
    (tmp_path / "y.csv").write_text(text)
    argv = ["estimate", "--system", f"{user_module}:system", "--data", "y.csv", "--out",
            "x.csv", "--estimator", "ekf", *flags]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert re.search(message, err) and len(err.strip().splitlines()) == 1


DISCRETE_PENDULUM = '''
import jax.numpy as jnp
from jaxobs.systems.model import StateSpaceModel


def model():
    return StateSpaceModel(
        lambda x, u: jnp.array([x[0] + 0.05 * x[1], x[1] - 0.05 * 9.8 * jnp.sin(x[0])]),
        n_states=2, measurement=lambda x, u: jnp.sin(x[:1]), time="discrete",
        state_names=("angle", "rate"))
'''


def test_estimate_runs_mhe_on_a_discrete_model(tmp_path, monkeypatch):
    """MHE on a discrete-time map with y = sin(angle): --mhe-dt defaults to the data's step."""
    import sys

    name = "jaxobs_test_discrete_pendulum"
    (tmp_path / f"{name}.py").write_text(DISCRETE_PENDULUM)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(sys.modules, name, raising=False)
    x, xs = np.array([0.5, 0.0]), []
    for _ in range(21):
        xs.append(x)
        x = np.array([x[0] + 0.05 * x[1], x[1] - 0.05 * 9.8 * np.sin(x[0])])
    angle = np.array(xs)[:, 0]
    y = np.sin(angle) + 0.01 * np.random.default_rng(1).normal(size=21)
    t = np.arange(21) * 0.02  # one map step per sample, whatever the clock says
    (tmp_path / "y.csv").write_text("t,s\n" + "".join(f"{a!r},{b!r}\n" for a, b in
                                                      zip(t.tolist(), y.tolist(), strict=True)))
    argv = ["estimate", "--system", f"{name}:model", "--data", "y.csv", "--estimator", "mhe",
            "--x0-hat", "0.5,0", "--horizon", "5", "--out", "x.csv"]
    assert main(argv) == 0
    rows = (tmp_path / "x.csv").read_text().splitlines()
    assert rows[0] == "t,angle,rate" and len(rows) == 22
    got = np.array([float(r.split(",")[1]) for r in rows[1:]])
    assert np.max(np.abs(got - angle)) < 0.05
