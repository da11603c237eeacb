"""The examples run end to end in their quick mode (a subprocess each, as a user runs them)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def run_example(name: str, *args: str, timeout: float = 150.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "examples" / name), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_flexible_joint_runs_end_to_end_with_a_verified_design(tmp_path):
    proc = run_example("flexible_joint.py", "--quick", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "certificate verified: True" in proc.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["design_verified"] is True
    assert summary["max_gain"] <= 200.0
    assert set(summary["l2_error"]) == {"NLPV observer", "EKF", "MHE"}
    assert summary["mhe"]["converged_share"] > 0.99
    late = "0.6-3"
    truth_norm = np.array(summary["l2_norm_of_truth"][late]["mean"])
    for name, per_window in summary["l2_error"].items():
        st = per_window[late]
        assert st["diverged"] == 0, name
        err = np.array(st["mean"])
        assert np.all(np.isfinite(err)), name
        # each estimate is far better than x^ = 0 on every state (the link states included,
        # which are not measured)
        assert np.all(err < 0.3 * truth_norm), (name, err, truth_norm)
    for stem in ("states_nlpv_observer", "states_ekf", "states_mhe", "error_distribution"):
        assert (tmp_path / f"{stem}.png").stat().st_size > 0
    design = json.loads((tmp_path / "design.json").read_text())
    assert design["verified"] is True and design["theta_names"] == []


def test_fit_noise_runs_quick(tmp_path):
    plot = tmp_path / "loss.png"
    proc = run_example("fit_noise.py", "--quick", "--plot", str(plot))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "pendulum: relative errors" in proc.stdout
    assert plot.stat().st_size > 0
