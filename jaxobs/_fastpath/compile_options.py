"""XLA:CPU compile options of jaxobs' programs, applied on the CPU backend only.

``cpu_jit(fun, options, **jit_kwargs)`` is ``jax.jit(fun, **jit_kwargs)`` whose programs are
compiled with ``options`` (XLA debug options by name, ``jax.jit``'s ``compiler_options``) when
they run on the CPU backend, and with none on any other. Options only act on the outermost
jit: one called inside another program's trace is compiled as part of that program.

``ELEMENTAL_EMITTERS``: XLA:CPU's older elemental IR emitters for the fused loops instead of
its fusion emitters (the default in jaxlib 0.10.2). Measured with jax and jaxlib 0.10.2
(2-core AMD EPYC, AVX2), process CPU, two runs of each:

- The MHE's programs are thousands of small fusions (``run_mhe_batched`` on the arm at MHE
  dt 0.1: about 11,800 lines of optimized HLO, 510 fused computations). Their XLA compile
  took 9.6 s with the fusion emitters and 5.1 s without; the first call of
  ``run_mhe_batched`` for 64 seeds at dt 0.05 (trace, lowering, compile, run) 17.0-17.3 s
  against 11.2-12.2 s, its later runs 0.37-0.56 s either way, the estimates equal to the last
  bit.
- The seeds-last fast paths keep the default: the fused Monte Carlo pass of the EKF ran about
  7% slower without the fusion emitters, for about 0.4 s less compilation.

On another jax version these figures need measuring again.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax

ELEMENTAL_EMITTERS = {"xla_cpu_use_fusion_emitters": False}


def cpu_jit(fun: Callable, options: dict, **jit_kwargs) -> Callable:
    """``jax.jit(fun, **jit_kwargs)``, compiled with ``options`` on the CPU backend (module
    docstring). The backend is read at the first call (importing a module starts no backend);
    a call on traced arguments (inside another jit, where jax refuses options, or under a
    transformation) runs the plain ``jax.jit``."""
    plain = jax.jit(fun, **jit_kwargs)
    with_options = jax.jit(fun, compiler_options=dict(options), **jit_kwargs)

    @functools.wraps(fun)
    def call(*args, **kwargs):
        traced = any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves((args, kwargs)))
        if traced or jax.default_backend() != "cpu":
            return plain(*args, **kwargs)
        return with_options(*args, **kwargs)

    return call
