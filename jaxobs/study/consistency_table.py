"""Filter consistency as a study output: NEES and NIS over seeds, with chi-square bands.

    summary, curves = ekf_consistency(scenario, seeds=1000)    # the EKF on fresh seeds
    out = study_consistency(cfg, scenario, truth)              # every covariance row of a study
    plot_consistency(out["curves"], out["filters"], "consistency.png")

The filters run on the fast path (the seeds-last layout of ``ScoredFilter``: the filter with
NEES and NIS computed in its step, no covariance stored), in chunks of seeds; NEES_k =
e_k^T P_k^-1 e_k with e_k = x_hat_k - x_k (dof n), NIS_k = r_k^T S_k^-1 r_k (dof p).
``consistency.consistency_summary`` compares the seed average at each step with the band of
chi2(S d) / S, and the average over seeds and steps with its own band: a filter whose covariance
can be believed stays inside. ``study_consistency`` is ``jaxobs reproduce``'s stage: it reuses
the study's truth (no second simulation), one summary per filter row with a covariance
(``COVARIANCE_ROWS``) and per window of the study.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxobs.consistency import consistency_summary
from jaxobs.estimators import ekf as E
from jaxobs.estimators import run_seeds_last, seeds_last_of
from jaxobs.estimators.base import StepOutput
from jaxobs.simulate import simulate

#: The study's rows whose filters carry a covariance, and their labels.
COVARIANCE_ROWS = {"ekf": "EKF (continuous-time)", "ekf-cd": "EKF (continuous-discrete)",
                   "ukf": "UKF", "iekf": "iterated EKF"}


def covariance_filter(name: str, system, config: E.EKFConfig):
    """The per-seed filter of row ``name`` (``COVARIANCE_ROWS``) reporting P and NIS."""
    from jaxobs.estimators import iekf as IE
    from jaxobs.estimators import ukf as UK

    make = {"ekf": E.ekf, "ekf-cd": E.ekf_cd, "ukf": UK.ukf, "iekf": IE.iekf}[name]
    return make(system, config, outputs=("P", "nis"))


def inverse_quadratic(P, e):
    """e^T P^-1 e for a symmetric positive definite P (n, n), e (n,): Cholesky and one
    triangular solve (the seeds-last transformation evaluates both entry by entry)."""
    L = jax.lax.linalg.cholesky(P, symmetrize_input=False)
    z = jax.lax.linalg.triangular_solve(L, e[:, None], left_side=True, lower=True)[:, 0]
    return z @ z


class ScoredFilter(eqx.Module):
    """A Kalman-type filter scored against the truth as it runs (``base.Estimator`` shape):
    its measurement is (y_k (p,), x_k (n,)) side by side; each step reports the filter's
    estimate and {"nees": e^T P^-1 e, "nis": r^T S^-1 r} (e = x_hat - x_k), so that no
    covariance is stored."""

    inner: E.KalmanFilter

    @property
    def n_states(self) -> int:
        return self.inner.n_states

    @property
    def n_outputs(self) -> int:
        return self.inner.n_outputs + self.inner.n_states

    @property
    def n_inputs(self) -> int:
        return self.inner.n_inputs

    @property
    def dt(self) -> float:
        return self.inner.dt

    @property
    def name(self) -> str:
        return f"{self.inner.name} scored"

    @property
    def accepts(self) -> tuple[str, ...]:
        return ()

    def init(self, x0):
        return self.inner.init(x0)

    def step(self, state, obs):
        p = self.inner.n_outputs
        state, out = self.inner.step(state, obs._replace(y=obs.y[:p]))
        nees = inverse_quadratic(out.diagnostics["P"], out.x_hat - obs.y[p:])
        return state, StepOutput(out.x_hat, {"nees": nees, "nis": out.diagnostics["nis"]})


def squares_runner(est, t, u, x0_hat, chunk: int):
    """``run(y (k, N+1, p), x (k, N+1, n)) -> (NEES (k, N+1), NIS (k, N+1))`` numpy of the
    per-seed filter ``est`` (outputs P, NIS) on its fast path (``ScoredFilter``), compiled once
    for ``chunk`` seeds (k <= chunk: padded with copies of the last seed, dropped again)."""
    scored = seeds_last_of(ScoredFilter(est))
    t = jnp.asarray(t)
    u = None if u is None else jnp.asarray(u)
    x0 = np.asarray(x0_hat, dtype=float)

    @jax.jit
    def squares(yx):
        d = run_seeds_last(scored, yx, t, u, x0, outputs=("nees", "nis")).diagnostics
        return d["nees"], d["nis"]

    def run(y, x):
        k = y.shape[0]
        yx = np.concatenate([np.asarray(y), np.asarray(x)], axis=-1)
        nees, nis = squares(np.pad(yx, [(0, chunk - k), (0, 0), (0, 0)], mode="edge"))
        return np.asarray(nees)[:k], np.asarray(nis)[:k]

    return run


def summarize(name: str, nees, nis, n: int, p: int, t, windows=(), confidence: float = 0.95):
    """(summary, curves) of NEES, NIS (S, N+1) on the grid t (N+1,): summary {"estimator",
    "diverged" (seeds with a non-finite value, left out), "nees", "nis" (``consistency_summary``
    over all steps), "windows" {label: {"nees", "nis"}} over each (t0, t1)}; curves {"t",
    "nees", "nis"}: the per-step seed averages (N+1,)."""
    from jaxobs.metrics import window_label

    nees, nis, t = np.asarray(nees), np.asarray(nis), np.asarray(t)
    ok = np.all(np.isfinite(nees), axis=1) & np.all(np.isfinite(nis), axis=1)
    nees, nis = nees[ok], nis[ok]
    summary = {"estimator": name, "diverged": int(np.sum(~ok)),
               "nees": consistency_summary(nees, n, confidence),
               "nis": consistency_summary(nis, p, confidence), "windows": {}}
    for t0, t1 in windows:
        inside = (t >= t0 - 1e-12) & (t <= t1 + 1e-12)
        summary["windows"][window_label((t0, t1))] = {
            "nees": consistency_summary(nees[:, inside], n, confidence),
            "nis": consistency_summary(nis[:, inside], p, confidence)}
    return summary, {"t": t, "nees": nees.mean(axis=0), "nis": nis.mean(axis=0)}


def ekf_consistency(scenario, seeds: int, *, chunk: int = 100, config=None, x0_hat=None,
                    confidence: float = 0.95) -> tuple[dict, dict]:
    """(summary, curves) of the EKF on ``scenario`` over seeds 0..seeds-1, simulated here
    chunk by chunk (``summarize``). ``config``: default ``ekf.config_for(scenario)``."""
    cfg = E.config_for(scenario) if config is None else config
    n = scenario.system.n_states
    x0 = np.zeros(n) if x0_hat is None else np.asarray(x0_hat, dtype=float)
    chunk = min(int(chunk), int(seeds))
    tr = simulate(scenario, list(range(chunk)))
    run = squares_runner(covariance_filter("ekf", scenario.system, cfg), tr.t,
                         tr.u if cfg.use_input else None, x0, chunk)
    parts = []
    for start in range(0, int(seeds), chunk):
        if start:
            tr = simulate(scenario, list(range(start, min(start + chunk, int(seeds)))))
        parts.append(run(tr.y, tr.x))
    nees, nis = (np.concatenate(v) for v in zip(*parts, strict=True))
    return summarize("ekf", nees, nis, n, scenario.system.n_outputs, tr.t,
                     confidence=confidence)


def study_consistency(cfg, scenario, truth, *, chunk: int = 100, progress=None) -> dict:
    """NEES and NIS of the study ``cfg``'s rows in ``COVARIANCE_ROWS`` on its ``truth`` (all
    ``cfg.seeds.count`` seeds; each filter as its Table 2 row runs it: the study's [ekf]
    statistics, started at [scenario] x0_hat and P0 where given, else at zero and [ekf] p0):
    {"filters": [summary per row], "curves": {row: curves}} (``summarize``, windows of
    ``cfg.scenario.windows``). ``progress(done, total)`` after each chunk (total: seeds times
    filters)."""
    from jaxobs.study.config import initial_options
    from jaxobs.study.montecarlo import filter_config

    names = [k for k in cfg.estimators if k in COVARIANCE_ROWS]
    n_seeds = int(truth.y.shape[0])
    chunk = min(int(chunk), n_seeds)
    n, p = scenario.system.n_states, scenario.system.n_outputs
    windows = [tuple(map(float, w)) for w in cfg.scenario.windows]
    out = {"filters": [], "curves": {}}
    for i, name in enumerate(names):
        start_at = initial_options(cfg, name)  # [scenario] x0_hat, P0 as the row has them
        fc = filter_config(scenario, cfg, truth.u, None, None, P0=start_at.get("P0"))
        u = truth.u if fc.use_input else None
        run = squares_runner(covariance_filter(name, scenario.system, fc), truth.t, u,
                             start_at.get("x0_hat", np.zeros(n)), chunk)
        parts = []
        for start in range(0, n_seeds, chunk):
            parts.append(run(truth.y[start:start + chunk], truth.x[start:start + chunk]))
            if progress is not None:
                progress(i * n_seeds + min(start + chunk, n_seeds), len(names) * n_seeds)
        nees, nis = (np.concatenate(v) for v in zip(*parts, strict=True))
        summary, curves = summarize(name, nees, nis, n, p, truth.t, windows)
        out["filters"].append({**summary, "label": COVARIANCE_ROWS[name]})
        out["curves"][name] = curves
    return out


def consistency_markdown(summaries: list[dict]) -> str:
    """Markdown table: per filter and window, the mean NEES / NIS against their dof, the share
    of steps whose seed average is inside the band (and above / below it), the band."""
    head = ["filter", "seeds", "diverged", "window", "quantity", "dof", "mean",
            "steps inside band", "above", "below", "band of the seed average"]
    lines = ["## Consistency: NEES and NIS over seeds", "",
             "Per step the average over seeds of NEES = e^T P^-1 e (dof n) and NIS = r^T S^-1 r "
             "(dof p) against the two-sided chi-square band of that average (chi2(S dof) / S); "
             "a filter whose covariance is right stays inside at about the band's confidence "
             "share of the steps, above it when P (S) is too small, below when too large (NEES is "
             "correlated from step to step: its excursions come in runs, so its share inside is "
             "noisier than the NIS's).", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summaries:
        parts = list(s.get("windows", {}).items())
        if all(v["nees"]["steps"] != s["nees"]["steps"] for _, v in parts):  # none is the whole
            parts.insert(0, ("all steps", {"nees": s["nees"], "nis": s["nis"]}))
        for window, vals in parts:
            for key in ("nees", "nis"):
                v = vals[key]
                lines.append("| " + " | ".join([
                    s.get("label", s["estimator"]), str(v["seeds"]), str(s["diverged"]),
                    window if window == "all steps" else f"{window} s",
                    key.upper(), str(v["dof"]), f"{v['mean']:.3f}",
                    f"{100 * v['fraction_inside']:.1f}% ({100 * v['confidence']:.0f}% band)",
                    f"{100 * v['fraction_above']:.1f}%", f"{100 * v['fraction_below']:.1f}%",
                    f"[{v['band'][0]:.3f}, {v['band'][1]:.3f}]"]) + " |")
    return "\n".join(lines) + "\n"


def consistency_figure(curves: dict, summaries: list[dict]):
    """NEES and NIS (two panels): each filter's per-step seed average, the band dashed."""
    import matplotlib.pyplot as plt

    from jaxobs.study.figures import STYLE

    by_name = {s["estimator"]: s for s in summaries}
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(1, 2, figsize=(9.6, 3.4), sharex=True, layout="constrained")
        for ax, key in zip(axes, ("nees", "nis"), strict=True):
            for name, c in curves.items():
                s = by_name[name][key]
                ax.plot(c["t"], c[key], lw=0.6, label=f"{by_name[name].get('label', name)}: "
                        f"{100 * s['fraction_inside']:.1f}% inside")
            first = by_name[next(iter(curves))][key]
            for b in first["band"]:
                ax.axhline(b, color="k", ls="--", lw=0.8)
            ax.set(title=f"{key.upper()} (dof {first['dof']}), mean over {first['seeds']} "
                         f"seeds; {100 * first['confidence']:.0f}% band dashed",
                   xlabel="time [s]")
            # below the panels, clear of the curves (filters that agree draw over each other)
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncols=2)
    return fig


def plot_consistency(curves: dict, summaries: list[dict], path) -> None:
    """``consistency_figure`` to ``path`` (curves {row: curves}, one summary per row)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = consistency_figure(curves, summaries)
    fig.savefig(path, dpi=110)
    plt.close(fig)
