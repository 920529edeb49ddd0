"""benchmarks/pixel_targets.py: the targets table pairs seeds for meco - fastwam and skips runs without results;
--record adds a finished run."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from _benchmark_script import load_benchmark
from meco_envs.expert import EXPERT_VERSION
from meco_policy.pipeline.configuration_policy import TrainConfig, default_episodes

targets = load_benchmark("pixel_targets")


def _row(variant: str, seed: int, sr: float | None, **train) -> dict:
    row = {"env": "MecoStackCubes-v0", "variant": variant, "seed": seed, "wall_min": 50.0,
           "train": {"env": "MecoStackCubes-v0", "variant": variant, "seed": seed, "num_threads": 1,
                     "action_windows": TrainConfig.action_windows, "expert_version": EXPERT_VERSION,
                     **train}}  # a run made at today's defaults
    if sr is not None:
        row.update(success_rate=sr, progress_rate=sr)
    return row


def test_difference_is_over_paired_seeds_only():
    rows = [_row("meco", 0, 80), _row("meco", 1, 90), _row("meco", 2, 100),
            _row("fastwam", 0, 70), _row("fastwam", 1, 86), _row("fastwam", 2, None)]  # seed 2 failed
    table = targets.targets_table(rows)
    assert "| MecoStackCubes-v0 | meco | defaults | 3 | 80, 90, 100 | 90.0 ± 24.8 |" in table
    assert "| MecoStackCubes-v0 | fastwam | defaults | 2 | 70, 86 |" in table
    assert "recipe defaults: meco - fastwam = +7.0 ± 38.1 SR points over 2 paired seeds" in table


def test_runs_of_another_recipe_are_neither_pooled_nor_paired_with_the_defaults():
    rows = [_row("meco", 0, 80), _row("meco", 1, 90), _row("meco", 0, 40, lr=0.003),
            _row("fastwam", 0, 70), {**_row("fastwam", 1, 20), "train": None}]
    del rows[-1]["train"]  # a row stored before rows kept their run's config
    table = targets.targets_table(rows)
    assert "| MecoStackCubes-v0 | meco | defaults | 2 | 80, 90 |" in table
    assert "| MecoStackCubes-v0 | meco | lr=0.003 | 1 | 40 |" in table
    assert "| MecoStackCubes-v0 | fastwam | not recorded | 1 | 20 |" in table
    assert "recipe defaults: meco - fastwam = +10.0 (no interval) SR points over 1 paired seeds" in table
    assert "recipe lr=0.003: meco" not in table


def _finished_run(run: Path, env: str, variant: str, seed: int, sr: float) -> None:
    (run / "eval" / env).mkdir(parents=True)
    (run / "train_config.json").write_text(json.dumps({"env": env, "variant": variant, "seed": seed,
                                                       "action_windows": TrainConfig.action_windows}))
    (run / "dataset.json").write_text(json.dumps({"dataset": "d", "episodes": 1000, "expert_version": EXPERT_VERSION}))
    per_episode = [100.0 if i < sr / 10 else 0.0 for i in range(10)]
    (run / "eval" / env / "results.json").write_text(json.dumps(
        {"success_rate": {"mean": sr, "per_episode": per_episode}, "progress_rate": {"mean": sr + 5}}))


def test_record_adds_an_outside_run_and_replaces_its_earlier_row(tmp_path, monkeypatch):
    run, out = tmp_path / "run", tmp_path / "targets"
    _finished_run(run, "MecoStackCubes-v0", "meco", 0, 60.0)
    out.mkdir()
    (out / "targets.json").write_text(json.dumps({"rows": [_row("meco", 0, 10), _row("fastwam", 0, 50)]}))
    monkeypatch.setattr(sys, "argv", ["pixel_targets.py", "--record", str(run), "--wall-min", "57.5",
                                      "--out", str(out)])
    targets.main()
    rows = json.loads((out / "targets.json").read_text())["rows"]
    meco = [r for r in rows if r["variant"] == "meco"]
    assert len(rows) == 2 and len(meco) == 1
    assert meco[0]["success_rate"] == 60.0 and meco[0]["wall_min"] == 57.5 and meco[0]["episodes"] == 10


def test_record_refuses_a_run_without_results(tmp_path, monkeypatch, capsys):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "train_config.json").write_text(json.dumps({"env": "MecoStackCubes-v0", "variant": "meco",
                                                                     "seed": 0}))
    monkeypatch.setattr(sys, "argv", ["pixel_targets.py", "--record", str(tmp_path / "run"), "--wall-min", "5",
                                      "--out", str(tmp_path / "targets")])
    with pytest.raises(SystemExit) as exc:
        targets.main()
    assert exc.value.code == 2 and "no eval/MecoStackCubes-v0/results.json" in capsys.readouterr().err
    assert not (tmp_path / "targets" / "targets.json").exists()


def test_one_seed_has_no_interval():
    table = targets.targets_table([_row("meco", 0, 50), _row("fastwam", 0, 54)])
    assert "| 50.0 (one seed: no interval) |" in table and "± 0.0" not in table
    assert "meco - fastwam = -4.0 (no interval) SR points over 1 paired seeds" in table


def test_a_recorded_row_keeps_its_runs_config(tmp_path, monkeypatch):
    run, out = tmp_path / "run", tmp_path / "targets"
    _finished_run(run, "MecoStackCubes-v0", "meco", 0, 60.0)
    monkeypatch.setattr(sys, "argv", ["pixel_targets.py", "--record", str(run), "--wall-min", "50",
                                      "--out", str(out)])
    targets.main()
    (row,) = json.loads((out / "targets.json").read_text())["rows"]
    assert row["train"] == {"env": "MecoStackCubes-v0", "variant": "meco", "seed": 0,
                            "action_windows": TrainConfig.action_windows, "expert_version": EXPERT_VERSION}
    assert targets.recipe_label(row) == "defaults"
    assert targets.recipe_label({**row, "train": {**row["train"], "action_windows": 7}}) == "action_windows=7"
    older_data = {k: v for k, v in row["train"].items() if k != "expert_version"}  # a row from before versions
    assert targets.recipe_label({**row, "train": older_data}) == "expert_version=1"
    (run / "dataset.json").unlink()  # a run from before dataset.json: its data came from expert version 1
    assert targets.run_row("MecoStackCubes-v0", "meco", 0, run, 50, 0)["train"]["expert_version"] == 1


def test_a_run_from_before_a_field_keeps_what_the_code_did_then_when_its_default_changes(monkeypatch):
    from meco_policy.pipeline.configuration_policy import absent_field_values

    monkeypatch.setattr(TrainConfig.__dataclass_fields__["action_windows"], "default", 48)
    assert absent_field_values()["action_windows"] == 0  # the field came in at 0: older runs trained without
    old = _row("meco", 0, 50)
    del old["train"]["action_windows"]  # a config from before the field
    assert targets.recipe_label(old) == "action_windows=0"
    assert targets.recipe_label(_row("meco", 0, 50, action_windows=48)) == "defaults"


def test_the_localiser_frame_label_is_the_frame_the_run_used():
    rand = "MecoStackCubesRandomized-v0"

    def row(env: str, **overrides) -> dict:
        r = _row("meco", 0, 50, model_overrides=json.dumps({**json.loads(TrainConfig(env=env).model_overrides),
                                                             **overrides}))
        return {**r, "env": env, "train": {**r["train"], "env": env}, "dataset_episodes": default_episodes(env)}
    assert targets.recipe_label(row(rand, **{"localiser.frame": "image"})) == "defaults"  # a run records auto resolved
    assert targets.recipe_label(row("MecoStackCubes-v0", **{"localiser.frame": "world"})) == "defaults"
    assert targets.recipe_label(row(rand, **{"localiser.frame": "auto"})) == "localiser.frame=camera"  # auto before
    no_frame = {k: v for k, v in json.loads(TrainConfig(env=rand).model_overrides).items() if k != "localiser.frame"}
    old = row(rand)
    old["train"]["model_overrides"] = json.dumps(no_frame)  # from before the frame field: the base frame
    assert targets.recipe_label(old) == "localiser.frame=world"


def test_a_run_recorded_before_an_override_joined_the_recipe_is_labelled_with_what_it_ran():
    today = json.loads(TrainConfig().model_overrides)
    assert today["localiser.start_share"] == 0.1
    r = _row("meco", 0, 50, model_overrides=json.dumps(today | {"localiser.frame": "world"}))
    assert targets.recipe_label(r) == "defaults"
    before = {k: v for k, v in today.items() if k != "localiser.start_share"} | {"localiser.frame": "world"}
    old = _row("meco", 0, 50, model_overrides=json.dumps(before))
    assert targets.recipe_label(old) == "localiser.start_share=0.0"


def test_the_randomized_ids_default_to_more_demonstrations_and_label_runs_by_them():
    assert TrainConfig().episodes == 1000 and TrainConfig(env="MecoSortCubes-v0").episodes == 1000
    assert TrainConfig(env="MecoStackCubesRandomized-v0").episodes == 2000
    assert TrainConfig(env="MecoStackCubesRandomized-v0", episodes=300).episodes == 300
    rand = "MecoStackCubesRandomized-v0"
    at = {**_row("meco", 0, 50), "env": rand}
    recorded = json.loads(TrainConfig(env=rand).model_overrides) | {"localiser.frame": "image"}  # as a run records
    at["train"] = {**at["train"], "env": rand, "episodes": 2000, "model_overrides": json.dumps(recorded)}
    at["dataset_episodes"] = 2000
    before = {**at, "dataset_episodes": 1000, "train": {**at["train"], "episodes": 1000}}
    older = {k: v for k, v in before.items() if k != "dataset_episodes"}  # recorded before the key: 1000 then
    smaller = {**at, "dataset_episodes": 300, "train": {**at["train"], "lr": 0.003}}  # an existing, smaller dataset
    assert [targets.recipe_label(r) for r in (at, before, older, smaller)] == [
        "defaults", "demos=1000", "demos=1000", "demos=300, lr=0.003"]
    clean = _row("meco", 0, 80)
    assert targets.recipe_label(clean) == "defaults" and targets.recipe_label({**clean, "dataset_episodes": 2000}) \
        == "demos=2000"


def test_a_localiser_swap_is_grouped_apart_and_pooled_only_in_its_own_line():
    swap = {"localiser_swap": "runs/old/checkpoints/step_000100", "wall_min": None}
    rows = [_row("meco", 0, 80), _row("fastwam", 0, 70),
            {**_row("meco", 1, 90), **swap}, {**_row("fastwam", 1, 94), **swap},
            {**_row("meco", 0, 10), **swap}]  # a swap on a seed a timed run has: the timed run wins the pool
    table = targets.targets_table(rows)
    assert "| MecoStackCubes-v0 | meco | defaults | 2 |" not in table
    assert "| MecoStackCubes-v0 | meco | defaults | 1 | 80 |" in table
    assert f"| MecoStackCubes-v0 | meco | defaults{targets.SWAP_MARK} | 2 | 10, 90 | 50.0 ± 508.2 |" in table
    assert f"| MecoStackCubes-v0 | fastwam | defaults{targets.SWAP_MARK} | 1 | 94 | 94.0 (one seed: no interval) " \
           "| 94.0 | -- |" in table
    assert "recipe defaults: meco - fastwam = +10.0 (no interval)" in table
    assert ("- MecoStackCubes-v0, today's defaults, timed runs and localiser swaps (*) pooled by seed: "
            "fastwam 70, 94*: 82.0 ± 152.5; meco 80, 90*: 85.0 ± 63.5; "
            "meco - fastwam = +3.0 ± 88.9 SR points over 2 paired seeds") in table
    assert "pooled" not in targets.targets_table(rows[:2])  # no swap: no pooled line
    covered = rows[:2] + [{**_row("fastwam", 0, 10), **swap}]  # the only swap's seed is timed: nothing to pool
    assert "pooled" not in targets.targets_table(covered)


def test_record_takes_a_localiser_swap_without_a_wall_time_and_keeps_its_timed_row(tmp_path, monkeypatch, capsys):
    run, out = tmp_path / "run", tmp_path / "targets"
    _finished_run(run, "MecoStackCubes-v0", "meco", 0, 60.0)
    (run / "provenance.json").write_text(json.dumps({"wam_from": "runs/x/checkpoints/step_000010"}))
    out.mkdir()
    (out / "targets.json").write_text(json.dumps({"rows": [_row("meco", 0, 10)]}))
    monkeypatch.setattr(sys, "argv", ["pixel_targets.py", "--record", str(run), "--wall-min", "5",
                                      "--out", str(out)])
    with pytest.raises(SystemExit) as exc:
        targets.main()
    assert exc.value.code == 2 and "drop --wall-min" in capsys.readouterr().err
    monkeypatch.setattr(sys, "argv", ["pixel_targets.py", "--record", str(run), "--out", str(out)])
    targets.main()
    rows = json.loads((out / "targets.json").read_text())["rows"]
    assert [(r["success_rate"], r.get("localiser_swap")) for r in rows] == [
        (10, None), (60.0, "runs/x/checkpoints/step_000010")]
    assert rows[1]["wall_min"] is None


def test_the_randomized_ids_default_to_the_longer_relit_localiser_and_label_runs_without_it():
    rand = "MecoStackCubesRandomized-v0"
    clean, randomized = json.loads(TrainConfig().model_overrides), json.loads(TrainConfig(env=rand).model_overrides)
    assert "localiser.relit_copies" not in clean and "localiser.train_minutes" not in clean
    assert randomized == clean | {"localiser.relit_copies": 1, "localiser.train_minutes": 40,
                                  "localiser.cube_keypoints": True, "localiser.map_loss": 0.03}
    assert json.loads(TrainConfig(env=rand, model_overrides="{}").model_overrides) == {}  # a value given replaces it

    def row(overrides: dict) -> dict:
        r = _row("meco", 0, 50, model_overrides=json.dumps(overrides | {"localiser.frame": "image"}))
        return {**r, "env": rand, "train": {**r["train"], "env": rand}, "dataset_episodes": 2000}
    assert targets.recipe_label(row(randomized)) == "defaults"
    assert targets.recipe_label(row(clean)) == ("localiser.cube_keypoints=False, localiser.map_loss=0.0, "
                                                "localiser.relit_copies=0, localiser.train_minutes=30.0")
    relit_only = clean | {"localiser.relit_copies": 1, "localiser.train_minutes": 40}  # s49's and s50's defaults
    assert targets.recipe_label(row(relit_only)) == "localiser.cube_keypoints=False, localiser.map_loss=0.0"
