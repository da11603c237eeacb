"""The README's Python snippets run as written, one after another, in one namespace."""

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_snippets_run_in_order(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) == 5  # four snippets that continue each other, then a user's module
    ns: dict = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"README.md python block {i + 1}", "exec"), ns)
    assert ns["truth"].x.shape == (1000, 1001, 2)
    assert ns["design"].verified
    err = ns["err"]
    assert err.shape == (1000, 2) and np.all(np.isfinite(err))
    assert capsys.readouterr().out.startswith("True [")
    assert set(ns["rmse"]) == {"ekf", "iekf", "ukf"}  # the general model's filters, NaN gap
    assert all(0 < v < 0.2 for v in ns["rmse"].values()), ns["rmse"]
    assert ns["pendulum"]().state_names == ("angle", "rate")  # the module's factory
