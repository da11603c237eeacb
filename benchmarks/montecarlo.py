"""The whole `jaxobs montecarlo --estimator ekf` command against its estimator and a plain vmap.

Runs ``python -m jaxobs montecarlo --estimator ekf --seeds S --out <tmp>.json`` ``--repeats``
times (a fresh process each: imports, compilation, truth simulation, estimation, statistics and
the JSON all included) and prints, as medians:

- the command's wall time and its estimator's own time, with their ratio (target <= 2.5). The
  command runs the EKF fused with the truth and the errors (one pass per chunk,
  ``study.montecarlo.fused_errors``), so its JSON has no estimator time of its own
  (``estimator_seconds`` is null, ``pass_seconds`` is the pass): the estimator's own time is
  measured here, in this process, right after each command (the same load), as the command
  runs it unfused (``compiled_runner``: the seeds-last EKF compiled for the unfused command's
  chunk, ``DEFAULT_CHUNK`` = 500 seeds, on one device, whatever chunk the fused command ran) on
  --baseline-steps steps of simulated measurements (the median of 3 runs: a single one moved
  by up to 2x at load 3-4), scaled to the command's seed-steps; a JSON
  that has ``estimator_seconds`` (an unfused run) is used as it is;
- a plain ``vmap`` of the per-seed EKF (``base.run_batched``, the usual way to batch a JAX filter)
  over the same S seeds, timed on the first ``--baseline-steps`` steps and scaled to the
  command's S x N seed-steps (ns per seed-step times seed-steps), and the ratio of the command's
  wall time to it (target <= 0.2).

Each run is printed with the load average at its start and its process CPU time beside the
wall time (the estimator's too): on a shared machine the CPU ratio moves less with the load.
The command splits each chunk's seeds over one JAX CPU device per core by default
(``--cpu-devices``, ``parallel.per_device``); every repeat also runs it with ``--cpu-devices 1``
(one device, as the estimator alone here runs), in alternating order, and both are printed.
``--cache`` adds two runs with JAX's persistent compilation cache (a second run's figure; the
headline is always the cold run without one).

The command's time stage by stage (imports, set-up, compilation, passes, teardown):
``benchmarks/montecarlo_stages.py``.

    python benchmarks/montecarlo.py [--seeds 4000] [--t-final 15] [--repeats 3] [--no-fuse]
                                    [--chunk N] [--cache]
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
from jaxobs.study.montecarlo import DEFAULT_CHUNK


def command_runs(seeds: int, t_final: float, repeats: int, extra: tuple = (),
                 cache: str | None = None) -> list[tuple[float, dict]]:
    """``repeats`` fresh processes of the command: [(wall seconds, JSON with "cpu_seconds",
    the child's user + system CPU time, added)]. ``cache``: JAX's persistent compilation cache
    in that folder (JAX_COMPILATION_CACHE_DIR)."""
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    if cache is not None:
        env["JAX_COMPILATION_CACHE_DIR"] = cache
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "mc.json"
        for _ in range(repeats):
            before = os.times()
            w0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "jaxobs", "montecarlo", "--estimator", "ekf",
                            "--seeds", str(seeds), "--t-final", str(t_final), "--out", str(out),
                            *extra],
                           check=True, env=env, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - w0
            after = os.times()
            cpu = (after.children_user - before.children_user
                   + after.children_system - before.children_system)
            runs.append((wall, {**json.loads(out.read_text()), "cpu_seconds": cpu}))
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


def estimator_ns(seeds: int, chunk: int, steps: int, repeats: int) -> tuple[float, float]:
    """ns per seed-step of the EKF alone as the unfused command runs it (``compiled_runner`` on
    chunks of ``chunk`` seeds), on ``steps`` steps: (wall, process CPU) medians."""
    from jaxobs.study.montecarlo import compiled_runner

    sc = paper_scenario(t_final=steps * 1e-3)
    chunk = min(chunk, seeds)
    traj = simulate(sc, chunk)
    est = E.ekf_seeds_last(sc.system, E.config_for(sc))
    run, _ = compiled_runner(est, traj.t, None, chunk, sc.system.n_outputs)
    run(traj.y)
    times, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        run(traj.y)
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    scale = 1e9 / (chunk * (steps + 1))
    return float(np.median(times)) * scale, float(np.median(cpus)) * scale


def summary(label: str, runs: list, est_runs: list, seed_steps: int,
            base_steps: int) -> float:
    """Print one variant's runs (each command beside the estimator alone measured right after it)
    and their medians; returns the median wall time."""
    print(f"{label}:")
    for (w, r), (e_ns, e_cpu) in zip(runs, est_runs or [(None, None)] * len(runs), strict=True):
        est = ""
        if e_ns is not None:
            e_s, e_c = e_ns * seed_steps * 1e-9, e_cpu * seed_steps * 1e-9
            est = (f"; estimator alone {e_s:5.2f} s (cpu {e_c:5.2f}): {w / e_s:4.2f}x wall, "
                   f"{r['cpu_seconds'] / e_c:4.2f}x cpu")
        print(f"  load {r['load']:4.2f}: command {w:6.2f} s (cpu {r['cpu_seconds']:6.2f}; pass "
              f"{r['pass_seconds'] or r['estimator_seconds']:5.2f}, compile "
              f"{r['compile_seconds']:4.2f}){est}")
    wall = float(np.median([w for w, _ in runs]))
    cpu = float(np.median([r["cpu_seconds"] for _, r in runs]))
    med = {k: (float(np.median([r[k] for _, r in runs])) if runs[0][1].get(k) is not None
               else None)
           for k in ("wall_seconds", "estimator_seconds", "compile_seconds", "simulate_seconds",
                     "metrics_seconds", "pass_seconds")}
    if med["estimator_seconds"] is None:  # fused: the estimator alone, measured here
        est_s = float(np.median([e for e, _ in est_runs])) * seed_steps * 1e-9
        est_cpu = float(np.median([c for _, c in est_runs])) * seed_steps * 1e-9
        est_how = (f"measured here after each command, median of 3 runs of {base_steps} steps, "
                   "scaled")
    else:
        est_s, est_cpu, est_how = med["estimator_seconds"], None, "the JSON's estimator_seconds"
    print(f"  command wall       : {wall:8.2f} s  ({wall / seed_steps * 1e9:6.1f} ns/seed-step; "
          f"cpu {cpu:.2f} s)")
    if med["pass_seconds"] is not None:
        print(f"  inside (JSON)      : wall {med['wall_seconds']:.2f} s = fused pass (truth, "
              f"estimator, errors) {med['pass_seconds']:.2f} + compile "
              f"{med['compile_seconds']:.2f} + rest")
    else:
        print(f"  inside (JSON)      : wall {med['wall_seconds']:.2f} s = estimator "
              f"{med['estimator_seconds']:.2f} + compile {med['compile_seconds']:.2f} + simulate "
              f"{med['simulate_seconds']:.2f} + metrics {med['metrics_seconds']:.2f} + rest")
    print(f"  estimator alone    : {est_s:8.2f} s  ({est_how}"
          + (f"; cpu {est_cpu:.2f} s)" if est_cpu is not None else ")"))
    print(f"  command / estimator: {wall / est_s:6.2f}x   (target <= 2.5)"
          + (f"; cpu {cpu / est_cpu:.2f}x" if est_cpu is not None else ""))
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4000)
    ap.add_argument("--t-final", type=float, default=15.0)
    ap.add_argument("--baseline-steps", type=int, default=1500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=None,
                    help="pass --chunk to the command (default: the command's own, 500 seeds per "
                         "device for the fused pass; --chunk 500 is the default before that)")
    ap.add_argument("--no-fuse", action="store_true",
                    help="run the command with --no-fuse (three timed steps per chunk)")
    ap.add_argument("--cache", action="store_true",
                    help="then two more runs with JAX's persistent compilation cache in a fresh "
                         "folder: the first writes it (cold), the second reads it (beside the "
                         "figure above, which is always without a cache)")
    args = ap.parse_args()
    load = os.getloadavg()[0]
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, {os.cpu_count()} cpus, "
          f"load average {load:.2f}")
    base_steps = min(args.baseline_steps, round(args.t_final / 1e-3))
    seed_steps = args.seeds * round(args.t_final / 1e-3)
    variants = [("default: one CPU device per core", ()),
                ("--cpu-devices 1", ("--cpu-devices", "1"))]
    flags = (("--no-fuse",) if args.no_fuse else ()) + (
        ("--chunk", str(args.chunk)) if args.chunk else ())
    runs = {v: [] for v, _ in variants}
    est_runs = {v: [] for v, _ in variants}
    for rep in range(args.repeats):  # the estimator alone right after each command: same load
        for label, devices in (variants if rep % 2 == 0 else variants[::-1]):
            load = os.getloadavg()[0]
            (w, r), = command_runs(args.seeds, args.t_final, 1, flags + devices)
            runs[label].append((w, {**r, "load": load}))
            if r.get("estimator_seconds") is None:  # the unfused command's chunk, as before
                est_runs[label].append(estimator_ns(args.seeds, DEFAULT_CHUNK, base_steps, 3))
    print(f"jaxobs montecarlo --estimator ekf --seeds {args.seeds} --t-final {args.t_final:g} "
          f"(median of {args.repeats} processes)")
    walls = {label: summary(label, runs[label], est_runs[label], seed_steps, base_steps)
             for label, _ in variants}
    plain_ns = plain_vmap_ns(args.seeds, base_steps, args.repeats)
    plain_s = plain_ns * seed_steps * 1e-9
    print(f"plain vmap EKF       : {plain_s:8.2f} s  ({plain_ns:6.1f} ns/seed-step on "
          f"{args.baseline_steps} steps, scaled to {seed_steps:.3g} seed-steps)")
    for label, wall in walls.items():
        print(f"command / plain      : {wall / plain_s:6.3f}x   (target <= 0.2; {label})")
    if args.cache:
        with tempfile.TemporaryDirectory() as cache:
            for what in ("cold, writes the cache", "reads the cache"):
                load = os.getloadavg()[0]
                (w, r), = command_runs(args.seeds, args.t_final, 1, flags, cache)
                print(f"persistent cache ({what}): load {load:4.2f}: command {w:6.2f} s (cpu "
                      f"{r['cpu_seconds']:6.2f}; compile {r['compile_seconds']:4.2f})")
    print(f"load average after   : {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
