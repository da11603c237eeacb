"""The README's Python snippets run as written, one after another, in one namespace; its
`jaxobs estimate` session gives the output it shows."""

import re
import shlex
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_snippets_run_in_order(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) == 6  # five snippets that continue each other, then a user's module
    ns: dict = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"README.md python block {i + 1}", "exec"), ns)
    assert ns["truth"].x.shape == (1000, 1001, 2)
    assert ns["design"].verified
    err = ns["err"]
    assert err.shape == (1000, 2) and np.all(np.isfinite(err))
    assert capsys.readouterr().out.startswith("True [")
    # the same pendulum through ekf, ukf, mhe: measured (0.020, 0.060) each, nlpv (0.057, 0.13)
    errors = ns["errors"]
    assert set(errors) == {"nlpv", "ekf", "ukf", "mhe"}
    for name in ("ekf", "ukf", "mhe"):
        assert np.all(0 < errors[name]) and np.all(errors[name] < errors["nlpv"]), errors
    assert set(ns["rmse"]) == {"ekf", "iekf", "ukf"}  # the general model's filters, NaN gap
    assert all(0 < v < 0.2 for v in ns["rmse"].values()), ns["rmse"]
    assert ns["pendulum"]().state_names == ("angle", "rate")  # the module's factory


def test_readme_estimate_session(tmp_path, monkeypatch, capsys):
    """The console block: mypend.py (the last Python block) and y.csv as shown, the command's
    line (its seconds aside) and x.csv as shown."""
    import sys

    from jaxobs.cli import main

    text = README.read_text()
    module = re.findall(r"```python\n(.*?)```", text, re.S)[-1]
    session = re.search(r"```console\n(.*?)```", text, re.S).group(1)
    parts = re.split(r"^\$ (.*)\n", session, flags=re.M)[1:]  # command, output, command, ...
    commands = dict(zip(parts[::2], parts[1::2], strict=True))
    (tmp_path / "mypend.py").write_text(module)
    (tmp_path / "y.csv").write_text(commands["cat y.csv"])
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(sys.modules, "mypend", raising=False)
    (command,) = [c for c in commands if c.startswith("jaxobs estimate")]
    assert main(shlex.split(command)[1:]) == 0
    seconds = re.compile(r"in \d+\.\d+ s")
    assert (seconds.sub("in S", capsys.readouterr().out)
            == seconds.sub("in S", commands[command]))
    assert (tmp_path / "x.csv").read_text() == commands["cat x.csv"]
    sys.modules.pop("mypend", None)
