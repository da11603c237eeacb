"""Tables of a study: Table 2 (L2 errors, mean +- std over seeds, the paper's values beside)."""

from __future__ import annotations

import csv
import io

import numpy as np

# The paper's Table 2 (one noise realization each), per window: (x1, x2, x3, x4).
PAPER_TABLE2 = {
    "nlpv": {"0-15": (0.1885, 0.1885, 0.1269, 0.1273), "5-15": (0.0278, 0.0278, 0.0435, 0.0435)},
    "ekf": {"0-15": (0.2310, 0.2468, 0.1557, 0.1804), "5-15": (0.0307, 0.0311, 0.0361, 0.0378)},
    "mhe-0.1": {"0-15": (0.2101, 0.2267, 0.3338, 0.4401),
                "5-15": (0.1413, 0.1327, 0.0972, 0.1091)},
    "mhe-0.05": {"0-15": (0.2046, 0.2426, 0.2679, 0.2427),
                 "5-15": (0.0812, 0.0759, 0.0941, 0.1012)},
}
# The paper's Table 1: sqrt(mu) of Theorem 1; the baseline was reported infeasible.
PAPER_TABLE1_SQRT_MU = 3.6085e-05


def _fmt(v: float) -> str:
    return "nan" if not np.isfinite(v) else f"{v:.4f}"


def paper_row_key(row: dict) -> str | None:
    """Which of the paper's rows a study row corresponds to (None if the paper has none)."""
    key = row["row"]
    if row.get("system", "two_link_arm") != "two_link_arm":  # a user's system ([system] factory)
        return None
    if key in ("nlpv-shared", "nlpv-paper"):  # the paper's NLPV row: its NLPV-section noise
        return "nlpv"
    if key in PAPER_TABLE2 and key != "nlpv":
        return key
    return None


def table2_markdown(rows: list[dict], windows: list[str]) -> str:
    """Markdown Table 2: one line per row, per window and state "mean +- std" and the paper's value.

    rows: dicts with keys row, label, seeds, diverged, status, windows {label: {mean, std}}.
    """
    states = None
    for r in rows:
        if r.get("status") == "ok":
            states = len(r["windows"][windows[0]]["mean"])
            break
    states = states or 4
    head = ["estimator", "seeds", "diverged"]
    for w in windows:
        head += [f"x{i + 1} [{w} s]" for i in range(states)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if r.get("status") != "ok":
            cells = [r["label"], str(r.get("seeds", "")), "", f"**{r['status']}**"]
            cells += [""] * (len(head) - len(cells))
            lines.append("| " + " | ".join(cells) + " |")
            continue
        cells = [r["label"], str(r["seeds"]), str(r["diverged"])]
        paper = PAPER_TABLE2.get(paper_row_key(r) or "", {})
        for w in windows:
            st = r["windows"][w]
            for i in range(states):
                cell = f"{_fmt(st['mean'][i])} ± {_fmt(st['std'][i])}"
                if w in paper:
                    cell += f" (paper {paper[w][i]:.4f})"
                cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Entries: mean ± std over seeds of the per-state L2-in-time error on each "
                 "window (trapezoid rule); in parentheses the paper's single-run value. Diverged "
                 "seeds are counted, never averaged in.")
    notes = table2_notes(rows)
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def _pct(v) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}%"


def table2_notes(rows: list[dict]) -> list[str]:
    """One line per NLPV row (its design, noise model, verdict, theta(y) against the box) and
    the notes that the shared-noise rows and the iterated EKF need."""
    notes = []
    keys = {r["row"] for r in rows}
    for r in rows:
        d = r.get("design")
        if r.get("status") != "ok" or not d:
            continue
        out = r.get("theta_y_outside_box", {})
        tc = d.get("trajectory_check") or {}
        verdict = ("verified on seed 0 of this truth" if d.get("verified") else
                   "NOT verified" + (" (run explicitly unverified: "
                                     + "; ".join(d.get("warnings", [])) + ")"
                                     if d.get("allowed_unverified") else ""))
        exc = out.get("max_excursion")
        notes.append(
            f"{r['label']}: design {d.get('row_design', d.get('method'))} (largest gain "
            f"{d.get('max_gain', float('nan')):.3g}) solved for {d.get('noise_maps')} noise, run "
            f"on {r.get('noise_maps')} noise; {verdict}; theta(y) outside the design's box on "
            f"{_pct(out.get('fraction'))} of samples"
            + ("" if exc is None else f" (largest excursion {exc:.2f} of the box width)")
            + (f", scheduled on {r['observer']['theta']}" if "observer" in r else "")
            + (f", certificate's trajectory check: {tc.get('theta_from')}"
               if tc.get("theta_from") else "") + ".")
    if keys & {"nlpv-shared", "nlpv-paper"}:
        notes.append("Shared-noise rows: one scalar noise enters the state through E = 1_4 and "
                     "the output through D = 1_2; with L0 D = E (the own solve: |E - L0 D| ~ 0; "
                     "the printed gains: L0 D ~ E) the noise cancels in the error equation, so "
                     "the error is the decay of the initial error (the same as on a noise-free "
                     "truth), not noise attenuation, and it does not compare with the rows on "
                     "separate noise.")
    if "iekf" in keys:
        notes.append("Iterated EKF: the output is linear (y = C x), so each Gauss-Newton "
                     "iteration of the update returns the EKF's update: it equals the EKF by "
                     "construction.")
    return notes


def table2_csv(rows: list[dict], windows: list[str]) -> str:
    """One CSV line per (row, window, state): mean, std, median, paper value, seed-0 value."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["estimator", "label", "window", "state", "mean", "std", "median", "single_run",
                "paper", "seeds", "diverged", "status"])
    for r in rows:
        if r.get("status") != "ok":
            w.writerow([r["row"], r["label"], "", "", "", "", "", "", "", r.get("seeds", ""), "",
                        r["status"]])
            continue
        paper = PAPER_TABLE2.get(paper_row_key(r) or "", {})
        for win in windows:
            st = r["windows"][win]
            single = r.get("single_run", {}).get(win)
            for i in range(len(st["mean"])):
                w.writerow([r["row"], r["label"], win, f"x{i + 1}", st["mean"][i], st["std"][i],
                            st["median"][i], "" if single is None else single[i],
                            paper[win][i] if win in paper else "", r["seeds"], r["diverged"],
                            "ok"])
    return buf.getvalue()
