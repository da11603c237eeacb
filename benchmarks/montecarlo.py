"""The whole `jaxobs montecarlo --estimator ekf` command against its estimator and a plain vmap.

Runs ``python -m jaxobs montecarlo --estimator ekf --seeds S --out <tmp>.json`` ``--repeats``
times (a fresh process each: imports, compilation, truth simulation, estimation, statistics and
the JSON all included) and prints, as medians:

- the command's wall time and its estimator's own time (``estimator_seconds`` of the same JSON),
  with their ratio (target <= 2.5);
- a plain ``vmap`` of the per-seed EKF (``base.run_batched``, the usual way to batch a JAX filter)
  over the same S seeds, timed on the first ``--baseline-steps`` steps and scaled to the
  command's S x N seed-steps (ns per seed-step times seed-steps), and the ratio of the command's
  wall time to it (target <= 0.2).

    python benchmarks/montecarlo.py [--seeds 4000] [--t-final 15] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import jaxobs  # noqa: F401  (float64)
from jaxobs.estimators import ekf as E
from jaxobs.estimators.base import run_batched
from jaxobs.simulate import paper_scenario, simulate


def command_runs(seeds: int, t_final: float, repeats: int) -> list[tuple[float, dict]]:
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "mc.json"
        for _ in range(repeats):
            w0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "jaxobs", "montecarlo", "--estimator", "ekf",
                            "--seeds", str(seeds), "--t-final", str(t_final), "--out", str(out)],
                           check=True, env=env, stdout=subprocess.DEVNULL)
            runs.append((time.perf_counter() - w0, json.loads(out.read_text())))
    return runs


def plain_vmap_ns(seeds: int, steps: int, repeats: int) -> float:
    """ns per seed-step of ``run_batched`` (vmap of the per-seed EKF) on ``steps`` steps."""
    sc = paper_scenario(t_final=steps * 1e-3)
    traj = simulate(sc, seeds)
    ekf = E.ekf(sc.system, E.config_for(sc))
    jax.block_until_ready(run_batched(ekf, traj.y, traj.t, traj.u).x_hat)  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run_batched(ekf, traj.y, traj.t, traj.u).x_hat)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) / (seeds * (steps + 1)) * 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4000)
    ap.add_argument("--t-final", type=float, default=15.0)
    ap.add_argument("--baseline-steps", type=int, default=1500)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    load = os.getloadavg()[0]
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, {os.cpu_count()} cpus, "
          f"load average {load:.2f}")
    runs = command_runs(args.seeds, args.t_final, args.repeats)
    wall = float(np.median([w for w, _ in runs]))
    med = {k: float(np.median([r[k] for _, r in runs]))
           for k in ("wall_seconds", "estimator_seconds", "compile_seconds", "simulate_seconds",
                     "metrics_seconds")}
    seed_steps = args.seeds * round(args.t_final / 1e-3)
    plain_ns = plain_vmap_ns(args.seeds, min(args.baseline_steps, round(args.t_final / 1e-3)),
                             args.repeats)
    plain_s = plain_ns * seed_steps * 1e-9
    print(f"jaxobs montecarlo --estimator ekf --seeds {args.seeds} --t-final {args.t_final:g} "
          f"(median of {args.repeats} processes)")
    print(f"  command wall       : {wall:8.2f} s  ({wall / seed_steps * 1e9:6.1f} ns/seed-step)")
    print(f"  inside (JSON)      : wall {med['wall_seconds']:.2f} s = estimator "
          f"{med['estimator_seconds']:.2f} + compile {med['compile_seconds']:.2f} + simulate "
          f"{med['simulate_seconds']:.2f} + metrics {med['metrics_seconds']:.2f} + rest")
    print(f"  plain vmap EKF     : {plain_s:8.2f} s  ({plain_ns:6.1f} ns/seed-step on "
          f"{args.baseline_steps} steps, scaled to {seed_steps:.3g} seed-steps)")
    print(f"  command / estimator: {wall / med['estimator_seconds']:6.2f}x   (target <= 2.5)")
    print(f"  command / plain    : {wall / plain_s:6.3f}x   (target <= 0.2)")


if __name__ == "__main__":
    main()
