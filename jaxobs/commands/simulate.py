"""Simulate the paper's two-link arm over noise seeds and save t, x, y to an .npz file."""

from __future__ import annotations

import time

import numpy as np

from jaxobs.commands._common import (
    add_scenario_arguments,
    check_trajectories_fit,
    check_writable,
    scenario_from_args,
)


def add_arguments(p):
    from jaxobs.parallel import add_cpu_devices_argument

    add_scenario_arguments(p)
    p.add_argument("--out", default="simulation.npz", help="output .npz (arrays t, x, y, u)")
    add_cpu_devices_argument(p)


def run(args) -> int:
    from jaxobs.parallel import use_cpu_devices
    from jaxobs.simulate import simulate

    use_cpu_devices(args.cpu_devices)  # before any JAX computation
    out = check_writable(args.out)
    scenario = scenario_from_args(args)
    check_trajectories_fit(scenario, args.seeds)
    t0 = time.perf_counter()
    traj = simulate(scenario, args.seeds)
    traj.x.block_until_ready()
    seconds = time.perf_counter() - t0
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez(tmp, t=np.asarray(traj.t), x=np.asarray(traj.x), y=np.asarray(traj.y),
             u=np.asarray(traj.u), seeds=np.asarray(traj.seeds))
    tmp.replace(out)
    finite = np.all(np.isfinite(np.asarray(traj.x)), axis=(1, 2))
    print(f"simulated {args.seeds} seed(s) x {scenario.n_steps} steps ({args.noise} noise) in "
          f"{seconds:.2f} s -> {out}"
          + ("" if finite.all() else f"; {int((~finite).sum())} seed(s) diverged"))
    return 0
