"""XLA:CPU scheduling of seeds-last computations, below every package that uses it.

- ``fusion``: ``staged`` (a jaxpr re-evaluated with a fusion plan), ``materialize``,
  ``stack_rows``, with the compiler facts they rest on and the JAX versions measured;
- ``trig``: vectorized float64 sin/cos for it.

Used by the estimators' seeds-last path (``jaxobs.estimators._batching``) and by
``jaxobs.simulate``, on the CPU backend only (each caller checks ``jax.default_backend()``).
"""
