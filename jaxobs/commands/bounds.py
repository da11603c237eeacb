"""Print the empirical bounds of the scheduling parameters and states as JSON."""

from __future__ import annotations

import json

from jaxobs._validation import JaxobsError
from jaxobs.commands._common import (
    add_scenario_arguments,
    check_trajectories_fit,
    check_writable,
    scenario_from_args,
)


def add_arguments(p):
    add_scenario_arguments(p)
    p.add_argument("--margin", type=float, default=0.0,
                   help="relative margin: widen each interval by MARGIN * width per side")
    p.add_argument("--out", default=None, help="also write the bounds to this JSON file")


def compute_bounds(scenario, seeds: int, margin: float) -> dict:
    """Bounds of theta (the arm's quasi-NLPV parameters) and of every state, from simulation."""
    from jaxobs.bounds import empirical_bounds
    from jaxobs.simulate import simulate
    from jaxobs.systems.two_link_arm import arm_nlpv

    traj = simulate(scenario, seeds)
    emb = arm_nlpv()
    names = [f"x{i + 1}" for i in range(scenario.system.n_states)]
    return empirical_bounds(traj.x, emb, margin=margin, state_names=names)


def run(args) -> int:
    from jaxobs.design.io import write_json_atomic

    if not 0 <= args.margin < float("inf"):  # before the simulation
        raise JaxobsError(f"--margin: expected a non-negative number, got {args.margin}")
    out = check_writable(args.out) if args.out else None
    scenario = scenario_from_args(args)
    check_trajectories_fit(scenario, args.seeds)
    bounds = compute_bounds(scenario, args.seeds, args.margin)
    data = {k: [lo, hi] for k, (lo, hi) in bounds.items()}
    print(json.dumps(data, indent=1))
    if out is not None:
        write_json_atomic(out, data)
    return 0
