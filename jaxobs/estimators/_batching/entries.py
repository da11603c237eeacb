"""Entries of the seeds-last layout: an (S,) array (one value per seed) or a Python float (a
constant known at trace time; 0.0 is a structural zero).

The arithmetic here folds constants while tracing, so a product with a structural zero costs
nothing and a constant 1 costs no multiply: this is what ``entrywise`` evaluates a per-seed
jaxpr with. ``barrier`` marks a stage boundary for ``fusion.staged``.
"""

from __future__ import annotations

from collections.abc import Sequence
from numbers import Number

import jax
import jax.numpy as jnp
import numpy as np


def is_const(a) -> bool:
    """True for a trace-time constant entry (a Python or numpy number)."""
    return isinstance(a, (Number, np.number))


def is_zero(a) -> bool:
    return is_const(a) and a == 0


def add(a, b):
    if is_const(a) and is_const(b):
        return float(a + b)
    if is_zero(a):
        return b
    if is_zero(b):
        return a
    return a + b


def neg(a):
    return -float(a) if is_const(a) else -a


def sub(a, b):
    return add(a, neg(b))


def mul(a, b):
    if is_const(a) and is_const(b):
        return float(a * b)
    if is_zero(a) or is_zero(b):
        return 0.0
    if is_const(a) and a == 1:
        return b
    if is_const(b) and b == 1:
        return a
    if is_const(a) and a == -1:
        return -b
    if is_const(b) and b == -1:
        return -a
    return a * b


def div(a, b):
    if is_const(a) and is_const(b):
        return float(a / b)
    if is_zero(a):
        return 0.0
    return a / b


def dot(xs: Sequence, ys: Sequence):
    """sum_k xs[k] * ys[k] with constant folding."""
    out = 0.0
    for a, b in zip(xs, ys, strict=True):
        out = add(out, mul(a, b))
    return out


def cholesky(a: tuple) -> tuple:
    """Lower Cholesky factor of a symmetric positive definite matrix (NaN where it is not)."""
    n = len(a)
    low = [[0.0] * n for _ in range(n)]
    for j in range(n):
        d = sub(a[j][j], dot(low[j][:j], low[j][:j]))
        d = float(np.sqrt(d)) if is_const(d) else jnp.sqrt(d)
        low[j][j] = d
        for i in range(j + 1, n):
            low[i][j] = div(sub(a[i][j], dot(low[i][:j], low[j][:j])), d)
    return tuple(tuple(r) for r in low)


def barrier(tree):
    """Mark a stage boundary for ``staged``: the array entries of ``tree`` are materialized once.

    ``tree`` is any nesting of tuples (``Mat``, ``Vec``) whose leaves are (S,) arrays or
    constants; constants pass through. Outside ``staged`` this is ``lax.optimization_barrier``,
    which XLA:CPU drops, so it never changes a value.
    """
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    first: dict = {}  # one barrier operand per distinct array (mirrored entries stay shared)
    for a in leaves:
        if not is_const(a):
            first.setdefault(id(a), a)
    if first:
        vals = dict(zip(first, jax.lax.optimization_barrier(list(first.values())),
                        strict=True))
        leaves = [a if is_const(a) else vals[id(a)] for a in leaves]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def materialize_entry(a, n_seeds: int, dtype):
    """An entry as an (S,) array (a constant broadcast)."""
    if is_const(a):
        return jnp.full((n_seeds,), a, dtype=dtype)
    return a

