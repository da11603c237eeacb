import json

from jaxobs.cli import main
from jaxobs.design.table1 import table1_markdown, table1_rows


def test_table1_rows_and_markdown(arm_inputs):
    rows = table1_rows(arm_inputs, methods=("nlpv", "dmvt"), gain_bound=100.0)
    assert [(r["method"], r["gain_bound"]) for r in rows] == [
        ("nlpv", None), ("nlpv", 100.0), ("dmvt", None), ("dmvt", 100.0)]
    assert all(r["feasible"] and r["verified"] for r in rows)
    assert rows[0]["max_gain"] > 1e4 and rows[1]["max_gain"] <= 100.0
    text = table1_markdown(rows)
    assert text.count("| NLPV, Theorem 1 |") == 2 and "as printed" in text
    assert "sqrt(mu)" in text and "verified" in text


def test_sweep_command(tmp_path, capsys):
    out = tmp_path / "sweep.json"
    # the trade-off of the paper's shared noise (mu falls without a bound: L0 D = E cancels)
    assert main(["design", "--sweep", "2,20,none", "--noise-maps", "shared",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| 2 | infeasible |" in printed and "none (P >= I)" in printed
    rows = json.loads(out.read_text())["rows"]
    assert [r["gain_bound"] for r in rows] == [2.0, 20.0, None]
    assert rows[1]["verified"] and rows[1]["max_gain"] <= 20.0
    assert rows[2]["mu"] < rows[1]["mu"]
