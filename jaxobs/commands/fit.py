"""Fit noise covariances to measurements by maximum likelihood through a Kalman-type filter.

    jaxobs fit --system MODULE:FACTORY --data y.npz --params Q,R [--estimator ekf]
               [--x0-hat 0,0] [--P0 1] [--variance V] [--max-iter 500] [--learning-rate 0.05]
               [--out fit.json]

--system and --data as for ``jaxobs estimate`` (the same file formats, ``jaxobs.data``; a
.npz may hold several series (S, N+1, p): their log-likelihoods are summed; a missing output,
an empty or nan cell, is left out of the likelihood, as the filter skips it). --params names
the covariances to learn, a comma-separated subset of Q (the process-noise intensity; per step
for a discrete-time model), R (per sample) and P0; each is a full symmetric positive definite
matrix (log-Cholesky parametrization), started from the scenario's noise statistics (as
``jaxobs estimate`` uses them; a singular Q gets 1e-9 max|Q| I added to start) or --P0.
The optimizer is Adam (``jaxobs.fit.fit``) on the mean -log-likelihood per sample; it stops when
the loss changes by less than --rtol over 20 iterations. The result (the fitted matrices, the
loss curve, iterations, why it stopped) is printed and written as JSON to --out.
"""

from __future__ import annotations

from jaxobs._validation import JaxobsError

LEARNABLE = ("Q", "R", "P0")
FILTERS = ("ekf", "ekf-cd", "iekf", "ukf")


def add_arguments(p):
    import argparse

    from jaxobs.commands._common import add_initial_state_arguments

    p.description = __doc__.strip()
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("--system", default=None, metavar="MODULE:FACTORY",
                   help="a function returning a jaxobs model or Scenario (as jaxobs estimate; "
                        "default: the paper's two-link arm)")
    p.add_argument("--data", required=True, metavar="FILE",
                   help="measurements, .csv or .npz (as jaxobs estimate)")
    p.add_argument("--params", required=True, metavar="NAMES",
                   help="the covariances to learn: a comma-separated subset of Q,R,P0")
    p.add_argument("--estimator", default="ekf", choices=FILTERS, help="the filter")
    add_initial_state_arguments(p)
    p.add_argument("--variance", type=float, default=None,
                   help="noise variance the starting Q, R follow (as jaxobs estimate)")
    p.add_argument("--max-iter", type=int, default=500, help="iterations at most")
    p.add_argument("--learning-rate", type=float, default=0.05, help="Adam's step size")
    p.add_argument("--rtol", type=float, default=1e-7,
                   help="stop when the loss changes by less than this (relative) over 20 "
                        "iterations")
    p.add_argument("--out", default=None, metavar="FILE.json", help="write the result here")


def learnable(text: str) -> tuple[str, ...]:
    """--params: a comma-separated subset of ``LEARNABLE``."""
    names = tuple(v.strip() for v in str(text).split(",") if v.strip())
    bad = [v for v in names if v not in LEARNABLE]
    if not names or bad or len(set(names)) != len(names):
        raise JaxobsError(f"--params: expected distinct names of {','.join(LEARNABLE)}, "
                          f"got {text!r}")
    return names


def run(args) -> int:
    import json

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxobs.commands._common import check_writable
    from jaxobs.commands.estimate import (
        covariance_from_flag,
        estimate_scenario,
        parse_numbers,
    )
    from jaxobs.data import read_measurements, uniform_step
    from jaxobs.estimators import ekf as E
    from jaxobs.estimators import iekf as IE
    from jaxobs.estimators import ukf as UK
    from jaxobs.fit import fit

    names = learnable(args.params)
    out = None if args.out is None else check_writable(args.out)
    if out is not None and out.suffix.lower() != ".json":
        raise JaxobsError(f"--out: expected a .json file, got {str(out)!r}")
    probe = read_measurements(args.data, missing=True)
    dt = uniform_step(probe.t, what=f"--data {args.data!r}", needs="jaxobs fit")
    scenario = estimate_scenario(args.system, dt, (probe.t.size - 1) * dt, args.variance)
    system = scenario.system
    data = read_measurements(args.data, system, missing=True)
    n = system.n_states
    P0 = None if args.P0 is None else covariance_from_flag("--P0", args.P0, n)
    cfg = E.config_for(scenario, P0=P0, use_input=data.u is not None)
    x0 = np.zeros(n) if args.x0_hat is None else parse_numbers("--x0-hat", args.x0_hat, (n,))
    start = {}
    for name in names:
        m = np.asarray(getattr(cfg, name), dtype=float)
        if np.linalg.eigvalsh(m).min() <= 0:
            m = m + 1e-9 * max(float(np.max(np.abs(m))), 1.0) * np.eye(m.shape[0])
        start[name] = m
    build = {"ekf": E.ekf, "ekf-cd": E.ekf_cd, "iekf": IE.iekf, "ukf": UK.ukf}[args.estimator]
    est = build(system, cfg)
    t = jnp.asarray(data.t - data.t[0])
    u = None if data.u is None else jnp.asarray(data.u)
    y = np.asarray(data.y)  # concrete: a NaN (missing output) is left out of the likelihood
    n_samples = y.shape[0] * y.shape[1]

    def loglik(params, _):
        # y stays concrete inside the jitted step (a NaN is then a missing output whose density
        # the filter leaves out, ``base.extras_for``); what involves params is still traced
        with jax.ensure_compile_time_eval():
            return jnp.sum(E.log_likelihood(est.with_config(**params), y, t, u, x0)) / n_samples

    res = fit(loglik, start, None, kinds={k: "covariance" for k in names},
              learning_rate=args.learning_rate, max_iter=args.max_iter, rtol=args.rtol,
              print_every=max(1, args.max_iter // 20))
    fitted = {k: np.asarray(v).tolist() for k, v in res.params.items()}
    for k, v in fitted.items():
        print(f"{k} = {np.array2string(np.asarray(v), precision=6)}")
    print(f"-log-likelihood per sample {res.losses[0]:.6g} -> {res.losses[-1]:.6g} in "
          f"{res.iterations} iterations ({res.reason})")
    if out is not None:
        out.write_text(json.dumps({"estimator": args.estimator, "params": fitted,
                                   "losses": res.losses.tolist(), "iterations": res.iterations,
                                   "converged": res.converged, "reason": res.reason}, indent=1))
        print(f"-> {out}")
    return 0
