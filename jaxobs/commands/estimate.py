"""Run an estimator on measurements from a file (CSV or NPZ) and write the estimates.

    jaxobs estimate --system MODULE:FACTORY --data y.csv --estimator ekf --out x_hat.csv
                    [--design design.json] [--x0-hat 0,0] [--P0 1] [--variance V]

MODULE:FACTORY names a function (in MODULE.py in the working directory, or an installed
package) that returns a jaxobs ControlAffineSystem, StateSpaceModel (continuous or discrete
time, any measurement function) or Scenario (``jaxobs.systems.loading``); without --system the
paper's two-link arm runs. The data's t gives the sample time (it must be uniform and
increasing); the data file format is in ``jaxobs.data``. An empty or nan output cell is a
missing sample: ekf, ekf-cd, ukf and iekf skip that output's update, nlpv injects nothing
from it, mhe leaves it out of every window's cost (and of its arrival EKF). The filters' Q
and R follow the scenario's noise (``noise_statistics``: the factory's Scenario, or
variance * I on the system's noise inputs E, D). The estimates are written as CSV
or NPZ by --out's extension with the columns t and the system's state names.
"""

from __future__ import annotations

import numpy as np

from jaxobs._validation import JaxobsError


def add_arguments(p):
    import argparse

    from jaxobs.commands._common import add_initial_state_arguments
    from jaxobs.study.montecarlo import ESTIMATORS

    p.description = __doc__.strip()  # the whole docstring: usage, conventions, file formats
    p.formatter_class = argparse.RawDescriptionHelpFormatter

    p.add_argument("--system", default=None, metavar="MODULE:FACTORY",
                   help="a function returning a jaxobs ControlAffineSystem, StateSpaceModel or "
                        "Scenario, imported from the working directory or an installed package "
                        "(default: the paper's two-link arm)")
    p.add_argument("--data", required=True, metavar="FILE",
                   help="measurements: .csv with a header naming t and the outputs (optional "
                        "input columns u1.. or the system's input names; an empty or nan output "
                        "cell is a missing sample), or .npz with t, y (N+1, p) or (S, N+1, p), "
                        "optional u")
    p.add_argument("--estimator", required=True, choices=sorted(ESTIMATORS),
                   help="the estimator to run")
    p.add_argument("--design", default=None, metavar="FILE",
                   help="design JSON for nlpv (`jaxobs design --out`); default: Theorem 1 with "
                        "gains bounded by 100, computed on the fly (the arm only)")
    add_initial_state_arguments(p, p0_default="I; mhe: the inverse of its prior weight")
    p.add_argument("--variance", type=float, default=None,
                   help="noise variance of the filter's model (default: the factory's Scenario, "
                        "1 for a bare system, 0.1 for the arm)")
    p.add_argument("--solver", default=None,
                   help="diffrax solver of nlpv / ekf-cd between samples (default tsit5)")
    p.add_argument("--mhe-dt", type=float, default=None,
                   help="mhe: its sample time, a whole multiple of the data's (default 0.05; "
                        "the data's for a discrete-time model)")
    p.add_argument("--horizon", type=int, default=None, help="mhe: horizon N (default 10)")
    p.add_argument("--out", required=True, metavar="FILE",
                   help="estimates: .csv (t and the state names) or .npz (t, x_hat, state_names)")


def parse_numbers(flag: str, text: str, sizes: tuple[int, ...]) -> np.ndarray:
    """Comma-separated numbers -> array; a one-line error naming ``flag`` unless the count is
    one of ``sizes``."""
    try:
        vals = np.array([float(v) for v in str(text).split(",")])
    except ValueError:
        raise JaxobsError(f"{flag}: expected comma-separated numbers, got {text!r}") from None
    if vals.size not in sizes or not np.all(np.isfinite(vals)):
        want = " or ".join(str(s) for s in sizes)
        raise JaxobsError(f"{flag}: expected {want} finite number(s), got {text!r}")
    return vals


def covariance_from_flag(flag: str, text: str, n: int) -> np.ndarray:
    """--P0: a number c (c I), n diagonal entries, or n*n entries row by row; checked PD."""
    from jaxobs.study.config import covariance_from_entries

    return covariance_from_entries(flag, parse_numbers(flag, text, (1, n, n * n)), n)


def estimate_scenario(spec: str | None, dt: float, t_final: float, variance: float | None):
    """The scenario ``jaxobs estimate`` runs on: the factory's (or the arm's) system on the
    data's grid."""
    from jaxobs.simulate import paper_scenario
    from jaxobs.systems.loading import load_factory, user_scenario

    if spec is None:
        return paper_scenario(dt=dt, t_final=t_final,
                              variance=0.1 if variance is None else variance)
    return user_scenario(load_factory(spec), dt=dt, t_final=t_final, variance=variance)


def estimator_options(args, n: int, dt: float, discrete: bool = False) -> dict:
    """The estimator's options from --x0-hat, --P0, --solver, --mhe-dt, --horizon (n states,
    the data's sample time dt; --mhe-dt defaults to dt for a discrete-time model, else 0.05),
    each checked against the estimator it applies to."""
    from jaxobs.commands.montecarlo import initial_state_options

    options = initial_state_options(args, n)
    if args.solver is not None:
        if args.estimator not in ("nlpv", "ekf-cd"):
            raise JaxobsError(f"--solver: applies to nlpv and ekf-cd, not {args.estimator}")
        options["solver"] = args.solver
    if args.estimator == "mhe":
        default = dt if discrete else 0.05
        options["mhe_dt"] = default if args.mhe_dt is None else args.mhe_dt
        ratio = options["mhe_dt"] / dt
        if not options["mhe_dt"] > 0 or abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
            raise JaxobsError(f"--mhe-dt: expected a whole multiple of the data's sample time "
                              f"{dt:g}, got {options['mhe_dt']:g}")
        if args.horizon is not None:
            options["horizon"] = args.horizon
    elif args.mhe_dt is not None or args.horizon is not None:
        raise JaxobsError(f"--mhe-dt, --horizon: apply to the mhe estimator, not "
                          f"{args.estimator}")
    return options


def run(args) -> int:
    from jaxobs.commands._common import check_writable
    from jaxobs.data import read_measurements, uniform_step, write_estimates
    from jaxobs.design.io import load_design
    from jaxobs.study.montecarlo import default_design, run_estimator_on_truth
    from jaxobs.systems.model import is_discrete

    out = check_writable(args.out)
    if out.suffix.lower() not in (".csv", ".npz"):
        raise JaxobsError(f"--out: expected a .csv or .npz file, got {str(out)!r}")
    if args.variance is not None and not args.variance > 0:
        raise JaxobsError(f"--variance: expected a positive number, got {args.variance}")
    if args.design is not None and args.estimator != "nlpv":
        raise JaxobsError(f"--design: only the nlpv estimator uses a design, not "
                          f"{args.estimator}")
    if args.estimator == "nlpv" and args.system is not None:
        raise JaxobsError("--estimator: nlpv needs the two-link arm's NLPV embedding; it does "
                          f"not run the --system {args.system!r} (use ekf, ekf-cd, ukf, iekf, mhe)")
    # the grid first (a system-free check), then the system, then the data against it
    probe = read_measurements(args.data, missing=True)
    dt = uniform_step(probe.t, what=f"--data {args.data!r}",
                      needs=f"--estimator {args.estimator}")
    n_steps = probe.t.size - 1
    scenario = estimate_scenario(args.system, dt, n_steps * dt, args.variance)
    system = scenario.system
    data = read_measurements(args.data, system, missing=True)
    if out.suffix.lower() == ".csv" and data.y.shape[0] > 1:
        raise JaxobsError(f"--out: a CSV holds one series, --data has {data.y.shape[0]} "
                          "(write .npz)")
    missing = np.isnan(data.y)
    options = estimator_options(args, system.n_states, dt, is_discrete(system))
    design = None
    if args.estimator == "nlpv":
        design = (load_design(args.design) if args.design is not None
                  else default_design(gain_bound=100.0))
    t = data.t - data.t[0]  # the filters' grid starts at 0; the file's times are written back
    u = (np.zeros((t.size, system.n_inputs)) if data.u is None else data.u)
    t_hat, x_hat, extra = run_estimator_on_truth(args.estimator, scenario, t, data.y, u,
                                                 design=design, **options)
    x_hat = np.asarray(x_hat)
    write_estimates(out, np.asarray(t_hat) + data.t[0], x_hat if x_hat.shape[0] > 1
                    else x_hat[0], system.state_names)
    bad = int(np.sum(~np.all(np.isfinite(x_hat), axis=(1, 2))))
    print(f"{args.estimator}: {x_hat.shape[0]} series x {n_steps} steps (dt {dt:g} s) in "
          f"{extra['estimator_seconds']:.2f} s -> {out}"
          + (f"; {int(missing.sum())} missing output sample(s) skipped" if missing.any() else "")
          + (f"; {bad} series diverged" if bad else ""))
    return 0


def factory_scenario_from_args(args, *, noise_choices=("paper", "sde")):
    """``jaxobs montecarlo --system``: the factory's system on --dt, --t-final with --noise and
    --variance; x0 and input from a returned Scenario (zero otherwise)."""
    from jaxobs._validation import check_choice, check_positive, steps_for
    from jaxobs.systems.loading import load_factory, user_scenario

    if args.estimator == "nlpv":
        raise JaxobsError("--estimator: nlpv needs the two-link arm's NLPV embedding; it does "
                          f"not run the --system {args.system!r}")
    if args.noise_maps is not None:
        raise JaxobsError("--noise-maps: applies to the arm; a --system keeps its own E and D")
    if args.seeds < 1:
        raise JaxobsError(f"--seeds: expected at least 1, got {args.seeds}")
    check_choice("--noise", args.noise, noise_choices)
    check_positive("--variance", args.variance)
    steps_for(args.dt, args.t_final, dt_name="--dt", t_name="--t-final")
    return user_scenario(load_factory(args.system), dt=args.dt, t_final=args.t_final,
                         noise=args.noise, variance=args.variance)
