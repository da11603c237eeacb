"""Arguments and checks shared by several subcommands."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from jaxobs._validation import JaxobsError


def add_scenario_arguments(p: argparse.ArgumentParser, *, noise_choices=("paper", "sde", "none")):
    """--seeds, --dt, --t-final, --noise, --noise-maps: the paper's scenario by default."""
    p.add_argument("--seeds", type=int, default=1, help="number of noise seeds (0..N-1)")
    p.add_argument("--dt", type=float, default=0.001, help="sample time [s]")
    p.add_argument("--t-final", type=float, default=15.0, help="final time [s]")
    p.add_argument("--noise", default="paper", metavar="{" + ",".join(noise_choices) + "}",
                   help="noise convention (README: Noise conventions)")
    p.add_argument("--noise-maps", default="separate", choices=("separate", "shared"),
                   help="separate process/measurement noise (EKF section; the default for "
                        "every estimator) or one shared scalar (NLPV section)")
    p.add_argument("--variance", type=float, default=0.1, help="noise variance")


def scenario_from_args(args, *, noise_choices=("paper", "sde", "none")):
    from jaxobs._validation import check_choice, steps_for
    from jaxobs.simulate import paper_scenario

    check_choice("--noise", args.noise, noise_choices)
    if args.seeds < 1:
        raise JaxobsError(f"--seeds: expected at least 1, got {args.seeds}")
    steps_for(args.dt, args.t_final, dt_name="--dt", t_name="--t-final")
    if not args.variance >= 0 or args.variance == float("inf"):
        raise JaxobsError(f"--variance: expected a non-negative number, got {args.variance}")
    try:
        return paper_scenario(noise=args.noise, dt=args.dt, t_final=args.t_final,
                              noise_maps=args.noise_maps, variance=args.variance)
    except JaxobsError as exc:  # name the CLI flag rather than the Python argument
        msg = str(exc).replace("t_final", "--t-final").replace("dt=", "--dt=")
        raise JaxobsError(msg) from None


def add_initial_state_arguments(p: argparse.ArgumentParser, *, p0_default: str = "I") -> None:
    """``--x0-hat`` and ``--P0``, the initial estimate and covariance of a filter run."""
    p.add_argument("--x0-hat", default=None, metavar="V1,V2,...",
                   help="initial estimate, one number per state (default 0)")
    p.add_argument("--P0", default=None, metavar="P",
                   help="initial covariance: a number (times I), n diagonal entries, or n*n "
                        f"entries row by row (default {p0_default})")


def check_writable(path: str | os.PathLike, what: str = "--out") -> Path:
    """Fail before any work if ``path`` cannot be written."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise JaxobsError(f"{what}: {str(path)!r} is a directory, expected a file path")
    if parent.exists() and not os.access(parent, os.W_OK):
        raise JaxobsError(f"{what}: cannot write to directory {str(parent)!r}")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise JaxobsError(f"{what}: cannot create directory {str(parent)!r}: {exc}") from None
    return path


def check_mhe_flags(dt: float, mhe_dt: float, horizon: int) -> None:
    """--mhe-dt (positive, a whole multiple of --dt) and --horizon (>= 1), before any work."""
    from jaxobs.estimators.mhe import samples_per_mhe_step

    if not mhe_dt > 0 or mhe_dt == float("inf"):
        raise JaxobsError(f"--mhe-dt: expected a positive sample time, got {mhe_dt:g}")
    if horizon < 1:
        raise JaxobsError(f"--horizon: expected at least 1, got {horizon}")
    try:
        samples_per_mhe_step(dt, mhe_dt)
    except JaxobsError as exc:
        raise JaxobsError(str(exc).replace("mhe_dt", "--mhe-dt")) from None


def check_trajectories_fit(scenario, seeds: int) -> None:
    """Refuse, before any work, a run that must hold every seed's trajectory (x and y) when it
    does not fit in memory: one line naming --seeds, the bytes needed and those available."""
    from jaxobs.memory import check_fits, trajectory_bytes

    sys = scenario.system
    need = trajectory_bytes(seeds, scenario.n_steps + 1, sys.n_states + sys.n_outputs)
    steps = scenario.n_steps
    check_fits(need, "--seeds", seeds, f"hold {seeds} trajectories of {steps} steps",
               "use fewer --seeds or a shorter --t-final (`jaxobs montecarlo` streams its seeds)")
