"""The fusion plan of ``_fastpath.fusion.staged``: values, how stage results reach later stages."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs._fastpath import fusion as B


def two_levels(x):
    """Level 1: 12 sines and a division; level 2: 12 divisions of them; (1000,) output."""
    s = [jnp.sin(x[i] * (i + 1.0)) for i in range(12)]
    q = x[0] / (3.0 + x[1] * x[1])
    d = [s[i] / (2.0 + s[(i + 1) % 12] + q) for i in range(12)]
    return sum(d)


def test_staged_equals_the_plain_function():
    x = jnp.asarray(np.random.default_rng(0).uniform(-3, 3, (12, 1000)))
    got = jax.jit(B.staged(two_levels, jax.ShapeDtypeStruct(x.shape, x.dtype)))(x)
    np.testing.assert_allclose(got, two_levels(x), rtol=1e-14, atol=1e-14)


def test_stage_results_are_passed_whole_to_the_next_stage():
    """A stage reads the rows of earlier stages' stacked results inside its own ``materialize``.

    Rows sliced out between the stages were ~100 small copies per UKF step, which XLA:CPU runs
    as separate tasks over its threads (405 -> 289 ns per seed-step when they went)."""
    x = jnp.zeros((12, 1000))
    jaxpr = jax.make_jaxpr(B.staged(two_levels, jax.ShapeDtypeStruct(x.shape, x.dtype)))(x).jaxpr
    conds = [e for e in jaxpr.eqns if e.primitive.name == "cond"]
    assert len(conds) == 2
    first_outs = set(conds[0].outvars)
    operands = conds[1].invars[1:]  # invars[0] is the branch index
    from_first = [v for v in operands if v in first_outs]
    assert from_first, "the second stage does not read the first stage's results"
    assert all(v in first_outs or v in jaxpr.invars for v in operands), (
        "an operand of the second stage is computed between the stages: "
        + ", ".join(str(e.primitive) for e in jaxpr.eqns if set(e.outvars) & set(operands)
                    and e is not conds[0]))


def split_loops(fun, x):
    hlo = jax.jit(fun).lower(x).compile().as_text()
    return [line.split("=")[0].strip() for line in hlo.splitlines()
            if "outer_dimension_partitions" in line]


def test_a_stage_whose_operand_is_a_constant_is_not_split_over_threads():
    """``1 / a``: the stacked numerators are a constant, which XLA folds; the row index of
    ``_unpartitioned`` must come from a runtime input, or the write becomes a pad that XLA
    splits over threads."""

    def f(x):
        a, b = x[0], x[1]
        for k in range(40):  # enough arithmetic per element for XLA to split the loop
            a = a * x[1] * 0.5 + x[2] * (0.1 + k * 0.01)
            b = b * x[0] * 0.5 + x[2] * (0.2 + k * 0.01)
        return jnp.stack([1.0 / (a * a + 3.0), 1.0 / (b * b + 4.0)])

    x = jnp.asarray(np.random.default_rng(3).uniform(-1, 1, (3, 1000)))
    staged = B.staged(f, jax.ShapeDtypeStruct(x.shape, x.dtype))
    np.testing.assert_allclose(jax.jit(staged)(x), f(x), rtol=1e-14)
    if jax.devices()[0].platform != "cpu" or not split_loops(f, x):
        pytest.skip("this XLA does not split such loops here (one core, or another backend)")
    assert split_loops(staged, x) == []
