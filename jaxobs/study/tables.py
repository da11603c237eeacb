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
    if key == "nlpv-shared":  # the paper's NLPV row was run on its NLPV-section noise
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
    return "\n".join(lines) + "\n"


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
