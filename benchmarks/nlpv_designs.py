"""Which NLPV design is best on the paper's truth (separate noise): a sweep scored against the EKF.

Every candidate is solved for the separate noise maps (E = [I4 0], D = [0 I2]) on the paper's
theta box, run with theta(y) clipped into that box (the default scheduling), and scored by its
mean L2 error on 5..15 s per state divided by the EKF's on the same seeds, in the same run.
Candidates are ranked on training seeds 0..7 by their worst state; the best of each family is
then scored on held-out seeds 100..115. Families: Theorem 1 (sigma, gain bound K, the state box
behind Gamma), the DMVT treatment of the same L2 LMI (sigma, K) and the H2 variant
(``jaxobs.design.h2``; treatment, error weights). Not a test; about 5 minutes on 2 cores.

    python benchmarks/nlpv_designs.py
"""

from __future__ import annotations

import time

import numpy as np

from jaxobs.design.baselines import design_dmvt
from jaxobs.design.defaults import arm_design_inputs
from jaxobs.design.h2 import design_h2, noise_intensity_weights
from jaxobs.design.nlpv_lmi import InfeasibleDesign, design_nlpv
from jaxobs.design.polytope import gamma_from_jacobian_bounds, hull_with_point, jacobian_bounds
from jaxobs.metrics import error_summary
from jaxobs.simulate import paper_scenario, simulate
from jaxobs.study.designs import clip_scheduling
from jaxobs.study.montecarlo import run_estimator_on_truth

TRAIN, HELD_OUT = np.arange(8), np.arange(100, 116)


def main() -> None:
    sc = paper_scenario(noise_maps="separate")
    a = arm_design_inputs(noise_maps="separate")
    emb = a.embedding
    truths = {"train": simulate(sc, TRAIN), "held-out": simulate(sc, HELD_OUT)}

    def score(which, design=None):
        tr = truths[which]
        if design is None:
            t, xh, _ = run_estimator_on_truth("ekf", sc, tr.t, tr.y, tr.u)
        else:
            box = [design.theta_bounds[n] for n in emb.theta_names]
            t, xh, _ = run_estimator_on_truth("nlpv", sc, tr.t, tr.y, tr.u, design=design,
                                              embedding=clip_scheduling(emb, box),
                                              allow_unverified=True)
        s = error_summary(np.asarray(t), np.asarray(tr.x), xh, [(5.0, 15.0)])
        return np.asarray(s["windows"]["5-15"]["mean"])

    ekf = {k: score(k) for k in truths}
    print("EKF mean L2 on 5..15 s, train:", np.round(ekf["train"], 4),
          "held-out:", np.round(ekf["held-out"], 4))
    xs = np.asarray(truths["train"].x).reshape(-1, 4)  # a wider state box: the noisy truth's
    wide = hull_with_point(np.stack([xs.min(0), xs.max(0)], 1), np.zeros(4))
    lo, hi = jacobian_bounds(emb.nonlinearity, wide, emb.f_dependence)
    g_wide = gamma_from_jacobian_bounds(lo, hi)
    nw = noise_intensity_weights(sc)
    th = a.theta_bounds
    cands = []
    for s in (0.01, 0.1):
        for k in (10.0, 30.0, 100.0, 1000.0):
            cands.append(("Theorem 1", f"sigma {s:g}, K {k:g}",
                          lambda s=s, k=k: design_nlpv(emb, th, a.gamma, sigma=s, gain_bound=k,
                                                       check=False)))
    cands.append(("Theorem 1", "sigma 0.01, K 100, Gamma of the noisy truth's state box",
                  lambda: design_nlpv(emb, th, g_wide, sigma=0.01, gain_bound=100.0,
                                      check=False)))
    for s in (0.01, 0.1):
        for k in (30.0, 100.0, 1000.0):
            cands.append(("DMVT", f"sigma {s:g}, K {k:g}",
                          lambda s=s, k=k: design_dmvt(emb, th, a.jacobian, sigma=s,
                                                       gain_bound=k, check=False)))
    cands.append(("H2", "Young/Gamma treatment, error weight 1",
                  lambda: design_h2(emb, th, a.gamma, noise_weights=nw, check=False)))
    for ew in ((1, 1, 1, 1), (1, 1, 1, 4)):
        cands.append(("H2", f"DMVT treatment, error weights {ew}",
                      lambda ew=ew: design_h2(emb, th, treatment="dmvt", jacobian_bounds=a.jacobian,
                                              error_weight=ew, noise_weights=nw, check=False)))
    print("\n| family | setting | largest gain | ratio to EKF, train (x1, x2, x3, x4) | worst |")
    print("|---|---|---|---|---|")
    best: dict = {}
    for family, label, build in cands:
        t0 = time.perf_counter()
        try:
            d = build()
        except InfeasibleDesign as exc:
            print(f"| {family} | {label} | - | infeasible ({exc.status}) | - |")
            continue
        r = score("train", d) / ekf["train"]
        print(f"| {family} | {label} | {d.max_gain:.3g} | {', '.join(f'{v:.2f}' for v in r)} | "
              f"{r.max():.2f} |  ({time.perf_counter() - t0:.0f} s)", flush=True)
        if family not in best or r.max() < best[family][0]:
            best[family] = (r.max(), label, d)
    print("\nbest of each family on held-out seeds 100..115 (ratio to the EKF on them):")
    for family, (_, label, d) in best.items():
        r = score("held-out", d) / ekf["held-out"]
        print(f"  {family} ({label}): {', '.join(f'{v:.2f}' for v in r)}; worst {r.max():.2f}")


if __name__ == "__main__":
    main()
