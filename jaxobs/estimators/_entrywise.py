"""A per-seed function evaluated entry by entry on the seeds-last layout of ``_batch``.

``vmap(f, in_axes=-1, out_axes=-1)`` of a per-seed function that builds small matrices (an
NLPV model's A(theta) x + G(theta) f(x), a product with a constant matrix) batches every
intermediate array with the seeds in front, (S, 4, 4) for a 4 x 4 matrix, and XLA:CPU then
transposes and multiplies full matrices, zeros included. ``entrywise(f, *example_args)``
instead re-evaluates f's jaxpr with every per-seed array held as a numpy object array of its
shape whose elements are ``_batch`` entries: (S,) arrays or trace-time constants. Products and
sums fold constants (a structural zero costs nothing, ``_batch.mul`` / ``_batch.add``), slicing,
reshaping and stacking move entries around without emitting any operation, and every other
elementwise primitive is applied to the (S,) arrays one entry at a time.

The primitives covered are the elementwise ones, ``broadcast_in_dim``, ``reshape``, ``squeeze``,
``transpose``, ``slice``, ``concatenate``, ``stack``, ``split``, ``dot_general``, ``reduce_sum`` /
``reduce_max`` / ``reduce_min``, ``iota``, ``copy``, and nested ``jit`` / ``custom_jvp_call`` /
``custom_vjp_call`` (their primal jaxpr). Anything else (a gather from an index array, a
while loop, a linear solve) raises ``NotEntrywise`` when ``entrywise`` traces f, so that a caller
can keep its ``vmap`` path for such a model.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import reduce

import jax
import jax.numpy as jnp
import numpy as np

from jaxobs.estimators import _batch as B


class NotEntrywise(Exception):
    """The function uses a primitive that ``entrywise`` does not evaluate entry by entry."""


_ELEMENTWISE = frozenset({
    "add", "add_any", "sub", "mul", "div", "neg", "max", "min", "pow", "integer_pow", "square",
    "abs", "sign", "floor", "ceil", "round", "sin", "cos", "tan", "asin", "acos", "atan", "atan2",
    "sinh", "cosh", "tanh", "asinh", "acosh", "atanh", "exp", "exp2", "log", "log1p", "expm1",
    "logistic", "sqrt", "rsqrt", "cbrt", "erf", "erfc", "erf_inv", "rem", "nextafter",
    "is_finite", "select_n", "clamp", "convert_element_type", "eq", "ne", "lt", "le", "gt",
    "ge", "and", "or", "not", "xor",
})
_CALLS = {"pjit": "jaxpr", "jit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
          "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr",
          "custom_vjp_call_jaxpr": "fun_jaxpr"}


def entries_of(x) -> np.ndarray:
    """An (*shape, S) array (seeds last) or a sequence of (S,) entries -> an object array of
    entries (an object array passes through)."""
    if isinstance(x, np.ndarray) and x.dtype == object:
        return x
    if isinstance(x, (tuple, list)):
        out = np.empty(len(x), dtype=object)
        for i, e in enumerate(x):
            out[i] = e
        return out
    out = np.empty(x.shape[:-1], dtype=object)
    for idx in np.ndindex(out.shape):
        out[idx] = x[idx]
    return out


def array_of(entries: np.ndarray, n_seeds: int, dtype=jnp.float64):
    """An object array of entries -> an (*shape, S) array."""
    flat = [B._materialize(e, n_seeds, dtype) for e in entries.ravel()]
    if not flat:
        return jnp.zeros((*entries.shape, n_seeds), dtype)
    return jnp.stack(flat).reshape(*entries.shape, n_seeds)


def _const(a: np.ndarray) -> np.ndarray:
    out = np.empty(a.shape, dtype=object)
    for idx in np.ndindex(a.shape):
        out[idx] = a[idx].item()
    return out


def entrywise(fun: Callable, *example_args) -> Callable:
    """``fun`` (per-seed arrays -> pytree of arrays), evaluated on object arrays of entries.

    ``example_args``: per-seed arrays or ``ShapeDtypeStruct``s (shapes without the seeds). The
    returned function takes object arrays of those shapes (``entries_of``) and returns the
    pytree of ``fun``'s outputs as object arrays. Raises ``NotEntrywise`` now if ``fun`` uses
    a primitive not covered (module docstring).
    """
    closed, out_shape = jax.make_jaxpr(fun, return_shape=True)(*example_args)
    out_tree = jax.tree_util.tree_structure(out_shape)
    _check(closed.jaxpr)
    if not all(B._is_concrete(c) for c in closed.consts):
        raise NotEntrywise("fun closes over a traced value: pass it as an argument")
    consts = [_const(np.asarray(c)) for c in closed.consts]

    def run(*args):
        leaves = jax.tree_util.tree_leaves(args, is_leaf=lambda a: isinstance(a, np.ndarray))
        n_seeds = next((e.shape[0] for a in leaves for e in np.ravel(a) if not B.is_const(e)),
                       None)
        outs = _eval(closed.jaxpr, consts, leaves, n_seeds)
        return jax.tree_util.tree_unflatten(out_tree, outs)

    return run


def _inner(eqn):
    name = eqn.primitive.name
    inner = eqn.params.get(_CALLS[name])
    if inner is None:
        inner = next((eqn.params[k] for k in ("call_jaxpr", "fun_jaxpr", "jaxpr")
                      if k in eqn.params), None)
    if inner is None:
        raise NotEntrywise(f"{name}: no inner jaxpr found")
    return (inner.jaxpr, inner.consts) if hasattr(inner, "jaxpr") else (inner, ())


def _check(jaxpr) -> None:
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name in _CALLS:
            _check(_inner(eqn)[0])
        elif name not in _ELEMENTWISE and name not in _STRUCTURAL:
            raise NotEntrywise(f"primitive {name!r} is not evaluated entry by entry")


def _eval(jaxpr, consts, args, n_seeds):
    from jax.extend import core as jcore

    env = {}

    def read(v):
        if isinstance(v, jcore.Literal):
            return _const(np.asarray(v.val))
        return env[v]

    env.update(zip(jaxpr.constvars, consts, strict=True))
    env.update(zip(jaxpr.invars, [np.asarray(a, dtype=object) if isinstance(a, np.ndarray)
                                  else _const(np.asarray(a)) for a in args], strict=True))
    for eqn in jaxpr.eqns:
        vals = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if name in _CALLS:
            inner, inner_consts = _inner(eqn)
            ic = [_const(np.asarray(c)) for c in inner_consts]
            outs = _eval(inner, ic, vals, n_seeds)
        elif name in _ELEMENTWISE:
            outs = [_elementwise(eqn, vals, n_seeds)]
        else:
            outs = _STRUCTURAL[name](vals, n_seeds=n_seeds, **eqn.params)
            outs = outs if isinstance(outs, list) else [outs]
        env.update(zip(eqn.outvars, outs, strict=True))
    return [read(v) for v in jaxpr.outvars]


def _elementwise(eqn, vals, n_seeds):
    aval = eqn.outvars[0].aval
    ops = [np.broadcast_to(v, aval.shape) for v in vals]
    out = np.empty(aval.shape, dtype=object)
    for idx in np.ndindex(aval.shape):
        out[idx] = _apply(eqn, [o[idx] for o in ops], n_seeds)
    return out


def _apply(eqn, xs, n_seeds):
    name = eqn.primitive.name
    if name in ("add", "add_any"):
        return B.add(*xs)
    if name == "sub":
        return B.sub(*xs)
    if name == "mul":
        return B.mul(*xs)
    if name == "neg":
        return B.neg(*xs)
    if name == "div":
        return B.div(*xs)
    if name == "integer_pow" and eqn.params["y"] == 2:
        return B.mul(xs[0], xs[0])
    if all(B.is_const(x) for x in xs):  # fold at trace time (concrete, also inside a trace)
        with jax.ensure_compile_time_eval():
            return eqn.primitive.bind(*[jnp.asarray(x, v.aval.dtype)
                                        for x, v in zip(xs, eqn.invars, strict=True)],
                                      **eqn.params).item()
    args = [jnp.full((n_seeds,), x, v.aval.dtype) if B.is_const(x) else x
            for x, v in zip(xs, eqn.invars, strict=True)]
    return eqn.primitive.bind(*args, **eqn.params)


def _broadcast_in_dim(vals, *, shape, broadcast_dimensions, **_):
    (a,) = vals
    expanded = [1] * len(shape)
    for src, dst in enumerate(broadcast_dimensions):
        expanded[dst] = a.shape[src]
    return np.broadcast_to(a.reshape(expanded), shape).copy()


def _reshape(vals, *, new_sizes, dimensions=None, **_):
    if dimensions is not None:
        raise NotEntrywise("reshape with dimensions")
    return vals[0].reshape(new_sizes)


def _slice(vals, *, start_indices, limit_indices, strides=None, **_):
    strides = strides or (1,) * len(start_indices)
    return vals[0][tuple(slice(s, e, k) for s, e, k in
                         zip(start_indices, limit_indices, strides, strict=True))]


def _dot_general(vals, *, dimension_numbers, **_):
    a, b = vals
    (lc, rc), (lb, rb) = dimension_numbers
    lf = [d for d in range(a.ndim) if d not in lc and d not in lb]
    rf = [d for d in range(b.ndim) if d not in rc and d not in rb]
    at = np.transpose(a, (*lb, *lf, *lc))
    bt = np.transpose(b, (*rb, *rf, *rc))
    nb = len(lb)
    batch, afree, bfree = at.shape[:nb], at.shape[nb:nb + len(lf)], bt.shape[nb:nb + len(rf)]
    k = int(np.prod([a.shape[d] for d in lc])) if lc else 1
    at = at.reshape(*batch, *afree, k)
    bt = bt.reshape(*batch, *bfree, k)
    out = np.empty((*batch, *afree, *bfree), dtype=object)
    for bi in np.ndindex(*batch):
        for ai in np.ndindex(*afree):
            for ci in np.ndindex(*bfree):
                out[(*bi, *ai, *ci)] = B.dot(at[(*bi, *ai)], bt[(*bi, *ci)])
    return out


def _reduce(op):
    def run(vals, *, axes, n_seeds, **_):
        a = np.moveaxis(vals[0], list(axes), list(range(len(axes))))
        a = a.reshape(-1, *a.shape[len(axes):])
        out = np.empty(a.shape[1:], dtype=object)
        for idx in np.ndindex(out.shape):
            out[idx] = reduce(lambda x, y: op(x, y, n_seeds), [a[(i, *idx)]
                                                                for i in range(a.shape[0])])
        return out

    return run


def _folded(const_op: Callable, op: Callable) -> Callable:
    """A binary op on entries: ``const_op`` on two constants, ``op`` otherwise."""
    return lambda x, y, _n: (const_op(x, y) if B.is_const(x) and B.is_const(y) else op(x, y))


def _iota(vals, *, dtype, shape, dimension, **_):
    a = np.broadcast_to(np.arange(shape[dimension]).reshape(
        [-1 if d == dimension else 1 for d in range(len(shape))]), shape)
    return _const(a.astype(np.dtype(dtype)))


def _split(vals, *, sizes, axis, **_):
    return list(np.split(vals[0], np.cumsum(sizes)[:-1], axis=axis))


_STRUCTURAL: dict[str, Callable] = {
    "split": _split,
    "broadcast_in_dim": _broadcast_in_dim,
    "reshape": _reshape,
    "squeeze": lambda vals, *, dimensions, **_: np.squeeze(vals[0], axis=tuple(dimensions)),
    "expand_dims": lambda vals, *, dimensions, **_: np.expand_dims(vals[0], tuple(dimensions)),
    "transpose": lambda vals, *, permutation, **_: np.transpose(vals[0], permutation),
    "slice": _slice,
    "concatenate": lambda vals, *, dimension, **_: np.concatenate(vals, axis=dimension),
    "stack": lambda vals, *, axis, **_: np.stack(vals, axis=axis),
    "dot_general": _dot_general,
    "reduce_sum": _reduce(lambda x, y, _n: B.add(x, y)),
    "reduce_max": _reduce(_folded(max, jnp.maximum)),
    "reduce_min": _reduce(_folded(min, jnp.minimum)),
    "iota": _iota,
    "copy": lambda vals, **_: vals[0],
    "copy_p": lambda vals, **_: vals[0],
}


def uncovered(fun: Callable, *example_args) -> str | None:
    """Why ``entrywise`` does not cover ``fun`` at ``example_args`` (one line), or None if it
    does. Traces ``fun`` (no compilation, no evaluation): callable at build time."""
    try:
        entrywise(fun, *example_args)
    except NotEntrywise as exc:
        return str(exc)
    return None


def seeds_last(fun: Callable, *example_args) -> Callable | None:
    """``fun`` on (*shape, S) arrays entry by entry, or None where ``entrywise`` does not apply.

    The returned function takes and returns seeds-last arrays (or object arrays of entries,
    passed through); its outputs are object arrays of entries (``array_of`` to stack them).
    """
    try:
        run = entrywise(fun, *example_args)
    except NotEntrywise:
        return None

    def call(*args):
        return run(*[entries_of(a) for a in args])

    return call


def shared_entries(a, n_seeds: int) -> np.ndarray:
    """A per-step value shared by every seed (an input u (s,)) as entries of (S,) arrays."""
    a = jnp.asarray(a)
    out = np.empty(a.shape, dtype=object)
    for idx in np.ndindex(a.shape):
        out[idx] = jnp.broadcast_to(a[idx], (n_seeds,))
    return out


def value_and_jacobian_fn(fun: Callable, n: int, *example_args) -> Callable | None:
    """For fun (n,) -> (m,) per seed: ``run(x, *args)`` -> (fun(x) (m entries), its Jacobian
    (m x n matrix of entries)) at x (n entries); ``args`` are shared by every seed and shaped
    like ``example_args``. None where ``entrywise`` does not cover fun (use
    ``_batch.value_and_jacobian``). Traced once here; ``run`` only evaluates.

    The forward-mode derivative is traced entry by entry, so its structural zeros and constant
    entries (d(x + dt v)/dv = dt) are folded while tracing: nothing to probe, nothing computed
    for them.
    """
    try:
        ew = entrywise(*_with_jacobian(fun, n, example_args))
    except NotEntrywise:
        return None

    def run(x: B.Vec, *args):
        n_seeds = next(e.shape[0] for e in x if not B.is_const(e))
        fx, J = ew(entries_of(list(x)), *[shared_entries(a, n_seeds) for a in args])
        return tuple(fx), tuple(tuple(row) for row in J)

    return run


def _with_jacobian(fun: Callable, n: int, example_args) -> tuple:
    examples = [jnp.zeros(n)] + [jnp.zeros(jnp.shape(a)) for a in example_args]
    return (lambda z, *a: (fun(z, *a), jax.jacfwd(fun)(z, *a))), *examples


def jacobian_uncovered(fun: Callable, n: int, *example_args) -> str | None:
    """``uncovered`` for ``value_and_jacobian_fn(fun, n, *example_args)``: None where it
    applies, else why not (one line)."""
    return uncovered(*_with_jacobian(fun, n, example_args))
