"""A study file with ``[system] factory``: a user's system through reproduce; arm-only keys
refused."""

import json

import numpy as np
import pytest

from jaxobs._validation import JaxobsError
from jaxobs.study import stages
from jaxobs.study.config import load_study
from jaxobs.study.reproduce import reproduce

STUDY = """
estimators = {estimators}
figures = false
[system]
factory = "{module}:system"
[scenario]
x0 = {x0}
dt = 0.01
t_final = 15.0
windows = [[0.0, 15.0]]  # the paper's window: its (arm's) values must not show for the pendulum
[seeds]
count = 3
mhe_fine = 2
[design]
methods = {methods}
sweep = []
[mhe]
dts = [0.05]
"""


def study(tmp_path, module, estimators='["ekf"]', x0="[0.5, 0.0]", methods="[]"):
    path = tmp_path / "user.toml"
    path.write_text(STUDY.format(module=module, estimators=estimators, x0=x0, methods=methods))
    return path


def test_reproduce_runs_the_users_system(user_module, tmp_path):
    cfg = load_study(study(tmp_path, user_module))
    res = reproduce(cfg, tmp_path / "out", progress=lambda m: None)
    assert not res["failed_stages"] and "bounds" not in res["stage_seconds"]
    (row,) = res["table2"]
    assert row["row"] == "ekf" and row["status"] == "ok" and row["steps"] == 1500
    saved = json.loads((tmp_path / "out" / "results.json").read_text())
    assert saved["config"]["system"]["factory"] == f"{user_module}:system"
    assert not (tmp_path / "out" / "table1.md").exists()
    assert row["system"] == "pendulum" and row["state_names"] == ["angle", "rate"]
    table = (tmp_path / "out" / "table2.md").read_text()
    assert "[0-15 s]" in table and "(paper" not in table
    # the truth is the pendulum from x0 = (0.5, 0): its angle error is small but not zero
    assert 0 < np.median(row["per_seed"]["0-15"], axis=0)[0] < 0.2


@pytest.mark.parametrize("kw, message", [
    ({"estimators": '["ekf", "nlpv"]'}, "key 'estimators' has 'nlpv', which needs the two-link"),
    ({"methods": '["nlpv"]'}, "key 'design.methods' designs observers for the two-link arm"),
])
def test_arm_only_keys_refused(user_module, tmp_path, kw, message):
    with pytest.raises(JaxobsError, match=message):
        load_study(study(tmp_path, user_module, **kw))


def test_x0_must_match_the_users_system(user_module, tmp_path):
    cfg = load_study(study(tmp_path, user_module, x0="[1.0, 1.0, 1.0]"))
    with pytest.raises(JaxobsError, match="key 'scenario.x0' has 3 entries, the system .* 2 "
                                          "states"):
        stages.scenario_for(cfg)
    bad = tmp_path / "bad.toml"
    bad.write_text(study(tmp_path, user_module).read_text().replace(
        f"{user_module}:system", "no_such_module_xyz:f"))
    with pytest.raises(JaxobsError, match="study: key 'system.factory': no module"):
        stages.scenario_for(load_study(bad))


@pytest.mark.parametrize("name", ["ekf"])
def test_initial_estimate_options(user_module, name):
    """x0_hat and P0 reach the filter: with P0 ~ 0 the first estimate stays at x0_hat."""
    from jaxobs.study.montecarlo import run_estimator_on_truth
    from jaxobs.systems.loading import load_factory, user_scenario

    sc = user_scenario(load_factory(f"{user_module}:system"), dt=0.01, t_final=0.05)
    y = np.ones((1, 6, 1))
    _, x_hat, extra = run_estimator_on_truth(name, sc, np.asarray(sc.times), y,
                                             x0_hat=[0.3, -0.2], P0=1e-12 * np.eye(2))
    np.testing.assert_allclose(x_hat[0, 0], [0.3, -0.2], atol=1e-9)
    assert extra["filter"]["P0"] == (1e-12 * np.eye(2)).tolist()


DISCRETE = '''
import jax.numpy as jnp
from jaxobs.systems.model import StateSpaceModel


def model():
    """A discrete-time pendulum map with y = sin(angle): no C, no vector field."""
    return StateSpaceModel(
        lambda x, u: jnp.array([x[0] + 0.05 * x[1], x[1] - 0.05 * 9.8 * jnp.sin(x[0])]),
        n_states=2, measurement=lambda x, u: jnp.sin(x[:1]), time="discrete",
        state_names=("angle", "rate"), name="discrete pendulum")
'''

GENERAL_STUDY = """
estimators = {estimators}
figures = false
[system]
factory = "jaxobs_test_discrete:model"
[scenario]
x0 = [0.8, 0.0]
x0_hat = {x0_hat}
P0 = [1e-4]
dt = 0.05
t_final = 1.0
variance = 1e-4
windows = [[0.0, 1.0]]
[seeds]
count = 3
[ekf]
process_variance = 1e-4
measurement_variance = 1e-4
[design]
methods = []
sweep = []
[mhe]
dts = [0.05]
"""


@pytest.fixture
def discrete_study(tmp_path, monkeypatch):
    import sys

    (tmp_path / "jaxobs_test_discrete.py").write_text(DISCRETE)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(sys.modules, "jaxobs_test_discrete", raising=False)

    def write(estimators='["ekf", "iekf"]', x0_hat="[0.8, 0.0]"):
        path = tmp_path / "general.toml"
        path.write_text(GENERAL_STUDY.format(estimators=estimators, x0_hat=x0_hat))
        return path

    return write


def test_reproduce_runs_a_discrete_nonlinear_model(discrete_study, tmp_path):
    """[system] factory returning a StateSpaceModel (discrete time, y = sin(angle)) through
    reproduce, with [scenario] x0_hat and P0 reaching every row."""
    res = reproduce(load_study(discrete_study()), tmp_path / "out", progress=lambda m: None)
    assert not res["failed_stages"]
    for row in res["table2"]:
        assert row["status"] == "ok" and row["steps"] == 20 and row["diverged"] == 0
        assert row["system"] == "discrete pendulum" and row["filter"]["P0"] == [[1e-4, 0],
                                                                                 [0, 1e-4]]
        # started at the truth with P0 = 1e-4 I: median errors (0.011, 0.051) for the ekf;
        # from x0_hat = 0 with that P0 they are (0.092, 0.226)
        med = np.median(row["per_seed"]["0-1"], axis=0)
        assert med[0] < 0.03 and med[1] < 0.1
    # the consistency stage starts its filters where the rows start them
    nees = {f["estimator"]: f["nees"]["mean"] for f in res["consistency"]["filters"]}
    # (x0_hat, P0): time-averaged NEES 2.9 for both, against 16.1 for the ekf started at zero
    assert set(nees) == {"ekf", "iekf"} and max(nees.values()) < 5.0


def test_rows_that_cannot_take_the_model_are_refused(discrete_study):
    cfg = load_study(discrete_study('["ekf", "ekf-cd"]'))
    with pytest.raises(JaxobsError, match="^study: key 'estimators' has 'ekf-cd', which needs a "
                                          "continuous-time model; .*discrete-time"):
        stages.scenario_for(cfg)
