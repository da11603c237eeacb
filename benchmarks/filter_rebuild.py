"""Cost of re-running a filter with new noise values: a new ``ekf(system, config)`` per call
against the same estimator object reused (the baseline, measured in the same run).

    python benchmarks/filter_rebuild.py [--steps 1000] [--repeats 5]

The arm's EKF over one trajectory of --steps steps; each call of the first kind builds the
filter with Q scaled by a new factor (same shapes). Before issue 18 the configuration was
closed over, so each new filter compiled again; with Q, R, P0 as pytree leaves it reuses the
compiled run. Figures: median seconds per call over --repeats calls after a warm-up call.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax

import jaxobs  # noqa: F401  (float64)
from jaxobs.estimators import ekf as E
from jaxobs.estimators.base import run
from jaxobs.simulate import paper_scenario, simulate


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    sc = paper_scenario(t_final=args.steps * 1e-3)
    tr = simulate(sc, 1)
    cfg = E.config_for(sc)
    y, t = tr.y[0], tr.t
    reused = E.ekf(sc.system, cfg)

    def timed(make):
        jax.block_until_ready(run(make(1.0), y, t).x_hat)  # warm-up
        out = []
        for i in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(run(make(1.0 + 0.1 * (i + 1)), y, t).x_hat)
            out.append(time.perf_counter() - t0)
        return statistics.median(out)

    base = timed(lambda s: reused)
    fresh = timed(lambda s: E.ekf(sc.system, cfg._replace(Q=s * cfg.Q)))
    print(f"jax {jax.__version__}, load average {os.getloadavg()[0]:.2f}, {args.steps} steps")
    print(f"  same estimator reused     : {base * 1e3:8.2f} ms per run (baseline)")
    print(f"  new ekf() with a new Q    : {fresh * 1e3:8.2f} ms per run")
    print(f"  ratio {fresh / base:.2f}x")


if __name__ == "__main__":
    main()
