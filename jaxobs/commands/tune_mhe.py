"""Tune the MHE weights by gradient descent through the estimator; check them on held-out seeds.

    jaxobs tune-mhe [--mhe-dt 0.05] [--train-seeds 16] [--test-seeds 64] [--steps 100]
                    [--lr 0.5] [--horizon 10] [--quick] --out tune.json

Starts from the paper's weights (l0 = I, arrival 100 I, process 200 I, measurement I), runs adam
on the log-weights (arrival, process, measurement) over the training seeds 0..N-1 of the paper's
scenario, and evaluates both weight sets on the held-out seeds N..N+M-1. Writes the JSON and a
plot of the loss history (<out stem>_loss.png / .pdf) next to it; progress per step on stderr
when it is a terminal (not with --quiet).

The JSON holds baseline_weights and tuned_weights (and tuned_log_weights), train_loss (the
history), test_loss (baseline, tuned, reduction, seeds_improved), test_l2, test_loss_per_seed,
test_diverged, test_convergence, train_convergence, seconds, settings, stopped (why it stopped)
and figures (the loss plot's file names).
"""

from __future__ import annotations

import json
import sys

from jaxobs._validation import JaxobsError

QUICK = {"train_seeds": 2, "test_seeds": 2, "steps": 3}


def add_arguments(p):
    p.add_argument("--mhe-dt", type=float, default=0.05, help="MHE sample time [s] (default 0.05)")
    p.add_argument("--horizon", type=int, default=10, help="MHE horizon N (default 10)")
    p.add_argument("--train-seeds", type=int, default=None,
                   help="training seeds 0..N-1 (default 16; --quick: 2)")
    p.add_argument("--test-seeds", type=int, default=None,
                   help="held-out seeds N..N+M-1 (default 64; --quick: 2)")
    p.add_argument("--steps", type=int, default=None,
                   help="optimiser steps, a fixed budget (default 100; --quick: 3)")
    p.add_argument("--lr", type=float, default=0.5, help="adam learning rate (default 0.5)")
    p.add_argument("--quick", action="store_true",
                   help="a smoke test: 2 training and 2 held-out seeds, 3 steps")
    p.add_argument("--out", required=True, help="the result JSON (the plot goes next to it)")


def _settings(args) -> dict:
    defaults = QUICK if args.quick else {"train_seeds": 16, "test_seeds": 64, "steps": 100}
    out = {k: getattr(args, k) if getattr(args, k) is not None else v
           for k, v in defaults.items()}
    for key, flag in (("train_seeds", "--train-seeds"), ("test_seeds", "--test-seeds"),
                      ("steps", "--steps")):
        if out[key] < 1:
            raise JaxobsError(f"{flag}: expected at least 1, got {out[key]}")
    if not args.lr > 0:
        raise JaxobsError(f"--lr: expected a positive learning rate, got {args.lr:g}")
    return out


def run(args) -> int:
    from pathlib import Path

    from jaxobs.commands._common import check_mhe_flags, check_writable
    from jaxobs.design.io import write_json_atomic
    from jaxobs.estimators.mhe import MHEConfig
    from jaxobs.simulate import paper_scenario
    from jaxobs.study.figures import save
    from jaxobs.study.tuning import loss_figure, tune_mhe

    settings = _settings(args)
    scenario = paper_scenario()
    check_mhe_flags(scenario.dt, args.mhe_dt, args.horizon)
    out = check_writable(args.out)
    config = MHEConfig(mhe_dt=args.mhe_dt, horizon=args.horizon)

    progress = None
    if sys.stderr.isatty() and not args.quiet:
        def progress(r):
            print(f"\rstep {r.step}/{r.steps}  training loss {r.loss:.5f}  {r.seconds:.0f} s",
                  end="", file=sys.stderr, flush=True)

    result = tune_mhe(scenario, config, train_seeds=settings["train_seeds"],
                      test_seeds=settings["test_seeds"], steps=settings["steps"],
                      learning_rate=args.lr, progress=progress)
    if progress is not None:
        print(file=sys.stderr)
    data = result.to_json()
    data["figures"] = save(loss_figure(result), Path(out).parent, f"{Path(out).stem}_loss")
    write_json_atomic(out, data)
    tl = data["test_loss"]
    print(json.dumps({
        "test_loss": tl, "tuned_weights": data["tuned_weights"],
        "seconds": {k: round(v, 1) for k, v in data["seconds"].items()},
        "stopped": data["stopped"], "out": str(out),
    }, indent=1))
    return 0
