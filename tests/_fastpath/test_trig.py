"""Vectorized sin/cos (``_trig``) against libm, and inside ``fusion.staged``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs._fastpath import fusion as B
from jaxobs._fastpath import trig as _trig


def ulps(got, want):
    got, want = np.asarray(got), np.asarray(want)
    return np.max(np.abs(got - want) / np.spacing(np.maximum(np.abs(want), 1e-300)))


@pytest.mark.parametrize("scale, max_ulp", [(1.0, 1), (10.0, 1), (1e3, 1), (9e4, 2)])
def test_sincos_is_within_an_ulp_or_two_of_libm(scale, max_ulp):
    x = np.random.default_rng(0).uniform(-scale, scale, 100_000)
    s, c = _trig.sincos(jnp.asarray(x))
    assert ulps(s, np.sin(x)) <= max_ulp
    assert ulps(c, np.cos(x)) <= max_ulp


def test_sincos_at_quadrant_boundaries_and_special_values():
    k = np.arange(-40, 41)
    x = np.concatenate([k * np.pi / 4, k * np.pi / 2, np.nextafter(k * np.pi / 4, np.inf),
                        [0.0, -0.0, 1e-300, -1e-300, 5e-324, 1e-8]])
    s, c = _trig.sincos(jnp.asarray(x))
    # near the zeros of sin/cos the relative ulp is meaningless: compare in absolute terms there
    np.testing.assert_allclose(s, np.sin(x), rtol=3e-16, atol=3e-16)
    np.testing.assert_allclose(c, np.cos(x), rtol=3e-16, atol=3e-16)


def test_out_of_range_nan_and_inf_fall_back_to_libm():
    x = jnp.asarray([0.5, 2.0 * _trig.LIMIT, 1e300])
    s, c = _trig.sincos(x)
    np.testing.assert_array_equal(s, jnp.sin(x))
    np.testing.assert_array_equal(c, jnp.cos(x))
    s, c = _trig.sincos(jnp.asarray([0.5, np.nan, np.inf]))
    assert np.isfinite(s[0]) and np.isnan(s[1]) and np.isnan(s[2]) and np.isnan(c[2])


def test_float32_goes_to_libm():
    x = jnp.linspace(-3, 3, 11, dtype=jnp.float32)
    s, c = _trig.sincos(x)
    assert s.dtype == jnp.float32
    np.testing.assert_array_equal(s, jnp.sin(x))
    with pytest.raises(TypeError, match="float64"):
        _trig.cis(x)


def test_sincos_parts_equal_cis_row_by_row_and_share_one_range_check():
    x = jnp.asarray(np.random.default_rng(4).uniform(-9, 9, (5, 64)))
    parts = jax.jit(lambda v: _trig.sincos_parts(v, (("cis", 2), ("sin", 2), ("cos", 1))))
    both, sin, cos = parts(x)
    z = jax.jit(_trig.cis)(x)
    assert both.dtype == jnp.complex128 and sin.dtype == cos.dtype == jnp.float64
    np.testing.assert_array_equal(both, z[:2])
    np.testing.assert_array_equal(sin, jnp.imag(z[2:4]))
    np.testing.assert_array_equal(cos, jnp.real(z[4:]))
    # one element beyond LIMIT in any part sends every part to libm
    x_far = x.at[4, 3].set(2.0 * _trig.LIMIT)
    both, sin, cos = parts(x_far)
    np.testing.assert_array_equal(sin, jnp.sin(x_far[2:4]))
    np.testing.assert_array_equal(cos, jnp.cos(x_far[4:]))
    np.testing.assert_array_equal(jnp.imag(both), jnp.sin(x_far[:2]))


def test_staged_sin_cos_equal_the_plain_function():
    def f(x):  # sin and cos of shared and of separate arguments, on two levels
        a, b = x[0], x[1]
        first = jnp.sin(a - b) * jnp.cos(a - b) + jnp.sin(a) + jnp.cos(b)
        return jnp.stack([first, jnp.sin(first) + jnp.cos(2.0 * a)])

    x = jnp.asarray(np.random.default_rng(2).uniform(-4, 4, (2, 1000)))
    staged = B.staged(f, jax.ShapeDtypeStruct(x.shape, x.dtype))
    np.testing.assert_allclose(jax.jit(staged)(x), f(x), rtol=0, atol=4e-15)
    # a diverged seed (an angle beyond LIMIT) takes the libm path for the whole batch
    x_far = x.at[0, 7].set(1e7)
    np.testing.assert_allclose(jax.jit(staged)(x_far), f(x_far), rtol=0, atol=4e-15)
    # a NaN in the first seed (the entry the stages read their index from) stays in its seed
    x_nan = x.at[0, 0].set(np.nan)
    got, want = jax.jit(staged)(x_nan), f(x_nan)
    assert np.all(np.isnan(got[:, 0]))
    np.testing.assert_allclose(got[:, 1:], want[:, 1:], rtol=0, atol=4e-15)


def test_staged_stages_are_not_split_over_threads():
    """XLA:CPU splits an arithmetic-heavy loop (the sin/cos kernel on (k, 1000)) over threads,
    which costs more than it gains for one step's arrays; ``staged`` keeps it whole."""

    def f(x):
        return jnp.stack([jnp.sin(x[0]) * jnp.cos(x[1]), jnp.cos(x[0] - x[1]), jnp.sin(x[2])])

    x = jnp.asarray(np.random.default_rng(3).uniform(-2, 2, (3, 1000)))
    spec = jax.ShapeDtypeStruct(x.shape, x.dtype)

    def split_loops(fun):
        hlo = jax.jit(fun).lower(x).compile().as_text()
        return [line.split("=")[0].strip() for line in hlo.splitlines()
                if "outer_dimension_partitions" in line]

    def plain_kernel(v):  # the same kernel without the guard: XLA splits it
        s, c = _trig._kernels(v)
        return jax.lax.cond(v[0, 0] == v[0, 0], lambda a: a, lambda a: a, s * c)

    if jax.devices()[0].platform != "cpu" or not split_loops(plain_kernel):
        pytest.skip("this XLA does not split such loops here (one core, or another backend)")
    assert split_loops(B.staged(f, spec)) == []


def test_in_range_is_false_for_nan_inf_or_limit_at_any_position():
    check = jax.jit(_trig.in_range)
    assert bool(check(np.full((2, 3), np.nextafter(_trig.LIMIT, 0.0))))
    for shape in ((3, 37), (9, 5), (11,)):
        x = np.random.default_rng(5).uniform(-9, 9, shape)
        assert bool(check(x))
        for value in (np.nan, np.inf, -np.inf, _trig.LIMIT, -_trig.LIMIT, 1e300):
            for pos in np.ndindex(x.shape):
                bad = x.copy()
                bad[pos] = value
                assert not bool(check(bad)), (value, pos)
