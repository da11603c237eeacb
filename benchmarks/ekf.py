"""Monte Carlo throughput of the EKF (and the NLPV observer): plain ``vmap`` vs the seeds-last path.

The baseline, measured in the same run: the plain ``Estimator`` (a jacfwd EKF, one seed per
scan) under ``jax.vmap`` over seeds (``base.run_batched``), the usual way to batch a JAX filter.
The fast path: ``run_seeds_last`` of the seeds-last estimator. Both run the paper scenario
(paper noise convention, Q = 0.1 dt I intensity, R = 0.1 I, P0 = I, x0_hat = 0, no input term
since u = 0). Figures: ns per seed-step, medians of ``--repeats`` runs after a warm-up run (so
compilation is excluded), wall clock and process CPU time; the ratio; the largest |difference|
of the estimates over the baseline's steps.

    python benchmarks/ekf.py [--seeds 1000] [--steps 15000] [--baseline-steps 1500]
                             [--repeats 3] [--which ekf,ekf-cd,nlpv] [--solver tsit5]
                             [--default-allocator]

The baseline is timed on the first ``--baseline-steps`` steps (its cost per step is constant;
the full 15000 would take minutes per repeat); the fast path on all ``--steps``, as one batch of
``--seeds`` and as chunks of 256 seeds one after another (a cache-sized batch). Both sides run
after ``jaxobs.memory.keep_freed_memory()`` (``--default-allocator``: without): a run's output
then reuses the previous run's buffer, as the baseline's smaller one does anyway.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

import jaxobs  # noqa: F401  (float64)
from jaxobs.estimators import ekf as E
from jaxobs.estimators._batching.run import run_seeds_last
from jaxobs.estimators.base import run_batched
from jaxobs.memory import keep_freed_memory
from jaxobs.simulate import paper_scenario, simulate


def _time(fn, repeats: int):
    jax.block_until_ready(fn())  # warm-up: compile
    wall, cpu = [], []
    out = None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn())
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu)), out


def _builders(name: str, scenario, solver: str):
    if name in ("ekf", "ekf-cd"):
        cfg = E.config_for(scenario, solver=solver)
        if name == "ekf":
            return E.ekf(scenario.system, cfg), E.ekf_seeds_last(scenario.system, cfg)
        return E.ekf_cd(scenario.system, cfg), E.ekf_cd_seeds_last(scenario.system, cfg)
    from jaxobs.estimators import nlpv as NL
    from jaxobs.systems.two_link_arm import arm_nlpv

    emb = arm_nlpv(noise="separate")
    design = NL.paper_gains_design(emb)
    cfg = NL.nlpv_config(scenario.dt, solver=solver)
    return (NL.nlpv_observer(emb, design, cfg, use_input=False),
            NL.nlpv_observer_seeds_last(emb, design, cfg, use_input=False))


def bench(name: str, seeds: int, steps: int, base_steps: int, repeats: int,
          solver: str) -> None:
    dt = 1e-3
    # the NLPV observer on the NLPV section's shared noise (its gains cancel that noise)
    sc = paper_scenario(t_final=steps * dt, noise_maps="shared" if name == "nlpv" else "separate")
    traj = simulate(sc, seeds)
    plain, fast = _builders(name, sc, solver)
    nb = base_steps + 1
    y_b, t_b, u_b = traj.y[:, :nb], traj.t[:nb], traj.u[:nb]
    pw, pc, p_out = _time(lambda: run_batched(plain, y_b, t_b, u_b).x_hat, repeats)
    fw, fc, f_out = _time(lambda: run_seeds_last(fast, traj.y, traj.t, None).x_hat, repeats)
    diff = float(np.max(np.abs(np.asarray(p_out) - np.asarray(f_out[:, :nb]))))
    chunk = min(256, seeds)
    parts = [traj.y[i:i + chunk] for i in range(0, seeds, chunk)]
    cw, cc, _ = _time(lambda: [run_seeds_last(fast, part, traj.t, None).x_hat
                               for part in parts], repeats)
    p_ns, f_ns = pw / (seeds * nb) * 1e9, fw / (seeds * (steps + 1)) * 1e9
    print(f"{name}: seeds={seeds}, fast steps={steps}, baseline steps={base_steps}, "
          f"median of {repeats}" + ("" if name == "ekf" else f", solver {solver}"))
    print(f"  plain vmap(jacfwd) : {p_ns:8.1f} ns/seed-step wall  "
          f"({pc / (seeds * nb) * 1e9:8.1f} cpu)")
    print(f"  seeds-last fast    : {f_ns:8.1f} ns/seed-step wall  "
          f"({fc / (seeds * (steps + 1)) * 1e9:8.1f} cpu)   {fw:.2f} s per run")
    print(f"  ... in chunks of {chunk}: {cw / (seeds * (steps + 1)) * 1e9:8.1f} ns/seed-step wall  "
          f"({cc / (seeds * (steps + 1)) * 1e9:8.1f} cpu)")
    cpu_ratio = pc / (seeds * nb) / (fc / (seeds * (steps + 1)))
    print(f"  ratio {p_ns / f_ns:5.1f}x (cpu {cpu_ratio:5.1f}x)"
          f"   max |x_hat plain - x_hat fast| = {diff:.2e}")


def size_arguments(doc: str) -> argparse.ArgumentParser:
    """The arguments every full-size filter benchmark takes (seeds, steps, repeats)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=15000)
    ap.add_argument("--baseline-steps", type=int, default=1500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--default-allocator", action="store_true",
                    help="leave the C allocator as it is (default: jaxobs.memory."
                         "keep_freed_memory, for both sides)")
    return ap


def set_allocator(default: bool) -> str:
    """``jaxobs.memory.keep_freed_memory()`` unless ``default``: the timed runs' outputs (64 MB
    at 1000 seeds x 2001 steps) then reuse the previous run's freed buffer instead of a fresh
    mmap faulted in page by page (a 16 MB output, the baselines', is recycled either way). The
    line to print."""
    if default:
        return "allocator: default"
    return ("allocator: freed buffers kept (keep_freed_memory)" if keep_freed_memory()
            else "allocator: default (keep_freed_memory does not apply here)")


def print_machine() -> None:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, {os.cpu_count()} cpus, "
          f"load average {load:.2f}")


def main() -> None:
    ap = size_arguments(__doc__)
    ap.add_argument("--which", default="ekf", help="comma-separated: ekf, ekf-cd, nlpv")
    ap.add_argument("--solver", default="tsit5",
                    help="diffrax solver of ekf-cd and nlpv (default tsit5)")
    args = ap.parse_args()
    allocator = set_allocator(args.default_allocator)  # before JAX starts its threads
    print_machine()
    print(allocator)
    for name in args.which.split(","):
        bench(name.strip(), args.seeds, args.steps, min(args.baseline_steps, args.steps),
              args.repeats, args.solver)


if __name__ == "__main__":
    main()
