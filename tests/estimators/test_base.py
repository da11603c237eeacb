"""``base.run`` / ``run_batched`` of an estimator with ``compile_options``: the options reach the
compile (a misspelt one is refused by XLA), the numbers are those of the plain jit, and
estimators with array leaves, traced parameters (grad) and MHE keep working."""

import equinox as eqx
import jax
import jax.monitoring
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs._fastpath.compile_options import ELEMENTAL_EMITTERS
from jaxobs.estimators import base
from jaxobs.estimators.mhe import COMPILE_OPTIONS, MHEConfig, make_mhe
from jaxobs.simulate import paper_scenario


class Smoother(eqx.Module):
    """x+ = a x + b y: an estimator whose parameters are array leaves."""

    a: jax.Array
    b: jax.Array
    compile_options: tuple = eqx.field(static=True, default=())
    n_states: int = eqx.field(static=True, default=2)
    n_outputs: int = eqx.field(static=True, default=2)
    n_inputs: int = eqx.field(static=True, default=0)
    name: str = eqx.field(static=True, default="smoother")
    dt: float | None = eqx.field(static=True, default=None)
    accepts: tuple = eqx.field(static=True, default=())

    def init(self, x0):
        return x0

    def step(self, x, obs):
        x = self.a * x + self.b * obs.y
        return x, base.StepOutput(x, {"square": x @ x})


def data(seeds=3, steps=12):
    rng = np.random.default_rng(0)
    return np.arange(steps + 1) * 0.1, rng.normal(size=(seeds, steps + 1, 2))


def test_options_reach_the_compile_and_change_no_number():
    t, y = data()
    plain = Smoother(jnp.array(0.5), jnp.array([1.0, 2.0]))
    with_opts = Smoother(plain.a, plain.b, compile_options=tuple(ELEMENTAL_EMITTERS.items()))
    for runner, yy in ((base.run, y[1]), (base.run_batched, y)):
        want, got = runner(plain, yy, t), runner(with_opts, yy, t)
        np.testing.assert_allclose(got.x_hat, want.x_hat, rtol=1e-15)
        np.testing.assert_allclose(got.diagnostics["square"], want.diagnostics["square"],
                                   rtol=1e-15)
    # new parameter values: the same compiled program (no compile), other numbers
    compiles = []

    def count(name, secs, **kw):
        if name.endswith("backend_compile_duration"):
            compiles.append(name)

    other = Smoother(jnp.array(0.25), plain.b, compile_options=with_opts.compile_options)
    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        got = base.run(other, y[0], t).x_hat
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    assert compiles == []
    np.testing.assert_allclose(got, base.run(Smoother(other.a, other.b), y[0], t).x_hat,
                               rtol=1e-15)
    misspelt = Smoother(plain.a, plain.b, compile_options=(("xla_cpu_no_such_option", True),))
    with pytest.raises(Exception, match="xla_cpu_no_such_option"):
        base.run(misspelt, y[0], t)


def test_gradient_through_an_estimator_with_options():
    t, y = data(seeds=1)
    opts = tuple(ELEMENTAL_EMITTERS.items())

    def loss(a, options):
        est = Smoother(a, jnp.array([1.0, 2.0]), compile_options=options)
        return jnp.sum(base.run(est, y[0], t).x_hat ** 2)

    g = jax.grad(loss)(jnp.array(0.5), opts)
    np.testing.assert_allclose(g, jax.grad(loss)(jnp.array(0.5), ()), rtol=1e-14)


def test_mhe_compiles_with_the_elemental_emitters():
    sc = paper_scenario(dt=0.01, t_final=0.1)
    est = make_mhe(sc.system, MHEConfig(mhe_dt=0.05, horizon=2), sc.dt)
    assert dict(est.compile_options) == COMPILE_OPTIONS == ELEMENTAL_EMITTERS
