"""The seeds-last runner's time blocks: whole blocks against a clamped last block, in one process.

``run_seeds_last`` transposes y and x_hat block by block (``_batching.run.block_size``): where
N+1 has a divisor near ``TIME_CHUNK`` every block is whole; otherwise the last block is clamped
and every block's write reads back the rows it keeps. This times the same estimator on the
same measurements cut to N+1 = 2001 samples (blocks of 87) and 2003 (a prime: blocks of 128, the
last clamped), interleaved run by run, by process CPU per seed-step (medians and minima of
``--repeats``): the ratio is what whole blocks save, the other processes of a loaded machine
weighing on both sides alike.

    python benchmarks/time_blocks.py [--seeds 1000] [--repeats 9] [--which ekf,ukf,nlpv]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time
from pathlib import Path

import jax
import numpy as np

import jaxobs  # noqa: F401  (float64)
from jaxobs.estimators import run_seeds_last
from jaxobs.estimators._batching.run import TIME_CHUNK, block_size
from jaxobs.memory import keep_freed_memory
from jaxobs.simulate import paper_scenario, simulate

LENGTHS = (2001, 2003)


def fast_estimator(name: str, scenario):
    """The seeds-last estimator of ``name`` (ekf, ukf, nlpv), as ``benchmarks/run_all.py``."""
    if name == "ukf":
        from jaxobs.estimators.ekf import config_for
        from jaxobs.estimators.ukf import ukf_seeds_last

        return ukf_seeds_last(scenario.system, config_for(scenario))
    spec = importlib.util.spec_from_file_location("_bench_ekf", Path(__file__).with_name("ekf.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module._builders(name, scenario, "tsit5")[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--which", default="ekf,ukf,nlpv")
    args = ap.parse_args()
    keep_freed_memory()
    print(f"jax {jax.__version__}, load average {os.getloadavg()[0]:.2f}")
    for name in args.which.split(","):
        sc = paper_scenario(t_final=(max(LENGTHS) - 1) * 1e-3,
                            noise_maps="shared" if name == "nlpv" else "separate")
        tr = simulate(sc, args.seeds)
        est = fast_estimator(name, sc)
        runs = {n: (lambda n=n, est=est, tr=tr:
                    run_seeds_last(est, tr.y[:, :n], tr.t[:n], None).x_hat) for n in LENGTHS}
        for fn in runs.values():
            jax.block_until_ready(fn())  # compile
        cpu: dict = {n: [] for n in LENGTHS}
        for _ in range(args.repeats):
            for n, fn in runs.items():
                c0 = time.process_time()
                jax.block_until_ready(fn())
                cpu[n].append((time.process_time() - c0) / (args.seeds * n) * 1e9)
        med = {n: float(np.median(v)) for n, v in cpu.items()}
        low = {n: min(v) for n, v in cpu.items()}
        for n in LENGTHS:
            size, whole = block_size(n, TIME_CHUNK)
            print(f"{name}: N+1={n}: blocks of {size} ({'whole' if whole else 'last clamped'}): "
                  f"{med[n]:.1f} ns CPU per seed-step (min {low[n]:.1f})")
        a, b = LENGTHS
        print(f"{name}: whole / clamped: {med[a] / med[b]:.3f} by the median, "
              f"{low[a] / low[b]:.3f} by the minimum")


if __name__ == "__main__":
    main()
