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
``reduce_max`` / ``reduce_min``, ``iota``, ``copy``, nested ``jit`` / ``custom_jvp_call`` /
``custom_vjp_call`` (their primal jaxpr); data movement with constant indices (``gather``,
``dynamic_slice``, ``pad``, ...: the entries are picked, nothing is emitted); ``cond`` (every
branch, each output entry selected; a constant index takes its branch only), ``scan`` of at most
``MAX_UNROLL`` steps (a ``fori_loop``; unrolled), a ``while`` whose predicate is a constant at
each step (a counter; unrolled); the small linear algebra ``cholesky``, ``triangular_solve`` and
``custom_linear_solve`` (``jnp.linalg.solve``: its solve entry by entry; the pivoted ``lu`` of a
matrix that varies by seed is not); ``optimization_barrier`` (a stage boundary,
``entries.barrier``). **Any other equation runs under ``vmap`` over the seeds** (``vmapped``: its
operands stacked seeds last, the result split into entries again), so every per-seed function
is evaluated, and ``uncovered`` names the primitives that took that path (a run's notes).
A value the function closes over that is traced (a parameter under ``grad``) is shared by every
seed.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import reduce

import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._fastpath.fusion import is_concrete
from jaxobs._validation import device_array
from jaxobs.estimators._batching import entries as B


class NotEntrywise(Exception):
    """A rule does not apply to this equation: it runs under ``vmap`` (``vmapped``)."""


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
    flat = [B.materialize_entry(e, n_seeds, dtype) for e in entries.ravel()]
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
    consts = [_const(np.asarray(c)) if is_concrete(c) else c for c in closed.consts]

    def run(*args, notes: set | None = None):
        leaves = jax.tree_util.tree_leaves(args, is_leaf=lambda a: isinstance(a, np.ndarray))
        n_seeds = next((e.shape[0] for a in leaves for e in np.ravel(a) if not B.is_const(e)),
                       None)
        if n_seeds is None and not all(isinstance(c, np.ndarray) for c in consts):
            n_seeds = 1  # only constants in, a traced value closed over: one seed's worth
        # a traced value closed over (a parameter): the same for every seed
        cs = [c if isinstance(c, np.ndarray) else shared_entries(c, n_seeds) for c in consts]
        outs = _eval(closed.jaxpr, cs, leaves, n_seeds, set() if notes is None else notes)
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


def _eval(jaxpr, consts, args, n_seeds, notes: set):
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
        try:
            if name in _CALLS:
                inner, inner_consts = _inner(eqn)
                ic = [_const(np.asarray(c)) for c in inner_consts]
                outs = _eval(inner, ic, vals, n_seeds, notes)
            elif name in _ELEMENTWISE:
                outs = [_elementwise(eqn, vals, n_seeds)]
            elif name in _STRUCTURAL:
                outs = _STRUCTURAL[name](vals, n_seeds=n_seeds, **eqn.params)
                outs = outs if isinstance(outs, list) else [outs]
            elif name in _CONTROL:
                outs = _CONTROL[name](eqn, vals, n_seeds, notes)
            elif name in _MOVES and _moves_constants(eqn, vals):
                outs = _move(eqn, vals)
            else:
                raise NotEntrywise(name)
        except NotEntrywise:  # a primitive (or a form of one) without a rule here
            outs = vmapped(eqn, vals, n_seeds, notes)
        env.update(zip(eqn.outvars, outs, strict=True))
    return [read(v) for v in jaxpr.outvars]


def _all_const(a: np.ndarray) -> bool:
    return all(B.is_const(e) for e in np.ravel(a))


def _bind(eqn, vals: list):
    bind = eqn.primitive.get_bind_params(eqn.params)
    subfuns, params = ([], bind) if isinstance(bind, dict) else bind
    outs = eqn.primitive.bind(*subfuns, *vals, **params)
    return list(outs) if eqn.primitive.multiple_results else [outs]


def vmapped(eqn, vals, n_seeds, notes: set) -> list:
    """One equation not covered entry by entry: its operands stacked seeds last and the
    primitive applied under ``vmap`` over the seeds (``notes`` records its name); on constants
    only, folded at trace time."""
    dtypes = [v.aval.dtype for v in eqn.invars]
    if n_seeds is None or all(_all_const(v) for v in vals):
        with jax.ensure_compile_time_eval():
            outs = _bind(eqn, [jnp.asarray(_const_array(v), d) for v, d in zip(vals, dtypes,
                                                                                strict=True)])
        return [_const(np.asarray(o)) for o in outs]
    notes.add(f"primitive {eqn.primitive.name!r}")
    args, axes = [], []
    for v, d in zip(vals, dtypes, strict=True):
        if _all_const(v):
            args.append(jnp.asarray(_const_array(v), d))
            axes.append(None)
        else:
            args.append(array_of(np.asarray(v, dtype=object), n_seeds, d))
            axes.append(-1)
    outs = jax.vmap(lambda *a: _bind(eqn, list(a)), in_axes=axes, out_axes=-1)(*args)
    return [entries_of(o) for o in outs]


def _const_array(a: np.ndarray) -> np.ndarray:
    return np.asarray(np.asarray(a, dtype=object).tolist())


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
    if name == "select_n" and B.is_const(xs[0]):  # a known predicate picks its case
        return xs[1 + int(xs[0])]
    if name == "select_n" and all(x is xs[1] for x in xs[2:]):
        return xs[1]
    if all(B.is_const(x) for x in xs):  # fold at trace time (concrete, also inside a trace)
        with jax.ensure_compile_time_eval():
            return eqn.primitive.bind(*[device_array(x, v.aval.dtype)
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


# --------------------------------------------------------------------------------------------
# data movement with constant indices: the primitive applied to the operands' entry numbers


_MOVES = {"gather": (0,), "dynamic_slice": (0,), "dynamic_update_slice": (0, 1), "pad": (0, 1),
          "rev": (0,), "sort": ()}


def _moves_constants(eqn, vals) -> bool:
    """True when every operand that is not moved data (indices, offsets) is a constant."""
    data = _MOVES[eqn.primitive.name]
    return eqn.primitive.name != "sort" and all(
        _all_const(v) for k, v in enumerate(vals) if k not in data)


def _move(eqn, vals) -> list:
    """Where each output entry comes from is found by applying the primitive, at trace time, to
    the numbers of the data operands' entries (the indices are constants); the entries are then
    picked, so a gather, a pad or a dynamic slice emits no operation."""
    data = _MOVES[eqn.primitive.name]
    pool, args, offset = [], [], 0
    for k, v in enumerate(vals):
        if k in data:
            args.append(np.arange(offset, offset + v.size).reshape(v.shape))
            pool.extend(np.ravel(v))
            offset += v.size
        else:
            args.append(_const_array(v).astype(eqn.invars[k].aval.dtype))
    params = dict(eqn.params)
    fill = None
    if eqn.primitive.name == "gather" and "FILL" in str(params.get("mode", "")).upper():
        fill = np.nan if params.get("fill_value") is None else params["fill_value"]
        params["fill_value"] = -1
    with jax.ensure_compile_time_eval():
        outs = eqn.primitive.bind(*[jnp.asarray(a) for a in args], **params)
    outs = list(outs) if eqn.primitive.multiple_results else [outs]
    result = []
    for o in outs:
        o = np.asarray(o)
        out = np.empty(o.shape, dtype=object)
        for idx in np.ndindex(o.shape):
            out[idx] = pool[o[idx]] if o[idx] >= 0 else float(fill)
        result.append(out)
    return result


# --------------------------------------------------------------------------------------------
# control flow and small linear algebra


MAX_UNROLL = 64  # scan lengths and while trip counts evaluated entry by entry, unrolled


def _cond(eqn, vals, n_seeds, notes):
    """Every branch entry by entry, and each output entry selected by the index (a constant
    index takes its branch only), as ``vmap`` of ``cond`` does with a per-seed predicate."""
    index, ops = vals[0], vals[1:]
    branches = eqn.params["branches"]
    idx = index[()] if index.ndim == 0 else None
    if B.is_const(idx):
        br = branches[int(np.clip(idx, 0, len(branches) - 1))]
        return _eval(br.jaxpr, [_const(np.asarray(c)) for c in br.consts], ops, n_seeds, notes)
    outs = [_eval(br.jaxpr, [_const(np.asarray(c)) for c in br.consts], ops, n_seeds, notes)
            for br in branches]
    idx = jnp.clip(idx, 0, len(branches) - 1)
    result = []
    for k, var in enumerate(eqn.outvars):
        out = np.empty(var.aval.shape, dtype=object)
        for pos in np.ndindex(out.shape):
            cases = [o[k][pos] for o in outs]
            if all(c is cases[0] or (B.is_const(c) and B.is_const(cases[0]) and c == cases[0])
                   for c in cases):
                out[pos] = cases[0]
            else:
                out[pos] = jax.lax.select_n(idx, *[jnp.broadcast_to(jnp.asarray(
                    c, var.aval.dtype), (n_seeds,)) for c in cases])
        result.append(out)
    return result


def _scan(eqn, vals, n_seeds, notes):
    """A scan of at most ``MAX_UNROLL`` steps, unrolled (a ``fori_loop`` with fixed bounds)."""
    p = eqn.params
    if p["length"] > MAX_UNROLL:
        return vmapped(eqn, vals, n_seeds, notes)
    body = p["jaxpr"]
    consts_b = [_const(np.asarray(c)) for c in body.consts]
    nc, nk = p["num_consts"], p["num_carry"]
    consts, carry, xs = vals[:nc], vals[nc:nc + nk], vals[nc + nk:]
    ys = []
    steps = range(p["length"])
    for i in (reversed(steps) if p["reverse"] else steps):
        out = _eval(body.jaxpr, consts_b, [*consts, *carry, *[x[i] for x in xs]], n_seeds,
                    notes)
        carry, y = out[:nk], out[nk:]
        ys.append(y)
    if p["reverse"]:
        ys = ys[::-1]
    stacked = [np.stack([y[k] for y in ys]) if ys else
               np.empty((0, *var.aval.shape[1:]), dtype=object)
               for k, var in enumerate(eqn.outvars[nk:])]
    return [*carry, *stacked]


def _while(eqn, vals, n_seeds, notes):
    """A while loop whose predicate is a constant at every step (a counter) is unrolled, up to
    ``MAX_UNROLL`` steps; any other runs under ``vmap`` over the seeds."""
    p = eqn.params
    cj, bj = p["cond_jaxpr"], p["body_jaxpr"]
    cn, bn = p["cond_nconsts"], p["body_nconsts"]
    cc, bc, carry = vals[:cn], vals[cn:cn + bn], vals[cn + bn:]
    cconsts = [_const(np.asarray(c)) for c in cj.consts]
    bconsts = [_const(np.asarray(c)) for c in bj.consts]
    for _ in range(MAX_UNROLL + 1):
        pred = _eval(cj.jaxpr, cconsts, [*cc, *carry], n_seeds, set())[0][()]
        if not B.is_const(pred):
            break
        if not pred:
            return carry
        carry = _eval(bj.jaxpr, bconsts, [*bc, *carry], n_seeds, notes)
    return vmapped(eqn, vals, n_seeds, notes)


def _linear_solve(eqn, vals, n_seeds, notes):
    """``custom_linear_solve`` (``jnp.linalg.solve``): its ``solve`` jaxpr entry by entry."""
    lengths, jaxprs = eqn.params["const_lengths"], eqn.params["jaxprs"]
    start = lengths.matvec + lengths.vecmat
    consts = vals[start:start + lengths.solve]
    b = vals[sum(lengths):]
    solve = jaxprs.solve
    return _eval(solve.jaxpr, [_const(np.asarray(c)) for c in solve.consts], [*consts, *b],
                 n_seeds, notes)


_CONTROL: dict[str, Callable] = {"cond": _cond, "scan": _scan, "while": _while,
                                 "custom_linear_solve": _linear_solve}


def _cholesky(vals, **_):
    a = vals[0]
    low = B.cholesky(tuple(tuple(row) for row in a))
    out = np.empty(a.shape, dtype=object)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            out[i, j] = low[i][j]
    return out


def _triangular_solve(vals, *, left_side, lower, transpose_a, conjugate_a, unit_diagonal,
                      **_):
    """op(a) x = b (left side) or x op(a) = b, a triangular, by substitution with one
    reciprocal per diagonal entry."""
    a, b = vals
    if a.ndim != 2 or b.ndim != 2:
        raise NotEntrywise("triangular_solve with batch dimensions")
    m = a.T if transpose_a else a
    low = lower != transpose_a
    if not left_side:  # x m = b  <=>  m^T x^T = b^T
        return _triangular_solve([m.T, b.T], left_side=True, lower=not low, transpose_a=False,
                                 conjugate_a=False, unit_diagonal=unit_diagonal).T
    n = m.shape[0]
    inv = [1.0 if unit_diagonal else B.div(1.0, m[i, i]) for i in range(n)]
    order = list(range(n)) if low else list(reversed(range(n)))
    x = np.empty(b.shape, dtype=object)
    for col in range(b.shape[1]):
        done: list = []
        for i in order:
            acc = b[i, col]
            for k in done:
                acc = B.sub(acc, B.mul(m[i, k], x[k, col]))
            x[i, col] = B.mul(acc, inv[i])
            done.append(i)
    return x


def _barrier(vals, **_):
    """``optimization_barrier`` in a per-seed function: ``entries.barrier`` of its entries (a
    stage boundary for ``fusion.staged``)."""
    marked = B.barrier([tuple(np.ravel(v)) for v in vals])
    out = []
    for entries, v in zip(marked, vals, strict=True):
        o = np.empty(v.size, dtype=object)
        for k, e in enumerate(entries):
            o[k] = e
        out.append(o.reshape(v.shape))
    return out


_STRUCTURAL.update({"cholesky": _cholesky, "triangular_solve": _triangular_solve,
                    "optimization_barrier": _barrier, "stop_gradient": lambda vals, **_: vals[0]})


def uncovered(fun: Callable, *example_args) -> str | None:
    """What of ``fun`` runs under ``vmap`` over the seeds instead of entry by entry (one line:
    the primitives), or None: all of it is evaluated entry by entry. Traces only (no
    compilation): callable when a filter is built."""
    run = entrywise(fun, *example_args)
    notes: set = set()
    shapes = jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct((*jnp.shape(a), 2), jnp.asarray(a).dtype
                                       if not hasattr(a, "dtype") else a.dtype), example_args)
    jax.eval_shape(lambda a: (run(*jax.tree_util.tree_map(entries_of, a), notes=notes), 0.0)[1],
                   shapes)
    return (", ".join(sorted(notes)) + " under vmap over the seeds") if notes else None


def seeds_last(fun: Callable, *example_args) -> Callable:
    """``fun`` on (*shape, S) arrays entry by entry (``entrywise``).

    The returned function takes and returns seeds-last arrays (or object arrays of entries,
    passed through); its outputs are object arrays of entries (``array_of`` to stack them).
    """
    run = entrywise(fun, *example_args)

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


def value_and_jacobian_fn(fun: Callable, n: int, *example_args) -> Callable:
    """For fun (n,) -> (m,) per seed: ``run(x, *args)`` -> (fun(x) (m entries), its Jacobian
    (m x n matrix of entries)) at x (n entries); ``args`` are shared by every seed and shaped
    like ``example_args``. Traced once here; ``run`` only evaluates.

    The forward-mode derivative is traced entry by entry, so its structural zeros and constant
    entries (d(x + dt v)/dv = dt) are folded while tracing: nothing to probe, nothing computed
    for them.
    """
    ew = entrywise(*_with_jacobian(fun, n, example_args))

    def run(x: tuple, *args):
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
