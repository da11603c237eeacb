"""A fast-path stage's zeroed buffer against a carried one, on XLA:CPU, in one process.

``fusion._unpartitioned`` writes each stage's rows into a zeroed (k + 1, S) buffer by an
in-place dynamic-update-slice inside the stage's ``cond`` (``fusion``, facts 1, 3 and 7): the
zeros are a separate kernel before every stage. This times a step of ``--levels`` stages, each
``--rows`` rows of polynomial arithmetic over ``--seeds`` seeds (a complex and a float64 result,
as a sin/cos level), in a ``--steps``-step scan, three ways, interleaved run by run, by process
CPU per step (medians and minima of ``--repeats``):

- ``cond``: the fast path's stage, a ``cond`` with two equal branches, zeroed buffers;
- ``cond+carried``: the same, the buffers passed into the ``cond`` from the scan's carry (the
  last step's), so that nothing is zeroed: XLA copies them before the in-place write instead;
- ``while``: a ``while_loop`` run once as the barrier, on carried buffers (the stage reads the
  loop index, or XLA hoists it out of the loop): XLA copies the loop's inputs.

It prints each variant's copies and broadcast kernels in the compiled HLO.

    python benchmarks/stage_buffers.py [--seeds 1000] [--rows 4] [--levels 6] [--repeats 7]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxobs  # noqa: F401  (float64)


def _zero_of(x):
    """0 read from the data (never folded by XLA), as ``fusion._unpartitioned``'s row index."""
    return (jnp.abs(jnp.ravel(x)[0]) < -1.0).astype(jnp.int32)


def _results(v):
    """A stage's two results: a complex (k/2, S) and a float64 (k - k/2, S) array."""
    a = v
    for k in range(12):
        a = a * v * 0.5 + (0.1 + k * 0.01)
    h = v.shape[0] // 2
    return jax.lax.complex(a[:h], v[:h]), a[h:]


def _write(buf, rows, z):
    return jax.lax.dynamic_update_slice(buf, rows, (z, jnp.int32(0)))


def stage_cond(x, bufs, carried: bool):
    def fn(x, bufs):
        z = _zero_of(x)
        fresh = [jnp.zeros((r.shape[0] + 1, *r.shape[1:]), r.dtype) for r in _results(x)]
        return tuple(_write(b, r, z) for b, r in zip(bufs if carried else fresh,
                                                     _results(x), strict=True))

    p = x[0, 0]
    out = jax.lax.cond(p == p, fn, fn, x, bufs)
    return out, out


def stage_while(x, bufs):
    z = _zero_of(x)

    def body(c):
        i, xx, bs = c
        v = xx + (i * z).astype(xx.dtype)  # reads the index: not hoisted out of the loop
        return i + 1, xx, tuple(_write(b, r, z) for b, r in zip(bs, _results(v), strict=True))

    out = jax.lax.while_loop(lambda c: c[0] < 1 - z, body, (jnp.int32(0), x, bufs))[2]
    return out, out


def runner(stage, rows: int, seeds: int, levels: int, steps: int):
    h = rows // 2

    def step(c, _):
        x, bufs = c
        new = []
        for lv in range(levels):
            out, b = stage(x, bufs[lv])
            new.append(b)
            x = x + 1e-3 * jnp.concatenate([jnp.real(out[0][:h]), out[1][:rows - h]])
        return (x, tuple(new)), None

    @jax.jit
    def f(x):
        b0 = tuple((jnp.zeros((h + 1, seeds), jnp.complex128),
                    jnp.zeros((rows - h + 1, seeds))) for _ in range(levels))
        (x, _), _ = jax.lax.scan(step, (x, b0), None, length=steps)
        return x

    return f


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1000)
    ap.add_argument("--rows", type=int, default=4)
    ap.add_argument("--levels", type=int, default=6)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    x = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (args.rows, args.seeds)))
    sizes = (args.rows, args.seeds, args.levels, args.steps)
    fs = {"cond": runner(lambda x, b: stage_cond(x, b, False), *sizes),
          "cond+carried": runner(lambda x, b: stage_cond(x, b, True), *sizes),
          "while": runner(stage_while, *sizes)}
    ref = None
    for name, f in fs.items():
        hlo = f.lower(x).compile().as_text()
        got = np.asarray(f(x))
        ref = got if ref is None else ref
        print(f"{name:13s} copies {hlo.count(' copy('):3d}, broadcast kernels "
              f"{hlo.count('wrapped_broadcast.'):3d}, same result {np.array_equal(got, ref)}")
    cpu: dict = {n: [] for n in fs}
    for r in range(args.repeats):
        for name, f in (list(fs.items()) if r % 2 == 0 else list(fs.items())[::-1]):
            c = time.process_time()
            f(x).block_until_ready()
            cpu[name].append((time.process_time() - c) / args.steps * 1e6)
    for name, v in cpu.items():
        print(f"{name:13s} us per step (process CPU): median {np.median(v):7.2f}, "
              f"min {np.min(v):7.2f}, median / cond {np.median(v) / np.median(cpu['cond']):.3f}")


if __name__ == "__main__":
    main()
