"""Time the truth simulation: 1000 seeds x 15000 steps of the paper convention, ns per seed-step.

Both generators: "philox" (the default, ``jaxobs.random``) and "threefry" (the earlier
``jax.random`` path). Baseline in the same run: the same Euler recursion in NumPy, vectorised
over seeds with a Python loop over time (what a hand-written study script does), timed on the
first 1500 steps, each repeat right after the philox run of the same repeat. Each side is
timed in wall-clock time and in process CPU time (the sum over the process's threads: on a
shared machine the CPU time ratio moves less with the load than the wall-clock one), and the
load average is printed beside them.

jaxobs runs on ``--devices`` CPU devices (default one per core, ``jax_num_cpu_devices``), so
``simulate`` gives each device a share of the seeds (``shard_map``, one thread each; the same
bits as one device), after ``jaxobs.memory.keep_freed_memory()`` on both sides
(``--default-allocator``: without), so a repeat reuses the previous repeat's freed result buffers
instead of faulting in 720 MB of fresh pages. The numpy baseline is one thread and stores no
trajectory.

Where the time goes (issue 19; one device, 1000 seeds x 3000 steps, process CPU time on the
2-core machine at a load average of ~4, measured by removing one part at a time): the normal
draws (three Philox2x32-10 words and Box-Muller pairs per step) ~40 ns per seed-step, the Euler
steps of the arm ~31, storing the states and outputs ~35 (stacking x in each block's scan ~10-16
of it, y ~3, the rest the transposes to seeds-first and the writes), and first touching the 48
fresh bytes per seed-step of the results ~23 more with the default allocator (page faults: an
array of ones of that size costs 36 ns per seed-step fresh, 4 reused; with transparent huge
pages, ``GLIBC_TUNABLES=glibc.malloc.hugetlb=1``, 8). Block sizes from 32 to 512 steps, and
writing the blocks in other layouts (per step, or transposed while stacked), were within the
noise (+-5%) of the 64-step blocks. Two devices split the same CPU time over both cores: at a
load of ~3.8, 74-91 ns per seed-step wall against 115-186 on one device (each run's two busy
threads used about equal CPU time). The shard_map replaced the fast path's sharding by
propagation from the seed keys, which on two devices took 2.2x the CPU time (232 against 104 ns
per seed-step for the shard_map, both on two devices, 1000 seeds x 3000 steps, load ~4.8).

Figures of this script (philox line, 1000 seeds x 15000 steps, wall, median of 3; load average
1.5-1.8 at the time, most of it this script): 2 devices 44.3 ns per seed-step (4.41x numpy's
195.0) and 48.1 (3.92x); ``--devices 1`` 91.5 (2.35x); the branch point before the device
split, same conditions, 130.0 (1.52x); ``--default-allocator`` on 2 devices 86.7 (2.36x: every
repeat faults in its 720 MB afresh, both threads at once). With the threefry runs left out of
the loop, 40.8 (4.70x, 5 repeats): a threefry run before each philox repeat costs it ~7 ns.
Earlier, before the block buffers were carried (``simulate.paper_blocks``), at load 2.0-3.4:
``--default-allocator`` 136.6 (1.38x), and the same with transparent huge pages for malloc's
large blocks (``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` in the environment) 101.3 (2.45x).
Under a load of ~3 the 2-device line ranged 1.7x-3.3x from run to run.

    python benchmarks/simulate.py [--seeds 1000] [--repeats 3] [--devices N]
                                  [--default-allocator]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

import jaxobs  # noqa: F401
from jaxobs.memory import keep_freed_memory
from jaxobs.simulate import paper_scenario, simulate
from jaxobs.systems.two_link_arm import ArmParams


def numpy_euler(seeds: int, steps: int, dt: float = 1e-3) -> tuple[float, float]:
    """(wall, process CPU) seconds of ``steps`` Euler steps of the arm for ``seeds`` seeds."""
    p = ArmParams()
    rng = np.random.default_rng(0)
    x = np.ones((seeds, 4))
    t0, c0 = time.perf_counter(), time.process_time()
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
    return time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--devices", type=int, default=os.cpu_count(),
                    help="CPU devices for jaxobs (default: one per core); the seeds are split "
                         "over them, one thread each")
    ap.add_argument("--default-allocator", action="store_true",
                    help="leave the C allocator as it is (default: jaxobs.memory."
                         "keep_freed_memory, for both sides)")
    args = ap.parse_args()
    # before JAX starts: its CPU device count and the allocator its threads use
    jax.config.update("jax_num_cpu_devices", args.devices)
    kept = not args.default_allocator and keep_freed_memory()
    scenarios = {g: paper_scenario(generator=g) for g in ("philox", "threefry")}
    for sc in scenarios.values():
        simulate(sc, args.seeds).x.block_until_ready()  # compile

    def timed(sc) -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        traj = simulate(sc, args.seeds)
        traj.x.block_until_ready()
        for a in (traj.x, traj.y):  # freeing 720 MB is part of the cost (and must not fall
            a.delete()              # into the numpy side's window)
        return time.perf_counter() - t0, time.process_time() - c0

    load0 = os.getloadavg()[0]
    n = paper_scenario().n_steps
    base_steps = n // 10
    runs: dict = {"numpy": [], **{g: [] for g in scenarios}}
    for _ in range(args.repeats):  # interleaved, so that every side sees the same load
        runs["philox"].append(timed(scenarios["philox"]))
        runs["numpy"].append(numpy_euler(args.seeds, base_steps))
        # threefry after numpy: the kernel time of freeing a threefry run's buffers landed in
        # the window of a numpy loop run right after it (+53 ns per seed-step of system time,
        # measured), which made the numpy side look up to 2x slower than alone
        runs["threefry"].append(timed(scenarios["threefry"]))
    med = {g: np.median(v, axis=0) for g, v in runs.items()}  # (wall, cpu) seconds
    np_ns = med.pop("numpy") / (args.seeds * base_steps) * 1e9
    print(f"seeds={args.seeds} steps={n} (paper convention, float64); load average "
          f"{load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end, {os.cpu_count()} CPUs")
    print(f"jaxobs on {jax.device_count()} {jax.devices()[0].platform} device(s); allocator: "
          f"{'freed buffers kept (keep_freed_memory)' if kept else 'default'}")
    for g, sec in med.items():
        ns = sec / (args.seeds * n) * 1e9
        print(f"jaxobs.simulate {g:8s}: wall {ns[0]:7.1f} ns/seed-step ({np_ns[0] / ns[0]:.2f}x "
              f"numpy), process CPU {ns[1]:7.1f} ({np_ns[1] / ns[1]:.2f}x numpy)  [median of "
              f"{args.repeats}, {sec[0]:.2f} s wall]")
    print(f"numpy baseline          : wall {np_ns[0]:7.1f} ns/seed-step, process CPU "
          f"{np_ns[1]:7.1f}  ({base_steps} steps)")


if __name__ == "__main__":
    main()
