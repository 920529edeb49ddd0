"""benchmarks/privileged_budget.py: budgets parse with clear errors, the table sorts rows and lands in the README."""
import argparse
import json

import pytest

from _benchmark_script import load_benchmark

budget = load_benchmark("privileged_budget")


def test_budgets_parse_and_bad_ones_say_what_is_expected():
    assert budget.parse_budget("32x3000") == (32, 3000, 1e-3)
    assert budget.parse_budget("256X16000x0.003") == (256, 16000, 0.003)
    for bad in ("32", "32x", "ax3000", "0x10", "32x10x-1", "1x2x3x4"):
        with pytest.raises(argparse.ArgumentTypeError, match="budget"):
            budget.parse_budget(bad)


def test_table_sorts_rows_and_replaces_the_readme_block(tmp_path, monkeypatch, capsys):
    doc = {"env": "MecoStackCubes-v0", "demos": 1000, "eval_seeds": [100000, 100029], "rows": [
        {"batch": 256, "steps": 16000, "lr": 1e-3, "windows": 4096000, "success_rate": 90.0, "progress_rate": 95.0},
        {"batch": 32, "steps": 3000, "lr": 1e-3, "windows": 96000, "success_rate": 20.0, "progress_rate": 42.0}]}
    results = tmp_path / "r.json"
    results.write_text(json.dumps(doc))
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{budget.MARKS[0]}\nold\n{budget.MARKS[1]}\ntail\n")
    monkeypatch.setattr("sys.argv", ["x", "--table", str(results), "--readme", str(readme)])
    budget.main()
    text = readme.read_text()
    assert "old" not in text and text.startswith("intro") and text.rstrip().endswith("tail")
    rows = [line for line in text.splitlines() if line.startswith("| ") and "batch" not in line]
    assert rows[0].startswith("| 32 | 3000 |") and "4,096,000 | 90 | 95" in rows[1]
    assert "30 held-out episodes" in capsys.readouterr().out
