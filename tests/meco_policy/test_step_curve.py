"""benchmarks/step_curve.py: one point per kept checkpoint, the run's own evaluation last, honest intervals."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from _benchmark_script import load_benchmark
from meco_policy.pipeline.confidence import wilson_ci95

step_curve = load_benchmark("step_curve")


def _results(wins: list[int], seed: int = 100000) -> str:
    return json.dumps({"success_rate": {"mean": 100 * sum(wins) / len(wins), "per_episode": wins},
                       "progress_rate": {"mean": 50.0}, "config": {"seed": seed}})


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_wilson_interval_brackets_the_rate_and_narrows_with_more_episodes():
    low50, high50 = wilson_ci95(40, 50)
    low500, high500 = wilson_ci95(400, 500)
    assert low50 < 80 < high50 and low500 < 80 < high500
    assert high500 - low500 < high50 - low50
    assert wilson_ci95(0, 10)[0] == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError):
        wilson_ci95(0, 0)


def test_curve_reuses_saved_points_adds_the_final_evaluation_and_reads_each_localiser(tmp_path):
    run = tmp_path / "run"
    _write(run / "train_config.json", json.dumps({"env": "MecoStackCubes-v0"}))
    for step, loc_steps in ((500, 100), (1000, 300)):
        _write(run / "checkpoints" / f"step_{step:06d}" / "localiser_log.json",
               json.dumps({"steps": loc_steps, "held_out_mm": {"mean": 9.0 - loc_steps / 100}}))
        _write(run / "checkpoints" / f"step_{step:06d}" / "manifest.json", "{}")  # a complete checkpoint
    _write(run / "checkpoints" / "latest", "step_001000")
    _write(run / "eval" / "MecoStackCubes-v0" / "results.json", _results([1, 1, 1, 0]))
    out = tmp_path / "curve"
    _write(out / "step_000500" / "results.json", _results([1, 0, 0, 0]))  # evaluated already: not re-run
    _write(run / "checkpoints" / "step_001000" / "localiser.safetensors", "weights")
    step_curve.main([str(run), "--steps", "500", "--out", str(out)])
    rows = json.loads((out / "step_curve.json").read_text())["rows"]
    # step 500 saved no localiser weights, so its point names the final checkpoint's localiser
    assert [(r["step"], r["checkpoint"], r["success_rate"], r["localiser_from"], r["localiser_steps"]) for r in rows] == [
        (500, "step_000500", 25.0, "step_001000", 300), (1000, "step_001000", 75.0, "step_001000", 300)]
    assert (out / "step_curve.png").stat().st_size > 0
    step_curve.main([str(run), "--plot-only", "--out", str(out)])  # redraws from the saved points alone
    assert json.loads((out / "step_curve.json").read_text())["rows"] == rows


def test_an_early_checkpoint_is_lent_the_final_localiser_with_its_manifest_entries(tmp_path):
    early, final = tmp_path / "step_000500", tmp_path / "step_001000"
    _write(early / "model.safetensors", "early weights")
    _write(early / "manifest.json", json.dumps({"files": {"model.safetensors": {"bytes": 13, "sha256": "a"}},
                                                "format_version": 1}))
    _write(final / "localiser.safetensors", "loc")
    _write(final / "localiser_log.json", "{}")
    entries = {"localiser.safetensors": {"bytes": 3, "sha256": "b"}, "localiser_log.json": {"bytes": 2, "sha256": "c"}}
    _write(final / "manifest.json", json.dumps({"files": entries, "format_version": 1}))
    got = step_curve.with_final_localiser(early, final, tmp_path / "lent")
    manifest = json.loads((got / "manifest.json").read_text())
    assert set(manifest["files"]) == {"model.safetensors", "localiser.safetensors", "localiser_log.json"}
    assert (got / "model.safetensors").read_text() == "early weights" and (got / "localiser.safetensors").read_text() == "loc"
    assert "localiser.safetensors" not in json.loads((early / "manifest.json").read_text())["files"]  # source untouched


def test_a_pruned_checkpoint_is_a_clear_error_naming_what_is_kept(tmp_path):
    run = tmp_path / "run"
    _write(run / "train_config.json", json.dumps({"env": "MecoStackCubes-v0"}))
    _write(run / "checkpoints" / "step_002000" / "config.json", "{}")
    with pytest.raises(FileNotFoundError, match="step_002000.*--keep-checkpoints"):
        step_curve.main([str(run), "--steps", "500", "--out", str(tmp_path / "curve")])
