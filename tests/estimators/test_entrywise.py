"""``entrywise``: a per-seed function evaluated entry by entry equals it under ``vmap``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs.estimators._batching import entrywise as EW

S = 6
M = np.array([[0.0, 1.0, 0.0], [2.0, 0.0, -1.0], [0.0, 0.0, 3.0]])


def model(x, s):
    """Matrices, products with constants and data, slicing, stacking, reductions, a nested
    jit and a custom_jvp (relu), selects, integer and float powers, transcendentals."""
    A = jnp.asarray(M) + s[0] * jnp.outer(x[:3], jnp.ones(3))
    v = A @ x[:3] + jnp.concatenate([x[3:], jnp.zeros(2)])
    w = jnp.stack([jnp.sin(x[0]) * jnp.cos(s[1]), jnp.exp(-x[1] ** 2), jnp.sqrt(1.0 + x[2] ** 2)])
    w = w * jnp.exp(jnp.asarray(-0.5))  # an operation on constants only: folded
    t = jax.jit(lambda a, b: jnp.tanh(a) / (2.0 + b))(v, w)
    r = jax.nn.relu(x[:3] - 0.1) + jnp.where(x[:3] > 0, x[:3] ** 3, -x[:3])
    return {"y": jnp.concatenate([t + r, jnp.sum(v * w)[None], jnp.max(w)[None]]),
            "m": (A.T @ A)[0, :]}


def test_equals_vmap():
    rng = np.random.default_rng(0)
    x, s = jnp.asarray(rng.normal(size=(4, S))), jnp.asarray(rng.normal(size=(2, S)))
    run = EW.seeds_last(model, jnp.zeros(4), jnp.zeros(2))
    assert run is not None
    got = run(x, s)
    want = jax.vmap(model, in_axes=(1, 1), out_axes=-1)(x, s)
    for key in ("y", "m"):
        np.testing.assert_allclose(EW.array_of(got[key], S), want[key], rtol=1e-14, atol=1e-14)


def test_constant_zeros_cost_nothing():
    """A product with a constant matrix emits one multiply per nonzero coefficient."""
    run = EW.seeds_last(lambda x: jnp.asarray(M) @ x, jnp.zeros(3))
    jaxpr = jax.make_jaxpr(lambda x: EW.array_of(run(x), S))(jnp.ones((3, S))).jaxpr
    muls = [e for e in jaxpr.eqns if e.primitive.name == "mul"]
    assert len(muls) == 2  # 2 and 3; the 1 costs nothing, the -1 is a negation, zeros vanish


def test_entries_in_and_out():
    x = jnp.arange(3.0 * S).reshape(3, S)
    e = EW.entries_of(x)
    assert e.shape == (3,) and e.dtype == object and e[1].shape == (S,)
    np.testing.assert_array_equal(EW.array_of(e, S), x)
    np.testing.assert_array_equal(EW.array_of(EW.entries_of([x[0], x[2]]), S), x[::2])
    const = EW.entrywise(lambda v: jnp.zeros(2) * v[0], jnp.zeros(3))(e)
    np.testing.assert_array_equal(EW.array_of(const, S), np.zeros((2, S)))


@pytest.mark.parametrize(("fun", "fallback"), [
    (lambda x: x[jnp.array([0, 2])], None),                            # gather, moved entries
    (lambda x: jax.lax.fori_loop(0, 3, lambda i, v: v * 2.0, x), None),  # scan, unrolled
    (lambda x: jax.lax.cond(x[0] > 0, jnp.sin, jnp.cos, x), None),     # both branches, select
    (lambda x: jax.lax.while_loop(lambda v: jnp.max(v) < 5.0, lambda v: v * 2.0, x), "'while'"),
    (lambda x: jnp.linalg.solve(jnp.eye(3) + jnp.outer(x, x), x), "'lu'"),
    (lambda x: jax.scipy.linalg.cho_solve(
        (jnp.linalg.cholesky(jnp.eye(3) + jnp.outer(x, x)), True), x), None),
    (lambda x: jax.scipy.linalg.solve_triangular(jnp.eye(3) + jnp.outer(x, x), x,
                                                 lower=False, trans=1), None),
])
def test_covered_or_under_vmap(fun, fallback):
    """Each function equals vmap; what is not evaluated entry by entry is named."""
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.uniform(0.5, 2.0, size=(3, S))) * jnp.asarray([1.0, -1.0, 1.0])[:, None]
    why = EW.uncovered(fun, jnp.zeros(3))
    assert (why is None) if fallback is None else (fallback in why), why
    got = EW.array_of(EW.seeds_last(fun, jnp.zeros(3))(x), S)
    want = jax.vmap(fun, in_axes=1, out_axes=-1)(x)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-14)


def test_a_traced_value_closed_over_is_shared_by_every_seed():
    """A parameter traced by grad or jit and closed over by the model (not an argument)."""
    x = jnp.asarray(np.random.default_rng(4).normal(size=(3, S)))

    def outer(c):
        got = EW.array_of(EW.seeds_last(lambda v: jnp.sin(v) * c, jnp.zeros(3))(x), S)
        return jnp.sum(got)

    np.testing.assert_allclose(jax.jit(outer)(2.0), 2.0 * jnp.sum(jnp.sin(x)), rtol=1e-14)
    np.testing.assert_allclose(jax.grad(outer)(2.0), jnp.sum(jnp.sin(x)), rtol=1e-14)


def test_inside_a_trace_constants_still_fold():
    """Under jit (where ``staged`` traces a step) a constant subexpression (``exp(-0.5)`` in
    ``model``) is folded to a number, not left as a tracer."""
    rng = np.random.default_rng(1)
    x, s = jnp.asarray(rng.normal(size=(4, S))), jnp.asarray(rng.normal(size=(2, S)))
    run = EW.seeds_last(model, jnp.zeros(4), jnp.zeros(2))
    got = jax.jit(lambda a, b: EW.array_of(run(a, b)["y"], S))(x, s)
    want = jax.vmap(model, in_axes=(1, 1), out_axes=-1)(x, s)["y"]
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14)


def test_value_and_jacobian_folds_structural_entries():
    dt = 0.01

    def euler(z, u):  # x + dt f(x, u) of a pendulum-like model
        return jnp.stack([z[0] + dt * z[1], z[1] + dt * (-jnp.sin(z[0]) + u[0])])

    rng = np.random.default_rng(2)
    x = tuple(jnp.asarray(rng.normal(size=S)) for _ in range(2))
    u = jnp.asarray([0.3])
    run = EW.value_and_jacobian_fn(euler, 2, u)
    fx, J = run(x, u)
    assert J[0] == (1.0, dt) and J[1][1] == 1.0  # constants, nothing computed for them
    want_f = jax.vmap(euler, in_axes=(1, None), out_axes=1)(jnp.stack(x), u)
    want_J = jax.vmap(jax.jacfwd(euler), in_axes=(1, None), out_axes=2)(jnp.stack(x), u)
    np.testing.assert_allclose(EW.array_of(EW.entries_of(list(fx)), S), want_f, rtol=1e-15)
    np.testing.assert_allclose(J[1][0], want_J[1, 0], rtol=1e-15)
    _, J = EW.value_and_jacobian_fn(lambda z: z[jnp.array([1, 0])], 2)(x)  # a gather
    assert J == ((0.0, 1.0), (1.0, 0.0))
