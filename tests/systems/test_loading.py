"""MODULE:FACTORY loading: a user's system from the working directory, and every bad spec."""

import numpy as np
import pytest

from jaxobs._validation import JaxobsError
from jaxobs.simulate import Scenario
from jaxobs.systems import ControlAffineSystem
from jaxobs.systems.loading import load_factory, user_scenario


def test_factory_from_working_directory(user_module):
    sys_ = load_factory(f"{user_module}:system")
    assert isinstance(sys_, ControlAffineSystem) and sys_.state_names == ("angle", "rate")
    sc = load_factory(f"{user_module}:scenario")
    assert isinstance(sc, Scenario)
    # a returned Scenario supplies x0 and the noise; the caller's grid and variance win
    built = user_scenario(sc, dt=0.02, t_final=1.0, variance=0.5)
    assert built.dt == 0.02 and built.t_final == 1.0
    np.testing.assert_array_equal(np.asarray(built.x0), [0.5, 0.0])
    np.testing.assert_allclose(np.asarray(built.noise_cov), 0.5 * np.eye(3))
    bare = user_scenario(sys_, dt=0.01, t_final=0.1)
    np.testing.assert_array_equal(np.asarray(bare.x0), [0.0, 0.0])


def test_installed_package_factory():
    assert load_factory("jaxobs.systems.two_link_arm:two_link_arm").name == "two_link_arm"


@pytest.mark.parametrize("spec, message", [
    ("nocolon", "expected MODULE:FACTORY"),
    (":system", "expected MODULE:FACTORY"),
    ("{m}:", "expected MODULE:FACTORY"),
    ("jaxobs_no_such_module_xyz:f", "no module 'jaxobs_no_such_module_xyz'"),
    ("{m}:missing", "has no attribute 'missing'"),
    ("{m}:not_callable", "is a int, expected a function"),
    ("{m}:broken", "raised RuntimeError: no pendulum today"),
    ("{m}:wrong",
     "returned a int, expected a jaxobs ControlAffineSystem, StateSpaceModel or Scenario"),
])
def test_bad_specs(user_module, spec, message):
    with pytest.raises(JaxobsError, match="^--system: .*" + message.replace("(", r"\(")):
        load_factory(spec.format(m=user_module))


def test_x0_of_wrong_length(user_module):
    with pytest.raises(JaxobsError, match="2 states, x0 has 3 entries"):
        user_scenario(load_factory(f"{user_module}:system"), dt=0.1, t_final=1.0,
                      x0=[0.0, 0.0, 0.0])
