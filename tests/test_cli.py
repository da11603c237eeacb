import json
import subprocess
import sys

import numpy as np
import pytest

from jaxobs.cli import main


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in ("simulate", "bounds"):
        assert name in out


def test_simulate_writes_npz(tmp_path):
    out = tmp_path / "sim.npz"
    assert main(["simulate", "--seeds", "3", "--t-final", "0.5", "--out", str(out)]) == 0
    data = np.load(out)
    assert data["x"].shape == (3, 501, 4) and data["y"].shape == (3, 501, 2)
    assert data["t"].shape == (501,)


def test_bounds_prints_json(tmp_path, capsys):
    out = tmp_path / "b.json"
    assert main(["bounds", "--seeds", "2", "--t-final", "1", "--margin", "0.05",
                 "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed) == {"theta1", "theta2", "theta3", "inv_h", "x1", "x2", "x3", "x4"}
    assert json.loads(out.read_text()) == printed


@pytest.mark.parametrize(
    "args, needle",
    [
        (["simulate", "--dt", "0"], "--dt"),
        (["simulate", "--t-final", "1.0005"], "--t-final"),
        (["simulate", "--noise", "white"], "--noise"),
        (["simulate", "--seeds", "0"], "--seeds"),
    ],
)
def test_cli_errors_are_one_line(args, needle):
    proc = subprocess.run([sys.executable, "-m", "jaxobs", *args], capture_output=True,
                          text=True)
    assert proc.returncode == 2  # through cli.exit_now (os._exit) as well as argparse's exit
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in proc.stderr


def test_entry_flushes_its_output_before_exit_now():
    """The executable ends by ``exit_now`` (``os._exit``): what main printed to a pipe (block
    buffered) still arrives whole, with main's exit status and the atexit handlers run."""
    code = ("import atexit, sys\nfrom jaxobs import cli\n"
            "atexit.register(lambda: print('atexit ran', file=sys.stderr))\n"
            "cli.main = lambda: (print('result ' * 2000, end=''), 3)[1]\ncli.entry()\n"
            "print('not reached')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 3
    assert proc.stdout == "result " * 2000 and proc.stderr == "atexit ran\n"


STARTUP = """
import logging, sys
import jax
counts = []
class Count(logging.Handler):
    def emit(self, record):
        counts.append(record.getMessage().startswith("Compiling"))
logging.getLogger("jax").addHandler(Count())
import jaxobs.cli, jaxobs.study.montecarlo
from jaxobs.simulate import paper_scenario
from jaxobs.study.montecarlo import filter_config
with jax.log_compiles():
    sc = paper_scenario(t_final=0.1)
    filter_config(sc, None, None, None, None)
print(sum(counts), "diffrax" in sys.modules)
"""


def test_startup_compiles_nothing_and_skips_diffrax():
    """Building the paper scenario and the EKF's configuration compiles no program (jnp on host
    constants compiles one per operation and shape: ~40 before a montecarlo run's real work),
    and the montecarlo command's modules do not import diffrax. A fresh process: in this one
    the small programs may already be compiled."""
    proc = subprocess.run([sys.executable, "-c", STARTUP], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["0", "False"]


def test_version_and_help_texts(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.startswith("jaxobs ")
    helps = {}
    for cmd in ("simulate", "bounds", "design", "montecarlo", "reproduce", "tune-mhe"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        helps[cmd] = " ".join(capsys.readouterr().out.split())
        assert "exit codes:" in helps[cmd] and "130 interrupted" in helps[cmd], cmd
        assert "--quiet" in helps[cmd], cmd
    mc = helps["montecarlo"]
    assert "{nlpv,ekf,ekf-cd,ukf,iekf,mhe}" in mc and "ns_per_seed_step" in mc  # the docstring
    assert "number of noise seeds (0..N-1) (default: 1000)" in mc
    assert "{euler,heun,midpoint,ralston,bosh3,tsit5,dopri5}" in mc and "{paper,sde}" in mc
    assert "(default: 0.0)" in helps["bounds"] and "(default: 10000)" in helps["design"]
    assert "manifest.json" in helps["reproduce"] and "test_loss" in helps["tune-mhe"]
    assert "(default: results)" in helps["reproduce"]
