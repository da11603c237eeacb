"""Run the paper's study end to end: Table 1 designs, Table 2 over seeds, figures.

    jaxobs reproduce [--config my.toml] [--seeds N] [--quick] [--no-figures] [--out results]
                     [--chunk K] [--coordinator HOST:PORT --num-processes N --process-id I]

Writes to --out: table1.md (the designs), table2.md and table2.csv (errors over seeds),
consistency.md (NEES and NIS of the EKF, UKF and IEKF rows against their chi-square bands),
results.json (every number, the configuration, versions, seeds, stage timings), design_*.json,
the figures (states_<row>, nlpv_error, nlpv_shared_error, error_distribution, tradeoff,
consistency; PNG and PDF) and manifest.json, written last (each file's size and SHA-256). The
files appear only when the run is complete; files the previous run's manifest lists that this
run does not write are removed (listed in the new manifest; study-like files of no manifest are
left and listed).
Ctrl-C stops at the next stage or chunk of seeds (exit 130) and leaves --out as it was.
Exit 3 when a stage failed (recorded in the tables).
With --coordinator/--num-processes/--process-id (or a cluster's environment) the estimator rows'
chunks of seeds are shared among processes, their per-seed errors gathered, and process 0 writes
--out; the other stages run whole on every process (docs/distributed.md).
"""

from __future__ import annotations

import dataclasses


def add_arguments(p):
    p.add_argument("--config", default=None, metavar="FILE",
                   help="study file (TOML) on top of the paper's (jaxobs/study/paper.toml)")
    p.add_argument("--seeds", type=int, default=None,
                   help="seeds for every row (overrides seeds.count; MHE at its finest dt "
                        "keeps seeds.mhe_fine); default: seeds.count of the study (1000)")
    p.add_argument("--out", default="results", help="output directory")
    p.add_argument("--quick", action="store_true",
                   help="a small version: at most 8 seeds (2 for MHE at its finest dt), 4 for "
                        "the bounds, the first 3 gain bounds of the sweep; prints what it "
                        "changed; about a minute")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    from jaxobs.parallel import add_process_arguments
    from jaxobs.study.montecarlo import DEFAULT_CHUNK

    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK,
                   help=f"seeds per chunk of the estimator rows (default {DEFAULT_CHUNK}); the "
                        "unit of work shared among processes")
    add_process_arguments(p, "the estimator rows' seeds")


def run(args) -> int:
    import tempfile
    from pathlib import Path

    from jaxobs._signals import deferred_sigint
    from jaxobs._validation import JaxobsError
    from jaxobs.parallel import initialize
    from jaxobs.study.config import config_changes, load_study, quick, validate_study
    from jaxobs.study.reproduce import check_output_dir, reproduce

    # before any JAX computation: jax.distributed must start before the backends
    distributed = initialize(args.coordinator, args.num_processes, args.process_id)
    import jax

    writer = not distributed or jax.process_index() == 0  # process 0 writes --out
    say = (lambda m: None) if args.quiet or not writer else (lambda m: print(m, flush=True))
    if args.chunk < 1:
        raise JaxobsError(f"--chunk: expected at least 1, got {args.chunk}")
    try:
        cfg = load_study(args.config)
    except JaxobsError as exc:
        raise JaxobsError(f"--config: {exc}" if args.config else str(exc)) from None
    study = cfg
    if args.quick:
        cfg = quick(cfg)
    if args.seeds is not None:
        if args.seeds < 1:
            raise JaxobsError(f"--seeds: expected at least 1, got {args.seeds}")
        cfg = dataclasses.replace(cfg, seeds=dataclasses.replace(
            cfg.seeds, count=args.seeds, mhe_fine=min(cfg.seeds.mhe_fine, args.seeds)))
    if args.no_figures:
        cfg = dataclasses.replace(cfg, figures=False)
    validate_study(cfg, "--seeds/--quick")
    changes = config_changes(study, cfg)
    if changes:
        flags = "/".join(f for f, on in (("--quick", args.quick), ("--seeds", args.seeds),
                                         ("--no-figures", args.no_figures)) if on)
        say(f"{flags} changed: " + "; ".join(changes))
    if not writer:  # the same stages, gathered numbers; files in a scratch directory
        with tempfile.TemporaryDirectory() as scratch, deferred_sigint():
            results = reproduce(dataclasses.replace(cfg, figures=False), scratch,
                                progress=say, chunk=args.chunk)
        return 0 if not results["failed_stages"] else 3
    created = not Path(args.out).exists()
    out = check_output_dir(args.out)  # after the config's checks, before any work
    try:
        with deferred_sigint():
            results = reproduce(cfg, out, progress=say, chunk=args.chunk)
    except BaseException:
        if created and not any(out.iterdir()):
            out.rmdir()  # leave no empty directory behind
        raise
    return 0 if not results["failed_stages"] else 3
