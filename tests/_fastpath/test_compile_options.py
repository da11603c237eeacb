"""cpu_jit: the options reach a top-level compile on CPU; nested in a jit or under grad it runs."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._fastpath.compile_options import ELEMENTAL_EMITTERS, cpu_jit


def test_top_level_nested_and_transformed_calls_agree():
    def f(x, k):
        return jnp.sin(x) * k + jnp.cumsum(x)

    fast = cpu_jit(f, ELEMENTAL_EMITTERS, static_argnums=1)
    x = jnp.linspace(-3.0, 3.0, 7)
    ref = np.asarray(jax.jit(f, static_argnums=1)(x, 2))
    np.testing.assert_array_equal(np.asarray(fast(x, 2)), ref)
    # inside another jit (jax refuses compiler options there) and under grad
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda v: fast(v, 2))(x)), ref)
    g = jax.grad(lambda v: fast(v, 2).sum())(x)
    np.testing.assert_allclose(np.asarray(g), 2 * np.cos(np.asarray(x)) + np.arange(7, 0, -1),
                               rtol=1e-14)
    assert fast.__name__ == "f"


def test_the_option_is_one_jax_accepts():
    x = jnp.ones(3)
    compiled = jax.jit(jnp.sin, compiler_options=dict(ELEMENTAL_EMITTERS)).lower(x).compile()
    np.testing.assert_allclose(np.asarray(compiled(x)), np.sin(1.0), rtol=1e-15)
