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

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxobs.estimators._batching import entrywise as EW
from jaxobs.estimators._batching.fusion import staged
from jaxobs.estimators.base import (
    EstimateResult,
    Estimator,
    Observation,
    check_measurements,
    check_x0,
    pick,
)


class SeedsLastEstimator(Estimator):
    """``base.Estimator``'s fields with ``init(x0_hat (n,), n_seeds) -> state`` and
    ``step(state, Observation) -> (state, out)`` on seeds-last arrays (module docstring).
    ``notes``: one line per part of the step that runs under ``vmap`` over the seeds instead of
    entry by entry (a model the fast path does not cover), for a run's diagnostics."""

    notes: tuple[str, ...] = eqx.field(static=True, default=())


def staged_step(raw_step: Callable, cache: dict, *args):
    """``raw_step(*args)`` through ``fusion.staged``, the plan built once per argument shapes
    (kept in ``cache``, a dict the caller owns). Use it inside a seeds-last ``step``."""
    key = tuple((tuple(a.shape), str(a.dtype)) if hasattr(a, "shape") else a
                for a in jax.tree_util.tree_leaves(args, is_leaf=lambda a: a is None))
    if key not in cache:
        spec = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), args)
        cache[key] = staged(raw_step, *spec)
    return cache[key](*args)


def seeds_last_of(est: Estimator, notes: tuple[str, ...] | None = None) -> SeedsLastEstimator:
    """The seeds-last estimator derived from a per-seed ``Estimator``: one transformation for
    every filter.

    The state is the per-seed state with the seeds as a last axis on every leaf (init: the
    same start for every seed). ``step`` evaluates the per-seed step's jaxpr entry by entry
    (``entrywise``: small products unrolled, constants and zeros folded, what it does not
    cover under ``vmap`` over the seeds equation by equation) and runs it through the fusion
    plan of ``fusion.staged`` (on the CPU backend; elsewhere ``vmap`` of the step). A missing
    input (u None) is a zero input, folded away. ``notes``: given, or the primitives that fall
    back to ``vmap`` (``_entrywise.uncovered`` of the step, traced once here).
    """
    def per_seed(state, y, u, t):
        return est.step(state, Observation(t, y, u))

    def raw(state, y, u, t):
        spec = [jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape[:-1], a.dtype), v)
                for v in (state, y)]
        run = EW.entrywise(per_seed, *spec, jax.ShapeDtypeStruct((est.n_inputs,), y.dtype),
                           jax.ShapeDtypeStruct((), y.dtype))
        n_seeds = y.shape[-1]
        u_e = np.zeros(est.n_inputs) if u is None else EW.shared_entries(u, n_seeds)
        out = run(jax.tree_util.tree_map(EW.entries_of, state), EW.entries_of(y), u_e,
                  EW.shared_entries(t, n_seeds))
        return jax.tree_util.tree_map(
            lambda e: EW.array_of(e, n_seeds), out,
            is_leaf=lambda a: isinstance(a, np.ndarray) and a.dtype == object)

    def vmapped_step(state, y, u, t):
        uu = jnp.zeros(est.n_inputs, y.dtype) if u is None else u
        return jax.vmap(lambda s_, y_: per_seed(s_, y_, uu, t), in_axes=-1, out_axes=-1)(state, y)

    cache: dict = {}

    def init(x0, n_seeds):
        return jax.tree_util.tree_map(
            lambda a: jnp.broadcast_to(a[..., None], (*a.shape, n_seeds)), est.init(x0))

    # traced leaves (the filter's parameters under jax.grad / jax.vmap / jit) cannot be folded
    # into the entry-by-entry step: vmap over the seeds then
    traced = any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(est))

    def step(state, obs):
        if traced or jax.default_backend() != "cpu":
            return vmapped_step(state, obs.y, obs.u, obs.t)
        return staged_step(raw, cache, state, obs.y, obs.u, obs.t)

    if notes is None and traced:
        notes = ("step: traced parameters, vmap over the seeds",)
    if notes is None:
        x0 = jnp.zeros(est.n_states)
        s0 = jax.eval_shape(est.init, x0)
        why = EW.uncovered(per_seed, s0, jax.ShapeDtypeStruct((est.n_outputs,), jnp.float64),
                           jax.ShapeDtypeStruct((est.n_inputs,), jnp.float64),
                           jax.ShapeDtypeStruct((), jnp.float64))
        notes = () if why is None else (f"step: {why}",)
    return SeedsLastEstimator(init, step, est.n_states, est.n_outputs, est.n_inputs, est.name,
                              notes)


# steps per block of the seeds-first <-> seeds-last transposes; measured on the arm's EKF at
# 1000 seeds: 32 steps 157, 128 steps 149, 512 steps 188 ns per seed-step
TIME_CHUNK = 128


def _time_block(a, start, shift, size: int, axis: int):
    """``size`` rows of ``a`` along ``axis`` from row ``start + shift``: a slice at the clamped
    ``start`` rolled back by ``shift`` (rows past the end of ``a`` wrap around: they feed only
    steps whose results are never written). Only the last block has a nonzero shift."""
    idx = [0] * a.ndim
    idx[axis] = start
    sizes = list(a.shape)
    sizes[axis] = size
    block = jax.lax.dynamic_slice(a, idx, sizes)
    return jax.lax.cond(shift == 0, lambda b: b, lambda b: jnp.roll(b, -shift, axis=axis), block)


def _write_block(buf, block, start, shift):
    """Write ``block`` (S, T, ...), rows k*T.. of the run, into ``buf`` (S, N+1, ...) at the
    clamped ``start`` = k*T - shift, keeping the ``shift`` rows before k*T that ``buf`` holds."""
    size = block.shape[1]
    idx = (0, start) + (0,) * (buf.ndim - 2)

    def shifted(block):
        old = jax.lax.dynamic_slice(buf, idx, (buf.shape[0], size, *buf.shape[2:]))
        rolled = jnp.roll(block, shift, axis=1)
        keep_old = (jnp.arange(size) < shift).reshape((1, size) + (1,) * (buf.ndim - 2))
        return jnp.where(keep_old, old, rolled)

    block = jax.lax.cond(shift == 0, lambda b: b, shifted, block)
    return jax.lax.dynamic_update_slice(buf, block, idx)


def _scan(est: SeedsLastEstimator, x0_hat, y, u, t, keep_diagnostics: bool,
          chunk: int = TIME_CHUNK):
    """y (S, N+1, p) -> x_hat (S, N+1, n), diagnostics (S, N+1, ...): one scan over blocks of
    ``chunk`` time steps, each an inner scan of the step.

    The step works on seeds-last arrays; the seeds-first input and output are transposed block
    by block (a block of a few steps stays in cache) instead of as whole arrays, which on
    XLA:CPU cost about a sixth of an EKF run. N+1 need not be a multiple of ``chunk``: the last
    block is read and written at a clamped start, and its steps past the end are discarded.
    """
    n_seeds, n_time = y.shape[0], y.shape[1]
    size = min(chunk, n_time)
    n_blocks = -(-n_time // size)
    state0 = est.init(x0_hat, n_seeds)

    def block_step(state, ob):
        state, out = est.step(state, ob)
        return state, (out.x_hat, out.diagnostics if keep_diagnostics else None)

    probe_obs = Observation(t[0], jnp.moveaxis(y[:, 0], 0, -1), None if u is None else u[0])
    out_shapes = jax.eval_shape(lambda s, o: block_step(s, o)[1], state0, probe_obs)
    bufs = jax.tree_util.tree_map(
        lambda a: jnp.zeros((n_seeds, n_time, *a.shape[:-1]), a.dtype), out_shapes)

    def body(carry, k):
        state, bufs = carry
        start = jnp.minimum(k * size, n_time - size)
        shift = k * size - start
        obs = Observation(
            _time_block(t, start, shift, size, 0),
            jnp.moveaxis(_time_block(y, start, shift, size, 1), 0, -1),  # (T, p, S)
            None if u is None else _time_block(u, start, shift, size, 0),
        )
        state, outs = jax.lax.scan(block_step, state, obs)
        bufs = jax.tree_util.tree_map(
            lambda buf, o: _write_block(buf, jnp.moveaxis(o, -1, 0), start, shift), bufs, outs)
        return (state, bufs), None

    (_, bufs), _ = jax.lax.scan(body, (state0, bufs), jnp.arange(n_blocks))
    return bufs


@eqx.filter_jit
def _run(est: SeedsLastEstimator, x0_hat, y, u, t, keep_diagnostics: bool):
    xs, diag = _scan(est, x0_hat, y, u, t, keep_diagnostics)
    return EstimateResult(xs, diag)


def run_seeds_last(
    est: SeedsLastEstimator,
    y,
    t,
    u=None,
    x0_hat=None,
    *,
    diagnostics: bool = False,
    outputs=None,
) -> EstimateResult:
    """Run over a batch of seeds in the seeds-last layout: y (S, N+1, p) -> x_hat (S, N+1, n).

    ``u`` (N+1, s) is shared by every seed; None means no input (the model's input term is
    dropped, which is exact when the input is zero). ``diagnostics`` keeps the per-step
    diagnostics, (S, N+1, ...), otherwise they are not computed. ``outputs``: the diagnostics
    keys to keep (implies ``diagnostics``); the estimator computes those it was derived with
    (e.g. ``ekf_seeds_last(system, config, outputs=("P", "loglik"))``). Each seed's numbers do
    not depend on the other seeds of the batch (run a large study in chunks of seeds).
    """
    no_input = u is None
    y, u, t = check_measurements(est, y, u, t, batched=True)
    x0 = check_x0(est, np.zeros(est.n_states) if x0_hat is None else x0_hat)
    keys = None if outputs is None else ((outputs,) if isinstance(outputs, str)
                                         else tuple(outputs))
    res = _run(est, x0, y, None if no_input else u, t, diagnostics or keys is not None)
    return res if keys is None else EstimateResult(res.x_hat, pick(res.diagnostics, keys,
                                                                   est.name))
