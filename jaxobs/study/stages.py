"""The stages of ``jaxobs reproduce``: truth, bounds, designs, estimator rows, figures.

Each stage is a plain function of the study config and the previous stages' outputs, so it can be
run, tested and timed alone; ``jaxobs.study.reproduce`` strings them together.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from jaxobs._validation import JaxobsError
from jaxobs.study.config import StudyConfig

# ----------------------------------------------------------------------------- truth and bounds


def scenario_for(cfg: StudyConfig):
    """The study's ``Scenario`` (the arm, ``cfg.scenario``'s grid, noise and x0)."""
    from jaxobs.simulate import paper_scenario

    sc = cfg.scenario
    return paper_scenario(noise=sc.noise, dt=sc.dt, t_final=sc.t_final, x0=sc.x0,
                          noise_maps=sc.noise_maps, variance=sc.variance)


def simulate_truth(cfg: StudyConfig, scenario):
    """The truth every row is run on: ``cfg.seeds.count`` seeds of ``scenario``."""
    from jaxobs.simulate import simulate

    traj = simulate(scenario, cfg.seeds.count)
    x = np.asarray(traj.x)
    finite = np.all(np.isfinite(x), axis=(1, 2))
    if not finite.all():  # no row could be scored against it
        bad = np.flatnonzero(~finite)
        raise JaxobsError(
            f"the truth diverged (NaN or inf) in {bad.size} of {finite.size} seeds (first: "
            f"seed {bad[0]}) from scenario.x0 = {list(cfg.scenario.x0)}: check the study's "
            "[scenario] keys")
    # an L2 error between two states this large would overflow float64: none could be measured
    limit = np.sqrt(np.finfo(float).max / x.shape[1]) / 2
    if np.max(np.abs(x)) > limit:
        raise JaxobsError(
            f"the truth reaches |x| = {np.max(np.abs(x)):.3g} (more than {limit:.3g}, where "
            f"errors overflow float64) from scenario.x0 = {list(cfg.scenario.x0)}: check the "
            "study's [scenario] keys")
    return traj


class DesignInputs(NamedTuple):
    """The arm's design inputs (``jaxobs.design.defaults.ArmDesignInputs``) and their sources."""

    arm: Any
    empirical: dict

    def describe(self) -> dict:
        a = self.arm
        return {"theta_bounds": a.theta_bounds, "state_bounds": a.state_bounds,
                "gamma": np.asarray(a.gamma).tolist(), "sources": a.sources,
                "empirical_from_truth": self.empirical}


def design_inputs(cfg: StudyConfig, truth) -> DesignInputs:
    """Theta box (paper or empirical), state box and Gamma, rho box, check trajectory."""
    from jaxobs.bounds import empirical_bounds
    from jaxobs.design.defaults import arm_design_inputs
    from jaxobs.systems.two_link_arm import arm_nlpv

    emb = arm_nlpv()
    n = emb.system.n_states
    names = [f"x{i + 1}" for i in range(n)]
    x = np.asarray(truth.x[: cfg.bounds.seeds])
    emp = empirical_bounds(x, emb, margin=cfg.bounds.margin, state_names=names)
    if cfg.bounds.source == "empirical":
        given = {k: emp[k] for k in emb.theta_names}
        arm = arm_design_inputs(given, bounds_source=f"empirical bounds of {x.shape[0]} seeds "
                                f"(margin {cfg.bounds.margin:g})")
    else:
        arm = arm_design_inputs()
    return DesignInputs(arm, {k: list(v) for k, v in emp.items()})


# ----------------------------------------------------------------------------- designs


def _design_call(method: str, inputs: DesignInputs, cfg: StudyConfig, gain_bound):
    from jaxobs.design.baselines import design_dmvt, design_quasi_lpv
    from jaxobs.design.nlpv_lmi import design_nlpv

    a = inputs.arm
    kw = dict(sigma=cfg.design.sigma, gain_bound=gain_bound, trajectory=a.check_states,
              synthesis={"bounds_sources": a.sources, "state_bounds": a.state_bounds})
    if method == "nlpv":
        return design_nlpv(a.embedding, a.theta_bounds, a.gamma, **kw)
    if method == "dmvt":
        return design_dmvt(a.embedding, a.theta_bounds, a.jacobian, **kw)
    if method == "qlpv":
        return design_quasi_lpv(a.quasi_lpv, a.rho_bounds, **kw)
    raise JaxobsError(f"design.methods: unknown method {method!r}")


def make_designs(cfg: StudyConfig, inputs: DesignInputs, method: str) -> list:
    """``method`` as printed and with ``cfg.design.gain_bound``: a (Design | error) per variant.

    An infeasible variant is returned as its ``InfeasibleDesign`` exception (reported in Table
    1), not raised.
    """
    from jaxobs.design.nlpv_lmi import InfeasibleDesign

    out = []
    for k in (None, cfg.design.gain_bound):
        try:
            out.append(_design_call(method, inputs, cfg, k))
        except InfeasibleDesign as exc:
            exc.gain_bound = k
            out.append(exc)
    return out


def design_rows(method: str, variants: list, sigma: float) -> list[dict]:
    from jaxobs.design.nlpv_lmi import InfeasibleDesign
    from jaxobs.design.table1 import design_summary, infeasible_summary

    rows = []
    for v in variants:
        if isinstance(v, InfeasibleDesign):
            rows.append(infeasible_summary(method, getattr(v, "gain_bound", None), v, sigma))
        else:
            rows.append(design_summary(v))
    return rows


def failed_design_rows(method: str, message: str, cfg: StudyConfig) -> list[dict]:
    return [{"method": method, "gain_bound": k, "feasible": False, "status": f"failed: {message}",
             "verified": False, "mu": float("nan"), "sqrt_mu": float("nan"),
             "max_gain": float("nan"), "cancellation_residual": None, "L0D": None,
             "l2_gain_bound": None, "solve_seconds": float("nan"), "n_vertices": None,
             "max_vertex_rel_eig": None, "sigma": cfg.design.sigma}
            for k in (None, cfg.design.gain_bound)]


def tradeoff(cfg: StudyConfig, inputs: DesignInputs) -> list[dict]:
    """The mu-vs-largest-gain curve of Theorem 1 over ``cfg.design.sweep``."""
    from jaxobs.design.nlpv_lmi import gain_tradeoff
    from jaxobs.design.table1 import tradeoff_rows

    a = inputs.arm
    points = gain_tradeoff(a.embedding, a.theta_bounds, a.gamma,
                           gain_bounds=tuple(cfg.design.sweep), sigma=cfg.design.sigma,
                           trajectory=a.check_states)
    return tradeoff_rows(points)


def table1_text(rows: list[dict], sweep: list[dict], sigma: float) -> str:
    from jaxobs.design.table1 import table1_markdown, tradeoff_markdown

    text = table1_markdown(rows, title="Table 1: observer LMIs on the two-link arm")
    if sweep:
        text += ("\n### Theorem 1 with a gain bound: mu against the largest gain entry "
                 f"(sigma = {sigma:g})\n\n" + tradeoff_markdown(sweep))
    return text


# ----------------------------------------------------------------------------- estimator rows


class Row(NamedTuple):
    """One Table 2 row: ``key`` (e.g. "ekf", "mhe-0.05"), label, seeds, options."""

    key: str
    label: str
    seeds: int
    options: dict


ROW_LABELS = {
    "nlpv": "NLPV observer",
    "nlpv-shared": "NLPV observer, shared noise (paper's NLPV setup)",
    "ekf": "EKF (continuous-time)",
    "ekf-cd": "EKF (continuous-discrete)",
    "ukf": "UKF",
    "iekf": "iterated EKF",
}


def estimator_rows(cfg: StudyConfig) -> list[Row]:
    """The rows ``cfg.estimators`` asks for; "mhe" expands to one row per ``cfg.mhe.dts``."""
    rows = []
    for name in cfg.estimators:
        if name != "mhe":
            rows.append(Row(name, ROW_LABELS[name], cfg.seeds.count, {}))
            continue
        for mdt in cfg.mhe.dts:
            fine = abs(mdt - cfg.scenario.dt) < 1e-12
            seeds = min(cfg.seeds.mhe_fine, cfg.seeds.count) if fine else cfg.seeds.count
            rows.append(Row(f"mhe-{mdt:g}", f"MHE (dt = {mdt:g})", seeds, {"mhe_dt": mdt}))
    return rows


def run_row(cfg: StudyConfig, row: Row, scenario, truth, designs: dict,
            windows, progress=None) -> tuple[dict, dict]:
    """Run one estimator row over its seeds: (Table 2 summary dict, seed single-run arrays);
    ``progress(done, total)`` after each chunk of seeds."""
    from jaxobs.metrics import error_summary
    from jaxobs.study.montecarlo import run_estimator_on_truth

    t0 = time.perf_counter()
    if row.key == "nlpv-shared":  # the paper's NLPV-section noise, same seeds
        import dataclasses

        shared = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario,
                                                                       noise_maps="shared"))
        scenario = scenario_for(shared)
        truth = simulate_truth(dataclasses.replace(
            shared, seeds=dataclasses.replace(cfg.seeds, count=row.seeds)), scenario)
    y = truth.y[: row.seeds]
    x = truth.x[: row.seeds]
    design = None
    if row.key.startswith("nlpv"):
        choice = cfg.design.observer if row.key == "nlpv" else cfg.design.observer_shared
        key = ("nlpv", cfg.design.gain_bound if choice == "bounded" else None)
        design = designs.get(key)
        if design is None:
            raise JaxobsError(f"no Theorem 1 design ({choice}) to run the NLPV observer with "
                              "(see Table 1)")
    name = "nlpv" if row.key.startswith("nlpv") else row.key
    if row.key.startswith("mhe"):
        name = "mhe"
    t_hat, x_hat, extra = run_estimator_on_truth(
        name, scenario, truth.t, y, truth.u, design=design, study=cfg, progress=progress,
        **row.options)
    idx = np.searchsorted(np.asarray(truth.t), np.asarray(t_hat) - 1e-12)
    xt = np.asarray(x)[:, idx]
    summary = error_summary(np.asarray(t_hat), xt, np.asarray(x_hat), windows)
    seconds = time.perf_counter() - t0
    steps = len(t_hat) - 1
    s0 = cfg.seeds.single_run
    out = {
        "row": row.key, "label": row.label, "status": "ok", "seeds": row.seeds,
        "steps": steps, "diverged": summary["diverged"],
        "diverged_seeds": summary["diverged_seeds"], "windows": summary["windows"],
        "single_run": {w: np.asarray(v)[s0].tolist() for w, v in summary["per_seed"].items()},
        "per_seed": {w: np.asarray(v).tolist() for w, v in summary["per_seed"].items()},
        "seconds": seconds, "ns_per_seed_step": seconds / (row.seeds * max(steps, 1)) * 1e9,
        **extra,
    }
    if design is not None:
        out["design"] = {"method": design.method, "gain_bound": design.gain_bound,
                         "verified": design.verified, "max_gain": design.max_gain}
    single = {"t": np.asarray(t_hat), "x_hat": np.asarray(x_hat[s0]), "x": xt[s0],
              "t_truth": np.asarray(truth.t), "x_truth": np.asarray(truth.x[s0])}
    return out, single


# ----------------------------------------------------------------------------- figures


def figures(cfg: StudyConfig, out: Path, truth, single: dict, rows: list[dict],
            sweep: list[dict], windows: list[str]) -> list[str]:
    """Write every figure (PNG + PDF) and return the file names."""
    from jaxobs.study import figures as F

    files = []
    s0 = cfg.seeds.single_run
    labels = {r["row"]: r["label"] for r in rows}
    for key, d in single.items():
        fig = F.states_figure(d["t_truth"], d["x_truth"], d["t"], d["x_hat"],
                              f"{labels[key]}: true and estimated states (seed {s0})")
        files += F.save(fig, out, f"states_{key}")
    for key in ("nlpv", "nlpv-shared"):
        if key in single:
            d = single[key]
            fig = F.error_figure(d["t"], d["x"], d["x_hat"],
                                 f"{labels[key]}: estimation error (seed {s0})")
            files += F.save(fig, out, f"{key.replace('-', '_')}_error")
    ok = {r["row"]: np.asarray(r["per_seed"][windows[-1]]) for r in rows
          if r.get("status") == "ok"}
    if ok:
        files += F.save(F.distribution_figure(ok, windows[-1]), out, "error_distribution")
    if sweep:
        files += F.save(F.tradeoff_figure(sweep), out, "tradeoff")
    return files
