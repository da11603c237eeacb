"""Where `jaxobs montecarlo --estimator ekf` spends its time, stage by stage (wall and CPU).

Runs the command in a child process (as ``python -m jaxobs`` would: ``cli.main``, then
``cli.exit_now`` where the checkout has it) with timestamps at: ``import jax``, ``import
jaxobs.cli``, the parser built (every command module imported), the scenario and settings
built (``study.montecarlo.fused_errors`` entered), the fused pass traced and compiled (small
eager compilations of the estimator's set-up included), the passes over every chunk (the
JSON's ``pass_seconds``), the JSON written, and the process gone (the parent's clock: the
interpreter's teardown). Each stage in wall-clock seconds and in the child's process CPU
seconds (on a shared machine the CPU time moves less with the load). ``JAX_LOG_COMPILES=1``
in the environment lists every compilation.

    python benchmarks/montecarlo_stages.py [--seeds 4000] [--t-final 15] [--repeats 1]
                                           [--checkout DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = """
import json, sys, time
w0, c0 = time.perf_counter(), time.process_time()
marks = []
def mark(name):
    marks.append((name, time.perf_counter() - w0, time.process_time() - c0))
    with open(sys.argv[1], "w") as f:
        json.dump({"marks": marks, "t0": time.time() - (time.perf_counter() - w0)}, f)
import jax
mark("import jax")
import jaxobs.cli as cli
mark("import jaxobs.cli")
import jaxobs.design.io as io
import jaxobs.study.montecarlo as mc
fused, write = mc.fused_errors, io.write_json_atomic
def fused_errors(*a, **k):
    mark("scenario, settings (parser built again)")
    out = fused(*a, **k)
    mark("fused pass traced + compiled")
    return out
def write_json_atomic(*a, **k):
    mark("passes over the chunks + statistics")
    out = write(*a, **k)
    mark("JSON written")
    return out
mc.fused_errors, io.write_json_atomic = fused_errors, write_json_atomic
cli.build_parser()
mark("parser built (command modules)")
code = cli.main(sys.argv[2:])
mark("main returned")
if hasattr(cli, "exit_now"):
    cli.exit_now(code)
sys.exit(code)
"""


def run_once(seeds: int, t_final: float, root: Path) -> tuple[list, float, float, dict]:
    env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    with tempfile.TemporaryDirectory() as tmp:
        marks, out = Path(tmp) / "marks.json", Path(tmp) / "mc.json"
        before = os.times()
        subprocess.run([sys.executable, "-c", CHILD, str(marks), "montecarlo", "--estimator",
                        "ekf", "--seeds", str(seeds), "--t-final", str(t_final), "--out",
                        str(out)], check=True, env=env, cwd=root, stdout=subprocess.DEVNULL)
        end = time.time()
        after = os.times()
        data = json.loads(marks.read_text())
        cpu = (after.children_user - before.children_user
               + after.children_system - before.children_system)
        return data["marks"], end - data["t0"], cpu, json.loads(out.read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4000)
    ap.add_argument("--t-final", type=float, default=15.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--checkout", default=str(Path(__file__).resolve().parents[1]),
                    help="the jaxobs checkout to time (default: this one)")
    args = ap.parse_args()
    for _ in range(args.repeats):
        load = os.getloadavg()[0]
        marks, total, cpu, result = run_once(args.seeds, args.t_final, Path(args.checkout))
        print(f"jaxobs montecarlo --estimator ekf --seeds {args.seeds} --t-final "
              f"{args.t_final:g}; load average {load:.2f} at the start")
        prev_w = prev_c = 0.0
        for name, w, c in marks:
            print(f"  {name:40s} wall {w - prev_w:6.2f} s  cpu {c - prev_c:6.2f} s")
            prev_w, prev_c = w, c
        print(f"  {'process exit (teardown)':40s} wall {total - prev_w:6.2f} s  "
              f"cpu {cpu - prev_c:6.2f} s")
        print(f"  {'total':40s} wall {total:6.2f} s  cpu {cpu:6.2f} s   (JSON: pass "
              f"{result['pass_seconds']:.2f} s, compile {result['compile_seconds']:.2f} s)")


if __name__ == "__main__":
    main()
