"""The paper's study end to end: bounds, Table 1 designs, estimators over seeds, Table 2, figures.

``reproduce(config, out_dir)`` runs the stages in order, each timed and reported; a stage that
fails (an infeasible design, say) is recorded as failed in the tables and the rest still runs.
Outputs in ``out_dir``: table1.md, table2.md, table2.csv, consistency.md (NEES and NIS of the
filter rows, ``consistency_table``), results.json (every number, the full
configuration, package versions, seeds, stage timings), the figures (PNG and PDF) and
manifest.json, written last (``jaxobs.study.output``): the files are staged and moved into place
only when the run is complete, so an interrupted or killed run leaves an earlier result intact.
A first Ctrl-C stops the run at the next stage or chunk of seeds (``jaxobs._signals``).
Across processes (``parallel.initialize`` before) every process runs every stage, but each
estimator row only on its share of the chunks of seeds, the per-seed errors gathered
(``stages.run_row``); the caller lets process 0 write (``commands.reproduce``).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import sys
import time
from collections.abc import Callable
from importlib import metadata
from typing import Any

import numpy as np

from jaxobs._signals import check_interrupt, signal_hook
from jaxobs.design.io import write_json_atomic
from jaxobs.study.config import StudyConfig
from jaxobs.study.output import ResultSet, check_output_dir

__all__ = ["StageLog", "check_output_dir", "package_versions", "reproduce"]


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in ("jaxobs", "jax", "jaxlib", "equinox", "diffrax", "optax", "cvxpy", "clarabel",
                 "numpy", "matplotlib"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


class StageLog:
    """Times stages, reports progress (with an ETA inside chunked stages), keeps failures instead
    of raising them, and stops at a stage or chunk boundary after a Ctrl-C."""

    def __init__(self, progress: Callable[[str], None], total: int | None = None):
        self.progress = progress
        self.total = total
        self.timings: dict[str, float] = {}
        self.failures: dict[str, str] = {}
        self._t0 = time.perf_counter()

    def chunk_done(self, done: int, total: int) -> None:
        """Progress callback of a chunked stage: seeds done, time so far, time left."""
        check_interrupt()
        if done < total:
            spent = time.perf_counter() - self._t0
            left = spent / max(done, 1) * (total - done)
            self.progress(f"    {done}/{total} seeds in {spent:.0f} s, about {left:.0f} s left")

    def run(self, name: str, fn: Callable[[], Any], *, required: bool = False):
        check_interrupt()
        of = f"/{self.total}" if self.total else ""
        self.progress(f"[{len(self.timings) + 1}{of}] {name} ...")
        signal_hook(name)
        check_interrupt()  # one that came before the stage began: the stage does not run
        t0 = self._t0 = time.perf_counter()
        try:
            value = fn()
            check_interrupt()
        except Exception as exc:  # a failed stage is reported, the study goes on
            dt = time.perf_counter() - t0
            self.timings[name] = dt
            msg = f"{type(exc).__name__}: {exc}".splitlines()[0]
            self.failures[name] = msg
            self.progress(f"    FAILED after {dt:.1f} s: {msg}")
            if required:  # the later stages cannot run without this one
                raise
            return None
        dt = time.perf_counter() - t0
        self.timings[name] = dt
        self.progress(f"    done in {dt:.1f} s")
        return value



def _windows(cfg: StudyConfig) -> list[tuple[float, float]]:
    return [tuple(map(float, w)) for w in cfg.scenario.windows]


def stage_count(cfg: StudyConfig) -> int:
    """How many stages ``reproduce`` runs for ``cfg``."""
    from jaxobs.study.consistency_table import COVARIANCE_ROWS
    from jaxobs.study.stages import estimator_rows

    arm = not cfg.system.factory  # bounds and the sweep run for the arm only
    consistency = any(k in COVARIANCE_ROWS for k in cfg.estimators)
    # truth, (bounds, sweep), the designs of the NLPV rows, Table 1's methods, rows,
    # (consistency), figures
    return (2 + 2 * arm + len(cfg.design.methods) + len(estimator_rows(cfg))
            + int(consistency) + int(cfg.figures))


def reproduce(cfg: StudyConfig, out_dir: str | os.PathLike, *,
              progress: Callable[[str], None] = print, chunk: int | None = None) -> dict[str, Any]:
    """Run the study ``cfg`` and write its outputs to ``out_dir``; returns the results dict.

    The outputs appear in ``out_dir`` only when the run completes (see the module docstring).
    ``chunk``: seeds per chunk of the estimator rows (``stages.run_row``); across processes
    (``parallel.initialize`` first) each process runs its share of every row's chunks.
    """
    out = check_output_dir(out_dir)
    files = ResultSet(out)
    try:
        results = _run_stages(cfg, files, progress, chunk)
        manifest = files.commit(_jsonable(results["config"]))
    except BaseException:
        files.abandon()
        raise
    if manifest["removed"]:
        progress(f"removed {len(manifest['removed'])} file(s) of the run before: "
                 + ", ".join(manifest["removed"]))
    if manifest["not_ours"]:
        progress(f"left {len(manifest['not_ours'])} file(s) of no run's manifest (listed in "
                 "manifest.json under not_ours): " + ", ".join(manifest["not_ours"]))
    return results


def _run_stages(cfg: StudyConfig, files: ResultSet, progress, chunk=None) -> dict[str, Any]:
    from jaxobs.design.io import save_design
    from jaxobs.metrics import window_label
    from jaxobs.study import stages
    from jaxobs.study.tables import table2_csv, table2_markdown

    stage = files.stage
    log = StageLog(progress, stage_count(cfg))
    t_start = time.perf_counter()
    import jax

    results: dict[str, Any] = {
        "config": cfg.to_json(),
        "versions": package_versions(),
        "devices": [str(d) for d in jax.local_devices()],
        "processes": jax.process_count(),
        "command": " ".join(sys.argv),
    }
    scenario = stages.scenario_for(cfg)
    windows = _windows(cfg)
    labels = [window_label(w) for w in windows]

    truth = log.run("truth simulation", lambda: stages.simulate_truth(cfg, scenario),
                    required=True)
    results["seeds"] = {"count": cfg.seeds.count, "values": list(range(cfg.seeds.count)),
                        "mhe_fine": cfg.seeds.mhe_fine, "single_run": cfg.seeds.single_run}
    arm = not cfg.system.factory  # bounds and designs exist for the arm only (validate_study)
    inputs = (log.run("bounds", lambda: stages.design_inputs(cfg, truth), required=True)
              if arm else None)
    results["bounds"] = {k: v for k, v in inputs.describe().items()} if arm else {}

    designs: dict = {}
    table1: list[dict] = []
    for method in cfg.design.methods:
        name = f"design {method}"
        variants = log.run(name, lambda m=method: stages.make_designs(cfg, inputs, m))
        if variants is None:
            table1 += stages.failed_design_rows(method, log.failures[name], cfg)
            continue
        table1 += stages.design_rows(method, variants, cfg.design.sigma)
        for v in variants:
            if not isinstance(v, Exception):
                designs[(method, v.gain_bound)] = v
    sweep = []
    if arm:
        sweep = log.run("gain trade-off sweep", lambda: stages.tradeoff(cfg, inputs)) or []
    results["table1"] = table1
    results["tradeoff"] = sweep
    if arm:
        files.write_text("table1.md", stages.table1_text(table1, sweep, cfg.design.sigma))
    for (method, k), d in designs.items():
        save_design(d, stage / f"design_{method}_{'printed' if k is None else f'K{k:g}'}.json")

    row_list = stages.estimator_rows(cfg)
    own = log.run("designs of the NLPV rows (the study's noise maps)",
                  lambda: stages.row_designs(cfg, inputs, scenario, row_list)) or {}
    results["row_designs"] = {}
    for key, d in own.items():
        designs[("row", key)] = d
        if isinstance(d, Exception):
            results["row_designs"][key] = {"feasible": False, "status": str(d)}
            continue
        from jaxobs.design.table1 import design_summary

        save_design(d, stage / f"design_row_{key}.json")
        results["row_designs"][key] = {**design_summary(d), "noise_maps": d.noise_maps}

    rows, single = [], {}
    for row in row_list:
        name = f"estimator {row.label}"
        res = log.run(name, lambda r=row: stages.run_row(cfg, r, scenario, truth, designs,
                                                           windows, progress=log.chunk_done,
                                                           chunk=chunk))
        if res is None:
            rows.append({"row": row.key, "label": row.label, "status": "failed: "
                         + log.failures[name], "seeds": row.seeds})
            continue
        summary, single_run = res
        rows.append(summary)
        single[row.key] = single_run
    results["table2"] = rows
    files.write_text("table2.md", table2_markdown(rows, labels))
    files.write_text("table2.csv", table2_csv(rows, labels))
    results["consistency"] = consistency_stage(cfg, scenario, truth, files, log)

    if cfg.figures:
        figs = log.run("figures", lambda: stages.figures(cfg, stage, truth, single, rows, sweep,
                                                         labels))
        results["figures"] = (figs or []) + results["consistency"].pop("figures", [])
    results["stage_seconds"] = log.timings
    results["failed_stages"] = log.failures
    results["total_seconds"] = time.perf_counter() - t_start
    write_json_atomic(stage / "results.json", _jsonable(results))
    progress(f"study finished in {results['total_seconds']:.1f} s -> {files.out}"
             + (f" ({len(log.failures)} stage(s) failed)" if log.failures else ""))
    return results


def consistency_stage(cfg: StudyConfig, scenario, truth, files: ResultSet, log: StageLog) -> dict:
    """The NEES / NIS stage on the study's truth (``consistency_table.study_consistency``):
    consistency.md and, with figures on, consistency.png / .pdf; returns results.json's
    "consistency" entry ({"filters": [...], "figures": [...]}; {} without a covariance row)."""
    from jaxobs.study import consistency_table as CT

    if not any(k in CT.COVARIANCE_ROWS for k in cfg.estimators):
        return {}

    def run():
        out = CT.study_consistency(cfg, scenario, truth, progress=log.chunk_done)
        files.write_text("consistency.md", CT.consistency_markdown(out["filters"]))
        figs = []
        if cfg.figures:
            from jaxobs.study.figures import save

            figs = save(CT.consistency_figure(out["curves"], out["filters"]), files.stage,
                        "consistency")
        return {"filters": out["filters"], "figures": figs}

    name = "consistency (NEES, NIS)"
    got = log.run(name, run)
    return got if got is not None else {"status": "failed: " + log.failures[name]}


def _jsonable(v):
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return _jsonable(dataclasses.asdict(v))
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v
