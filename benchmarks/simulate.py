"""Time the truth simulation: 1000 seeds x 15000 steps of the paper convention, ns per seed-step.

Both generators: "philox" (the default, ``jaxobs.random``) and "threefry" (the earlier
``jax.random`` path). Baseline in the same run: the same Euler recursion in NumPy, vectorised
over seeds with a Python loop over time (what a hand-written study script does), timed on the
first 1500 steps.

    python benchmarks/simulate.py [--seeds 1000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import jaxobs  # noqa: F401
from jaxobs.simulate import paper_scenario, simulate
from jaxobs.systems.two_link_arm import ArmParams


def numpy_euler(seeds: int, steps: int, dt: float = 1e-3) -> float:
    p = ArmParams()
    rng = np.random.default_rng(0)
    x = np.ones((seeds, 4))
    t0 = time.perf_counter()
    for _ in range(steps):
        w = rng.normal(size=(seeds, 6)) * np.sqrt(0.1)
        q1, q2, dq1, dq2 = x.T
        c, s = np.cos(q1 - q2), np.sin(q1 - q2)
        h = p.p1 * p.p3 - p.p2**2 * c**2
        g1 = -p.p4 * np.sin(q1) - (p.p2 * s * dq2**2 + p.p6 * dq1)
        g2 = -p.p5 * np.sin(q2) - (-p.p2 * s * dq1**2 + p.p6 * (dq2 - dq1))
        dd1 = (p.p3 * g1 - p.p2 * c * g2) / h
        dd2 = (-p.p2 * c * g1 + p.p1 * g2) / h
        f = np.stack([dq1, dq2, dd1, dd2], axis=1)
        x = x + dt * (f + w[:, :4])
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    def timed(generator: str) -> float:
        sc = paper_scenario(generator=generator)
        simulate(sc, args.seeds).x.block_until_ready()  # compile
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            simulate(sc, args.seeds).x.block_until_ready()
            times.append(time.perf_counter() - t0)
        return float(np.median(times))

    n = paper_scenario().n_steps
    med = {g: timed(g) for g in ("philox", "threefry")}
    base_steps = n // 10
    base = [numpy_euler(args.seeds, base_steps) for _ in range(args.repeats)]
    np_ns = np.median(base) / (args.seeds * base_steps) * 1e9
    print(f"seeds={args.seeds} steps={n} (paper convention, float64)")
    for g, sec in med.items():
        ns = sec / (args.seeds * n) * 1e9
        print(f"jaxobs.simulate {g:8s}: {ns:8.1f} ns/seed-step  (median of {args.repeats}, "
              f"{sec:.2f} s total; {np_ns / ns:.2f}x the numpy baseline)")
    print(f"numpy baseline          : {np_ns:8.1f} ns/seed-step  ({base_steps} steps)")


if __name__ == "__main__":
    main()
