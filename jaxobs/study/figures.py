"""Figures of a study, one style throughout, saved as PNG and vector PDF.

- ``states_<row>``: true vs estimated states for one seed (the paper's Figure 1 and MHE figure);
- ``nlpv_error``: the NLPV observer's error over time (Figure 2);
- ``error_distribution``: per-seed L2 errors on a window, per state and method;
- ``tradeoff``: H-infinity level mu against the largest gain entry of the gain-bounded designs.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

STYLE = {
    "figure.dpi": 120,
    "savefig.dpi": 150,
    "font.size": 9,
    "axes.titlesize": 9,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "lines.linewidth": 1.1,
    "pdf.fonttype": 42,
    "axes.spines.top": False,
    "axes.spines.right": False,
}
STATE_SYMBOLS = (r"$q_1$", r"$q_2$", r"$\dot q_1$", r"$\dot q_2$")
STATE_UNITS = ("rad", "rad", "rad/s", "rad/s")
STATE_LABELS = tuple(f"{s} [{u}]" for s, u in zip(STATE_SYMBOLS, STATE_UNITS, strict=True))
#: error panels name the state they are the error of: "error of q1 [rad]"
ERROR_LABELS = tuple(f"error of {s} [{u}]" for s, u in zip(STATE_SYMBOLS, STATE_UNITS,
                                                             strict=True))
#: the L2-in-time error sqrt(int e^2 dt) of a state in [u] is in [u s^1/2]
L2_LABELS = tuple(f"{s} [{u}" + r"$\cdot$s$^{1/2}$]" for s, u in zip(STATE_SYMBOLS, STATE_UNITS,
                                                                      strict=True))


def _labels(n: int, base: Sequence[str], prefix: str) -> list[str]:
    return list(base) if n == len(base) else [f"{prefix}{i + 1}" for i in range(n)]


def save(fig, out_dir: Path, name: str) -> list[str]:
    """Write ``name``.png and ``name``.pdf, each by rename (never half-written); returns the
    file names."""
    from jaxobs._files import atomic_path
    from jaxobs._signals import signal_hook

    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    try:
        for ext in ("png", "pdf"):
            path = out_dir / f"{name}.{ext}"
            with atomic_path(path) as tmp:
                fig.savefig(tmp, format=ext, bbox_inches="tight")
            files.append(path.name)
            signal_hook("figure file")
    finally:
        plt.close(fig)
    return files


def states_figure(t, x, t_hat, x_hat, title: str, state_labels=None):
    """True (t (N+1,), x (N+1, n)) against estimated (t_hat, x_hat) states, one panel a state;
    the legend sits below the panels, clear of the curves and the title."""
    n = x.shape[1]
    labels = state_labels or _labels(n, STATE_LABELS, "x")
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(n, 1, figsize=(6.4, 1.5 * n + 0.9), sharex=True,
                                 layout="constrained")
        axes = np.atleast_1d(axes)
        for i, ax in enumerate(axes):
            ax.plot(t, x[:, i], color="black", label="true")
            ax.plot(t_hat, x_hat[:, i], color="tab:red", linestyle="--", label="estimate")
            ax.set_ylabel(labels[i])
        fig.suptitle(title)
        fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=2)
        axes[-1].set_xlabel("time [s]")
    return fig


def error_figure(t, x, x_hat, title: str, error_labels=None):
    """Estimation error x - x_hat over time, one panel a state."""
    n = x.shape[1]
    labels = error_labels or _labels(n, ERROR_LABELS, "error of x")
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(n, 1, figsize=(6.4, 1.4 * n + 0.6), sharex=True,
                                 layout="constrained")
        for i, ax in enumerate(np.atleast_1d(axes)):
            ax.plot(t, x[:, i] - x_hat[:, i], color="tab:blue")
            ax.set_ylabel(labels[i])
            ax.axhline(0.0, color="black", linewidth=0.6)
        fig.suptitle(title)
        np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    return fig


def distribution_figure(per_seed: dict[str, np.ndarray], window: str, error_labels=None):
    """Box plots of per-seed L2 errors (S, n) per method, one panel a state (log scale);
    ``error_labels``: the panel titles, each with its unit."""
    names = list(per_seed)
    n = next(iter(per_seed.values())).shape[1]
    labels = error_labels or _labels(n, L2_LABELS, "x")
    cols = min(n, 2)
    rows = -(-n // cols)
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(rows, cols, figsize=((0.32 * len(names) + 0.9) * cols + 0.6,
                                                      2.9 * rows), sharey=True,
                                 layout="constrained", squeeze=False)
        for i, ax in enumerate(axes.flat):
            if i >= n:
                ax.set_visible(False)
                continue
            data = [np.asarray(per_seed[k])[:, i] for k in names]
            data = [d[np.isfinite(d)] for d in data]
            ax.boxplot(data, tick_labels=names, showfliers=True, flierprops={"markersize": 2})
            ax.set_yscale("log")
            ax.set_title(labels[i])
            ax.tick_params(axis="x", rotation=90)  # upright names never overlap
        for ax in axes[:, 0]:
            ax.set_ylabel(f"L2 error on {window} s")
        fig.suptitle(f"Distribution over seeds ({window} s)", fontsize=9)
    return fig


def tradeoff_figure(points: list[dict]):
    """mu against the largest gain entry; points: dicts with gain_bound, mu, max_gain, feasible.

    An infeasible (or unsolved) gain bound K is marked by a dotted line at K with its status
    (infeasible only with a checked certificate), not dropped; the points are joined by a line
    only when there are 3 or more (fewer show no curve).
    """
    pts = [p for p in points if p.get("feasible") and np.isfinite(p.get("mu", np.nan))]
    bad = [p for p in points if p not in pts and p.get("gain_bound") is not None]
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(4.8, 3.4), layout="constrained")
        if pts:
            g = [p["max_gain"] for p in pts]
            mu = [p["mu"] for p in pts]
            ax.loglog(g, mu, marker="o", color="tab:blue",
                      linestyle="-" if len(pts) > 2 else "none", label="feasible")
            for p in pts:
                kb = "none" if p["gain_bound"] is None else f"{p['gain_bound']:g}"
                ax.annotate(f"K={kb}", (p["max_gain"], p["mu"]), fontsize=7,
                            textcoords="offset points", xytext=(4, 4))
        for j, p in enumerate(bad):
            ax.axvline(p["gain_bound"], color="tab:red", linestyle=":",
                       label="infeasible K" if j == 0 else None)
            ax.annotate(f"K={p['gain_bound']:g}: {p.get('status', 'infeasible')}"[:40],
                        (p["gain_bound"], 0.95), xycoords=("data", "axes fraction"),
                        rotation=90, fontsize=7, color="tab:red", ha="right", va="top")
        ax.set_xscale("log")
        ax.set_yscale("log")
        if pts or bad:
            ax.legend(loc="best")
        ax.set_xlabel("largest gain entry max |L_j| [-]")
        ax.set_ylabel(r"H$_\infty$ level $\mu$ [-]")
        ax.set_title(r"Gain-bounded Theorem 1: $\mu$ vs gain size")
    return fig
