"""The seeds-last estimator shape: the same init / step / one ``lax.scan`` as ``base.Estimator``,
with the seed batch as the last axis of every array in the state.

    state = est.init(x0_hat, n_seeds)                  # x0_hat (n,): the same start for all seeds
    state, out = est.step(state, Observation(t_k, y_k, u_k))
    out.x_hat                                          # (n, S)
    out.diagnostics                                    # pytree, each leaf (..., S)

``y_k`` is (p, S); ``u_k`` is (s,) (one input sequence for every seed) or None when the run has
no input (the model then drops its input term). ``run_seeds_last`` takes and returns the usual
seeds-first arrays, (S, N+1, p) in and (S, N+1, n) out, so it is a drop-in for
``base.run_batched`` and is checked against it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._fastpath.fusion import LEVEL_PRIMITIVES, MAX_STACK, stack_rows, staged
from jaxobs.estimators._batching import entries as B
from jaxobs.estimators._batching import entrywise as EW
from jaxobs.estimators.base import (
    EstimateResult,
    Estimator,
    Observation,
    check_measurements,
    check_x0,
    extras_for,
    pick,
)


class SeedsLastEstimator(Estimator):
    """``base.Estimator``'s fields with ``init(x0_hat (n,), n_seeds) -> state`` and
    ``step(state, Observation) -> (state, out)`` on seeds-last arrays (module docstring).
    ``notes``: one line per part of the step that runs under ``vmap`` over the seeds instead of
    entry by entry (a model the fast path does not cover), for a run's diagnostics.
    ``state_of(state)``: the per-seed state pytree with the seeds as a last axis on every leaf
    (the carried state may be packed: ``StateLayout``)."""

    notes: tuple[str, ...] = eqx.field(static=True, default=())
    state_of: Callable = eqx.field(static=True, default=lambda state: state)


# the primitives that start a level of a filter step's fusion plan: a division is computed
# inside the stages that read it (``fusion``, fact 6)
STEP_LEVELS = LEVEL_PRIMITIVES - {"div"}


def staged_step(raw_step: Callable, cache: dict, *args):
    """``raw_step(*args)`` through ``fusion.staged``, the plan built once per argument shapes
    (kept in ``cache``, a dict the caller owns). Use it inside a seeds-last ``step``."""
    key = tuple((tuple(a.shape), str(a.dtype)) if hasattr(a, "shape") else a
                for a in jax.tree_util.tree_leaves(args, is_leaf=lambda a: a is None))
    if key not in cache:
        spec = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), args)
        cache[key] = staged(raw_step, *spec, levels=STEP_LEVELS)
    return cache[key](*args)


class StateLayout(NamedTuple):
    """The packed seeds-last state of ``seeds_last_of`` on the CPU backend.

    ``rep[k]``: the flat state entry whose value entry k always has (itself, or an entry the
    step's output shares it with: the mirrored half of a ``symmetric`` covariance, which the init
    state shares too); ``slot[k]``: (chunk, row) of entry k's value in the packed state, a tuple
    of (<= ``MAX_STACK``, S) arrays, chunks per state leaf (a chunk mixing a cheap leaf with an
    expensive one can be split over threads by XLA:CPU: ``fusion``, fact 3)."""

    treedef: object
    shapes: tuple[tuple[int, ...], ...]
    dtypes: tuple
    rep: tuple[int, ...]
    slot: tuple[tuple[int, int], ...]

    def pack(self, entries, n_seeds: int) -> tuple:
        """Flat state entries ((S,) arrays or constants) -> the packed chunks."""
        chunks = []
        for leaf, keep in enumerate(_kept(self)):
            chunks += stack_rows([B.materialize_entry(entries[k], n_seeds, self.dtypes[leaf])
                                  for k in keep])
        return tuple(chunks)

    def unpack(self, chunks) -> list:
        """The packed chunks -> the flat state entries ((S,) arrays)."""
        rows: list = []
        for k, r in enumerate(self.rep):  # r <= k: an entry's representative comes first
            c, i = self.slot[r]
            rows.append(chunks[c][i] if r == k else rows[r])
        return rows

    def tree(self, flat: list):
        """Flat entries -> the state pytree of object arrays of entries."""
        leaves, start = [], 0
        for shape in self.shapes:
            size = int(np.prod(shape, dtype=int))
            leaves.append(EW.entries_of(list(flat[start:start + size])).reshape(shape))
            start += size
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


def _kept(layout: StateLayout) -> list[list[int]]:
    """For each state leaf, its flat entries that are stored (their own representative)."""
    out, start = [], 0
    for shape in layout.shapes:
        size = int(np.prod(shape, dtype=int))
        out.append([k for k in range(start, start + size) if layout.rep[k] == k])
        start += size
    return out


def _flat_entries(tree) -> list:
    leaves = jax.tree_util.tree_leaves(tree, is_leaf=lambda a: isinstance(a, np.ndarray))
    return [e for leaf in leaves for e in np.ravel(leaf)]


def _same(a, b) -> bool:
    return a is b or (B.is_const(a) and B.is_const(b) and a == b)


def state_layout(est: Estimator, run: Callable, specs: tuple,
                 notes: set | None = None) -> StateLayout:
    """The packing of ``est``'s seeds-last state: entries the step's output shares (the same
    entry object, on distinct input entries; checked on the init state too) are stored once,
    the rest in chunks of ``MAX_STACK`` rows (``fusion``, fact 2). Traces the entrywise step
    once, on two seeds (no compilation); ``notes`` collects what it runs under ``vmap``.

    Sharing found on distinct inputs holds on any input: an output entry is an input entry, a
    constant or the result of one equation, and two positions that hold the same one take it
    from the same place whatever the inputs are (the derived step checks it as it traces)."""
    state_spec = specs[0]
    leaves, treedef = jax.tree_util.tree_flatten(state_spec)
    base = StateLayout(treedef, tuple(tuple(a.shape) for a in leaves),
                       tuple(a.dtype for a in leaves), (), ())
    size = sum(int(np.prod(s, dtype=int)) for s in base.shapes)
    with_seeds = [jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct((*a.shape, 2), a.dtype), s) for s in specs]

    def outputs(arrays):
        state = base.tree(_flat_entries(jax.tree_util.tree_map(EW.entries_of, arrays[0])))
        out = run(state, *[jax.tree_util.tree_map(EW.entries_of, a) for a in arrays[1:]],
                  notes=notes)
        return _flat_entries(out[0])

    found: list = []
    jax.eval_shape(lambda arrays: found.append(outputs(arrays)) or 0.0, with_seeds)
    out = found[0]
    first: dict = {}
    rep = [first.setdefault(id(e), k) if not B.is_const(e) else k for k, e in enumerate(out)]
    init = []
    jax.eval_shape(lambda x0: init.append(_flat_entries(EW.entrywise(est.init, jax.ShapeDtypeStruct(
        x0.shape[:-1], x0.dtype))(EW.entries_of(x0)))) or 0.0,
        jax.ShapeDtypeStruct((est.n_states, 2), jnp.float64))
    rep = tuple(r if _same(init[0][k], init[0][r]) else k for k, r in enumerate(rep))
    slot: dict = {}
    chunk = 0
    for keep in _kept(base._replace(rep=rep)):
        for i, k in enumerate(keep):
            slot[k] = (chunk + i // MAX_STACK, i % MAX_STACK)
        chunk += -(-len(keep) // MAX_STACK)
    return base._replace(rep=rep, slot=tuple(slot.get(k, (-1, -1)) for k in range(size)))


def seeds_last_of(est: Estimator, notes: tuple[str, ...] | None = None) -> SeedsLastEstimator:
    """The seeds-last estimator derived from a per-seed ``Estimator``: one transformation for
    every filter.

    ``step`` evaluates the per-seed step's jaxpr entry by entry (``entrywise``: small products
    unrolled, constants and zeros folded, what it does not cover under ``vmap`` over the seeds
    equation by equation) and runs it through the fusion plan of ``fusion.staged``, with the
    state packed (``state_layout``: entries the step keeps equal stored once, in chunks of
    ``MAX_STACK`` rows); on any other backend than CPU, ``vmap`` of the step, the state the
    per-seed state with the seeds as a last axis on every leaf. Init: the same start for every
    seed. A missing input (u None) is a zero input, folded away. ``notes``: given, or the
    primitives that fall back to ``vmap`` (``entrywise.uncovered`` of the step, traced once).
    A step given per-sample extras (``Observation.mask`` (p, S), ``R``, ``Q`` shared by the
    seeds) runs under ``vmap`` over the seeds on the unpacked state: the same numbers, not the
    entry-by-entry speed. So does a filter whose leaves are traced (its parameters under
    ``jax.grad`` / ``jax.vmap``): the state is then never packed.
    """
    def per_seed(state, y, u, t):
        return est.step(state, Observation(t, y, u))

    layouts: dict = {}

    def layout_for(dtype, notes: set | None = None) -> tuple[Callable, StateLayout]:
        """The entrywise step and the state layout, for per-seed arguments of ``dtype``."""
        key = np.dtype(dtype).name
        if key not in layouts:
            specs = (jax.eval_shape(est.init, jax.ShapeDtypeStruct((est.n_states,), dtype)),
                     *(jax.ShapeDtypeStruct(s, dtype) for s in
                       ((est.n_outputs,), (est.n_inputs,), ())))
            run = EW.entrywise(per_seed, *specs)
            layouts[key] = run, state_layout(est, run, specs, notes)
        return layouts[key]

    def raw(chunks, y, u, t):
        run, layout = layout_for(y.dtype)
        n_seeds = y.shape[-1]
        u_e = np.zeros(est.n_inputs) if u is None else EW.shared_entries(u, n_seeds)
        state, out = run(layout.tree(layout.unpack(chunks)), EW.entries_of(y), u_e,
                         EW.shared_entries(t, n_seeds))
        out = jax.tree_util.tree_map(
            lambda e: EW.array_of(e, n_seeds), out,
            is_leaf=lambda a: isinstance(a, np.ndarray) and a.dtype == object)
        flat = _flat_entries(state)
        if not all(_same(flat[k], flat[r]) for k, r in enumerate(layout.rep)):
            raise AssertionError("seeds_last_of: a state entry stored once differs from its "
                                 "representative (a bug of state_layout)")
        return layout.pack(flat, n_seeds), out

    def vmapped_step(state, y, u, t):
        uu = jnp.zeros(est.n_inputs, y.dtype) if u is None else u
        return jax.vmap(lambda s_, y_: per_seed(s_, y_, uu, t), in_axes=-1, out_axes=-1)(state, y)

    cache: dict = {}

    # traced leaves (the filter's parameters under jax.grad / jax.vmap / jit) cannot be folded
    # into the entry-by-entry step: vmap over the seeds then, on the unpacked state
    traced = any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(est))

    def packed() -> bool:
        """Whether the carried state is the packed layout (CPU backend, untraced leaves)."""
        return jax.default_backend() == "cpu" and not traced

    def pack(state, dtype):
        """The seeds-last per-seed state as the carried state (packed on CPU, untraced)."""
        if not packed():
            return state
        n_seeds = jax.tree_util.tree_leaves(state)[0].shape[-1]
        return layout_for(dtype)[1].pack(_flat_entries(
            jax.tree_util.tree_map(EW.entries_of, state)), n_seeds)

    def init(x0, n_seeds):
        return pack(jax.tree_util.tree_map(
            lambda a: jnp.broadcast_to(a[..., None], (*a.shape, n_seeds)), est.init(x0)),
            x0.dtype)

    def extras_step(state, obs):
        uu = jnp.zeros(est.n_inputs, obs.y.dtype) if obs.u is None else obs.u

        def one(s_, y_, m_):
            return est.step(s_, Observation(obs.t, y_, uu, m_, obs.R, obs.Q))

        axes = (-1, -1, None if obs.mask is None else -1)
        new, out = jax.vmap(one, in_axes=axes, out_axes=-1)(state_of(state), obs.y, obs.mask)
        return pack(new, obs.y.dtype), out

    def step(state, obs):
        if obs.mask is not None or obs.R is not None or obs.Q is not None:
            return extras_step(state, obs)
        if not packed():
            return vmapped_step(state, obs.y, obs.u, obs.t)
        return staged_step(raw, cache, state, obs.y, obs.u, obs.t)

    def state_of(state):
        if not packed():
            return state
        layout = layout_for(state[0].dtype)[1]
        n_seeds = state[0].shape[-1]
        leaves = jax.tree_util.tree_leaves(layout.tree(layout.unpack(state)),
                                           is_leaf=lambda a: isinstance(a, np.ndarray))
        return jax.tree_util.tree_unflatten(layout.treedef, [
            EW.array_of(e, n_seeds, d) for e, d in zip(leaves, layout.dtypes, strict=True)])

    if notes is None and traced:
        notes = ("step: traced parameters, vmap over the seeds",)
    if notes is None:  # traced once here, with the float64 layout
        found: set = set()
        layout_for(jnp.float64, found)
        notes = (f"step: {', '.join(sorted(found))} under vmap over the seeds",) if found else ()
    return SeedsLastEstimator(init, step, est.n_states, est.n_outputs, est.n_inputs, est.name,
                              dt=est.dt, accepts=est.accepts, notes=notes, state_of=state_of)


# steps per block of the seeds-first <-> seeds-last transposes; measured on the arm's EKF at
# 1000 seeds: 32 steps 157, 128 steps 149, 512 steps 188 ns per seed-step
TIME_CHUNK = 128


def block_size(n_time: int, chunk: int = TIME_CHUNK) -> tuple[int, bool]:
    """(steps per block of ``_scan``, whether they divide ``n_time`` = N+1): the divisor of
    n_time in [chunk/2, 2 chunk] nearest to ``chunk`` where there is one (every block whole),
    else ``chunk`` (the last block clamped; its write reads back the rows it keeps). At 1000
    seeds, process CPU per seed-step, interleaved in one process at load 3-4: 87-step whole
    blocks against 128 with a clamped last one, N+1 = 2001 both, 0.90-1.00 of the time by the
    median (NLPV observer, four runs), EKF 0.97; ``benchmarks/time_blocks.py`` (N+1 = 2001
    against 2003) 0.94-1.02 by the median, 0.96-1.01 by the minimum (EKF, UKF, NLPV): a few
    percent at most, at the edge of the noise here."""
    if n_time <= chunk:
        return n_time, True
    near = [d for d in range(-(-chunk // 2), 2 * chunk + 1) if n_time % d == 0]
    if not near:
        return chunk, False
    return min(near, key=lambda d: (abs(d - chunk), d)), True


def _time_block(a, start, size: int, axis: int):
    """``size`` rows of ``a`` along ``axis`` from row ``start``."""
    idx = [0] * a.ndim
    idx[axis] = start
    sizes = list(a.shape)
    sizes[axis] = size
    return jax.lax.dynamic_slice(a, idx, sizes)


def _write_block(buf, block, start, shift):
    """Write ``block`` (S, T, ...) into ``buf`` (S, N+1, ...) at rows ``start``.., keeping the
    first ``shift`` rows that ``buf`` holds (the last block's overlap with the one before;
    None: whole blocks, none kept). One in-place update: the transpose and the selection fuse
    into it."""
    size = block.shape[1]
    idx = (0, start) + (0,) * (buf.ndim - 2)
    if shift is None:
        return jax.lax.dynamic_update_slice(buf, block, idx)
    old = jax.lax.dynamic_slice(buf, idx, (buf.shape[0], size, *buf.shape[2:]))
    keep_old = (jnp.arange(size) < shift).reshape((1, size) + (1,) * (buf.ndim - 2))
    return jax.lax.dynamic_update_slice(buf, jnp.where(keep_old, old, block), idx)


def _scan(est: SeedsLastEstimator, x0_hat, y, u, t, keep_diagnostics: bool,
          chunk: int = TIME_CHUNK, extras=(None, None, None)):
    """y (S, N+1, p) -> x_hat (S, N+1, n), diagnostics (S, N+1, ...): one scan over blocks of
    ``chunk`` time steps, each an inner loop of the step. ``extras``: (mask (S, N+1, p), R
    (N+1, p, p), Q (N+1, n, n)), each None or carried block by block as y and u are.

    The step works on seeds-last arrays; the seeds-first input and output are transposed block
    by block (a block of a few steps stays in cache) instead of as whole arrays, which on
    XLA:CPU cost about a sixth of an EKF run. Blocks are of ``block_size(N+1, chunk)`` steps:
    a divisor of N+1 where one is near ``chunk``. Otherwise the last block is read and written
    at the clamped start N+1-T, ``shift`` = k*T - start rows before its first new step; step i
    of a block reads and writes row (i + shift) mod T of it (one scalar index: no roll of the
    block), and the rows past the end (wrapped around, i >= T - shift) are discarded.
    """
    n_seeds, n_time = y.shape[0], y.shape[1]
    size, whole = block_size(n_time, chunk)
    n_blocks = -(-n_time // size)
    state0 = est.init(x0_hat, n_seeds)

    def block_step(state, ob):
        state, out = est.step(state, ob)
        return state, (out.x_hat, out.diagnostics if keep_diagnostics else None)

    mask, R, Q = extras
    probe_obs = Observation(t[0], jnp.moveaxis(y[:, 0], 0, -1), None if u is None else u[0],
                            None if mask is None else jnp.moveaxis(mask[:, 0], 0, -1),
                            None if R is None else R[0], None if Q is None else Q[0])
    out_shapes = jax.eval_shape(lambda s, o: block_step(s, o)[1], state0, probe_obs)
    bufs = jax.tree_util.tree_map(
        lambda a: jnp.zeros((n_seeds, n_time, *a.shape[:-1]), a.dtype), out_shapes)

    def body(carry, k):
        state, bufs, outs = carry
        start = k * size if whole else jnp.minimum(k * size, n_time - size)
        shift = 0 if whole else k * size - start
        obs = Observation(
            _time_block(t, start, size, 0),
            jnp.moveaxis(_time_block(y, start, size, 1), 0, -1),  # (T, p, S)
            None if u is None else _time_block(u, start, size, 0),
            None if mask is None else jnp.moveaxis(_time_block(mask, start, size, 1), 0, -1),
            None if R is None else _time_block(R, start, size, 0),
            None if Q is None else _time_block(Q, start, size, 0),
        )

        def inner(c, i):
            state, outs = c
            row = i if whole else (i + shift) % size
            ob = jax.tree_util.tree_map(lambda a: jax.lax.dynamic_index_in_dim(
                a, row, keepdims=False), obs)
            state, out = block_step(state, ob)
            outs = jax.tree_util.tree_map(
                lambda buf, o: jax.lax.dynamic_update_index_in_dim(buf, o, row, 0), outs, out)
            return (state, outs), None

        (state, outs), _ = jax.lax.scan(inner, (state, outs), jnp.arange(size))
        bufs = jax.tree_util.tree_map(
            lambda buf, o: _write_block(buf, jnp.moveaxis(o, -1, 0), start,
                                        None if whole else shift), bufs, outs)
        return (state, bufs, outs), None

    # the block's output rows: every row is written by one of the block's steps, so the
    # buffer is carried from block to block (zeroed once, not once per block)
    outs = jax.tree_util.tree_map(lambda a: jnp.zeros((size, *a.shape), a.dtype), out_shapes)
    (_, bufs, _), _ = jax.lax.scan(body, (state0, bufs, outs), jnp.arange(n_blocks))
    return bufs


@eqx.filter_jit
def _run(est: SeedsLastEstimator, x0_hat, y, u, t, keep_diagnostics: bool,
         extras=(None, None, None)):
    xs, diag = _scan(est, x0_hat, y, u, t, keep_diagnostics, extras=extras)
    return EstimateResult(xs, diag)


def run_seeds_last(
    est: SeedsLastEstimator,
    y,
    t,
    u=None,
    x0_hat=None,
    *,
    diagnostics: bool = False,
    R=None,
    Q=None,
    outputs=None,
) -> EstimateResult:
    """Run over a batch of seeds in the seeds-last layout: y (S, N+1, p) -> x_hat (S, N+1, n).

    ``u`` (N+1, s) is shared by every seed; None means no input (the model's input term is
    dropped, which is exact when the input is zero). ``diagnostics`` keeps the per-step
    diagnostics, (S, N+1, ...), otherwise they are not computed. ``outputs``: the diagnostics
    keys to keep (implies ``diagnostics``); the estimator computes those it was derived with
    (e.g. ``ekf_seeds_last(system, config, outputs=("P", "loglik"))``). Each seed's numbers do
    not depend on the other seeds of the batch (run a large study in chunks of seeds). NaNs in
    y and per-sample ``R`` (N+1, p, p), ``Q`` (N+1, n, n) as ``base.run`` (the step then runs
    under ``vmap`` over the seeds).
    """
    no_input = u is None
    y, u, t = check_measurements(est, y, u, t, batched=True)
    x0 = check_x0(est, np.zeros(est.n_states) if x0_hat is None else x0_hat)
    y, mask, R, Q = extras_for(est, y, t.shape[0], R=R, Q=Q)
    keys = None if outputs is None else ((outputs,) if isinstance(outputs, str)
                                         else tuple(outputs))
    keep = diagnostics or keys is not None
    if mask is None and R is None and Q is None:
        res = _run(est, x0, y, None if no_input else u, t, keep)
    else:
        res = _run(est, x0, y, None if no_input else u, t, keep, (mask, R, Q))
    return res if keys is None else EstimateResult(res.x_hat, pick(res.diagnostics, keys,
                                                                   est.name))
