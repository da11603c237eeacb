"""The XLA:CPU scheduling of the fast path: a jaxpr re-evaluated with a fusion plan (``staged``).

Applied on the CPU backend only: ``jaxobs.estimators._batching.run.seeds_last_of`` and
``jaxobs.simulate.seeds_last_field`` check ``jax.default_backend()`` and run ``vmap``
elsewhere. Measured with jax and jaxlib 0.10.2 on XLA:CPU (2-core AMD EPYC, AVX2); what the
compiled HLO of an EKF step showed (``jit(f).lower(x).compile().as_text()``), the facts the
plan rests on:

1. XLA:CPU fuses every producer into each of its consumers, recomputing it per consumer and per
   element of a broadcast (``jacfwd`` broadcasts the primal values over the tangent directions:
   the arm's six sin/cos became about a hundred evaluations per seed-step), and it removes
   ``lax.optimization_barrier`` before fusing. A ``lax.cond`` whose two branches are the same
   function is kept, and its results are materialized buffers (``materialize``): each level of
   expensive operations (transcendentals, divisions, square roots; those of one kind stacked
   into one operation) is computed inside one, once per seed.
2. A concatenate of more than ``MAX_STACK`` = 8 operands is no longer fused into one loop (one
   kernel per operand): stage results are stacked in chunks of 8 (``stack_rows``), and so is
   the state a seeds-last step carries (``run.StateLayout``: the arm's EKF wrote its 16 P
   entries through one concatenate, ten separate kernels per step).
3. An elementwise loop with enough arithmetic per byte is split over threads; for one
   seed-step's (k, S) arrays that costs more than it saves (the UKF: 289 against 302 ns per
   seed-step, 308 against 453 ns of CPU time on 2 cores). XLA never splits a loop that may
   update a buffer in place, so each stage is written into a buffer by a dynamic-update-slice
   at an index read from the data and never folded (``_unpartitioned``).
4. Small copies between stages are run by XLA:CPU's executor as separate tasks on its threads,
   at a cost larger than the copies: a stage's results stay stacked and later stages read their
   rows inside their own ``materialize`` (``_Row``).
5. Float64 sin and cos are scalar libm calls (about 9.5 ns per element); ``trig.cis`` computes
   both as vectorized arithmetic in one pass (about 5 ns), ``trig.sincos_parts`` the rows of a
   level whose sine (or cosine) alone is read as float64 rows beside the complex ones.

6. A float64 division costs a few multiplies (vectorized ``vdivpd``); as its own level it costs
   a ``materialize`` (a conditional, a zeroed buffer, a kernel): the filters' step is as fast
   or faster with each division computed inside the stages that read it (the NLPV observer,
   Tsit5, in three A/B runs under load 6-13: 1-4% less CPU by the minimum, 2-7% by the median;
   the EKF and the UKF unchanged), so ``run.seeds_last_of`` plans without ``div`` as a level.

7. Each stage's buffer (``_unpartitioned``) is zeroed before its in-place write: a separate
   broadcast kernel per stage result (53 in the compiled NLPV observer step, both branches of
   each range check counted; about 4.5% of its perf samples). No other form tried writes less:
   XLA:CPU has no uninitialized buffer (``lax.empty`` lowers to zeros on CPU; the
   ``AllocateBuffer`` custom call has no Host implementation). A buffer passed into the ``cond``
   (the last step's, carried by the scan; branch ``nlpv3-scratch-experiment``) is copied before
   a branch writes it in place: 53 broadcasts became 83 copies, and the NLPV observer (1000
   seeds x 2001 steps, process CPU, interleaved in one process, load 2.4) took 9% more by the
   median, 11% by the minimum (15 pairs), the same numbers bit for bit. A ``while_loop`` run
   once as the barrier copies its inputs, and XLA hoists the stage out of the loop unless it
   reads the loop index. That branch's ``benchmarks/stage_buffers.py`` times the three forms
   on a synthetic single-``cond`` step (there the copies cost about what the zeros do). Fewer
   buffers, a level's sin-only rows stored as complex rows beside its cis rows (one buffer and
   one write per level: 29 broadcasts instead of 53), took 13% more by the minimum, 21% by the
   median (11 pairs, load 2.4): the float64 rows' smaller writes are worth more than the
   kernels saved.

8. Tried on the NLPV observer and lost (1000 seeds x 2001 steps, process CPU, interleaved A/B
   in one process against this plan; branch ``nlpv4-step-check-experiment``):
   - one range check per step instead of one per level (``trig``: the polynomials in every
     level, all sin/cos arguments checked after the last level, the whole step again with
     libm's sin and cos if one fails): 1% / 2% less by the median / minimum (25 pairs, load
     2.3), against 5% / 7% less with no check at all in the same run: re-evaluating the 19
     arguments from the stacks costs most of what the per-level checks do, for a second copy
     of the step in the program (first call 3.7 -> 4.7 s). With a flag row appended to each
     level's first part, checked after the last level: 12% / 15% more. A slice of the
     check's ``_unpartitioned`` buffer (rows 0..k-1 read before the reduction) fused into the
     write, which is then no longer in place and was split over threads (fact 3): Eigen's
     ``GlobalSteal`` took 10-13% of the samples and the step 36-44% more; read the whole
     buffer (its extra row is zero) instead.
   - a barrier's float64 rows two by two as the parts of complex128 rows (the model's shared
     subexpressions, a division among them, computed once per pair): 17% / 8% more (7 pairs,
     load 4.5); each reader loads a part of a complex row by scalar loads and shuffles, and
     the numbers moved by up to 6e-13 (FMA contraction differs across the new boundaries).
   - the whole step inside one more ``materialize`` (no sequence of more than 8 thunks left
     that is not a chain, which XLA:CPU's executor runs on its threads): 1% less by the
     median and the minimum (30 pairs, load 4.8), inside the noise here.
   - each time block's y written in place into a buffer carried by the block scan (one
     kernel on one thread per block instead of a transpose and a copy that XLA split over two
     threads; switches between threads in ``perf``, 8 s: 257 -> 50): 3% more by the median, 1.5%
     less by the minimum (60 pairs, load 3.7), wall clock the same.
   - the compile options ``xla_cpu_enable_concurrency_optimized_scheduler`` false,
     ``xla_cpu_scheduler_type`` CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED or
     ``xla_cpu_multi_thread_eigen`` false: 2-8% more by the median, within 2.5% by the
     minimum (5 runs each, load 4.4), the same numbers.

On another backend or jax version these facts need measuring again (``benchmarks/ekf.py``).
``entries.barrier`` (``linalg.stage`` in a per-seed step) marks further stage boundaries.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from numbers import Number
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._fastpath.trig import sincos_parts

MAX_STACK = 8  # XLA:CPU fuses a concatenate of at most 8 operands into one loop


def is_concrete(x) -> bool:
    """True for a value known at trace time (numpy, a Python number, a non-traced jax array)."""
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

LEVEL_PRIMITIVES = _EXPENSIVE
"""The primitives that start a level of ``staged`` by default (public: a caller may pass
another set as ``levels``)."""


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

    def __init__(self, closed, stage: bool, levels: frozenset = _EXPENSIVE):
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
                          or (prim.name in levels and not prim.multiple_results)):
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
        parts, _ = _sincos_parts(plan, group)
        shape = eqn0.outvars[0].aval.shape
        args = jnp.stack([jnp.broadcast_to(jnp.asarray(invals[r][0], jnp.float64), shape)
                          for _, firsts in parts for r in firsts])
        return sincos_parts(args, [(kind, len(firsts)) for kind, firsts in parts],
                            finish=lambda z: _unpartitioned(z, probe))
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
    """A float64 sin or cos at default accuracy: computed by ``trig.sincos_parts``."""
    return (e.primitive.name in ("sin", "cos") and e.params.get("accuracy") is None
            and e.outvars[0].aval.dtype == jnp.float64)


def _sincos_parts(plan: _Plan, group: list[int]):
    """For a sin/cos group: its distinct arguments in parts by what is read of them, [(kind,
    [position in ``group`` of the first equation of each argument])] with kind "cis" (sin and
    cos), "sin" or "cos" (empty parts left out), and for each equation (part, row, part of a
    complex row or None)."""
    slot: dict = {}
    firsts: list[int] = []
    reads: list[set] = []
    of = []
    for r, i in enumerate(group):
        arg = plan.eqns[i].ins[0]
        key = ("literal", r) if isinstance(arg, plan.Literal) else arg
        if key not in slot:
            slot[key] = len(firsts)
            firsts.append(r)
            reads.append(set())
        reads[slot[key]].add(plan.eqns[i].eqn.primitive.name)
        of.append(slot[key])
    kinds = ["cis" if len(rd) == 2 else next(iter(rd)) for rd in reads]
    parts, where = [], {}
    for kind in ("cis", "sin", "cos"):
        members = [k for k, kd in enumerate(kinds) if kd == kind]
        for row, k in enumerate(members):
            where[k] = (len(parts), row)
        if members:
            parts.append((kind, [firsts[k] for k in members]))
    refs = []
    for k, i in zip(of, group, strict=True):
        part, row = where[k]
        name = plan.eqns[i].eqn.primitive.name
        refs.append((part, row, None if parts[part][0] != "cis" else
                     "imag" if name == "sin" else "real"))
    return parts, refs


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
    consts = {k: v for k, v in plan.const_binds if is_concrete(v)}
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
                _, refs = _sincos_parts(plan, group)
                base = len(stacks)
                known.update((plan.eqns[i].outs[0], _Row(base + part, row, name))
                             for (part, row, name), i in zip(refs, group, strict=True))
                stacks.extend(res)
            else:
                known.update((plan.eqns[i].outs[0], _Row(len(stacks), r))
                             for r, i in enumerate(group))
                stacks.append(res)
    return _evaluate(plan, {**consts, **known}, plan.outvars, dots_as_sums, stacks)


def staged(fun: Callable, *example_args, dots_as_sums: bool = True, stage: bool = True,
           levels: frozenset = LEVEL_PRIMITIVES):
    """``fun`` re-evaluated from its jaxpr with a fusion plan suited to XLA on CPU.

    XLA:CPU fuses every producer into each of its consumers and so recomputes a ``sin`` (or a
    division) once per consumer, and once per element of a broadcast (``jacfwd`` broadcasts the
    primal values over the tangent directions): in a Jacobian of the arm a handful of
    transcendentals turned into dozens per seed. Here the jaxpr of ``fun`` (traced at
    ``example_args``, nested jits inlined) is evaluated level by level: all expensive
    elementwise operations (transcendentals, divisions, square roots) whose inputs are ready are
    computed together inside one ``materialize`` (those of one kind stacked into one operation),
    so each is computed once per seed; the cheap operations between them are left to XLA to fuse.
    Float64 sin and cos of a level are computed together by ``trig.sincos_parts`` (1-2 ulp from
    libm; an argument whose sin and cos are both read as one complex row, one whose sine or
    cosine alone is read as a float64 row).
    With ``dots_as_sums`` every ``dot_general`` becomes broadcast products and unrolled sums
    (``without_dots``). The values are the same operations in the same order: identical up to
    the order of additions in the rewritten dots and the last ulp or two of sin and cos.
    ``levels``: the primitives that start a level (default ``LEVEL_PRIMITIVES``); one left out
    is computed inside each stage that uses it (``run.seeds_last_of`` leaves out ``div``).
    """
    closed = jax.make_jaxpr(fun)(*example_args)
    out_tree = jax.tree_util.tree_structure(jax.eval_shape(fun, *example_args))
    plan = _Plan(closed, stage, frozenset(levels))

    def wrapped(*args):
        flat = jax.tree_util.tree_leaves(args)
        outs = _run_plan(plan, flat, dots_as_sums)
        return jax.tree_util.tree_unflatten(out_tree, outs)

    return wrapped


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
