"""`jaxobs reproduce` interrupted: Ctrl-C in every stage, SIGKILL while figures are written.

The signals are sent by the study's own test hook ($JAXOBS_TEST_SIGNAL, ``jaxobs._signals``) as a
stage starts (it then does not run) or, for the EKF, 0.3 s into the stage (it runs to its end),
not by sleeping and guessing. The runs share a persistent XLA cache so each stage compiles once
(a tiny study: 2 seeds, 0.2 s). Its one estimator row is the EKF: every run re-traces the rows
it reaches (the cache holds compiled programs, not traces), and with the EKF (continuous-
discrete) as the row, which is slower to trace, this module took 94 s of CPU against 57 s.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TINY = """
estimators = ["ekf"]
[seeds]
count = 2
mhe_fine = 1
[bounds]
seeds = 2
[design]
methods = ["nlpv"]
sweep = [10.0]
[scenario]
t_final = 0.2
windows = [[0.0, 0.2]]
"""
SMALL = TINY.replace('["nlpv"]', "[]").replace("[10.0]", "[]")
# In one process: a complete run under umask 027 (the earlier result), then one run interrupted
# in each stage (the EKF one last, its SIGINT sent 0.3 s into the stage),
# the report printed, and last a run of the SMALL study killed (SIGKILL) as it writes figures.
DRIVER = r"""
import json, os, sys
from pathlib import Path
from jaxobs.cli import main
from jaxobs.study.output import file_entry, read_manifest
cfg, small, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
os.umask(0o027)
assert main(["reproduce", "--quiet", "--config", cfg, "--out", str(out)]) == 0
before = read_manifest(out)
modes = {p.name: p.stat().st_mode & 0o777 for p in out.iterdir()}
stages = list(json.loads((out / "results.json").read_text())["stage_seconds"])
last = "estimator EKF (continuous-time)"
runs = {}
for name in [s for s in stages if s != last] + [last]:
    os.environ["JAXOBS_TEST_SIGNAL"] = f"{name}:INT" + (":0.3" if name == last else "")
    code = main(["reproduce", "--quiet", "--config", cfg, "--out", str(out)])
    runs[name] = {"code": code, "files": sorted(p.name for p in out.iterdir()),
                  "intact": all(file_entry(out / n) == e for n, e in before["files"].items())}
print(json.dumps({"stages": stages, "runs": runs, "modes": modes,
                  "files": sorted(before["files"])}), flush=True)
os.environ["JAXOBS_TEST_SIGNAL"] = "figure file:KILL"
main(["reproduce", "--quiet", "--config", small, "--out", str(out)])
"""


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("interrupts")
    cfg, small = tmp / "tiny.toml", tmp / "small.toml"
    cfg.write_text(TINY)
    small.write_text(SMALL)
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_COMPILATION_CACHE_DIR=str(tmp / "xla"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    env.pop("JAXOBS_TEST_SIGNAL", None)
    out = tmp / "out"
    proc = subprocess.run([sys.executable, "-c", DRIVER, str(cfg), str(small), str(out)],
                          env=env, capture_output=True, text=True, cwd=tmp)
    report = json.loads(proc.stdout.strip().splitlines()[-1]) if proc.stdout.strip() else None
    return proc, report, out


def test_sigint_in_every_stage_exits_130_and_leaves_the_earlier_result(interrupted):
    proc, rep, _ = interrupted
    assert rep is not None, proc.stderr[-2000:]  # no crash before the SIGKILL (was -11)
    # truth, bounds, design, sweep, the NLPV rows' designs, the estimator row, the
    # consistency (NEES, NIS) of its filter, figures
    assert len(rep["stages"]) == 8 and "figures" in rep["stages"]
    assert "consistency (NEES, NIS)" in rep["stages"]
    assert set(rep["runs"]) == set(rep["stages"])
    complete = sorted(rep["files"] + ["manifest.json"])
    assert any(f.startswith("states_") for f in complete)
    for name, run in rep["runs"].items():
        # exit 130, the earlier files unchanged, nothing new or partial (no staging folder)
        assert (run["code"], run["intact"], run["files"]) == (130, True, complete), name
    assert "Traceback" not in proc.stderr


def test_outputs_have_the_umask_mode(interrupted):
    modes = interrupted[1]["modes"]
    assert modes and all(m == 0o640 for m in modes.values()), modes


def test_sigkill_while_writing_figures_leaves_the_earlier_figures(interrupted):
    from jaxobs.study.output import file_entry, read_manifest

    proc, rep, out = interrupted
    assert proc.returncode == -9, proc.stderr[-2000:]
    before = read_manifest(out)
    assert sorted(before["files"]) == rep["files"]
    visible = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    assert visible == sorted([*before["files"], "manifest.json"])
    for name, entry in before["files"].items():
        assert file_entry(out / name) == entry, name  # no 0-byte or new figure in place
    staged = [p for p in out.iterdir() if p.name.startswith(".jaxobs-staging-")]
    assert len(staged) == 1 and any(p.suffix == ".png" for p in staged[0].iterdir())
