"""A user's own system from a ``MODULE:FACTORY`` spec (``jaxobs estimate --system``, the study
file's ``[system] factory``, ``jaxobs montecarlo --system``).

    # mypend.py, in the working directory or an installed package
    def pendulum():
        return ControlAffineSystem(lambda x: jnp.array([x[1], -jnp.sin(x[0])]), None,
                                   C=[[1.0, 0.0]], state_names=("angle", "rate"))

    load_factory("mypend:pendulum")       # -> a Scenario or a ControlAffineSystem

The factory is called with no arguments and returns a ``ControlAffineSystem`` or a ``Scenario``
(a system with its defaults: x0, input, noise convention and covariance). Where a command builds
the scenario itself (the sample time from the data, the study's grid) only the parts it does not
set are taken from a returned ``Scenario``. MODULE is imported with the working directory first
on ``sys.path``, so a file ``MODULE.py`` beside the data is found.
"""

from __future__ import annotations

import importlib
import os
import sys

from jaxobs._validation import JaxobsError


def _import(module: str, what: str, spec: str):
    path = os.getcwd()
    added = path not in sys.path
    if added:
        sys.path.insert(0, path)
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and (module == exc.name or module.startswith(exc.name + ".")):
            raise JaxobsError(f"{what}: no module {module!r} (from {spec!r}) in the working "
                              "directory or the installed packages") from None
        raise JaxobsError(f"{what}: importing {module!r} failed: {exc}") from None
    except Exception as exc:  # the user's module raised while importing
        raise JaxobsError(f"{what}: importing {module!r} failed: "
                          f"{type(exc).__name__}: {exc}".splitlines()[0]) from None
    finally:
        if added and path in sys.path:
            sys.path.remove(path)


def load_factory(spec: str, *, what: str = "--system"):
    """Call the factory named by ``spec`` ("MODULE:FACTORY") -> its ``Scenario`` or
    ``ControlAffineSystem``; ``what`` (the flag or key) heads every error."""
    from jaxobs.simulate import Scenario
    from jaxobs.systems.base import ControlAffineSystem
    from jaxobs.systems.model import StateSpaceModel

    module, sep, attr = str(spec).partition(":")
    if not sep or not module or not attr or ":" in attr:
        raise JaxobsError(f"{what}: expected MODULE:FACTORY (e.g. mypend:pendulum), got {spec!r}")
    mod = _import(module, what, spec)
    factory = mod
    for part in attr.split("."):
        if not hasattr(factory, part):
            raise JaxobsError(f"{what}: module {module!r} has no attribute {attr!r}")
        factory = getattr(factory, part)
    if not callable(factory):
        raise JaxobsError(f"{what}: {spec!r} is a {type(factory).__name__}, expected a function")
    try:
        obj = factory()
    except Exception as exc:
        raise JaxobsError(f"{what}: {spec}() raised {type(exc).__name__}: "
                          f"{exc}".splitlines()[0]) from None
    if not isinstance(obj, (Scenario, ControlAffineSystem, StateSpaceModel)):
        raise JaxobsError(f"{what}: {spec}() returned a {type(obj).__name__}, expected a "
                          "jaxobs ControlAffineSystem, StateSpaceModel or Scenario")
    return obj


def user_scenario(obj, *, dt: float, t_final: float, x0=None, noise: str | None = None,
                  variance: float | None = None, what: str = "--system"):
    """A ``Scenario`` of ``obj`` (a system or a Scenario from ``load_factory``) on the grid dt,
    t_final; x0, noise and variance replace a returned Scenario's where given (defaults for a
    bare system: x0 = 0, "paper" noise, variance 1)."""
    import numpy as np

    from jaxobs.simulate import Scenario

    base = obj if isinstance(obj, Scenario) else None
    system = obj if base is None else base.system
    n, q = system.n_states, system.n_noises
    if x0 is None:
        x0 = np.zeros(n) if base is None else np.asarray(base.x0)
    if len(np.atleast_1d(x0)) != n:
        raise JaxobsError(f"{what}: the system has {n} states, x0 has {len(np.atleast_1d(x0))} "
                          "entries")
    noise = noise or ("paper" if base is None else base.noise)
    if variance is not None:
        cov = variance * np.eye(q)
    else:
        cov = None if base is None else np.asarray(base.noise_cov)
    if base is None:
        return Scenario(system, x0, dt, t_final, noise, cov)
    return Scenario(system, x0, dt, t_final, noise, cov, base.input, base.generator,
                    scheme=base.scheme, substeps=base.substeps)
