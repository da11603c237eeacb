"""Empirical bounds of scheduling parameters and states from simulated trajectories.

The paper "runs example simulations to determine the bounds"; this module does that for any
embedding, with an optional relative margin (each interval widened by margin * width per side).
"""

from __future__ import annotations

import jax
import numpy as np

from jaxobs._validation import JaxobsError
from jaxobs.systems.base import NLPVEmbedding


def _interval(values: np.ndarray, margin: float) -> list[tuple[float, float]]:
    lo, hi = np.min(values, axis=0), np.max(values, axis=0)
    pad = margin * (hi - lo)
    return [(float(a), float(b)) for a, b in zip(lo - pad, hi + pad, strict=True)]


def empirical_bounds(
    x, embedding: NLPVEmbedding | None = None, *, margin: float = 0.0,
    state_names=None, parameter_names=None, scheduling=None,
) -> dict[str, tuple[float, float]]:
    """Ranges over every seed and sample of x (S, N+1, n) or (N+1, n).

    Returns {parameter name: (lo, hi), ..., state name: (lo, hi)}; parameters come from
    ``embedding.scheduling`` (or a given ``scheduling`` map with ``parameter_names``), states are
    named x1..xn unless ``state_names`` is given. Non-finite samples raise (a diverged truth
    gives no bounds).
    """
    x = np.asarray(x, dtype=float)
    if x.ndim not in (2, 3):
        raise JaxobsError(f"x: expected shape (S, N+1, n) or (N+1, n), got {x.shape}")
    if margin < 0 or not np.isfinite(margin):
        raise JaxobsError(f"margin: expected a non-negative number, got {margin!r}")
    flat = x.reshape(-1, x.shape[-1])
    if not np.all(np.isfinite(flat)):
        raise JaxobsError("x: holds NaN or inf (a diverged trajectory gives no bounds)")
    n = flat.shape[1]
    if embedding is not None and n != embedding.system.n_states:
        raise JaxobsError(f"x: expected {embedding.system.n_states} states (the last axis) for "
                          f"the embedding {', '.join(embedding.theta_names) or '(no theta)'}, "
                          f"got shape {x.shape}")
    names = list(state_names or (f"x{i + 1}" for i in range(n)))
    if len(names) != n:
        raise JaxobsError(f"state_names: expected {n} names, got {len(names)}")
    out: dict[str, tuple[float, float]] = {}
    if embedding is not None:
        scheduling = embedding.scheduling
        parameter_names = embedding.theta_names
    if scheduling is not None:
        theta = np.asarray(jax.jit(jax.vmap(scheduling))(flat))
        out.update(zip(parameter_names, _interval(theta, margin), strict=True))
    out.update(zip(names, _interval(flat, margin), strict=True))
    return out
