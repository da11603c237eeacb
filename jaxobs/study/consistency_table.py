"""Filter consistency as a study output: the EKF's NEES and NIS over seeds, with chi-square bands.

    summary, curves = ekf_consistency(scenario, seeds=1000)  # results entries, (N+1,) curves
    plot_consistency(curves, summary, "consistency.png")

The EKF runs on the fast path (``ekf_seeds_last`` with outputs P and NIS), in chunks of seeds;
NEES_k = e_k^T P_k^-1 e_k with e_k = x_hat_k - x_k (dof n), NIS_k = r_k^T S_k^-1 r_k (dof p).
``consistency.consistency_summary`` compares the seed average at each step with the band of
chi2(S d) / S, and the average over seeds and steps with its own band: a filter whose covariance
can be believed stays inside.
"""

from __future__ import annotations

import numpy as np

from jaxobs.consistency import consistency_summary, normalized_squares
from jaxobs.estimators import ekf as E
from jaxobs.estimators._batching.run import run_seeds_last
from jaxobs.simulate import simulate


def ekf_consistency(scenario, seeds: int, *, chunk: int = 100, config=None, x0_hat=None,
                    confidence: float = 0.95) -> tuple[dict, dict]:
    """(summary, curves) of the EKF on ``scenario`` over seeds 0..seeds-1: summary
    {"nees": ..., "nis": ...} (``consistency_summary`` each, plus "diverged", the seeds with a
    non-finite NEES, left out of the averages and counted); curves {"t", "nees", "nis"}: the
    per-step seed averages (N+1,). ``config``: default ``ekf.config_for(scenario)``."""
    cfg = E.config_for(scenario) if config is None else config
    est = E.ekf_seeds_last(scenario.system, cfg, outputs=("P", "nis"))
    n = scenario.system.n_states
    x0 = np.zeros(n) if x0_hat is None else np.asarray(x0_hat, dtype=float)
    nees_all, nis_all = [], []
    for start in range(0, int(seeds), int(chunk)):
        tr = simulate(scenario, list(range(start, min(start + chunk, int(seeds)))))
        res = run_seeds_last(est, tr.y, tr.t, tr.u if cfg.use_input else None, x0,
                             outputs=("P", "nis"))
        nees_all.append(np.asarray(normalized_squares(res.x_hat - tr.x, res.diagnostics["P"])))
        nis_all.append(np.asarray(res.diagnostics["nis"]))
    nees, nis = np.concatenate(nees_all), np.concatenate(nis_all)
    ok = np.all(np.isfinite(nees), axis=1) & np.all(np.isfinite(nis), axis=1)
    summary = {"estimator": "ekf", "diverged": int(np.sum(~ok)),
               "nees": consistency_summary(nees[ok], n, confidence),
               "nis": consistency_summary(nis[ok], scenario.system.n_outputs, confidence)}
    curves = {"t": np.asarray(tr.t), "nees": nees[ok].mean(axis=0), "nis": nis[ok].mean(axis=0)}
    return summary, curves


def plot_consistency(curves: dict, summary: dict, path) -> None:
    """Per-step seed averages of NEES and NIS with their chi-square bands, to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharex=True)
    for ax, key in zip(axes, ("nees", "nis"), strict=True):
        s = summary[key]
        ax.plot(curves["t"], curves[key], lw=0.6, label=f"mean over {s['seeds']} seeds")
        for b in s["band"]:
            ax.axhline(b, color="k", ls="--", lw=0.8)
        ax.set(title=f"{summary['estimator'].upper()} {key.upper()} (dof {s['dof']}): "
                     f"{100 * s['fraction_inside']:.0f}% of steps inside the "
                     f"{100 * s['confidence']:.0f}% band", xlabel="t [s]", yscale="log")
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
