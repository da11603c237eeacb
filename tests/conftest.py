import os

import jax
import pytest

import jaxobs  # noqa: F401  (float64 on)


def pytest_configure(config):
    """One persistent XLA compilation cache for the whole run (both xdist workers and the
    subprocesses tests start): the suite is compile-bound, and many tests compile the same
    study stages (the arm's EKF, the NLPV observer, ...) with the same shapes. A clean checkout
    starts with an empty cache, under .pytest_cache/; set JAX_COMPILATION_CACHE_DIR to choose
    another place, or to an empty string to run without it."""
    # one CPU device in the test process and the commands it starts, as a user's own choice
    # (parallel.use_cpu_devices leaves it alone): an in-process `main(["montecarlo", ...])`
    # would otherwise give the rest of the run one device per core, and every `jaxobs
    # montecarlo` / `simulate` subprocess would claim both cores beside the other xdist worker
    # (the suite took 833 s instead of ~755). Tests of several devices ask for them.
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        os.environ.setdefault("JAX_NUM_CPU_DEVICES", "1")
        jax.config.update("jax_num_cpu_devices", int(os.environ["JAX_NUM_CPU_DEVICES"]))
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ and getattr(config, "cache", None):
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(config.cache.mkdir("jax-compilation"))
    where = os.environ.get("JAX_COMPILATION_CACHE_DIR", "")
    if where:
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


# The longest modules, longest first (test seconds on this 2-core machine, `--durations=0`,
# 2026-12-24): pytest-xdist hands out whole modules (--dist loadscope) in collection order
# (--no-loadscope-reorder; by default it orders them by their number of tests, which put
# test_reproduce, 4 tests and 210 s, to the last quarter of the run and left the other worker
# idle for 50 s at the end). Modules not named here follow in collection order; the list only
# orders the run, a stale entry costs balance, nothing else.
SLOW_MODULES = (
    "estimators/test_mhe.py",            # 330 s
    "study/test_reproduce.py",           # 210 s (its quick study warms the compile cache of
    "study/test_tuning.py",              # 140 s  test_example_paper_study, kept after it)
    "estimators/test_mhe_missing.py",    # 70-200 s
    "commands/test_estimate.py",         # 90 s
    "estimators/test_peer_problems.py",  # 85 s
    "study/test_montecarlo.py",          # 60 s
    "test_simulate.py",                  # 60 s
    "estimators/test_nlpv.py",           # 60 s
    "estimators/test_seeds_last_of.py",  # 55 s
    "estimators/test_any_model.py",      # 55 s
    "test_distributed.py",               # 50 s
    "test_examples.py",                  # 50 s
    "study/test_interrupts.py",          # 50 s
    "test_example_paper_study.py",       # 35-65 s
    "estimators/test_likelihood.py",     # 40 s
    "estimators/test_mhe_models.py",     # 30-85 s
)


def pytest_collection_modifyitems(config, items):
    """Run the modules of ``SLOW_MODULES`` first, in its order (stable: each module's tests
    keep their order)."""
    rank = {f"tests/{m}": i for i, m in enumerate(SLOW_MODULES)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))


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
