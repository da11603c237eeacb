"""The paper's study end to end: bounds, Table 1 designs, estimators over seeds, Table 2, figures.

``reproduce(config, out_dir)`` runs the stages in order, each timed and reported; a stage that
fails (an infeasible design, say) is recorded as failed in the tables and the rest still runs.
Outputs in ``out_dir``: table1.md, table2.md, table2.csv, results.json (every number, the full
configuration, package versions, seeds, stage timings) and the figures (PNG and PDF). Files are
written atomically, so an interrupted run never leaves a corrupt results.json.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from jaxobs._validation import JaxobsError
from jaxobs.design.io import write_json_atomic
from jaxobs.study.config import StudyConfig


def check_output_dir(out_dir: str | os.PathLike) -> Path:
    """Create ``out_dir`` if needed and prove it writable, before any work is done."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise JaxobsError(f"--out: {str(out)!r} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out, prefix=".write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise JaxobsError(f"--out: cannot write to {str(out)!r}: {exc.strerror or exc}") from None
    return out


def write_text_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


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
    """Times stages, reports progress, and keeps failures instead of raising them."""

    def __init__(self, progress: Callable[[str], None]):
        self.progress = progress
        self.timings: dict[str, float] = {}
        self.failures: dict[str, str] = {}

    def run(self, name: str, fn: Callable[[], Any], *, required: bool = False):
        self.progress(f"[{len(self.timings) + 1}] {name} ...")
        t0 = time.perf_counter()
        try:
            value = fn()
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


def reproduce(cfg: StudyConfig, out_dir: str | os.PathLike, *,
              progress: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the study ``cfg`` and write its outputs to ``out_dir``; returns the results dict."""
    from jaxobs.metrics import window_label
    from jaxobs.study import stages
    from jaxobs.study.tables import table2_csv, table2_markdown

    out = check_output_dir(out_dir)
    log = StageLog(progress)
    t_start = time.perf_counter()
    import jax

    results: dict[str, Any] = {
        "config": cfg.to_json(),
        "versions": package_versions(),
        "devices": [str(d) for d in jax.local_devices()],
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
        write_text_atomic(out / "table1.md", stages.table1_text(table1, sweep, cfg.design.sigma))
    for (method, k), d in designs.items():
        from jaxobs.design.io import save_design

        save_design(d, out / f"design_{method}_{'printed' if k is None else f'K{k:g}'}.json")

    row_list = stages.estimator_rows(cfg)
    own = log.run("designs of the NLPV rows (the study's noise maps)",
                  lambda: stages.row_designs(cfg, inputs, scenario, row_list)) or {}
    results["row_designs"] = {}
    for key, d in own.items():
        designs[("row", key)] = d
        if isinstance(d, Exception):
            results["row_designs"][key] = {"feasible": False, "status": str(d)}
            continue
        from jaxobs.design.io import save_design
        from jaxobs.design.table1 import design_summary

        save_design(d, out / f"design_row_{key}.json")
        results["row_designs"][key] = {**design_summary(d), "noise_maps": d.noise_maps}

    rows, single = [], {}
    for row in row_list:
        name = f"estimator {row.label}"
        res = log.run(name, lambda r=row: stages.run_row(cfg, r, scenario, truth, designs,
                                                           windows))
        if res is None:
            rows.append({"row": row.key, "label": row.label, "status": "failed: "
                         + log.failures[name], "seeds": row.seeds})
            continue
        summary, single_run = res
        rows.append(summary)
        single[row.key] = single_run
    results["table2"] = rows
    write_text_atomic(out / "table2.md", table2_markdown(rows, labels))
    write_text_atomic(out / "table2.csv", table2_csv(rows, labels))

    if cfg.figures:
        figs = log.run("figures", lambda: stages.figures(cfg, out, truth, single, rows, sweep,
                                                         labels))
        results["figures"] = figs or []
    results["stage_seconds"] = log.timings
    results["failed_stages"] = log.failures
    results["total_seconds"] = time.perf_counter() - t_start
    write_json_atomic(out / "results.json", _jsonable(results))
    progress(f"study finished in {results['total_seconds']:.1f} s -> {out}"
             + (f" ({len(log.failures)} stage(s) failed)" if log.failures else ""))
    return results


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
