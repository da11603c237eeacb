"""Table 1 of the paper, extended: every design method, as printed and gain-bounded.

Columns: feasible, status, mu, sqrt(mu), largest gain entry, |E - L0 D| / |E|, the scale-free
L2 bound sqrt(mu / (sigma lambda_min(P))), solve time, verified. The paper's own Table 1 has
sqrt(mu) = 3.6085e-5 for Theorem 1 and "infeasible" for its LPV baseline.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from jaxobs.design.io import Design
from jaxobs.design.nlpv_lmi import DEFAULT_SIGMA, InfeasibleDesign, TradeoffPoint

METHOD_LABELS = {
    "nlpv": "NLPV, Theorem 1",
    "dmvt": "DMVT (convex embedding)",
    "qlpv": "quasi-LPV, polytopic (10 rho)",
}


def design_summary(design: Design) -> dict[str, Any]:
    """The figures of one design as a flat dict (JSON-safe)."""
    syn = design.synthesis
    return {
        "method": design.method,
        "gain_bound": design.gain_bound,
        "feasible": design.feasible,
        "status": design.status,
        "verified": design.verified,
        "mu": design.mu,
        "sqrt_mu": math.sqrt(design.mu) if design.mu >= 0 else float("nan"),
        "max_gain": design.max_gain,
        "cancellation_residual": syn.get("cancellation_residual"),
        "L0D": syn.get("L0D"),
        "l2_gain_bound": syn.get("l2_gain_bound"),
        "solve_seconds": design.solve_seconds,
        "n_vertices": syn.get("n_vertices"),
        "max_vertex_rel_eig": design.checks.get("vertices", {}).get("max_rel_eig"),
        "sigma": design.sigma,
    }


def infeasible_summary(method: str, gain_bound, exc: InfeasibleDesign, sigma: float) -> dict:
    """The row of a method whose LMI had no solution."""
    return {"method": method, "gain_bound": gain_bound, "feasible": False, "status": exc.status,
            "verified": False, "mu": float("nan"), "sqrt_mu": float("nan"),
            "max_gain": float("nan"), "cancellation_residual": None, "L0D": None,
            "l2_gain_bound": None, "solve_seconds": exc.seconds, "n_vertices": None,
            "max_vertex_rel_eig": None, "sigma": sigma}


def table1_rows(
    inputs=None,
    *,
    sigma: float = DEFAULT_SIGMA,
    gain_bound: float = 100.0,
    gain_norm: str = "column",
    methods: Sequence[str] = ("nlpv", "dmvt", "qlpv"),
    n_random: int = 10_000,
) -> list[dict[str, Any]]:
    """Solve every method as printed and with ``gain_bound``; one summary dict per design.

    ``inputs``: an ``ArmDesignInputs`` (default ``arm_design_inputs()``).
    """
    from jaxobs.design.baselines import design_dmvt, design_quasi_lpv
    from jaxobs.design.defaults import arm_design_inputs
    from jaxobs.design.nlpv_lmi import design_nlpv

    inputs = inputs if inputs is not None else arm_design_inputs()
    calls = {
        "nlpv": lambda **kw: design_nlpv(inputs.embedding, inputs.theta_bounds, inputs.gamma,
                                         **kw),
        "dmvt": lambda **kw: design_dmvt(inputs.embedding, inputs.theta_bounds,
                                         inputs.jacobian, **kw),
        "qlpv": lambda **kw: design_quasi_lpv(inputs.quasi_lpv, inputs.rho_bounds, **kw),
    }
    rows = []
    for method in methods:
        for k in (None, gain_bound):
            try:
                d = calls[method](sigma=sigma, gain_bound=k, gain_norm=gain_norm,
                                  trajectory=inputs.check_trajectory, n_random=n_random)
                rows.append(design_summary(d))
            except InfeasibleDesign as exc:
                rows.append(infeasible_summary(method, k, exc, sigma))
    return rows


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float, np.floating)):
        v = float(v)
        if not math.isfinite(v):
            return "-"
        return f"{v:.{digits}g}"
    return str(v)


def table1_markdown(rows: Sequence[dict[str, Any]], *, title: str | None = None) -> str:
    """Markdown for ``table1_rows``."""
    head = ["method", "gain bound", "feasible", "status", "mu", "sqrt(mu)", "largest gain",
            "abs(E - L0 D)/abs(E)", "L2 bound", "vertices", "solve [s]", "verified"]
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        label = METHOD_LABELS.get(r["method"], r["method"])
        kb = "as printed" if r["gain_bound"] is None else f"{r['gain_bound']:g}"
        cells = [label, kb, _fmt(r["feasible"]), r["status"], _fmt(r["mu"]), _fmt(r["sqrt_mu"]),
                 _fmt(r["max_gain"]), _fmt(r["cancellation_residual"], 2),
                 _fmt(r["l2_gain_bound"]), _fmt(r["n_vertices"]), _fmt(r["solve_seconds"], 2),
                 _fmt(r["verified"])]
        lines.append("| " + " | ".join(cells) + " |")
    sigma = rows[0]["sigma"] if rows else DEFAULT_SIGMA
    lines += [
        "",
        f"sigma = {sigma:g}. 'as printed': P >= 1e-6 I, M >= 1e-6 I, no gain bound; mu then "
        "scales with that margin (the LMI is homogeneous), the L2 bound "
        "sqrt(mu / (sigma lambda_min(P))) does not. Gain-bounded: P >= I and every |L_j entry| "
        "<= K. The paper: Theorem 1 sqrt(mu) = 3.6085e-05, its LPV baseline infeasible.",
    ]
    return "\n".join(lines) + "\n"


def tradeoff_rows(points: Sequence[TradeoffPoint]) -> list[dict[str, Any]]:
    """Rows of a ``gain_tradeoff`` curve."""
    out = []
    for pt in points:
        row = {"gain_bound": pt.gain_bound, "status": pt.status, "feasible": pt.feasible,
               "verified": pt.verified, "mu": pt.mu,
               "sqrt_mu": math.sqrt(pt.mu) if pt.mu >= 0 else float("nan"),
               "max_gain": pt.max_gain, "solve_seconds": pt.solve_seconds}
        if pt.design is not None:
            row["l2_gain_bound"] = pt.design.synthesis.get("l2_gain_bound")
            row["cancellation_residual"] = pt.design.synthesis.get("cancellation_residual")
        if pt.evidence is not None:
            row["evidence"] = pt.evidence
        out.append(row)
    return out


def tradeoff_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown for ``tradeoff_rows``."""
    head = ["gain bound K", "status", "mu", "sqrt(mu)", "largest gain", "L2 bound",
            "solve [s]", "verified"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        kb = "none (P >= I)" if r["gain_bound"] is None else f"{r['gain_bound']:g}"
        lines.append("| " + " | ".join([
            kb, r["status"], _fmt(r["mu"]), _fmt(r["sqrt_mu"]), _fmt(r["max_gain"]),
            _fmt(r.get("l2_gain_bound")), _fmt(r["solve_seconds"], 2),
            "infeasibility proven" if (r.get("evidence") or {}).get("verified")
            else _fmt(r["verified"]),
        ]) + " |")
    notes = [f"- K = {r['gain_bound']:g}: {r['status']}: {r['evidence']['reason']}"
             for r in rows if not r["feasible"] and r.get("evidence") and r["gain_bound"]]
    if notes:
        lines += ["", "Infeasible points (evidence of the checked dual certificate):", *notes]
    return "\n".join(lines) + "\n"


def table1(inputs=None, **kwargs) -> tuple[list[dict[str, Any]], str]:
    """(rows, markdown) of Table 1; keyword arguments as ``table1_rows``."""
    rows = table1_rows(inputs, **kwargs)
    return rows, table1_markdown(rows, title="Table 1: observer LMIs on the two-link arm")
