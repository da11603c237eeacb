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


@pytest.mark.parametrize("params, message", [
    ("Q,S", "--params: expected distinct names of Q,R,P0, got 'Q,S'"),
    ("", "--params: expected distinct names"),
])
def test_fit_refuses_unknown_parameters(user_module, tmp_path, capsys, params, message):
    rc = main(["fit", "--system", f"{user_module}:scenario", "--data", "y.npz",
               "--params", params])
    assert rc == 2
    assert message in capsys.readouterr().err
