"""benchmarks/archive_run.py copies what the report tables read and leaves the weights behind."""
from __future__ import annotations

from pathlib import Path

import pytest

from _benchmark_script import load_benchmark

archive_run = load_benchmark("archive_run")


def _touch(path: Path, text: str = "{}") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_archive_copies_results_and_the_newest_localiser_log_but_no_weights(tmp_path):
    run = tmp_path / "runs" / "a1"
    for name in ("train_config.json", "metrics.jsonl", "loss_curve.png", "provenance.json",
                 "eval/MecoStackCubes-v0/results.json",
                 "eval/MecoStackCubes-v0-priv/results.json", "can_sim/stack.json",
                 "checkpoints/step_000010/localiser_log.json", "checkpoints/step_000010/model.safetensors"):
        _touch(run / name)
    _touch(run / "checkpoints" / "step_000020" / "localiser_log.json", '{"newest": true}')
    _touch(run / "checkpoints" / "latest", "step_000020\n")
    into = tmp_path / "results"
    archive_run.archive(run, into)
    got = sorted(str(p.relative_to(into / "a1")) for p in (into / "a1").rglob("*") if p.is_file())
    assert got == ["can_sim/stack.json", "eval/MecoStackCubes-v0-priv/results.json",
                   "eval/MecoStackCubes-v0/results.json", "localiser_log.json", "loss_curve.png", "metrics.jsonl",
                   "provenance.json", "train_config.json"]
    assert (into / "a1" / "localiser_log.json").read_text() == '{"newest": true}'


def test_archive_refuses_a_folder_that_is_not_a_finished_run(tmp_path, capsys):
    _touch(tmp_path / "half" / "metrics.jsonl")
    with pytest.raises(SystemExit) as exc:
        archive_run.main([str(tmp_path / "half"), "--into", str(tmp_path / "out")])
    assert exc.value.code == 2
    assert "missing train_config.json" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
