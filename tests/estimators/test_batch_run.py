"""The seeds-last run: blocks of time steps, transposed block by block, against a plain loop.

The run is cut into blocks of ``chunk`` steps (the last one read and written at a clamped start);
a toy estimator whose state remembers every step shows that each step sees its own t, y and u,
in order, exactly once, and that every row of the output is written by its own step.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs.estimators._batching import run as BR
from jaxobs.estimators.base import StepOutput


def toy_estimator(n=2, p=3, s=1):
    """x_{k+1} = 0.5 x_k + sum(y_k) + t_k (+ u_k); reports x_{k+1}, and t_k, y_k as diagnostics."""

    def init(x0, n_seeds):
        return jnp.broadcast_to(x0[:, None], (n, n_seeds))

    def step(x, obs):
        drive = jnp.sum(obs.y, axis=0) + obs.t
        if obs.u is not None:
            drive = drive + obs.u[0]
        x = 0.5 * x + drive[None, :] * jnp.arange(1.0, n + 1)[:, None]
        return x, StepOutput(x, {"t": jnp.broadcast_to(obs.t, x.shape[1:]), "y": obs.y})

    return BR.SeedsLastEstimator(init, step, n, p, s, "toy")


def reference(y, t, u, n=2):
    S, N1, _ = y.shape
    x = np.zeros((S, n))
    out = np.zeros((S, N1, n))
    for k in range(N1):
        drive = y[:, k].sum(axis=1) + t[k] + (0.0 if u is None else u[k, 0])
        x = 0.5 * x + drive[:, None] * np.arange(1.0, n + 1)[None, :]
        out[:, k] = x
    return out


def test_block_size_takes_a_near_divisor_of_the_samples_else_the_chunk():
    assert BR.block_size(5, 8) == (5, True)
    assert BR.block_size(18, 8) == (9, True)  # 6 and 9 divide 18; 9 is nearer 8
    assert BR.block_size(24, 8) == (8, True)
    assert BR.block_size(23, 8) == (8, False)  # prime: the last block clamped
    assert BR.block_size(2001, 128) == (87, True)
    assert BR.block_size(15001, 128) == (128, False)


@pytest.mark.parametrize("n_time", [1, 5, 7, 8, 9, 18, 23, 24])
@pytest.mark.parametrize("with_input", [False, True])
def test_blocks_equal_a_plain_loop(n_time, with_input):
    rng = np.random.default_rng(n_time)
    S, p = 3, 3
    y = rng.standard_normal((S, n_time, p))
    t = np.arange(n_time) * 0.1 + 1.0
    u = rng.standard_normal((n_time, 1)) if with_input else None
    est = toy_estimator(p=p)
    # chunk 8: one block, whole blocks (of 8 or of a near divisor: 9 for 18), blocks plus a
    # clamped last one (23)
    xs, diag = BR._scan(est, jnp.zeros(2), jnp.asarray(y), None if u is None else jnp.asarray(u),
                        jnp.asarray(t), True, chunk=8)
    np.testing.assert_allclose(xs, reference(y, t, u), rtol=1e-14, atol=0)
    np.testing.assert_array_equal(diag["t"], np.broadcast_to(t, (S, n_time)))
    np.testing.assert_array_equal(diag["y"], y)


def test_run_seeds_last_matches_with_the_default_chunk():
    rng = np.random.default_rng(1)
    n_time = BR.TIME_CHUNK * 2 + 3
    y = rng.standard_normal((4, n_time, 3))
    t = np.linspace(0.0, 1.0, n_time)
    got = BR.run_seeds_last(toy_estimator(), y, t, diagnostics=True)
    np.testing.assert_allclose(got.x_hat, reference(y, t, None), rtol=1e-14, atol=0)
    assert got.diagnostics["y"].shape == (4, n_time, 3)
