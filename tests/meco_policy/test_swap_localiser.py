"""benchmarks/swap_localiser.py: the new run keeps the WAM's weights and reads cubes through the new localiser."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from _benchmark_script import load_benchmark
from _policy_fixtures import SMALL_MODEL, looking_down_pose, small_train_config, write_synthetic_dataset
from meco_policy import load_policy
from meco_policy.pipeline.checkpoint import load_checkpoint, resolve_checkpoint
from meco_policy.pipeline.training import train

swap_localiser = load_benchmark("swap_localiser")

LOCALISER_ON = {**SMALL_MODEL, "localiser.enabled": True, "localiser.train_minutes": 0.02, "localiser.channels": 8,
                "localiser.keypoints": 4, "localiser.frame_stride": 2}


def test_a_swapped_run_keeps_the_wam_and_reads_through_the_new_localiser(tmp_path):
    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=3, length=20, camera_pose=looking_down_pose())
    cfg = small_train_config(dataset, tmp_path / "run", steps=2, model_overrides=json.dumps(LOCALISER_ON))
    run = train(cfg, quiet=True).run_dir
    new = swap_localiser.swap(run, "image", tmp_path / "swapped")
    old_ckpt, new_ckpt = load_checkpoint(resolve_checkpoint(run)), load_checkpoint(new)
    assert new_ckpt.state_dict.keys() == old_ckpt.state_dict.keys()
    assert all(torch.equal(new_ckpt.state_dict[k], v) for k, v in old_ckpt.state_dict.items())
    assert new_ckpt.config["model"]["localiser"]["frame"] == "image"
    assert old_ckpt.config["model"]["localiser"]["frame"] == "world"
    assert load_policy(tmp_path / "swapped").reads_camera_pose and not load_policy(run).reads_camera_pose
    assert json.loads((tmp_path / "swapped" / "provenance.json").read_text())["localiser_frame"] == "image"
    overrides = json.loads(json.loads((tmp_path / "swapped" / "train_config.json").read_text())["model_overrides"])
    assert overrides["localiser.frame"] == "image" and overrides["localiser.channels"] == 8  # the rest kept
    with pytest.raises(FileExistsError):
        swap_localiser.swap(run, "image", tmp_path / "swapped")
    with pytest.raises(SystemExit) as stop:  # no checkpoint there: a clear exit, nothing written
        swap_localiser.main([str(tmp_path / "nothing"), "--frame", "image", "--out", str(tmp_path / "x")])
    assert stop.value.code == 2 and not (tmp_path / "x").exists()


def test_set_changes_localiser_fields_and_refuses_unknown_ones(tmp_path):
    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=3, length=20)
    cfg = small_train_config(dataset, tmp_path / "run", steps=2, model_overrides=json.dumps(LOCALISER_ON))
    run = train(cfg, quiet=True).run_dir
    assert swap_localiser.main([str(run), "--set", "augment=true", "--set", "channels=6",
                                "--out", str(tmp_path / "aug")]) == 0
    localiser = load_checkpoint(resolve_checkpoint(tmp_path / "aug")).config["model"]["localiser"]
    assert localiser["augment"] is True and localiser["channels"] == 6 and localiser["frame"] == "world"
    provenance = json.loads((tmp_path / "aug" / "provenance.json").read_text())
    assert provenance["localiser_changes"] == {"augment": True, "channels": 6}
    for bad in ("no_such_field=1", "augment", 'channels="wide"'):  # unknown, no '=', wrong type: exit 2, none written
        with pytest.raises(SystemExit) as stop:
            swap_localiser.main([str(run), "--set", bad, "--out", str(tmp_path / "bad")])
        assert stop.value.code == 2 and not (tmp_path / "bad").exists()


def test_dataset_trains_the_localiser_on_another_dataset(tmp_path):
    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=3, length=20)
    cfg = small_train_config(dataset, tmp_path / "run", steps=2, model_overrides=json.dumps(LOCALISER_ON))
    run = train(cfg, quiet=True).run_dir
    more = write_synthetic_dataset(tmp_path / "more", episodes=5, length=20)
    assert swap_localiser.main([str(run), "--dataset", str(more), "--out", str(tmp_path / "more-run")]) == 0
    provenance = json.loads((tmp_path / "more-run" / "provenance.json").read_text())
    assert provenance["localiser_dataset"] == str(more)
    assert Path(provenance["localiser_from"]).is_relative_to(more)  # trained and cached beside the other dataset
    with pytest.raises(SystemExit) as stop:  # no such folder: exit 2, nothing written
        swap_localiser.main([str(run), "--dataset", str(tmp_path / "none"), "--out", str(tmp_path / "bad")])
    assert stop.value.code == 2 and not (tmp_path / "bad").exists()


def test_localiser_from_takes_another_runs_trained_localiser_and_refuses_a_different_config(tmp_path):
    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=3, length=20)
    runs = {}
    for name, seed, overrides in (("a", 0, LOCALISER_ON), ("b", 1, LOCALISER_ON),
                                  ("wide", 2, {**LOCALISER_ON, "localiser.channels": 6})):
        cfg = small_train_config(dataset, tmp_path / name, steps=2, seed=seed, model_overrides=json.dumps(overrides))
        runs[name] = train(cfg, quiet=True).run_dir
    assert swap_localiser.main([str(runs["a"]), "--localiser-from", str(runs["b"]), "--out", str(tmp_path / "ab")]) == 0
    a, b = (load_checkpoint(resolve_checkpoint(runs[k])) for k in ("a", "b"))
    ab = load_checkpoint(resolve_checkpoint(tmp_path / "ab"))
    assert all(torch.equal(ab.state_dict[k], v) for k, v in a.state_dict.items())  # a's WAM
    localiser = swap_localiser.WEIGHTS_FILE
    assert (ab.path / localiser).read_bytes() == (b.path / localiser).read_bytes()  # b's localiser
    assert (ab.path / localiser).read_bytes() != (a.path / localiser).read_bytes()
    provenance = json.loads((tmp_path / "ab" / "provenance.json").read_text())
    assert provenance["localiser_from"] == str(b.path) and provenance["localiser_threads"] is None
    for bad in ([str(runs["a"]), "--localiser-from", str(runs["wide"])],  # channels differ
                [str(runs["a"]), "--localiser-from", str(runs["b"]), "--frame", "image"],  # not combinable
                [str(runs["a"]), "--localiser-from", str(tmp_path / "nothing")]):  # no checkpoint
        with pytest.raises(SystemExit) as stop:
            swap_localiser.main([*bad, "--out", str(tmp_path / "bad")])
        assert stop.value.code == 2 and not (tmp_path / "bad").exists()
