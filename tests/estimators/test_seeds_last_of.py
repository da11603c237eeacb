"""The one transformation (``_batching.run.seeds_last_of``): on random small models, the derived
seeds-last run of every filter equals its per-seed step under ``vmap`` (estimates and
diagnostics), and one seed run alone. Replaces the per-filter "seeds-last equals plain" tests."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs.estimators import ekf as E
from jaxobs.estimators import iekf as IE
from jaxobs.estimators import ukf as UK
from jaxobs.estimators._batching.run import run_seeds_last, seeds_last_of
from jaxobs.estimators.base import run, run_batched
from jaxobs.systems.base import ControlAffineSystem

OPS = (jnp.sin, jnp.cos, jnp.tanh, lambda v: v, lambda v: v * v, lambda v: jnp.exp(-v * v))


def random_model(seed: int):
    """n states, p outputs, one input: x' = A x + sum of c op(x_j) x_k terms (+ a branch and an
    index-array gather) + b(x) u, y = C x (C with zeros); a nonlinear h for the IEKF/UKF."""
    rng = np.random.default_rng(seed)
    n, p = int(rng.integers(2, 4)), int(rng.integers(1, 3))
    A = rng.normal(size=(n, n)) * (rng.random((n, n)) < 0.6) - np.eye(n)
    terms = [(int(rng.integers(len(OPS))), int(rng.integers(n)), int(rng.integers(n)),
              int(rng.integers(n)), float(rng.normal())) for _ in range(2 * n)]
    perm = jnp.asarray(rng.permutation(n))
    b = rng.normal(size=n)

    def drift(x):
        rows = [sum(0.3 * c * OPS[op](x[j]) * jnp.tanh(x[k])
                    for op, j, k, i_, c in terms if i_ == i) for i in range(n)]
        extra = jnp.stack([jnp.asarray(r, x.dtype) for r in rows])
        return jnp.asarray(A) @ x + extra + 0.1 * jax.lax.cond(x[0] > 0, jnp.sin, jnp.cos,
                                                                x[perm])

    def input_matrix(x):
        return jnp.asarray(b)[:, None] * (1.0 + 0.1 * jnp.cos(x[:, None]))

    C = rng.normal(size=(p, n)) * (rng.random((p, n)) < 0.7)
    C[np.arange(p), np.arange(p)] = 1.0
    Ch = jnp.asarray(C)

    def h(x):
        return jnp.sin(Ch @ x) + 0.1 * (Ch @ x) ** 2

    system = ControlAffineSystem(drift, input_matrix, C, n_inputs=1, name=f"random {seed}")
    return system, h


def data(system, seed: int, seeds: int = 3, steps: int = 30):
    rng = np.random.default_rng(100 + seed)
    t = np.arange(steps + 1) * 0.01
    y = 0.5 * rng.normal(size=(seeds, steps + 1, system.n_outputs))
    u = np.sin(3.0 * t)[:, None]
    return t, y, u


FILTERS = {
    "ekf": lambda s, c, h: E.ekf(s, c),
    "ekf-cd": lambda s, c, h: E.ekf_cd(s, c._replace(solver="heun", substeps=2)),
    "iekf": lambda s, c, h: IE.iekf(s, c, 3, measurement=h),
    "ukf": lambda s, c, h: UK.ukf(s, c),
    "ukf-h": lambda s, c, h: UK.ukf(s, c, UK.UKFParams(0.5, 2.0, 1.0), measurement=h),
}


@pytest.mark.parametrize(("seed", "name"), [(0, "ekf"), (1, "ekf-cd"), (0, "iekf"), (1, "iekf"),
                                           (1, "ukf"), (0, "ukf-h")])
def test_derived_equals_per_seed(seed, name):
    system, h = random_model(seed)
    n, p = system.n_states, system.n_outputs
    cfg = E.ekf_config(system, 0.01, 0.05 * np.eye(n), 0.1 * np.eye(p), 0.5 * np.eye(n))
    plain = FILTERS[name](system, cfg, h)
    t, y, u = data(system, seed)
    x0 = 0.1 * np.arange(n)
    derived = seeds_last_of(plain)
    assert derived.notes == ()  # every equation of the step entry by entry
    fast = run_seeds_last(derived, y, t, u, x0, diagnostics=True)
    want = run_batched(plain, y, t, u, x0)
    assert np.all(np.isfinite(np.asarray(want.x_hat)))
    np.testing.assert_allclose(fast.x_hat, want.x_hat, rtol=0, atol=1e-10)
    for key, val in want.diagnostics.items():
        np.testing.assert_allclose(fast.diagnostics[key], val, rtol=1e-9, atol=1e-10)
    one = run(plain, y[1], t, u, x0)
    np.testing.assert_allclose(fast.x_hat[1], one.x_hat, rtol=0, atol=1e-10)


def test_other_backends_run_vmap_of_the_step(monkeypatch):
    """Off the CPU backend the derived step is ``vmap`` of the per-seed step on the unpacked
    state (no XLA:CPU fusion plan, no packed layout): the same numbers."""
    system, h = random_model(2)
    n, p = system.n_states, system.n_outputs
    cfg = E.ekf_config(system, 0.01, 0.05 * np.eye(n), 0.1 * np.eye(p), 0.5 * np.eye(n))
    plain = E.ekf(system, cfg)
    t, y, u = data(system, 2, steps=10)
    derived = seeds_last_of(plain, notes=())
    packed = derived.init(jnp.zeros(n), 3)  # on CPU: P's mirrored half stored once
    assert sum(c.shape[0] for c in packed) == n + n * (n + 1) // 2
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    state = derived.init(jnp.zeros(n), 3)
    assert jax.tree_util.tree_structure(state) == jax.tree_util.tree_structure(
        plain.init(jnp.zeros(n)))  # the per-seed state, seeds last
    fast = run_seeds_last(derived, y, t, u)
    np.testing.assert_allclose(fast.x_hat, run_batched(plain, y, t, u).x_hat, rtol=0,
                               atol=1e-12)


@pytest.mark.parametrize("name", ["ekf", "ekf-cd", "ukf"])
def test_full_process_noise_keeps_the_upper_half(name):
    """Every predicted covariance is mirrored from its upper triangle after Q is added, so with
    a full (non-diagonal) Q too the packed state holds P's upper half only (n + n(n+1)/2 rows;
    the derived step checks as it traces that the entries stored once stay equal), and the
    derived run still equals the per-seed one (5 steps)."""
    system, h = random_model(1)  # n = 2
    n, p = system.n_states, system.n_outputs
    M = np.random.default_rng(7).normal(size=(n, n))
    cfg = E.ekf_config(system, 0.01, 0.05 * (M @ M.T + np.eye(n)), 0.1 * np.eye(p))
    plain = FILTERS[name](system, cfg, h)
    derived = seeds_last_of(plain, notes=())
    assert sum(c.shape[0] for c in derived.init(jnp.zeros(n), 3)) == n + n * (n + 1) // 2
    t, y, u = data(system, 1, steps=5)
    np.testing.assert_allclose(run_seeds_last(derived, y, t, u).x_hat,
                               run_batched(plain, y, t, u).x_hat, rtol=0, atol=1e-10)
