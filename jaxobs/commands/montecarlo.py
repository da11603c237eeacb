"""Run an estimator over many noise seeds of the paper scenario and save the error statistics.

    jaxobs montecarlo --estimator {nlpv,ekf,ekf-cd,ukf,iekf,mhe} --seeds N [--dt DT]
                      [--t-final T] [--noise {paper,sde}] [--design design.json]
                      [--system MODULE:FACTORY] [--x0-hat V1,V2,..] [--P0 P]
                      [--save-per-seed FILE] --out mc.json

The JSON holds estimator, seeds, dt, t_final, noise, noise_maps, windows ({"0-15": {mean, std,
median}, ...}: per-state L2 errors over seeds), diverged (count), wall_seconds, ns_per_seed_step,
local_devices (each chunk's seeds split over them: ``--cpu-devices``, default one CPU device
per core), and the estimator's settings (nlpv: "design", with the noise maps it was solved
for and the certificate's verdict on this run's truth; mhe: "mhe", with its weighting). Every
estimator runs on the same truth by default: separate process and measurement noise
(--noise-maps separate).
Without --design, nlpv runs the default design solved for the run's noise maps
(``jaxobs.study.montecarlo.default_design``; about 20 s). A --design file is re-verified on this
run's truth; an unverified one, or one solved for other noise maps or another system, is refused
unless --allow-unverified-design (recorded in the JSON). --system runs a user's model instead of
the arm (any model of ``jaxobs.systems.model``'s protocol: continuous or discrete time, any
measurement function; nlpv needs the arm). Every estimate starts at --x0-hat (default 0) with
covariance --P0 (default I; mhe: its prior weight is the inverse).
Seeds are streamed a chunk at a time (memory bounded by --chunk whatever --seeds): for ekf,
ekf-cd, ukf and iekf on paper noise, truth, estimator and errors in one pass over time
(--no-fuse: three steps, each timed in the JSON);
--save-per-seed writes the per-seed errors (.npz: seeds, windows, errors (S, W, n), diverged)
whole or not at all. With --coordinator/--num-processes/--process-id (or a cluster's environment)
the seeds are shared among processes and process 0 writes (docs/distributed.md).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from jaxobs.commands._common import (
    add_scenario_arguments,
    check_mhe_flags,
    check_writable,
    scenario_from_args,
)


def add_arguments(p):
    from jaxobs.parallel import add_cpu_devices_argument, add_process_arguments
    from jaxobs.study.montecarlo import DEFAULT_CHUNK, ESTIMATORS, FUSED_CHUNK_PER_DEVICE

    p.add_argument("--estimator", required=True, choices=sorted(ESTIMATORS),
                   help="the estimator to run")
    add_scenario_arguments(p, noise_choices=("paper", "sde"))
    p.set_defaults(seeds=1000, noise_maps=None)  # separate, unless --system (below)
    p.add_argument("--system", default=None, metavar="MODULE:FACTORY",
                   help="a user's system: a function returning a jaxobs ControlAffineSystem, "
                        "StateSpaceModel or Scenario (x0 and input from it, else 0); --dt, "
                        "--t-final, --noise, --variance apply (default: the two-link arm)")
    from jaxobs.commands._common import add_initial_state_arguments

    add_initial_state_arguments(p, p0_default="I; mhe: the inverse of its prior weight")
    p.add_argument("--design", default=None, metavar="FILE",
                   help="design JSON for nlpv (`jaxobs design --out`); default: the default "
                        "design for the run's noise maps, computed on the fly")
    p.add_argument("--allow-unverified-design", action="store_true",
                   help="nlpv: run a design that fails the certificate check on this run's "
                        "truth or was solved for other noise maps (a warning, recorded in the "
                        "JSON)")
    from jaxobs.estimators.integrate import SOLVERS

    p.add_argument("--solver", default=None, choices=tuple(SOLVERS),
                   help="diffrax solver of nlpv / ekf-cd between samples (default tsit5)")
    p.add_argument("--chunk", type=int, default=None,
                   help=f"seeds simulated and estimated at a time (default: "
                        f"{FUSED_CHUNK_PER_DEVICE} per local device for the fused pass, which "
                        f"holds no trajectory; {DEFAULT_CHUNK} otherwise; the results depend on "
                        "it only to rounding)")
    p.add_argument("--mhe-dt", type=float, default=0.05,
                   help="mhe: its sample time, a whole multiple of --dt (default 0.05)")
    p.add_argument("--horizon", type=int, default=10, help="mhe: horizon N (default 10)")
    p.add_argument("--weighting", default=None, choices=("noise-model", "paper"),
                   help="mhe: weights from the scenario's noise model (default, as `jaxobs "
                        "reproduce`) or the paper's printed weights")
    p.add_argument("--save-per-seed", default=None, metavar="FILE",
                   help="also write the per-seed errors to this .npz (seeds, windows, errors "
                        "(S, W, n), diverged)")
    p.add_argument("--no-fuse", action="store_true",
                   help="simulate, estimate and compute the errors as three steps per chunk "
                        "(the JSON then times each) instead of one fused pass (ekf, ekf-cd, ukf, "
                        "iekf on paper noise); the numbers agree to rounding")
    add_process_arguments(p)
    add_cpu_devices_argument(p)
    p.add_argument("--out", required=True, help="output JSON file")


class _Progress:
    """A one-line progress bar with an ETA on stderr, only when stdout is a terminal; a line
    while the estimator compiles (``done == 0``)."""

    def __init__(self, label: str, enabled: bool):
        self.label, self.enabled = label, enabled
        self.t0 = time.perf_counter()
        self.ref = None  # (time, done) after the first chunk: compilation excluded from the rate

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if done == 0:
            sys.stderr.write(f"{self.label}: compiling ...\n")
            sys.stderr.flush()
            return
        eta = ""
        if self.ref is None:
            self.ref = (now, done)
        elif done > self.ref[1]:
            rate = (now - self.ref[0]) / (done - self.ref[1])
            eta = f", ETA {_clock(rate * (total - done))}"
        width = 30
        fill = int(width * done / max(total, 1))
        sys.stderr.write(f"\r{self.label} [{'#' * fill}{'.' * (width - fill)}] "
                         f"{done}/{total} seeds, {_clock(now - self.t0)}{eta}   ")
        if done >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
    return f"{s // 60}:{s % 60:02d}"


def save_per_seed(path, per_seed: dict) -> None:
    """Write the per-seed errors to ``path`` (.npz) by a rename: whole or not at all."""
    import os

    import numpy as np

    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    try:
        np.savez(tmp, seeds=per_seed["seeds"], windows=np.asarray(per_seed["windows"]),
                 errors=per_seed["errors"], diverged=per_seed["diverged"])
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def initial_state_options(args, n: int) -> dict:
    """{"x0_hat": (n,), "P0": (n, n)} from --x0-hat and --P0 where given (nlpv: no --P0)."""
    from jaxobs._validation import JaxobsError
    from jaxobs.commands.estimate import covariance_from_flag, parse_numbers

    options = {}
    if args.x0_hat is not None:
        options["x0_hat"] = parse_numbers("--x0-hat", args.x0_hat, (n,))
    if args.P0 is not None:
        if args.estimator == "nlpv":
            raise JaxobsError("--P0: the nlpv observer has no covariance")
        options["P0"] = covariance_from_flag("--P0", args.P0, n)
    return options


def run(args) -> int:
    from jaxobs._validation import JaxobsError, check_positive
    from jaxobs.design.io import load_design, write_json_atomic
    from jaxobs.parallel import cluster_detected, initialize, use_cpu_devices
    from jaxobs.study.designs import DEFAULT_DESIGN_LABEL, default_design
    from jaxobs.study.montecarlo import (
        check_mhe_horizon,
        check_size,
        default_chunk,
        default_windows,
        fusable,
        montecarlo,
    )

    # before any JAX computation: the CPU device count and jax.distributed are set before the
    # backends start
    several = (args.num_processes or 1) > 1 or (args.coordinator is None and cluster_detected())
    use_cpu_devices(args.cpu_devices, several)
    distributed = initialize(args.coordinator, args.num_processes, args.process_id)
    out = check_writable(args.out)
    per_seed_out = (check_writable(args.save_per_seed, "--save-per-seed")
                    if args.save_per_seed else None)
    if args.chunk is not None and args.chunk < 1:
        raise JaxobsError(f"--chunk: expected at least 1, got {args.chunk}")
    if args.system is not None:
        from jaxobs.commands.estimate import factory_scenario_from_args

        scenario = factory_scenario_from_args(args, noise_choices=("paper", "sde"))
    else:
        if args.noise_maps is None:  # the same noise model for every estimator (issue 15)
            args.noise_maps = "separate"
        scenario = scenario_from_args(args, noise_choices=("paper", "sde"))
    if args.variance == 0 and args.estimator != "nlpv":
        raise JaxobsError(f"--variance: expected a positive number for {args.estimator} (its "
                          "noise statistics come from it), got 0")
    fused = not args.no_fuse and fusable(args.estimator, scenario)
    chunk = (default_chunk(args.estimator, scenario, args.seeds, fuse=not args.no_fuse)
             if args.chunk is None else args.chunk)  # montecarlo's default, said here first
    check_size(scenario, args.seeds, chunk, len(default_windows(scenario.t_final)),
               names={"seeds": "--seeds", "chunk": "--chunk", "t_final": "--t-final"},
               warn=lambda msg: print(f"warning: {msg}", file=sys.stderr, flush=True),
               fused=fused)
    import jax

    writer = not distributed or jax.process_index() == 0
    interactive = sys.stdout.isatty() and writer
    if args.estimator != "nlpv" and (args.design is not None or args.allow_unverified_design):
        raise JaxobsError(f"--design, --allow-unverified-design: only the nlpv estimator uses a "
                          f"design, not {args.estimator}")
    options = {} if args.solver is None else {"solver": args.solver}
    if args.estimator == "mhe":
        check_mhe_flags(args.dt, args.mhe_dt, args.horizon)
        if args.solver is not None:
            raise JaxobsError("--solver: applies to nlpv and ekf-cd, not mhe")
        check_positive("--mhe-dt", args.mhe_dt)
        check_mhe_horizon(args.horizon, args.mhe_dt, args.dt, args.t_final,
                          names=("--horizon", "--mhe-dt"))
        options = {"mhe_dt": args.mhe_dt, "horizon": args.horizon,
                   "weighting": args.weighting or "noise-model"}
    elif args.mhe_dt != 0.05 or args.horizon != 10 or args.weighting is not None:
        raise JaxobsError(f"--mhe-dt, --horizon, --weighting: apply to the mhe estimator, not "
                          f"{args.estimator}")
    design, design_source = None, None
    if args.design is not None:
        design, design_source = load_design(args.design), args.design
    elif args.estimator == "nlpv":
        if interactive:
            print(f"computing the default design ({DEFAULT_DESIGN_LABEL}, {args.noise_maps} "
                  "noise) ...", flush=True)
        design = default_design(noise_maps=args.noise_maps)
        design_source = f"computed: {DEFAULT_DESIGN_LABEL} (default_design)"
    if args.estimator == "nlpv":
        options["allow_unverified"] = args.allow_unverified_design
    options.update(initial_state_options(args, scenario.system.n_states))
    result = montecarlo(args.estimator, seeds=args.seeds, scenario=scenario, design=design,
                        chunk=args.chunk, progress=_Progress(args.estimator, interactive),
                        per_seed=per_seed_out is not None, fuse=not args.no_fuse, **options)
    if not writer:  # process 0 writes the results of all processes
        return 0
    if per_seed_out is not None:
        save_per_seed(per_seed_out, result.pop("per_seed"))
        result["per_seed_file"] = str(per_seed_out)
    if design_source is not None:
        result.setdefault("design", {})["source"] = design_source
    result["local_devices"] = jax.local_device_count()
    write_json_atomic(out, result)
    last = list(result["windows"])[-1]
    med = ", ".join(f"{v:.4f}" for v in result["windows"][last]["median"])
    print(f"{args.estimator}: {result['seeds']} seeds x {round(result['t_final'] / result['dt'])}"
          f" steps in {result['wall_seconds']:.1f} s ({result['ns_per_seed_step']:.0f} ns per "
          f"seed-step); median L2 on {last} s: ({med}); {result['diverged']} diverged -> {out}")
    return 0
