"""Monte Carlo throughput of the UKF and the iterated EKF: plain ``vmap`` vs the seeds-last path.

A sibling of ``benchmarks/ekf.py``, measured the same way. The baseline, in the same run: the
plain ``Estimator`` (``ukf.ukf`` / ``iekf.iekf``, one seed per scan) under ``jax.vmap`` over seeds
(``base.run_batched``). The fast path: ``run_seeds_last`` of ``ukf_seeds_last`` /
``iekf_seeds_last``. Both run the paper scenario (paper noise, Q = 0.1 dt I intensity, i.e.
0.1 dt^2 I per step, R = 0.1 I, P0 = I, x0_hat = 0, no input term since u = 0). Figures: ns per
seed-step, medians of ``--repeats`` runs after a warm-up (compilation excluded), wall clock and
process CPU time; the ratio; the largest |difference| of the estimates over the baseline's steps.

    python benchmarks/ukf.py [--seeds 1000] [--steps 15000] [--baseline-steps 1500]
                             [--repeats 3] [--which ukf,iekf] [--iterations 2]

The baseline is timed on the first ``--baseline-steps`` steps (its cost per step is constant);
the fast path on all ``--steps``.
"""

from __future__ import annotations

import os
import sys

import numpy as np

import jaxobs  # noqa: F401  (float64)
from jaxobs.estimators._batching.run import run_seeds_last
from jaxobs.estimators.base import run_batched
from jaxobs.estimators.ekf import config_for
from jaxobs.estimators.iekf import iekf, iekf_seeds_last
from jaxobs.estimators.ukf import ukf, ukf_seeds_last
from jaxobs.simulate import paper_scenario, simulate

# the sibling benchmark's timer (warm-up, medians), its size arguments and machine line
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ekf import _time, print_machine, set_allocator, size_arguments  # noqa: E402


def bench(name: str, seeds: int, steps: int, base_steps: int, repeats: int,
          iterations: int) -> tuple[float, float]:
    sc = paper_scenario(t_final=steps * 1e-3)
    traj = simulate(sc, seeds)
    cfg = config_for(sc)
    if name == "ukf":
        plain, fast, label = ukf(sc.system, cfg), ukf_seeds_last(sc.system, cfg), "ukf"
    else:
        plain, fast = iekf(sc.system, cfg, iterations), iekf_seeds_last(sc.system, cfg, iterations)
        label = f"iekf ({iterations} Gauss-Newton iterations)"
    nb = base_steps + 1
    y_b, t_b, u_b = traj.y[:, :nb], traj.t[:nb], traj.u[:nb]
    pw, pc, p_out = _time(lambda: run_batched(plain, y_b, t_b, u_b).x_hat, repeats)
    fw, fc, f_out = _time(lambda: run_seeds_last(fast, traj.y, traj.t, None).x_hat, repeats)
    diff = float(np.max(np.abs(np.asarray(p_out) - np.asarray(f_out[:, :nb]))))
    p_ns, f_ns = pw / (seeds * nb) * 1e9, fw / (seeds * (steps + 1)) * 1e9
    pc_ns, fc_ns = pc / (seeds * nb) * 1e9, fc / (seeds * (steps + 1)) * 1e9
    print(f"{label}: seeds={seeds}, fast steps={steps}, baseline steps={base_steps}, "
          f"median of {repeats}")
    print(f"  plain vmap      : {p_ns:8.1f} ns/seed-step wall  ({pc_ns:8.1f} cpu)")
    print(f"  seeds-last fast : {f_ns:8.1f} ns/seed-step wall  ({fc_ns:8.1f} cpu)   "
          f"{fw:.2f} s per run")
    print(f"  ratio {p_ns / f_ns:5.1f}x (cpu {pc_ns / fc_ns:5.1f}x)   "
          f"max |x_hat plain - x_hat fast| = {diff:.2e}")
    return p_ns / f_ns, pc_ns / fc_ns


def main() -> None:
    ap = size_arguments(__doc__)
    ap.add_argument("--which", default="ukf,iekf", help="comma-separated: ukf, iekf")
    ap.add_argument("--iterations", type=int, default=2, help="IEKF Gauss-Newton iterations")
    args = ap.parse_args()
    allocator = set_allocator(args.default_allocator)  # before JAX starts its threads
    print_machine()
    print(allocator)
    for name in args.which.split(","):
        bench(name.strip(), args.seeds, args.steps, min(args.baseline_steps, args.steps),
              args.repeats, args.iterations)


if __name__ == "__main__":
    main()
