"""The seeds-last fast path of Monte Carlo runs, derived from a filter's per-seed step.

- ``run``: ``seeds_last_of(estimator)`` (the transformation), ``run_seeds_last`` (one scan
  over blocks of time steps, seeds-first arrays in and out);
- ``entrywise``: a per-seed jaxpr evaluated entry by entry on (S,) arrays, constants folded,
  with rules for the small fixed-size linear algebra and control flow; any other equation
  under ``vmap`` over the seeds;
- ``entries``: the constant-folding arithmetic of those entries.

The XLA:CPU scheduling (``staged``, with the compiler facts it rests on) is
``jaxobs._fastpath.fusion``, applied on the CPU backend only.
"""
