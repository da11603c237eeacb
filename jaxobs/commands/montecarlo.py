"""Run an estimator over many noise seeds of the paper scenario and save the error statistics.

    jaxobs montecarlo --estimator {nlpv,ekf,ekf-cd} --seeds N [--dt DT] [--t-final T]
                      [--noise {paper,sde}] [--design design.json] [--save-per-seed FILE]
                      --out mc.json

The JSON holds estimator, seeds, dt, t_final, noise, windows ({"0-15": {mean, std, median}, ...}:
per-state L2 errors over seeds), diverged (count), wall_seconds, ns_per_seed_step. Seeds are
streamed a chunk at a time (memory bounded by --chunk whatever --seeds); --save-per-seed writes
the per-seed errors (.npz: seeds, windows, errors (S, W, n), diverged) whole or not at all.
Noise maps default to the paper's sections: shared (one scalar noise) for nlpv, separate for the
EKFs.
Without --design, nlpv runs a Theorem 1 design with every gain entry bounded by 100, computed
here (``jaxobs.study.montecarlo.default_design``; about 10 s).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from jaxobs.commands._common import add_scenario_arguments, check_writable, scenario_from_args


def add_arguments(p):
    from jaxobs.study.montecarlo import DEFAULT_CHUNK, ESTIMATORS

    p.add_argument("--estimator", required=True, choices=sorted(ESTIMATORS),
                   help="the estimator to run")
    add_scenario_arguments(p, noise_choices=("paper", "sde"))
    p.set_defaults(seeds=1000, noise_maps=None)
    p.add_argument("--design", default=None, metavar="FILE",
                   help="design JSON for nlpv (`jaxobs design --out`); default: Theorem 1 with "
                        "gains bounded by 100, computed on the fly")
    p.add_argument("--solver", default=None,
                   help="diffrax solver of nlpv / ekf-cd between samples (default tsit5)")
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK,
                   help=f"seeds simulated and estimated at a time (default {DEFAULT_CHUNK}; "
                        "the results do not depend on it)")
    p.add_argument("--mhe-dt", type=float, default=0.05,
                   help="mhe: its sample time, a whole multiple of --dt (default 0.05)")
    p.add_argument("--horizon", type=int, default=10, help="mhe: horizon N (default 10)")
    p.add_argument("--save-per-seed", default=None, metavar="FILE",
                   help="also write the per-seed errors to this .npz (seeds, windows, errors "
                        "(S, W, n), diverged)")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="run as one of several processes (jax.distributed): the address of "
                        "process 0; with --num-processes and --process-id. Without them a "
                        "cluster's environment (SLURM, Open MPI) is detected")
    p.add_argument("--num-processes", type=int, default=None, metavar="N",
                   help="number of processes (with --coordinator)")
    p.add_argument("--process-id", type=int, default=None, metavar="I",
                   help="this process's index 0..N-1 (with --coordinator); process 0 writes")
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


def run(args) -> int:
    from jaxobs._validation import JaxobsError
    from jaxobs.design.io import load_design, write_json_atomic
    from jaxobs.parallel import initialize
    from jaxobs.study.montecarlo import check_size, default_design, default_windows, montecarlo

    # before any JAX computation: jax.distributed must start before the backends
    distributed = initialize(args.coordinator, args.num_processes, args.process_id)
    out = check_writable(args.out)
    per_seed_out = (check_writable(args.save_per_seed, "--save-per-seed")
                    if args.save_per_seed else None)
    if args.chunk < 1:
        raise JaxobsError(f"--chunk: expected at least 1, got {args.chunk}")
    if args.noise_maps is None:
        args.noise_maps = "shared" if args.estimator == "nlpv" else "separate"
    scenario = scenario_from_args(args, noise_choices=("paper", "sde"))
    check_size(scenario, args.seeds, args.chunk, len(default_windows(scenario.t_final)),
               names={"seeds": "--seeds", "chunk": "--chunk", "t_final": "--t-final"},
               warn=lambda msg: print(f"warning: {msg}", file=sys.stderr, flush=True))
    import jax

    writer = not distributed or jax.process_index() == 0
    interactive = sys.stdout.isatty() and writer
    design, design_source = None, None
    if args.design is not None:
        if args.estimator != "nlpv":
            raise JaxobsError(f"--design: only the nlpv estimator uses a design, not "
                              f"{args.estimator}")
        design, design_source = load_design(args.design), args.design
    elif args.estimator == "nlpv":
        if interactive:
            print("computing the default design (Theorem 1, gain bound 100) ...", flush=True)
        design = default_design(gain_bound=100.0)
        design_source = "computed: Theorem 1 with gain bound 100 (default_design)"
    options = {} if args.solver is None else {"solver": args.solver}
    if args.estimator == "mhe":
        if args.solver is not None:
            raise JaxobsError("--solver: applies to nlpv and ekf-cd, not mhe")
        options = {"mhe_dt": args.mhe_dt, "horizon": args.horizon}
    elif args.mhe_dt != 0.05 or args.horizon != 10:
        raise JaxobsError(f"--mhe-dt, --horizon: apply to the mhe estimator, not "
                          f"{args.estimator}")
    result = montecarlo(args.estimator, seeds=args.seeds, scenario=scenario, design=design,
                        chunk=args.chunk, progress=_Progress(args.estimator, interactive),
                        per_seed=per_seed_out is not None, **options)
    if not writer:  # process 0 writes the results of all processes
        return 0
    if per_seed_out is not None:
        save_per_seed(per_seed_out, result.pop("per_seed"))
        result["per_seed_file"] = str(per_seed_out)
    if design_source is not None:
        result.setdefault("design", {})["source"] = design_source
    write_json_atomic(out, result)
    last = list(result["windows"])[-1]
    med = ", ".join(f"{v:.4f}" for v in result["windows"][last]["median"])
    print(f"{args.estimator}: {result['seeds']} seeds x {round(result['t_final'] / result['dt'])}"
          f" steps in {result['wall_seconds']:.1f} s ({result['ns_per_seed_step']:.0f} ns per "
          f"seed-step); median L2 on {last} s: ({med}); {result['diverged']} diverged -> {out}")
    return 0
