"""Figures: the legend clear of the curves, state names and units everywhere, readable ticks,
the trade-off plot honest about infeasible gain bounds; files written by rename."""

import numpy as np

from jaxobs.study import figures as F

T = np.linspace(0.0, 15.0, 301)
X = np.stack([np.cos(T), np.sin(T), -np.sin(T), np.cos(T)], axis=1)
ROWS = ["nlpv", "nlpv-shared", "ekf", "ekf-cd", "ukf", "iekf", "mhe-0.1", "mhe-0.05",
        "mhe-0.001"]


def _boxes(fig, artists):
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    return [a.get_window_extent(r) for a in artists]


def test_states_legend_is_clear_of_every_panel():
    fig = F.states_figure(T, X, T, X + 0.01, "EKF: true and estimated states (seed 0)")
    (legend,) = fig.legends
    box, title, *panels = _boxes(fig, [legend, fig._suptitle, *fig.axes])
    assert not any(box.overlaps(p) for p in [title, *panels])
    assert [a.get_ylabel() for a in fig.axes] == list(F.STATE_LABELS)


def test_error_panels_name_the_states():
    fig = F.error_figure(T, X, X + 0.01, "NLPV observer: estimation error (seed 0)")
    labels = [a.get_ylabel() for a in fig.axes]
    for label, symbol, unit in zip(labels, F.STATE_SYMBOLS, F.STATE_UNITS, strict=True):
        assert symbol in label and f"[{unit}]" in label
    assert r"$\dot q_1$" in labels[2]


def test_distribution_ticks_do_not_overlap_and_units_are_given():
    rng = np.random.default_rng(0)
    fig = F.distribution_figure({k: rng.uniform(0.01, 1.0, (8, 4)) for k in ROWS}, "5-15")
    for ax in fig.axes:
        boxes = _boxes(fig, ax.get_xticklabels())
        assert len(boxes) == len(ROWS)
        assert not any(a.overlaps(b) for a, b in zip(boxes, boxes[1:], strict=False))
        assert r"s$^{1/2}$]" in ax.get_title()
    assert "5-15 s" in fig.axes[0].get_ylabel() and len(fig.axes) == 4


def test_tradeoff_marks_infeasible_points_and_joins_only_three_or_more():
    pts = [{"gain_bound": 2.0, "feasible": False, "status": "infeasible", "mu": np.nan,
            "max_gain": np.nan},
           {"gain_bound": 5.0, "feasible": True, "mu": 3.0, "max_gain": 4.9},
           {"gain_bound": 10.0, "feasible": True, "mu": 1.0, "max_gain": 9.8}]
    ax = F.tradeoff_figure(pts).axes[0]
    curve = [ln for ln in ax.get_lines() if ln.get_label() == "feasible"]
    assert len(curve) == 1 and curve[0].get_linestyle() == "None"  # 2 points: not joined
    marked = [ln for ln in ax.get_lines() if ln.get_label() == "infeasible K"]
    assert len(marked) == 1 and np.allclose(marked[0].get_xdata(), 2.0)
    assert any("K=2: infeasible" in t.get_text() for t in ax.texts)
    more = pts + [{"gain_bound": 20.0, "feasible": True, "mu": 0.5, "max_gain": 19.0}]
    ax = F.tradeoff_figure(more).axes[0]
    assert [ln.get_linestyle() for ln in ax.get_lines() if ln.get_label() == "feasible"] == ["-"]


def test_save_writes_by_rename_with_the_umask_mode(tmp_path):
    import os

    old = os.umask(0o027)
    try:
        files = F.save(F.error_figure(T, X, X, "e"), tmp_path, "nlpv_error")
    finally:
        os.umask(old)
    assert sorted(files) == sorted(p.name for p in tmp_path.iterdir())  # no temporary left
    assert all((tmp_path / f).stat().st_mode & 0o777 == 0o640 for f in files)
