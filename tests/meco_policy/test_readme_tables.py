"""benchmarks/readme_tables.py: its run lists name archived runs, and its commands write every README block."""
from __future__ import annotations

from _benchmark_script import load_benchmark

tables = load_benchmark("readme_tables")


def test_every_listed_run_is_archived():
    assert tables.not_archived() == []


def test_the_commands_name_each_table_and_every_listed_run():
    report, targets, parity = tables.commands("README.md", "docs/parity.md")
    for flag in ("--runs", "--learnability", "--ladder", "--recipe", "--can-replay", "--depth-probe"):
        assert flag in report
    recipe = report[report.index("--recipe") + 1:report.index("--readme")]
    assert recipe == [str(tables.RECIPE / n) for n in tables.RECIPE_RUNS]
    assert "--table" in targets and targets[-2:] == ["--readme", "README.md"]
    assert parity[-2:] == ["--out", "docs/parity.md"] and "--readme" not in parity
    runs = parity[parity.index("--runs") + 1:parity.index("--can-replay")]
    assert runs == [str(tables.RECIPE / n) for n in tables.CAN_PARITY_RUNS]


def test_dry_run_runs_nothing(tmp_path, capsys):
    readme = tmp_path / "README.md"
    readme.write_text("untouched\n")
    parity = tmp_path / "parity.md"
    assert tables.main(["--readme", str(readme), "--parity", str(parity), "--dry-run"]) == 0
    assert readme.read_text() == "untouched\n" and not parity.exists()
    assert capsys.readouterr().out.count("$ ") == 3
