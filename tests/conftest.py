import pytest

import jaxobs  # noqa: F401  (float64 on)

# A user's own system module, as `jaxobs estimate --system` / `[system] factory` import it.
USER_PENDULUM = '''
import jax.numpy as jnp
from jaxobs.simulate import Scenario
from jaxobs.systems import ControlAffineSystem


def drift(x):
    return jnp.array([x[1], -9.81 * jnp.sin(x[0]) - 0.2 * x[1]])


def torque_map(x):
    return jnp.array([[0.0], [1.0]])


def system():
    return ControlAffineSystem(drift, torque_map, C=[[1.0, 0.0]], state_names=("angle", "rate"),
                               input_names=("torque",), name="pendulum")


def scenario():
    return Scenario(system(), [0.5, 0.0], 0.01, 0.5, "paper", 0.01)


def broken():
    raise RuntimeError("no pendulum today")


def wrong():
    return 42


not_callable = 3
'''


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """Write the pendulum module to tmp_path (the working directory) and return its name."""
    import sys

    name = "jaxobs_test_user_pendulum"
    (tmp_path / f"{name}.py").write_text(USER_PENDULUM)
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(sys.modules, name, raising=False)
    yield name
    sys.modules.pop(name, None)
