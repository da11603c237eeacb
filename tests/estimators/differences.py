"""Central finite differences for the tests that check a derivative against them."""

import jax.numpy as jnp
import numpy as np


def central_differences(fn, p0, eps: float = 1e-5) -> np.ndarray:
    """d fn / d p at p0 (P,) by central differences: (m, P) for fn -> (m,)."""
    p0 = jnp.asarray(p0)
    return np.stack([(fn(p0.at[i].add(eps)) - fn(p0.at[i].add(-eps))) / (2 * eps)
                     for i in range(p0.shape[0])], axis=-1)
