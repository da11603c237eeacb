import numpy as np
import pytest

from jaxobs import JaxobsError, arm_nlpv
from jaxobs.bounds import empirical_bounds
from jaxobs.simulate import paper_scenario, simulate


def test_arm_bounds_inside_paper_box():
    traj = simulate(paper_scenario(), 8)
    b = empirical_bounds(traj.x, arm_nlpv(), state_names=["x1", "x2", "x3", "x4"])
    assert list(b)[:4] == ["theta1", "theta2", "theta3", "inv_h"]
    paper = {"theta1": (-0.1, 1.0), "theta2": (-1.0, 0.6), "theta3": (-0.5, 0.5),
             "inv_h": (0.098, 0.125)}
    for k, (lo, hi) in paper.items():
        assert paper[k][0] - 1e-3 <= b[k][0] <= b[k][1] <= hi + 1e-3, k
    wide = empirical_bounds(traj.x, arm_nlpv(), margin=0.1)
    w = b["theta1"][1] - b["theta1"][0]
    assert wide["theta1"][0] == pytest.approx(b["theta1"][0] - 0.1 * w)


def test_bounds_errors():
    with pytest.raises(JaxobsError, match="margin"):
        empirical_bounds(np.zeros((3, 4)), margin=-1)
    x = np.zeros((2, 3, 4))
    x[0, 1, 2] = np.nan
    with pytest.raises(JaxobsError, match="NaN"):
        empirical_bounds(x)


def test_bounds_refuse_data_of_another_system():
    pendulum = np.zeros((2, 11, 2))  # (S, N+1, n=2) against the arm's 4 states
    with pytest.raises(JaxobsError, match=r"x: expected 4 states .* got shape \(2, 11, 2\)"):
        empirical_bounds(pendulum, arm_nlpv())
    with pytest.raises(JaxobsError, match="state_names: expected 4 names, got 2"):
        empirical_bounds(np.zeros((11, 4)), state_names=["a", "b"])
