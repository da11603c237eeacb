"""`jaxobs fit` on a user's pendulum: R learned from series written to an .npz."""

import json

import numpy as np
import pytest

from jaxobs.cli import main
from jaxobs.simulate import simulate
from jaxobs.systems.loading import load_factory


def test_fit_learns_the_measurement_variance(user_module, tmp_path, capsys):
    truth = simulate(load_factory(f"{user_module}:scenario"), 20)  # R = 0.01, 51 samples
    np.savez(tmp_path / "y.npz", t=np.asarray(truth.t), y=np.asarray(truth.y))
    rc = main(["fit", "--system", f"{user_module}:scenario", "--data", str(tmp_path / "y.npz"),
               "--params", "Q,R", "--variance", "0.04", "--max-iter", "120",
               "--learning-rate", "0.1", "--out", str(tmp_path / "fit.json")])
    assert rc == 0, capsys.readouterr().err
    res = json.loads((tmp_path / "fit.json").read_text())
    assert res["losses"][-1] < res["losses"][0]
    R = res["params"]["R"][0][0]  # started at 0.04
    assert abs(R / 0.01 - 1) < 0.15, R
    assert "iterations" in capsys.readouterr().out


def test_fit_leaves_missing_outputs_out_of_the_likelihood(user_module, tmp_path, capsys):
    """NaN in the .npz (a gap in one series, one lone sample in another): the first loss is
    -log_likelihood / samples of the starting filter on y with those NaN (the filter skips
    them: tests/estimators/test_likelihood.py), finite, and the fit lowers it."""
    import jax.numpy as jnp

    from jaxobs.estimators import ekf as E
    from jaxobs.systems.loading import user_scenario

    truth = simulate(load_factory(f"{user_module}:scenario"), 3)
    y = np.array(truth.y)
    y[0, 10:15] = y[2, 30] = np.nan
    np.savez(tmp_path / "y.npz", t=np.asarray(truth.t), y=y)
    rc = main(["fit", "--system", f"{user_module}:scenario", "--data", str(tmp_path / "y.npz"),
               "--params", "R", "--variance", "0.04", "--max-iter", "5",
               "--learning-rate", "0.1", "--out", str(tmp_path / "fit.json")])
    assert rc == 0, capsys.readouterr().err
    res = json.loads((tmp_path / "fit.json").read_text())
    t = np.asarray(truth.t)
    sc = user_scenario(load_factory(f"{user_module}:scenario"), dt=float(t[1] - t[0]),
                       t_final=float(t[-1] - t[0]), variance=0.04)
    est = E.ekf(sc.system, E.config_for(sc, use_input=False))
    want = -float(jnp.sum(E.log_likelihood(est, y, t, None, np.zeros(2)))) / y[:, :, 0].size
    assert np.isfinite(want) and res["losses"][0] == pytest.approx(want, rel=1e-10)
    assert res["losses"][-1] < res["losses"][0]


@pytest.mark.parametrize("params, message", [
    ("Q,S", "--params: expected distinct names of Q,R,P0, got 'Q,S'"),
    ("", "--params: expected distinct names"),
])
def test_fit_refuses_unknown_parameters(user_module, tmp_path, capsys, params, message):
    rc = main(["fit", "--system", f"{user_module}:scenario", "--data", "y.npz",
               "--params", params])
    assert rc == 2
    assert message in capsys.readouterr().err
