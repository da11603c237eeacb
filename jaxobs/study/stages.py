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
from jaxobs.study.config import StudyConfig, check_rows_for_model, initial_options

# ----------------------------------------------------------------------------- truth and bounds


def scenario_for(cfg: StudyConfig):
    """The study's ``Scenario``: the arm (or ``cfg.system.factory``'s system) on
    ``cfg.scenario``'s grid, noise and x0."""
    from jaxobs.simulate import paper_scenario

    sc = cfg.scenario
    if cfg.system.factory:
        from jaxobs.systems.loading import load_factory, user_scenario

        what = "study: key 'system.factory'"
        obj = load_factory(cfg.system.factory, what=what)
        n = getattr(obj, "system", obj).n_states
        if len(sc.x0) != n:
            raise JaxobsError(f"study: key 'scenario.x0' has {len(sc.x0)} entries, the system "
                              f"{cfg.system.factory!r} has {n} states")
        scenario = user_scenario(obj, dt=sc.dt, t_final=sc.t_final, x0=sc.x0, noise=sc.noise,
                                 variance=sc.variance, what=what)
        check_rows_for_model(cfg, scenario.system)
        return scenario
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
    # theta as the observer schedules on it: theta(y) of the truth's noisy measurements
    y = np.asarray(truth.y[: cfg.bounds.seeds])
    emp_y = empirical_bounds(y, margin=cfg.bounds.margin, state_names=["y1", "y2"],
                             scheduling=emb.scheduling_from_output,
                             parameter_names=emb.theta_names)
    if cfg.bounds.source == "empirical":
        given = {k: emp_y[k] for k in emb.theta_names}
        arm = arm_design_inputs(given, bounds_source=f"empirical bounds of theta(y), "
                                f"{x.shape[0]} seeds (margin {cfg.bounds.margin:g})")
    else:
        arm = arm_design_inputs()
    empirical = {k: list(v) for k, v in emp.items()}
    empirical.update({f"{k}(y)": list(emp_y[k]) for k in emb.theta_names})
    return DesignInputs(arm, empirical)


#: Rows on the study's truth with a design of their own (``default_design``'s kinds).
ROW_DESIGNS = {"nlpv": "theorem1", "nlpv-dmvt": "dmvt", "nlpv-h2": "h2"}


def row_designs(cfg: StudyConfig, inputs: DesignInputs, scenario, rows) -> dict:
    """The designs of the rows in ``ROW_DESIGNS`` that ``rows`` holds, each solved for the
    study's noise maps on the theta box of ``inputs`` (paper or empirical): {row key: Design or
    its ``InfeasibleDesign``}."""
    from jaxobs.design.defaults import arm_design_inputs
    from jaxobs.design.nlpv_lmi import InfeasibleDesign
    from jaxobs.study.designs import default_design

    wanted = [r.key for r in rows if r.key in ROW_DESIGNS]
    if not wanted:
        return {}
    a = inputs.arm
    arm = arm_design_inputs(a.theta_bounds, bounds_source=a.sources["theta_bounds"],
                            noise_maps=cfg.scenario.noise_maps)
    bound = cfg.design.gain_bound if cfg.design.observer == "bounded" else None
    out = {}
    for key in wanted:
        kind = ROW_DESIGNS[key]
        try:
            out[key] = default_design(noise_maps=cfg.scenario.noise_maps, kind=kind,
                                      gain_bound=bound if kind == "theorem1"
                                      else cfg.design.gain_bound,
                                      sigma=None if kind == "h2" else cfg.design.sigma,
                                      scenario=scenario, inputs=arm)
        except InfeasibleDesign as exc:
            out[key] = exc
    return out


# ----------------------------------------------------------------------------- designs


def _design_call(method: str, inputs: DesignInputs, cfg: StudyConfig, gain_bound):
    from jaxobs.design.baselines import design_dmvt, design_quasi_lpv
    from jaxobs.design.nlpv_lmi import design_nlpv

    a = inputs.arm
    kw = dict(sigma=cfg.design.sigma, gain_bound=gain_bound, trajectory=a.check_trajectory,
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
                           trajectory=a.check_trajectory)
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
    "nlpv": "NLPV observer, Theorem 1",
    "nlpv-dmvt": "NLPV observer, DMVT design",
    "nlpv-h2": "NLPV observer, H2 design (DMVT treatment, noise-intensity weights)",
    "nlpv-shared": "NLPV observer, shared noise, own Theorem 1 solve as printed",
    "nlpv-paper": "NLPV observer, shared noise, the paper's printed gains",
    "ekf": "EKF (continuous-time)",
    "ekf-cd": "EKF (continuous-discrete)",
    "ukf": "UKF",
    "iekf": "iterated EKF",
}
#: Rows run on the paper's NLPV-section (shared) noise instead of the study's truth.
SHARED_ROWS = ("nlpv-shared", "nlpv-paper")


def estimator_rows(cfg: StudyConfig) -> list[Row]:
    """The rows ``cfg.estimators`` asks for; "mhe" expands to one row per ``cfg.mhe.dts``."""
    rows = []
    d = cfg.design
    k = f"K = {d.gain_bound:g}, " if d.observer == "bounded" else "as printed, "
    settings = {"nlpv": f" ({k}sigma = {d.sigma:g})",
                "nlpv-dmvt": f" (K = {d.gain_bound:g}, sigma = {d.sigma:g})",
                "nlpv-h2": ""}
    for name in cfg.estimators:
        if name != "mhe":
            rows.append(Row(name, ROW_LABELS[name] + settings.get(name, ""), cfg.seeds.count,
                            {}))
            continue
        for mdt in cfg.mhe.dts:
            fine = abs(mdt - cfg.scenario.dt) < 1e-12
            seeds = min(cfg.seeds.mhe_fine, cfg.seeds.count) if fine else cfg.seeds.count
            rows.append(Row(f"mhe-{mdt:g}", f"MHE (dt = {mdt:g})", seeds, {"mhe_dt": mdt}))
    return rows


def _row_design(cfg: StudyConfig, row: Row, designs: dict):
    """(design, options) of an NLPV row; raises ``JaxobsError`` when its design is missing."""
    from jaxobs.design.nlpv_lmi import InfeasibleDesign

    options = {"clip_theta": cfg.design.scheduling == "clipped"}
    if row.key == "nlpv-paper":
        from jaxobs.estimators.nlpv import paper_gains_design
        from jaxobs.systems.two_link_arm import arm_nlpv

        # only gains are printed (no P, M, box): nothing to verify; run, flagged, on purpose
        return paper_gains_design(arm_nlpv(noise="shared")), {**options,
                                                               "allow_unverified": True}
    if row.key == "nlpv-shared":
        key = ("nlpv", cfg.design.gain_bound if cfg.design.observer_shared == "bounded"
               else None)
        design, what = designs.get(key), f"Theorem 1 ({cfg.design.observer_shared}, Table 1)"
    else:
        design, what = designs.get(("row", row.key)), f"{row.label} design"
    if design is None or isinstance(design, InfeasibleDesign):
        why = f": {design}" if isinstance(design, InfeasibleDesign) else " (see Table 1)"
        raise JaxobsError(f"no {what} to run the NLPV observer with{why}")
    return design, options


def theta_outside(design, y) -> dict:
    """Share of theta(y) samples (every 10th of y (S, N+1, p)) outside ``design``'s theta box,
    and the largest excursion relative to the box width."""
    import jax

    from jaxobs.design.polytope import outside_box
    from jaxobs.systems.two_link_arm import arm_nlpv

    if not design.theta_bounds:
        return {"fraction": None, "reason": "the design has no theta box"}
    box = np.array([design.theta_bounds[n] for n in design.theta_names])
    yy = np.asarray(y)[:, ::10].reshape(-1, np.shape(y)[-1])
    theta = np.asarray(jax.jit(jax.vmap(arm_nlpv().scheduling_from_output))(yy))
    n_out, excursion = outside_box(theta, box)
    return {"fraction": n_out / len(theta), "max_excursion": excursion, "samples": len(theta)}


def run_row(cfg: StudyConfig, row: Row, scenario, truth, designs: dict,
            windows, progress=None, chunk: int | None = None) -> tuple[dict, dict]:
    """Run one estimator row over its seeds: (Table 2 summary dict, seed single-run arrays);
    ``progress(done, total)`` after each chunk of ``chunk`` seeds (default
    ``montecarlo.DEFAULT_CHUNK``). Across processes (``parallel.initialize``) each process runs
    its chunks (``parallel.process_chunks``) and the per-seed errors are gathered
    (``gathered_summary``): every process returns the numbers of a one-process run."""
    from jaxobs.parallel import process_chunks
    from jaxobs.study.montecarlo import DEFAULT_CHUNK, run_estimator_on_truth

    t0 = time.perf_counter()
    if row.key in SHARED_ROWS:  # the paper's NLPV-section noise, same seeds
        import dataclasses

        shared = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario,
                                                                       noise_maps="shared"))
        scenario = scenario_for(shared)
        truth = simulate_truth(dataclasses.replace(
            shared, seeds=dataclasses.replace(cfg.seeds, count=row.seeds)), scenario)
    y = truth.y[: row.seeds]
    x = truth.x[: row.seeds]
    design, options = None, dict(row.options)
    if row.key.startswith("nlpv"):
        design, more = _row_design(cfg, row, designs)
        options.update(more)
    name = "nlpv" if row.key.startswith("nlpv") else row.key
    if row.key.startswith("mhe"):
        name = "mhe"
    chunk = min(chunk or DEFAULT_CHUNK, row.seeds)
    n_chunks = -(-row.seeds // chunk)
    mine = process_chunks(n_chunks)
    options.update(initial_options(cfg, name))  # [scenario] x0_hat, P0
    # a process with no chunk of this row runs chunk 0 for the grid and contributes nothing
    t_hat, parts, extra = run_estimator_on_truth(
        name, scenario, truth.t, y, truth.u, design=design, study=cfg, progress=progress,
        chunk=chunk, chunk_ids=mine or [0], **options)
    s0 = cfg.seeds.single_run
    summary, x_hat0 = gathered_summary(truth.t, x, t_hat, parts if mine else [], mine, chunk,
                                       n_chunks, windows, s0)
    idx = np.searchsorted(np.asarray(truth.t), np.asarray(t_hat) - 1e-12)
    seconds = time.perf_counter() - t0
    steps = len(t_hat) - 1
    out = {
        "row": row.key, "label": row.label, "status": "ok", "seeds": row.seeds,
        "system": scenario.system.name, "state_names": list(scenario.system.state_names),
        "steps": steps, "diverged": summary["diverged"],
        "diverged_seeds": summary["diverged_seeds"], "windows": summary["windows"],
        "single_run": {w: np.asarray(v)[s0].tolist() for w, v in summary["per_seed"].items()},
        "per_seed": {w: np.asarray(v).tolist() for w, v in summary["per_seed"].items()},
        "seconds": seconds, "ns_per_seed_step": seconds / (row.seeds * max(steps, 1)) * 1e9,
        **extra,
    }
    out["noise_maps"] = "shared" if row.key in SHARED_ROWS else cfg.scenario.noise_maps
    if design is not None:
        out["design"] = {**extra.get("design", {}), "row_design": design.method}
        out["theta_y_outside_box"] = theta_outside(design, y)
    single = {"t": np.asarray(t_hat), "x_hat": x_hat0, "x": np.asarray(x[s0])[idx],
              "t_truth": np.asarray(truth.t), "x_truth": np.asarray(truth.x[s0])}
    return out, single


def gathered_summary(t, x, t_hat, parts: list, chunk_ids, chunk: int, n_chunks: int, windows,
                     s0: int) -> tuple[dict, np.ndarray]:
    """``metrics.error_summary`` of a row over all its seeds, from this process's chunks:
    ``parts[j]`` is x_hat (k, M, n) of chunk ``chunk_ids[j]`` (seeds c*chunk.., truth x (S, N+1,
    n) on the grid t, estimates on t_hat). Each chunk's per-seed errors are computed here and
    gathered from every process (``parallel.gather_chunks``); so is x_hat (M, n) of seed ``s0``.
    Returns (the summary dict, that x_hat)."""
    from jaxobs.metrics import diverged_seeds, l2_error, summary_of_errors
    from jaxobs.parallel import gather_chunks

    idx = np.searchsorted(np.asarray(t), np.asarray(t_hat) - 1e-12)
    t_hat = np.asarray(t_hat)
    errs, bad, own = [], [], []
    for c, x_hat in zip(chunk_ids, parts, strict=True):
        xt = np.asarray(x[c * chunk:(c + 1) * chunk])[:, idx]
        with np.errstate(invalid="ignore", over="ignore"):
            errs.append(np.stack([l2_error(t_hat, xt, x_hat, w) for w in windows], axis=1))
        bad.append(diverged_seeds(xt, x_hat))
        own.append(x_hat[s0 - c * chunk:][:1] if c == s0 // chunk else x_hat[:0])
    n = np.shape(x)[-1]
    errs = gather_chunks(errs, n_chunks, (len(windows), n))
    bad = gather_chunks(bad, n_chunks, dtype=bool)
    x_hat0 = gather_chunks(own, n_chunks, (len(t_hat), n))[0]
    return summary_of_errors(errs, bad, windows), x_hat0


# ----------------------------------------------------------------------------- figures


def figures(cfg: StudyConfig, out: Path, truth, single: dict, rows: list[dict],
            sweep: list[dict], windows: list[str]) -> list[str]:
    """Write every figure (PNG + PDF) and return the file names."""
    from jaxobs.study import figures as F

    files = []
    s0 = cfg.seeds.single_run
    labels = {r["row"]: r["label"] for r in rows}
    names = {r["row"]: r.get("state_names") for r in rows} if cfg.system.factory else {}
    for key, d in single.items():  # a user's system: its own state names on the panels
        fig = F.states_figure(d["t_truth"], d["x_truth"], d["t"], d["x_hat"],
                              f"{labels[key]}: true and estimated states (seed {s0})",
                              state_labels=names.get(key))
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
