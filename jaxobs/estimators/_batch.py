"""Seeds-last building blocks: small matrices whose entries are (S,) arrays or trace-time constants.

On XLA CPU a batch of tiny matrix products runs far faster as elementwise work on arrays with the
seed batch as the last, contiguous axis than as batched ``dot_general`` (PEER-FIGURES.md). The
helpers here write such products *unrolled*: a small matrix is a tuple of rows, each entry either

- an ``(S,)`` array (one value per seed), or
- a Python float: a constant known at trace time (``0.0`` is a structural zero).

Products fold constants while tracing, so a structural zero costs nothing and a constant 1 costs no
multiply: multiplying by ``C = [I 0]`` or adding a diagonal ``R`` only touches the entries that
matter. A symmetric matrix is carried packed (upper triangle, ``(n(n+1)/2, S)``, or
``sym_pack_rows`` chunks for a scan carry) and unpacked into rows that share their mirrored
entries, so only the upper triangle is ever computed.

Conversions: ``from_array`` / ``to_array`` for ``(r, c, S)`` arrays, ``vec`` / ``vec_to_array``
for ``(n, S)``, ``sym_unpack`` / ``sym_pack`` for packed symmetric matrices, ``const`` for numpy
matrices. Jacobians come from ``jax.jacfwd`` vmapped with batch-last axes
(``value_and_jacobian``), the fallback for a model that ``_entrywise`` does not cover (which
folds a Jacobian's zero and constant entries while tracing). ``rk_step`` runs a diffrax
explicit Runge-Kutta tableau (``tableau_of``) on any pytree of such entries.

**Fusion on XLA:CPU** (what the compiled HLO of an EKF step showed, ``jit(f).lower(x).compile()
.as_text()``). XLA fuses every producer into each of its consumers, recomputing it per consumer
and per element of a broadcast: ``jacfwd`` broadcasts the primal values over the tangent
directions, so the arm's six sin/cos became about a hundred evaluations per seed-step, and
each of the 10 entries of an updated covariance recomputed the whole gain. It also removes
``lax.optimization_barrier`` before fusing. ``staged(f, *example_args)`` re-evaluates ``f``'s
jaxpr with a fusion plan: expensive elementwise ops (transcendentals, divisions) are computed
level by level, those of one kind stacked into one op, each level inside a ``materialize``
(a ``lax.cond`` with identical branches, which XLA keeps), and ``barrier(tree)`` marks further
stage boundaries (under ``staged`` its entries are materialized once; elsewhere it is a no-op).
A concatenate of more than 8 operands is no longer fused into one loop (``stack_rows`` chunks).
Float64 sin and cos are computed by ``_trig.cis`` (vectorized arithmetic instead of scalar libm
calls; a sin and a cos of one argument share one pass), and each stage is written so that XLA
keeps it on one thread (``_unpartitioned``). A stage's results stay stacked and later stages
read their rows inside their own ``materialize`` (``_Row``): no copies between the stages, which
XLA:CPU's executor would run as separate tasks on its threads.
Typical use: write the step with these helpers and ``barrier`` at the points where a small
result feeds many consumers (a gain K, an updated P, a Jacobian), then run
``staged(step, *shapes)`` inside the scan (``_batch_run.staged_step``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from numbers import Number
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxobs.estimators._trig import cis

Entry = object  # float (trace-time constant) or an (S,) array
Mat = tuple  # tuple of rows, each a tuple of entries
Vec = tuple  # tuple of entries
MAX_STACK = 8  # XLA:CPU fuses a concatenate of at most 8 operands into one loop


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


def dot(xs: Sequence, ys: Sequence):
    """sum_k xs[k] * ys[k] with constant folding."""
    out = 0.0
    for a, b in zip(xs, ys, strict=True):
        out = add(out, mul(a, b))
    return out


def sum_entries(xs: Sequence):
    out = 0.0
    for a in xs:
        out = add(out, a)
    return out


# ---------------------------------------------------------------------------------------------
# construction and conversion


def const(m) -> Mat:
    """A numpy matrix (r, c) as a matrix of trace-time constants."""
    m = np.asarray(m, dtype=float)
    return tuple(tuple(float(v) for v in row) for row in m)


def const_vec(v) -> Vec:
    return tuple(float(a) for a in np.asarray(v, dtype=float))


def eye(n: int) -> Mat:
    return const(np.eye(n))


def zeros(r: int, c: int) -> Mat:
    return const(np.zeros((r, c)))


def from_array(x) -> Mat:
    """(r, c, S) array -> matrix of (S,) entries."""
    return tuple(tuple(x[i, j] for j in range(x.shape[1])) for i in range(x.shape[0]))


def vec(x) -> Vec:
    """(n, S) array -> vector of (S,) entries."""
    return tuple(x[i] for i in range(x.shape[0]))


def _materialize(a, n_seeds: int, dtype):
    if is_const(a):
        return jnp.full((n_seeds,), a, dtype=dtype)
    return a


def _batch_size(entries) -> tuple[int, object]:
    for a in entries:
        if not is_const(a):
            return a.shape[0], a.dtype
    raise ValueError("every entry is a constant: pass n_seeds")


def vec_to_array(v: Vec, n_seeds: int | None = None, dtype=jnp.float64):
    """Vector of entries -> (n, S) array."""
    if n_seeds is None:
        n_seeds, dtype = _batch_size(v)
    return jnp.stack([_materialize(a, n_seeds, dtype) for a in v])


def to_array(m: Mat, n_seeds: int | None = None, dtype=jnp.float64):
    """Matrix of entries -> (r, c, S) array."""
    if n_seeds is None:
        n_seeds, dtype = _batch_size([a for row in m for a in row])
    return jnp.stack([vec_to_array(row, n_seeds, dtype) for row in m])


def shape(m: Mat) -> tuple[int, int]:
    return len(m), len(m[0]) if m else 0


# ---------------------------------------------------------------------------------------------
# symmetric matrices, packed as the upper triangle (row by row)


def sym_index(n: int) -> list[tuple[int, int]]:
    """(i, j) with i <= j in packing order: (0,0), (0,1), ..., (0,n-1), (1,1), ..."""
    return [(i, j) for i in range(n) for j in range(i, n)]


def sym_size(n: int) -> int:
    return n * (n + 1) // 2


def sym_dim(k: int) -> int:
    """n from the packed length k = n(n+1)/2."""
    n = int(round((np.sqrt(8 * k + 1) - 1) / 2))
    if sym_size(n) != k:
        raise ValueError(f"packed length {k} is not n(n+1)/2")
    return n


def sym_unpack(packed) -> Mat:
    """(n(n+1)/2, S) -> symmetric matrix whose mirrored entries are the same arrays."""
    n = sym_dim(packed.shape[0])
    rows = [[None] * n for _ in range(n)]
    for k, (i, j) in enumerate(sym_index(n)):
        rows[i][j] = rows[j][i] = packed[k]
    return tuple(tuple(r) for r in rows)


def sym_from_upper(entries: Sequence) -> Mat:
    """Symmetric matrix from its upper-triangle entries in ``sym_index`` order (shared mirrors)."""
    n = sym_dim(len(entries))
    rows = [[None] * n for _ in range(n)]
    for (i, j), e in zip(sym_index(n), entries, strict=True):
        rows[i][j] = rows[j][i] = e
    return tuple(tuple(r) for r in rows)


def sym_upper(m: Mat) -> tuple:
    """The upper-triangle entries of a symmetric matrix in ``sym_index`` order."""
    return tuple(m[i][j] for i, j in sym_index(len(m)))


def sym_pack(m: Mat, n_seeds: int | None = None, dtype=jnp.float64):
    """Symmetric matrix -> (n(n+1)/2, S), reading the upper triangle only."""
    n = len(m)
    return vec_to_array(tuple(m[i][j] for i, j in sym_index(n)), n_seeds, dtype)


def sym_pack_numpy(m) -> np.ndarray:
    """(..., n, n) numpy -> (..., n(n+1)/2) upper triangle in packing order."""
    m = np.asarray(m)
    n = m.shape[-1]
    return np.stack([m[..., i, j] for i, j in sym_index(n)], axis=-1)


def sym_unpack_array(packed):
    """(n(n+1)/2, ...) array -> (n, n, ...) full symmetric array."""
    n = sym_dim(packed.shape[0])
    idx = np.zeros((n, n), dtype=int)
    for k, (i, j) in enumerate(sym_index(n)):
        idx[i, j] = idx[j, i] = k
    return packed[idx]


def sym_pack_rows(m: Mat, n_seeds: int | None = None, dtype=jnp.float64) -> tuple:
    """Symmetric matrix -> upper triangle as ``stack_rows`` chunks (tuple of (<=8, S) arrays).

    The carry form for a scan: one kernel per chunk instead of one per entry on XLA:CPU.
    """
    n = len(m)
    v = vec_to_array(tuple(m[i][j] for i, j in sym_index(n)), n_seeds, dtype)
    return tuple(v[i:i + MAX_STACK] for i in range(0, v.shape[0], MAX_STACK))


def sym_unpack_rows(chunks: Sequence) -> Mat:
    """Inverse of ``sym_pack_rows``."""
    return sym_unpack(jnp.concatenate(list(chunks)) if len(chunks) > 1 else chunks[0])


def sym_pack_rows_numpy(m, n_seeds: int) -> tuple:
    """A numpy (n, n) symmetric matrix as ``sym_pack_rows`` chunks, the same for every seed."""
    v = sym_pack_numpy(m)[:, None] * np.ones((1, n_seeds))
    return tuple(jnp.asarray(v[i:i + MAX_STACK]) for i in range(0, v.shape[0], MAX_STACK))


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


# ---------------------------------------------------------------------------------------------
# algebra


def transpose(a: Mat) -> Mat:
    return tuple(zip(*a, strict=True)) if a else ()


def matvec(a: Mat, v: Vec) -> Vec:
    return tuple(dot(row, v) for row in a)


def matmul(a: Mat, b: Mat) -> Mat:
    bt = transpose(b)
    return tuple(tuple(dot(row, col) for col in bt) for row in a)


def matmul_t(a: Mat, b: Mat) -> Mat:
    """a b^T."""
    return tuple(tuple(dot(ra, rb) for rb in b) for ra in a)


def matmul_t_sym(a: Mat, b: Mat) -> Mat:
    """a b^T for a product known to be symmetric: computes the upper triangle and mirrors it."""
    n = len(a)
    rows = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):
            rows[i][j] = rows[j][i] = dot(a[i], b[j])
    return tuple(tuple(r) for r in rows)


def sandwich(a: Mat, p: Mat) -> Mat:
    """a p a^T (symmetric for symmetric p): the upper triangle only."""
    return matmul_t_sym(matmul(a, p), a)


def madd(a: Mat, b: Mat) -> Mat:
    return tuple(tuple(add(x, y) for x, y in zip(ra, rb, strict=True))
                 for ra, rb in zip(a, b, strict=True))


def msub(a: Mat, b: Mat) -> Mat:
    return tuple(tuple(sub(x, y) for x, y in zip(ra, rb, strict=True))
                 for ra, rb in zip(a, b, strict=True))


def mscale(s, a: Mat) -> Mat:
    return tuple(tuple(mul(s, x) for x in row) for row in a)


def vadd(a: Vec, b: Vec) -> Vec:
    return tuple(add(x, y) for x, y in zip(a, b, strict=True))


def vsub(a: Vec, b: Vec) -> Vec:
    return tuple(sub(x, y) for x, y in zip(a, b, strict=True))


def vscale(s, a: Vec) -> Vec:
    return tuple(mul(s, x) for x in a)


def symmetrize(a: Mat) -> Mat:
    """(a + a^T) / 2 as a matrix with shared mirrored entries."""
    n = len(a)
    rows = [[None] * n for _ in range(n)]
    for i in range(n):
        rows[i][i] = a[i][i]
        for j in range(i + 1, n):
            rows[i][j] = rows[j][i] = mul(0.5, add(a[i][j], a[j][i]))
    return tuple(tuple(r) for r in rows)


def inverse(a: Mat) -> Mat:
    """Inverse of a small square matrix: closed form (adjugate / determinant) for n <= 3.

    For n > 3 use ``solve_spd`` (symmetric positive definite) or convert with ``to_array`` and
    ``jnp.linalg``; unpivoted elimination is not offered because it is unsafe for general input.
    """
    n = len(a)
    if n == 1:
        return ((div(1.0, a[0][0]),),)
    if n == 2:
        det = sub(mul(a[0][0], a[1][1]), mul(a[0][1], a[1][0]))
        inv_det = div(1.0, det)
        return (
            (mul(a[1][1], inv_det), mul(neg(a[0][1]), inv_det)),
            (mul(neg(a[1][0]), inv_det), mul(a[0][0], inv_det)),
        )
    if n == 3:
        def cof(i, j):
            r = [k for k in range(3) if k != i]
            c = [k for k in range(3) if k != j]
            m = sub(mul(a[r[0]][c[0]], a[r[1]][c[1]]), mul(a[r[0]][c[1]], a[r[1]][c[0]]))
            return m if (i + j) % 2 == 0 else neg(m)

        cofs = [[cof(i, j) for j in range(3)] for i in range(3)]
        det = dot(a[0], cofs[0])
        inv_det = div(1.0, det)
        return tuple(tuple(mul(cofs[j][i], inv_det) for j in range(3)) for i in range(3))
    raise NotImplementedError("inverse: closed form only for n <= 3; use solve_spd")


def div(a, b):
    if is_const(a) and is_const(b):
        return float(a / b)
    if is_zero(a):
        return 0.0
    return a / b


def cholesky(a: Mat) -> Mat:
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


def solve_spd(a: Mat, b: Mat) -> Mat:
    """a^-1 b for symmetric positive definite a (Cholesky, forward and back substitution)."""
    low = cholesky(a)
    n = len(a)
    cols = []
    for col in transpose(b):
        z = [0.0] * n
        for i in range(n):
            z[i] = div(sub(col[i], dot(low[i][:i], z[:i])), low[i][i])
        w = [0.0] * n
        for i in reversed(range(n)):
            w[i] = div(sub(z[i], dot([low[k][i] for k in range(i + 1, n)], w[i + 1:])), low[i][i])
        cols.append(tuple(w))
    return transpose(tuple(cols))


# ---------------------------------------------------------------------------------------------
# explicit Runge-Kutta steps on pytrees (the tableaux of diffrax's solvers)


class Tableau(NamedTuple):
    """An explicit Runge-Kutta tableau: stage i+1 at c[i] from a[i] (weights of stages 0..i);
    the step's result weights every stage by b."""

    c: tuple[float, ...]
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    name: str = "rk"


def tableau_of(solver) -> Tableau:
    """The tableau of a diffrax explicit Runge-Kutta solver (``diffrax.Euler`` included)."""
    import diffrax

    if isinstance(solver, diffrax.Euler):
        return Tableau((), (), (1.0,), "euler")
    tab = getattr(solver, "tableau", None)
    if tab is None or not hasattr(tab, "a_lower"):
        raise ValueError(f"solver: expected an explicit Runge-Kutta solver, got {solver!r}")
    return Tableau(
        tuple(float(v) for v in np.asarray(tab.c)),
        tuple(tuple(float(v) for v in np.asarray(row)) for row in tab.a_lower),
        tuple(float(v) for v in np.asarray(tab.b_sol)),
        type(solver).__name__.lower(),
    )


def _needed_stages(tab: Tableau) -> list[bool]:
    n = len(tab.b)
    need = [b != 0 for b in tab.b]
    for i in reversed(range(1, n)):  # stage i uses a[i-1][j] for j < i
        if need[i]:
            for j, aij in enumerate(tab.a[i - 1]):
                need[j] = need[j] or aij != 0
    return need


def rk_step(vf: Callable, y, dt: float, tab: Tableau, *, stage_barrier: bool = True):
    """One explicit Runge-Kutta step of the autonomous y' = vf(y) (y any pytree of arrays).

    Stages that the result does not use (the first-same-as-last stage of Tsit5, Dopri5) are
    skipped. The same arithmetic as the diffrax solver up to the order of the additions.
    ``stage_barrier`` marks each stage derivative with ``barrier`` (under ``staged`` each is then
    computed once instead of inside every later stage that uses it).
    """
    need = _needed_stages(tab)
    mark = barrier if stage_barrier else (lambda k: k)
    ks = [mark(vf(y))]
    for i in range(1, len(tab.b)):
        if not need[i]:
            ks.append(None)
            continue
        yi = _combine(y, dt, tab.a[i - 1], ks)
        ks.append(mark(vf(yi)))
    return _combine(y, dt, tab.b, ks)


def _combine(y, dt, weights, ks):
    terms = [(w, k) for w, k in zip(weights, ks, strict=False) if w != 0]
    if not terms:
        return y

    def comb(y0, *kk):
        acc = terms[0][0] * kk[0]
        for (w, _), k in zip(terms[1:], kk[1:], strict=True):
            acc = acc + w * k
        return y0 + dt * acc

    return jax.tree_util.tree_map(comb, y, *[k for _, k in terms])


# ---------------------------------------------------------------------------------------------
# Jacobians by autodiff, batch last


def value_and_jacobian(fun: Callable, x, *args):
    """f(x) (m, S) and its Jacobian df/dx (m, n, S) for x (n, S), by ``vmap(jacfwd)``.

    ``args`` are shared by every seed (not batched). One evaluation of ``fun`` serves both.
    """
    jac = jax.jacfwd(lambda z, *a: (fun(z, *a),) * 2, has_aux=True)
    J, fx = jax.vmap(jac, in_axes=(1,) + (None,) * len(args), out_axes=(2, 1))(x, *args)
    return fx, J


def _is_concrete(x) -> bool:
    return isinstance(x, (np.ndarray, np.number, Number)) or (
        isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer))


def _dot_as_sums(lhs, rhs, dimension_numbers, preferred_element_type=None, **_):
    """``lax.dot_general`` as broadcast products and unrolled sums (no dot op)."""
    (lc, rc), (lb, rb) = dimension_numbers
    lf = [d for d in range(lhs.ndim) if d not in lc and d not in lb]
    rf = [d for d in range(rhs.ndim) if d not in rc and d not in rb]
    a = jnp.transpose(lhs, (*lb, *lf, *lc))
    b = jnp.transpose(rhs, (*rb, *rf, *rc))
    nb, nlf, nrf = len(lb), len(lf), len(rf)
    k = int(np.prod([lhs.shape[d] for d in lc])) if lc else 1
    a = a.reshape(a.shape[: nb + nlf] + (k,))
    b = b.reshape(b.shape[: nb + nrf] + (k,))
    a = a.reshape(a.shape[: nb + nlf] + (1,) * nrf + (k,))
    b = b.reshape(b.shape[:nb] + (1,) * nlf + b.shape[nb:])
    if k <= 16:
        out = a[..., 0] * b[..., 0]
        for i in range(1, k):
            out = out + a[..., i] * b[..., i]
    else:
        out = jnp.sum(a * b, axis=-1)
    if preferred_element_type is not None:
        out = out.astype(preferred_element_type)
    return out


_EXPENSIVE = frozenset({
    "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh", "asinh",
    "acosh", "atanh", "exp", "exp2", "log", "log1p", "expm1", "logistic", "sqrt", "rsqrt",
    "cbrt", "pow", "div", "rem", "erf", "erfc", "erf_inv", "lgamma", "digamma",
})
_INLINE = frozenset({"pjit", "jit", "closed_call", "core_call"})


class _Eqn:
    """One equation of a flattened jaxpr: inputs and outputs as hashable keys or literals."""

    __slots__ = ("eqn", "ins", "outs")

    def __init__(self, eqn, ins, outs):
        self.eqn, self.ins, self.outs = eqn, ins, outs


def _signature(eqn, ins):
    """A hashable identity of an equation for common-subexpression elimination (or None)."""
    from jax.extend import core as jcore

    params = []
    for name, val in sorted(eqn.params.items()):
        if isinstance(val, (jcore.Jaxpr, jcore.ClosedJaxpr)) or callable(val):
            return None
        params.append((name, repr(val)))
    keys = tuple((repr(k.val), str(k.aval)) if isinstance(k, jcore.Literal) else k for k in ins)
    return eqn.primitive.name, tuple(params), keys


def _flatten(jaxpr, consts, scope=(), env=None, seen=None):
    """Inline nested jit calls and merge repeated equations (CSE).

    Variables become keys ``(scope, var)`` so that repeated inlinings stay apart. Returns
    (equations, const bindings, keys of the outputs).
    """
    from jax.extend import core as jcore

    env = dict(env or {})
    seen = {} if seen is None else seen
    counter = [0]

    def key(v):
        if isinstance(v, jcore.Literal):
            return v
        return env.get(v, (scope, v))

    eqns: list[_Eqn] = []
    binds = [((scope, v), c) for v, c in zip(jaxpr.constvars, consts, strict=True)]
    for eqn in jaxpr.eqns:
        ins = [key(v) for v in eqn.invars]
        if eqn.primitive.name in _INLINE:
            inner = eqn.params.get("jaxpr", eqn.params.get("call_jaxpr"))
            inner_jaxpr = inner.jaxpr if hasattr(inner, "jaxpr") else inner
            inner_consts = inner.consts if hasattr(inner, "consts") else ()
            counter[0] += 1
            sub_env = dict(zip(inner_jaxpr.invars, ins, strict=True))
            sub_eqns, sub_binds, sub_outs = _flatten(
                inner_jaxpr, inner_consts, (*scope, counter[0]), sub_env, seen)
            eqns.extend(sub_eqns)
            binds.extend(sub_binds)
            env.update(zip(eqn.outvars, sub_outs, strict=True))
            continue
        sig = _signature(eqn, ins) if not eqn.effects else None
        if sig is not None and sig in seen:
            env.update(zip(eqn.outvars, seen[sig], strict=True))
            continue
        outs = [(scope, v) for v in eqn.outvars]
        if sig is not None:
            seen[sig] = outs
        eqns.append(_Eqn(eqn, ins, outs))
    return eqns, binds, [key(v) for v in jaxpr.outvars]


def _bind(eqn, invals, dots_as_sums: bool):
    if dots_as_sums and eqn.primitive.name == "dot_general":
        return [_dot_as_sums(*invals, **eqn.params)]
    bind = eqn.primitive.get_bind_params(eqn.params)
    subfuns, params = ([], bind) if isinstance(bind, dict) else bind  # jax < 0.7: a pair
    outs = eqn.primitive.bind(*subfuns, *invals, **params)
    return list(outs) if eqn.primitive.multiple_results else [outs]


class _Plan:
    """A flattened jaxpr with the level of every expensive equation (see ``staged``)."""

    def __init__(self, closed, stage: bool):
        from jax.extend import core as jcore

        self.Literal = jcore.Literal
        self.eqns, self.const_binds, self.outvars = _flatten(closed.jaxpr, closed.consts)
        self.invars = [((), v) for v in closed.jaxpr.invars]
        self.producer = {k: i for i, e in enumerate(self.eqns) for k in e.outs}
        level: dict = {}
        self.levels: dict[int, list[int]] = {}
        for i, e in enumerate(self.eqns):
            lv = max((level.get(k, 0) for k in e.ins if not isinstance(k, jcore.Literal)),
                     default=0)
            prim = e.eqn.primitive
            if stage and (prim.name == "optimization_barrier"
                          or (prim.name in _EXPENSIVE and not prim.multiple_results)):
                lv += 1
                self.levels.setdefault(lv, []).append(i)
            for k in e.outs:
                level[k] = lv


class _Row(NamedTuple):
    """A value kept as a row of a stacked stage result: ``stacks[stack][row]``, or its real or
    imaginary part (``part``) for a ``cis`` result. Read only where it is used (``_evaluate``)."""

    stack: int
    row: int
    part: str | None = None


def _read_row(ref: _Row, stacks: Sequence):
    a = stacks[ref.stack][ref.row]
    return jnp.real(a) if ref.part == "real" else jnp.imag(a) if ref.part == "imag" else a


def _evaluate(plan: _Plan, known: dict, wanted, dots_as_sums: bool, stacks: Sequence = ()):
    """Values of the ``wanted`` keys from ``known`` ones, evaluating producers on demand; a
    known ``_Row`` is read from ``stacks`` when first used."""
    memo = dict(known)

    def read(k):
        if isinstance(k, plan.Literal):
            return k.val
        if k in memo:
            if isinstance(memo[k], _Row):
                memo[k] = _read_row(memo[k], stacks)
            return memo[k]
        e = plan.eqns[plan.producer[k]]
        outs = _bind(e.eqn, [read(a) for a in e.ins], dots_as_sums)
        for ok, o in zip(e.outs, outs, strict=True):
            memo[ok] = o
        return memo[k]

    return [read(k) for k in wanted]


def stack_rows(rows: Sequence) -> tuple:
    """Stack equal-shaped arrays in chunks of at most ``MAX_STACK``: a tuple of arrays.

    XLA:CPU computes a concatenate of up to 8 expressions in one loop (one kernel) and splits a
    longer one into one kernel per operand; chunking keeps one kernel per 8 rows.
    """
    rows = list(rows)
    return tuple(jnp.stack(rows[i:i + MAX_STACK]) for i in range(0, len(rows), MAX_STACK))


def _barrier_layout(plan: _Plan, group: list[int]) -> dict:
    """Operand positions of a barrier group, by operand shape: {aval string: [flat index]}."""
    classes: dict = {}
    flat = [v for i in group for v in plan.eqns[i].eqn.invars]
    for j, v in enumerate(flat):
        classes.setdefault(str(v.aval), []).append(j)
    return classes


def _group_apply(plan: _Plan, group: list[int], invals: list[list], dots_as_sums: bool, probe):
    """One group of a level inside the barrier, as stacked arrays (rows = results).

    ``probe``: a runtime input of the step (never a constant) for ``_unpartitioned``.

    Expensive primitives of one kind are applied once to stacked operands; the operands of
    barriers are stacked by shape (``_barrier_layout``). The rows are read back inside the
    stages that use them (``_Row``), where the read fuses into the consumers.
    """
    eqn0 = plan.eqns[group[0]].eqn
    if eqn0.primitive.name == "optimization_barrier":
        flat = [jnp.asarray(v) for vals in invals for v in vals]
        return tuple(stack_rows([flat[j] for j in idx])
                     for idx in _barrier_layout(plan, group).values())
    if _is_sincos(eqn0):
        firsts, _ = _sincos_rows(plan, group)
        shape = eqn0.outvars[0].aval.shape
        args = jnp.stack([jnp.broadcast_to(jnp.asarray(invals[r][0], jnp.float64), shape)
                          for r in firsts])
        return cis(args, finish=lambda z: _unpartitioned(z, probe))
    shape = eqn0.outvars[0].aval.shape
    dtype = eqn0.outvars[0].aval.dtype
    stacked = [jnp.stack([jnp.broadcast_to(jnp.asarray(vals[i], dtype), shape)
                          for vals in invals]) for i in range(len(eqn0.invars))]
    return _unpartitioned(_bind(eqn0, stacked, dots_as_sums)[0], probe)


def _unpartitioned(rows, probe):
    """``rows`` (k, ...) written into a (k + 1, ...) buffer by a dynamic-update-slice; the
    caller reads rows 0..k-1.

    XLA:CPU splits an elementwise loop over two or more threads when its cost model finds
    enough arithmetic per byte (the polynomials of ``_trig``, the model code fused into a
    stacked transcendental). For one seed-step's (k, S) arrays that costs more than it saves:
    measured on 2 cores, the UKF's fast path took 289 ns per seed-step (308 ns of CPU time)
    with the write below and 302 ns (453 ns of CPU) without it.
    XLA never splits a loop that may update a buffer in place, so the write below keeps
    the stage on one thread. The row index is read from ``probe`` (an input of the step, not
    ``rows``, so that the computation of ``rows`` fuses into the write, and never a constant):
    0 for every value, NaN and infinities included, but not folded by XLA, which would
    otherwise turn the write into a pad and split that.
    """
    p = jnp.ravel(probe)[0]
    zero = (jnp.abs(p) < -1.0).astype(jnp.int32)  # False for every float, NaN included
    buf = jnp.zeros((rows.shape[0] + 1, *rows.shape[1:]), rows.dtype)
    return jax.lax.dynamic_update_slice(buf, rows, (zero,) + (jnp.int32(0),) * (rows.ndim - 1))


def _is_sincos(e) -> bool:
    """A float64 sin or cos at default accuracy: computed by ``_trig.cis``."""
    return (e.primitive.name in ("sin", "cos") and e.params.get("accuracy") is None
            and e.outvars[0].aval.dtype == jnp.float64)


def _sincos_rows(plan: _Plan, group: list[int]) -> tuple[list[int], list[int]]:
    """For a sin/cos group: the positions in ``group`` of its distinct arguments, and for each
    equation its row: k for a sin (the imaginary part of row k of ``cis`` of the stacked
    distinct arguments), n + k for a cos (the real part of row k), n distinct arguments."""
    firsts: list[int] = []
    slot: dict = {}
    rows = []
    for r, i in enumerate(group):
        arg = plan.eqns[i].ins[0]
        key = ("literal", r) if isinstance(arg, plan.Literal) else arg
        if key not in slot:
            slot[key] = len(firsts)
            firsts.append(r)
        rows.append(slot[key])
    n = len(firsts)
    return firsts, [k if plan.eqns[i].eqn.primitive.name == "sin" else n + k
                    for k, i in zip(rows, group, strict=True)]


def _group_key(e):
    if e.primitive.name == "optimization_barrier":
        return ("optimization_barrier",)
    if _is_sincos(e):  # sin and cos of one argument share a reduction and both kernels
        return ("sincos", str(e.outvars[0].aval))
    return (e.primitive.name, repr(sorted(e.params.items())), str(e.outvars[0].aval),
            tuple(str(getattr(v, "aval", None)) for v in e.invars))


def _run_plan(plan: _Plan, args, dots_as_sums: bool):
    """Evaluate the plan level by level, each level inside one ``materialize``.

    A level's results stay stacked (``stacks``) and are passed whole to the later levels, which
    read their rows inside their own ``materialize`` (``_Row``), where the read fuses into the
    consumer. Rows sliced out between the levels would be ~100 small copies per step, which
    XLA:CPU's executor runs as independent tasks, spread over threads at a cost larger than
    the copies themselves.
    """
    consts = {k: v for k, v in plan.const_binds if _is_concrete(v)}
    known = {k: v for k, v in plan.const_binds if k not in consts}
    known.update(zip(plan.invars, args, strict=True))
    stacks: list = []
    for lv in sorted(plan.levels):
        groups: dict = {}
        for i in plan.levels[lv]:
            groups.setdefault(_group_key(plan.eqns[i].eqn), []).append(i)
        kkeys = [k for k, v in known.items() if not isinstance(v, _Row)]
        rows = {k: v for k, v in known.items() if isinstance(v, _Row)}

        def level_fn(vals, stacks_in, groups=groups, kkeys=kkeys, rows=rows):
            # concrete constants stay concrete (closed over, not passed through the barrier)
            env = {**consts, **rows, **dict(zip(kkeys, vals, strict=True))}
            probe = env[plan.invars[0]]  # the step's first input, as this stage receives it
            return [_group_apply(plan, group,
                                 [_evaluate(plan, env, plan.eqns[i].ins, dots_as_sums, stacks_in)
                                  for i in group], dots_as_sums, probe)
                    for group in groups.values()]

        outs = materialize(level_fn, [known[k] for k in kkeys], list(stacks), probe=args[0])
        for group, res in zip(groups.values(), outs, strict=True):
            eqn0 = plan.eqns[group[0]].eqn
            if eqn0.primitive.name == "optimization_barrier":
                keys = [k for i in group for k in plan.eqns[i].outs]
                for idx, chunks in zip(_barrier_layout(plan, group).values(), res, strict=True):
                    refs = []
                    for chunk in chunks:
                        refs += [_Row(len(stacks), r) for r in range(chunk.shape[0])]
                        stacks.append(chunk)
                    known.update(zip([keys[j] for j in idx], refs, strict=True))
            elif _is_sincos(eqn0):
                firsts, where = _sincos_rows(plan, group)
                n = len(firsts)
                known.update((plan.eqns[i].outs[0],
                              _Row(len(stacks), row, "imag") if row < n
                              else _Row(len(stacks), row - n, "real"))
                             for row, i in zip(where, group, strict=True))
                stacks.append(res)
            else:
                known.update((plan.eqns[i].outs[0], _Row(len(stacks), r))
                             for r, i in enumerate(group))
                stacks.append(res)
    return _evaluate(plan, {**consts, **known}, plan.outvars, dots_as_sums, stacks)


def staged(fun: Callable, *example_args, dots_as_sums: bool = True, stage: bool = True):
    """``fun`` re-evaluated from its jaxpr with a fusion plan suited to XLA on CPU.

    XLA:CPU fuses every producer into each of its consumers and so recomputes a ``sin`` (or a
    division) once per consumer, and once per element of a broadcast (``jacfwd`` broadcasts the
    primal values over the tangent directions): in a Jacobian of the arm a handful of
    transcendentals turned into dozens per seed. Here the jaxpr of ``fun`` (traced at
    ``example_args``, nested jits inlined) is evaluated level by level: all expensive
    elementwise operations (transcendentals, divisions, square roots) whose inputs are ready are
    computed together inside one ``materialize`` (those of one kind stacked into one operation),
    so each is computed once per seed; the cheap operations between them are left to XLA to fuse.
    Float64 sin and cos of a level are computed together by ``_trig.cis`` (1-2 ulp from libm).
    With ``dots_as_sums`` every ``dot_general`` becomes broadcast products and unrolled sums
    (``without_dots``). The values are the same operations in the same order: identical up to
    the order of additions in the rewritten dots and the last ulp or two of sin and cos.
    """
    closed = jax.make_jaxpr(fun)(*example_args)
    out_tree = jax.tree_util.tree_structure(jax.eval_shape(fun, *example_args))
    plan = _Plan(closed, stage)

    def wrapped(*args):
        flat = jax.tree_util.tree_leaves(args)
        outs = _run_plan(plan, flat, dots_as_sums)
        return jax.tree_util.tree_unflatten(out_tree, outs)

    return wrapped


def without_dots(fun: Callable, *example_args) -> Callable:
    """``fun`` re-expressed with every ``dot_general`` as broadcast products and sums.

    A model written with ``@`` (e.g. ``M(q)^-1 @ v`` or ``Bbar(x) @ u``) turns into batched
    ``dot_general`` ops under ``vmap(jacfwd)``, which XLA on CPU runs poorly for tiny shapes. The
    returned function evaluates the jaxpr of ``fun`` traced at ``example_args`` (the per-seed
    shapes) with each dot replaced by elementwise products, so ``jacfwd`` / ``vmap`` of it emit
    only elementwise ops. Same values up to the order of the additions (round-off).
    """
    return staged(fun, *example_args, dots_as_sums=True, stage=False)


def materialize(fn: Callable, *args, probe=None):
    """``fn(*args)``, computed once and stored: a fusion barrier that XLA on CPU keeps.

    XLA:CPU fuses a producer into every consumer, recomputing it per consumer (and per element
    of a broadcast), and removes ``lax.optimization_barrier`` before fusing. A ``lax.cond``
    whose two branches are both ``fn`` is kept, and its results are materialized buffers, so
    consumers read them instead of recomputing ``fn``. The predicate is read from the data
    (``a == a`` on one element of ``probe``, default the first leaf of ``args``: pass a runtime
    value, not a constant, or XLA folds the predicate and drops the barrier); either branch gives
    the same result, so the value never depends on it.
    """
    if probe is None:
        probe = jax.tree_util.tree_leaves(args)[0]
    probe = jnp.ravel(probe)[0]
    return jax.lax.cond(probe == probe, fn, fn, *args)
