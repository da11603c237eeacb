"""Design an observer by LMI (Theorem 1, DMVT or quasi-LPV), a gain sweep, or Table 1.

    jaxobs design --method nlpv [--sigma S] [--gain-bound K] [--bounds FILE]
                  [--noise-maps {separate,shared}] --out design.json
    jaxobs design --sweep [K1,K2,...] [--out sweep.json]
    jaxobs design --table1 [--out table1.md]

Defaults: the paper's printed theta bounds, Gamma from the nominal trajectory's state range
(``jaxobs.design.defaults``); ``--bounds`` takes a ``jaxobs bounds`` JSON file instead.
``--noise-maps`` (default separate, the truth `jaxobs montecarlo` simulates by default; shared
for --table1, the paper's Table 1) sets E, D of the LMI and the certificate's check trajectory;
the design file records it and a run on other noise maps refuses the design.
"""

from __future__ import annotations

import json
import sys

from jaxobs._validation import JaxobsError

METHODS = ("nlpv", "dmvt", "qlpv", "h2")


def add_arguments(p):
    from jaxobs.design.constants import DEFAULT_SIGMA

    p.add_argument("--method", default="nlpv", choices=METHODS,
                   help="nlpv: Theorem 1 (default); dmvt: convex-embedding baseline; "
                        "qlpv: polytopic quasi-LPV baseline (1024 vertices); h2: the H2 "
                        "(error-covariance) variant with the DMVT treatment and noise-intensity "
                        "weights (jaxobs.design.h2; --sigma is its decay rate, default 0)")
    p.add_argument("--sigma", type=float, default=None,
                   help=f"decay rate sigma (default {DEFAULT_SIGMA:g}, h2: 0; the paper prints "
                        "none)")
    p.add_argument("--gain-bound", type=float, default=None, metavar="K",
                   help="guarantee every |entry| of every L_j <= K (P >= I); default: none, "
                        "Theorem 1 as printed")
    p.add_argument("--gain-norm", default="column", choices=("column", "spectral"),
                   help="how K is imposed: column (r'P^-1 r <= K^2 per column of R_j, "
                        "default) or spectral (||R_j||_2 <= K)")
    p.add_argument("--bounds", default=None, metavar="FILE",
                   help="bounds JSON as `jaxobs bounds` writes: all theta names, and "
                        "optionally x1..x4 (state box for Gamma) and rho1..rho10")
    p.add_argument("--noise-maps", default=None, choices=("separate", "shared"),
                   help="noise model the design is solved for: separate process and "
                        "measurement noise (default) or one shared scalar (default of --table1)")
    p.add_argument("--out", default=None,
                   help="design JSON (or the markdown of --table1, the JSON of --sweep)")
    p.add_argument("--table1", action="store_true",
                   help="solve every method, as printed and with --gain-bound (default 100)")
    p.add_argument("--sweep", nargs="?", const="default", default=None, metavar="K1,K2,...",
                   help="the mu-vs-largest-gain trade-off of --method over these gain bounds "
                        "('none' = unbounded)")
    p.add_argument("--check-seeds", type=int, default=1,
                   help="noisy trajectories the certificate check runs on (default 1)")
    p.add_argument("--n-random", type=int, default=10_000,
                   help="random box points of the certificate check (>= 10000)")
    p.add_argument("--require-verified", action="store_true",
                   help="exit 1 when the certificate check does not verify the design")


def _sweep_bounds(text: str):
    from jaxobs.design.nlpv_lmi import DEFAULT_SWEEP

    if text == "default":
        return DEFAULT_SWEEP
    out = []
    for part in text.split(","):
        part = part.strip().lower()
        if part in ("none", "inf"):
            out.append(None)
            continue
        try:
            k = float(part)
        except ValueError:
            raise JaxobsError(f"--sweep: expected comma-separated gain bounds or 'none', "
                              f"got {part!r}") from None
        if not k > 0:
            raise JaxobsError(f"--sweep: gain bounds must be positive, got {k:g}")
        out.append(k)
    return tuple(out)


def _inputs(args):
    from jaxobs.design.defaults import arm_design_inputs
    from jaxobs.design.polytope import read_bounds_file

    if args.check_seeds < 1:
        raise JaxobsError(f"--check-seeds: expected at least 1, got {args.check_seeds}")
    maps = args.noise_maps or ("shared" if args.table1 else "separate")
    if args.bounds is None:
        return arm_design_inputs(check_seeds=args.check_seeds, noise_maps=maps)
    bounds = read_bounds_file(args.bounds)
    return arm_design_inputs(bounds, bounds_source=f"--bounds file {args.bounds!r}",
                             check_seeds=args.check_seeds, noise_maps=maps)


def _design(args, inputs, gain_bound, **extra):
    from jaxobs.design.baselines import design_dmvt, design_quasi_lpv
    from jaxobs.design.nlpv_lmi import design_nlpv

    common = dict(sigma=args.sigma, gain_bound=gain_bound, gain_norm=args.gain_norm,
                  trajectory=inputs.check_trajectory, n_random=args.n_random,
                  synthesis={"bounds_sources": inputs.sources,
                             "state_bounds": inputs.state_bounds}, **extra)
    if args.method in ("nlpv", "dmvt", "h2"):  # checked as run: theta(y) clipped into the box
        from jaxobs.study.designs import clip_scheduling

        emb = clip_scheduling(inputs.embedding, [inputs.theta_bounds[n]
                                                 for n in inputs.embedding.theta_names])
        common["synthesis"]["scheduling"] = "theta(y) clipped into theta_bounds"
    if args.method == "h2":
        from jaxobs.design.h2 import design_h2, noise_intensity_weights
        from jaxobs.simulate import paper_scenario

        common.pop("gain_bound")
        common.pop("gain_norm")
        common["sigma"] = 0.0 if args.sigma_given is None else args.sigma_given
        nw = noise_intensity_weights(paper_scenario(noise_maps=inputs.noise_maps))
        return design_h2(emb, inputs.theta_bounds, treatment="dmvt",
                         jacobian_bounds=inputs.jacobian, noise_weights=nw, **common)
    if args.method == "nlpv":
        return design_nlpv(emb, inputs.theta_bounds, inputs.gamma, **common)
    if args.method == "dmvt":
        return design_dmvt(emb, inputs.theta_bounds, inputs.jacobian, **common)
    common["synthesis"]["rho_bounds"] = inputs.rho_bounds
    return design_quasi_lpv(inputs.quasi_lpv, inputs.rho_bounds, **common)


def run(args) -> int:
    from jaxobs._validation import check_positive
    from jaxobs.commands._common import check_writable
    from jaxobs.design.constants import DEFAULT_SIGMA
    from jaxobs.design.io import save_design, write_json_atomic
    from jaxobs.design.table1 import (
        design_summary,
        table1,
        tradeoff_markdown,
        tradeoff_rows,
    )

    args.sigma_given = args.sigma
    if args.sigma is None:
        args.sigma = DEFAULT_SIGMA
    elif args.method == "h2":
        if args.sigma < 0:
            raise JaxobsError(f"--sigma: expected a non-negative number, got {args.sigma:g}")
    else:
        check_positive("--sigma", args.sigma)
    if args.gain_bound is not None:
        check_positive("--gain-bound", args.gain_bound)
    if args.n_random < 10_000:
        raise JaxobsError(f"--n-random: expected at least 10000, got {args.n_random}")
    if args.table1 and args.sweep is not None:
        raise JaxobsError("--table1, --sweep: choose one")
    if args.method == "h2" and args.sweep is not None:
        raise JaxobsError("--sweep: sweeps gain bounds; the h2 method has none")
    if args.method == "h2" and args.gain_bound is not None:
        raise JaxobsError("--gain-bound: the h2 method has no gain bound")
    out = check_writable(args.out) if args.out else None
    sweep = _sweep_bounds(args.sweep) if args.sweep is not None else None
    inputs = _inputs(args)

    if args.table1:
        k = 100.0 if args.gain_bound is None else args.gain_bound
        _, text = table1(inputs, sigma=args.sigma, gain_bound=k, gain_norm=args.gain_norm,
                         n_random=args.n_random)
        print(text, end="")
        if out is not None:
            from jaxobs._files import write_text_atomic

            write_text_atomic(out, text)
        return 0

    if sweep is not None:
        from jaxobs.design.nlpv_lmi import gain_tradeoff

        points = gain_tradeoff(None, None, None, gain_bounds=sweep,
                               design_fn=lambda _e, _t, _g, gain_bound, **kw:
                               _design(args, inputs, gain_bound, **kw))
        rows = tradeoff_rows(points)
        print(f"mu vs largest gain, method {args.method}, sigma {args.sigma:g}, P >= I")
        print(tradeoff_markdown(rows), end="")
        if out is not None:
            write_json_atomic(out, {"method": args.method, "sigma": args.sigma, "rows": rows})
        return 0

    design = _design(args, inputs, args.gain_bound)
    summary = design_summary(design)
    summary["out"] = str(out) if out is not None else None
    if out is not None:
        save_design(design, out)
    print(json.dumps(summary, indent=1, default=str))
    if not design.verified:
        failed = [k for k, v in design.checks.items() if isinstance(v, dict) and not v.get("ok")]
        print(f"jaxobs design: warning: {design.method} design (solver status "
              f"{design.status!r}) is NOT verified by the certificate check "
              f"(failed: {', '.join(failed) or 'none'})", file=sys.stderr)
        if args.require_verified:
            return 1
    return 0
