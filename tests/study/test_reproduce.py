"""`jaxobs reproduce`: the quick study, re-runs, failures per stage, devices, bad input."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxobs import JaxobsError
from jaxobs.cli import main

SMALL = """
estimators = ["ekf", "nlpv"]
figures = false
[seeds]
count = 4
[design]
methods = ["nlpv"]
sweep = [10.0]
sigma = {sigma}
[scenario]
t_final = 6.0
windows = [[0.0, 6.0], [5.0, 6.0]]
"""


def _table2(out):
    return json.loads((out / "results.json").read_text())["table2"]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    code = main(["reproduce", "--quick", "--out", str(out)])
    return code, out


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """The SMALL study (sigma 0.01) run once in this process: the first of the re-run pair and
    the one-device side of the two-device comparison (both ran this same study)."""
    tmp = tmp_path_factory.mktemp("small")
    cfg = tmp / "s.toml"
    cfg.write_text(SMALL.format(sigma=0.01))
    out = tmp / "a"
    return main(["reproduce", "--config", str(cfg), "--out", str(out)]), cfg, out


def test_quick_study_writes_every_output(quick_run):
    code, out = quick_run
    assert code == 0
    for name in ("table1.md", "table2.md", "table2.csv", "results.json"):
        assert (out / name).stat().st_size > 0
    res = json.loads((out / "results.json").read_text())
    assert res["failed_stages"] == {}
    rows = {r["row"]: r for r in res["table2"]}
    assert {"nlpv", "nlpv-shared", "ekf", "ekf-cd", "ukf", "iekf", "mhe-0.1", "mhe-0.05",
            "mhe-0.001"} <= set(rows)
    assert all(r["status"] == "ok" for r in rows.values())
    assert rows["mhe-0.001"]["seeds"] == 2 and rows["ekf"]["seeds"] == 8
    # the paper's EKF row is matched in order of magnitude on 5..15 s
    ekf = np.asarray(rows["ekf"]["windows"]["5-15"]["mean"])
    assert np.all((ekf > 0.01) & (ekf < 0.1))
    for key in ("config", "versions", "seeds", "stage_seconds", "table1", "tradeoff"):
        assert key in res
    assert "(paper 0.0307)" in (out / "table2.md").read_text()
    for fig in ("states_ekf", "nlpv_error", "error_distribution", "tradeoff"):
        assert (out / f"{fig}.png").is_file() and (out / f"{fig}.pdf").is_file()
    assert (out / "design_nlpv_printed.json").is_file()
    # NEES / NIS of every filter with a covariance, on the study's truth (8 seeds)
    cons = {c["estimator"]: c for c in res["consistency"]["filters"]}
    assert set(cons) == {"ekf", "ekf-cd", "ukf", "iekf"}
    assert cons["ekf"]["nees"]["seeds"] == 8 and cons["ekf"]["nis"]["dof"] == 2
    assert "consistency.png" in res["figures"] and (out / "consistency.pdf").is_file()
    assert "| EKF (continuous-time) | 8 |" in (out / "consistency.md").read_text()


def test_rerun_gives_identical_numbers_and_failures_are_reported(tmp_path, small_run):
    code, cfg, a = small_run
    b = tmp_path / "b"
    assert code == 0
    assert main(["reproduce", "--config", str(cfg), "--out", str(b)]) == 0
    for ra, rb in zip(_table2(a), _table2(b), strict=True):
        assert ra["windows"] == rb["windows"]
    # an impossible decay rate with a gain bound: that design fails, the study goes on
    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL.format(sigma=1000.0))
    c = tmp_path / "c"
    assert main(["reproduce", "--config", str(bad), "--out", str(c)]) == 3
    rows = {r["row"]: r for r in _table2(c)}
    assert rows["ekf"]["status"] == "ok"
    assert rows["nlpv"]["status"].startswith("failed")
    t1 = (c / "table1.md").read_text()
    assert "infeasible" in t1


def test_two_devices_give_the_same_numbers(tmp_path, small_run):
    code, cfg, one = small_run
    two = tmp_path / "two"
    env = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}  # (conftest)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    proc = subprocess.run([sys.executable, "-m", "jaxobs", "reproduce", "--config", str(cfg),
                           "--out", str(two)], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert code == 0
    res2 = json.loads((two / "results.json").read_text())
    assert len(res2["devices"]) == 2
    for r1, r2 in zip(_table2(one), _table2(two), strict=True):
        np.testing.assert_allclose(r1["windows"]["5-6"]["mean"], r2["windows"]["5-6"]["mean"],
                                   rtol=1e-12, atol=0)


def test_bad_input_before_any_work(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(JaxobsError, match="--out"):
        from jaxobs.study.reproduce import check_output_dir

        check_output_dir(blocker)
    assert main(["reproduce", "--out", str(blocker)]) == 2
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    if not os.access(ro, os.W_OK):  # root can write anywhere
        assert main(["reproduce", "--out", str(ro / "x")]) == 2
    cfg = tmp_path / "u.toml"
    cfg.write_text("[scenario]\nspeed = 3\n")
    assert main(["reproduce", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
