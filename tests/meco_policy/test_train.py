"""Training runs: a short run leaves a loadable checkpoint; killed + resumed equals straight; budget stop."""
import json
import shutil

import numpy as np
import pytest
import torch

from _policy_fixtures import small_train_config, write_synthetic_dataset
from meco_policy.model.configuration_meco import ReadScheduleConfig
from meco_policy.pipeline.checkpoint import CheckpointMismatch, load_checkpoint, set_latest
from meco_policy.pipeline.training import lr_factor, train
from meco_policy.train import main


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("ds"), episodes=4, length=40)


def test_lr_schedule_warms_up_then_decays_to_zero():
    assert lr_factor(0, 100, 10) == pytest.approx(0.1)
    assert lr_factor(9, 100, 10) == pytest.approx(1.0)
    assert lr_factor(55, 100, 10) == pytest.approx(0.5)
    assert lr_factor(100, 100, 10) == pytest.approx(0.0)


def test_lr_schedule_follows_the_time_budget_when_it_is_ahead_of_the_steps():
    assert lr_factor(20, 1000, 10, budget_fraction=0.5) == pytest.approx(0.5)  # time, not steps, sets progress
    assert lr_factor(20, 1000, 10, budget_fraction=1.0) == pytest.approx(0.0)
    assert lr_factor(550, 1000, 100, budget_fraction=0.1) == pytest.approx(0.5)  # steps ahead of the clock
    assert lr_factor(5, 1000, 10, budget_fraction=0.9) == pytest.approx(0.6)  # warm-up is by steps


def test_budget_stopped_run_anneals_the_lr_and_the_read_edge_over_the_budget(dataset, tmp_path):
    budget_s = 6.0
    cfg = small_train_config(dataset, tmp_path / "run", steps=100000, log_every=1, warmup_steps=1,
                             time_budget_min=budget_s / 60)
    assert cfg.variant == "meco"
    result = train(cfg, quiet=True)
    assert result.stopped_early and 1 < result.steps_done < 100000
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    lrs = [r["lr"] for r in records]
    # by steps alone the LR would still be at its peak (1e-3) this early in a 100000-step cosine
    assert lrs[-1] == pytest.approx(0.0, abs=1e-12) and lrs[0] > 0
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))
    # the read decay spans half the budget (decay_steps = steps / 2): a step begun after it reads p_end
    p_end = ReadScheduleConfig().p_end
    late = [r for prev, r in zip(records, records[1:]) if prev["elapsed_s"] >= 0.55 * budget_s]
    assert late and all(r["read_prob"] == pytest.approx(p_end) for r in late)
    assert records[0]["read_prob"] > p_end + 0.5  # it started near p_start


def test_the_deadline_cuts_the_loop_budget_by_what_came_before_and_the_evaluation_reserve():
    from meco_policy.pipeline.configuration_policy import EVAL_RESERVE_S, TrainConfig

    cfg = TrainConfig(time_budget_min=45.0, deadline_min=60.0, eval_episodes=50)
    reserve = 50 * EVAL_RESERVE_S
    assert cfg.eval_reserve_s() == pytest.approx(reserve)
    assert cfg.loop_budget_s(setup_s=720.0) == pytest.approx(3600 - 720 - reserve)  # a slow machine: cut
    assert cfg.loop_budget_s(setup_s=60.0) == pytest.approx(45 * 60)  # a fast one: the time budget
    assert cfg.loop_budget_s(setup_s=720.0, elapsed_before_s=1200.0) == pytest.approx(45 * 60)  # resumed
    assert cfg.loop_budget_s(setup_s=4000.0, elapsed_before_s=100.0) == pytest.approx(101.0)  # past it: one step
    assert TrainConfig(deadline_min=None).loop_budget_s(setup_s=3000.0) == pytest.approx(45 * 60)
    assert TrainConfig(time_budget_min=None, deadline_min=None).loop_budget_s(setup_s=1.0) is None
    no_eval = TrainConfig(time_budget_min=None, deadline_min=10.0, eval_episodes=0)
    assert no_eval.loop_budget_s(setup_s=30.0) == pytest.approx(570.0)


def test_a_deadline_run_stops_in_time_with_the_lr_annealed(dataset, tmp_path):
    deadline_s = 6.0
    cfg = small_train_config(dataset, tmp_path / "run", steps=100000, log_every=1, warmup_steps=1,
                             deadline_min=deadline_s / 60, eval_episodes=0)
    result = train(cfg, quiet=True)
    assert result.stopped_early and 1 < result.steps_done < 100000
    assert result.budget_s < deadline_s  # the tokenizer and the caches came out of it
    assert result.budget_s <= result.elapsed_s < result.budget_s + 2.0
    lrs = [json.loads(line)["lr"] for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert lrs[-1] == pytest.approx(0.0, abs=1e-12) and lrs[0] > 0


def test_short_run_writes_loadable_checkpoint_and_logs(dataset, tmp_path):
    result = main(["--dataset", str(dataset), "--out", str(tmp_path / "run"), "--steps", "12", "--batch-size", "4",
                   "--log-every", "3", "--ckpt-every", "6", "--eval-episodes", "0", "--tokenizer-steps", "4",
                   "--num-threads", "1",
                   "--model-overrides", small_train_config(dataset, tmp_path).model_overrides])
    run = tmp_path / "run"
    assert result.steps_done == 12 and result.checkpoint.name == "step_000012"
    ckpt = load_checkpoint(run)
    assert ckpt.path == result.checkpoint and ckpt.config["variant"] == "meco"
    assert ckpt.config["model"]["read"]["decay_steps"] == 6  # half of training, as in the paper
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [3, 6, 9, 12]
    assert all(np.isfinite(r["loss"]) and "read_prob" in r for r in lines)
    assert (run / "loss_curve.png").stat().st_size > 1000
    from meco_envs.expert import EXPERT_VERSION
    assert json.loads((run / "dataset.json").read_text()) == {
        "dataset": str(dataset), "episodes": 4, "expert_version": EXPERT_VERSION}

    from meco_policy import load_policy

    policy = load_policy(run)
    with load_checkpoint(run).path.joinpath("config.json").open() as f:
        assert json.load(f)["tasks"] == ["Stack the three sponge cubes vertically."]
    assert policy.config.n_action_steps == 8


def test_resume_after_kill_equals_straight_run(dataset, tmp_path):
    straight = train(small_train_config(dataset, tmp_path / "a"), quiet=True)
    # "Kill" after the step-4 checkpoint: copy the run, drop everything written after step 4.
    killed = tmp_path / "b"
    shutil.copytree(tmp_path / "a", killed)
    shutil.rmtree(killed / "checkpoints" / "step_000008")
    set_latest(killed, killed / "checkpoints" / "step_000004")
    resumed = train(small_train_config(dataset, killed, resume=True), quiet=True)
    assert resumed.steps_done == 8
    a = load_checkpoint(straight.checkpoint, load_training_state=True)
    b = load_checkpoint(resumed.checkpoint, load_training_state=True)
    assert a.state_dict.keys() == b.state_dict.keys()
    for k in a.state_dict:
        assert torch.equal(a.state_dict[k], b.state_dict[k]), k
    assert a.training_state["sampler"] == b.training_state["sampler"]
    steps_a = [json.loads(x)["step"] for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    steps_b = [json.loads(x)["step"] for x in (killed / "metrics.jsonl").read_text().splitlines()]
    assert steps_a == steps_b == [2, 4, 6, 8]
    with pytest.raises(CheckpointMismatch, match="batch_size"):
        train(small_train_config(dataset, killed, resume=True, batch_size=2), quiet=True)


def test_ema_checkpoints_deploy_the_average_and_resume_exactly(dataset, tmp_path):
    overrides = json.dumps({**json.loads(small_train_config(dataset, tmp_path).model_overrides), "loss.state": 1.0})
    cfg = lambda out, **kw: small_train_config(dataset, out, ema_decay=0.9, model_overrides=overrides, **kw)  # noqa: E731
    straight = train(cfg(tmp_path / "a"), quiet=True)
    ckpt = load_checkpoint(straight.checkpoint, load_training_state=True)
    raw = ckpt.training_state["raw_model"]
    assert ckpt.training_state["ema_updates"] == 8
    assert any(not torch.equal(raw[k], ckpt.state_dict[k]) for k in raw)  # model.safetensors is the average
    assert any("state_head" in k for k in raw)  # the state head trains (and is pruned only at deploy)
    logs = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert all(r["loss_state"] > 0 for r in logs)
    killed = tmp_path / "b"
    shutil.copytree(tmp_path / "a", killed)
    shutil.rmtree(killed / "checkpoints" / "step_000008")
    set_latest(killed, killed / "checkpoints" / "step_000004")
    resumed = load_checkpoint(train(cfg(killed, resume=True), quiet=True).checkpoint, load_training_state=True)
    for k in ckpt.state_dict:
        assert torch.equal(ckpt.state_dict[k], resumed.state_dict[k]), k
        assert torch.equal(raw[k], resumed.training_state["raw_model"][k]), k
    with pytest.raises(CheckpointMismatch, match="ema_decay"):
        train(small_train_config(dataset, killed, resume=True, model_overrides=overrides), quiet=True)
    with pytest.raises(CheckpointMismatch, match="place_noise_m: checkpoint 0.0 vs now 0.004"):
        train(cfg(killed, resume=True, place_noise_m=0.004), quiet=True)

    from meco_policy import load_policy

    assert load_policy(tmp_path / "a") is not None  # the deployed graph loads from the averaged weights


def test_time_budget_stops_with_a_checkpoint_and_refuses_overwrite(dataset, tmp_path):
    result = train(small_train_config(dataset, tmp_path / "run", steps=50, time_budget_min=1e-5), quiet=True)
    assert result.stopped_early and result.steps_done == 1
    assert load_checkpoint(tmp_path / "run", load_training_state=True).training_state["step"] == 1
    with pytest.raises(CheckpointMismatch, match="--resume"):
        train(small_train_config(dataset, tmp_path / "run"), quiet=True)


@pytest.mark.timeout(120)
def test_sigterm_checkpoints_and_exits_cleanly(dataset, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    cfg = small_train_config(dataset, tmp_path / "run", steps=100000, ckpt_every=100000)
    cmd = [sys.executable, "-m", "meco_policy.train", "--dataset", cfg.dataset, "--out", cfg.out, "--steps",
           "100000", "--ckpt-every", "100000", "--batch-size", "4", "--action-windows", str(cfg.action_windows),
           "--log-every", "1", "--tokenizer-steps", "4",
           "--num-threads", "1", "--model-overrides", cfg.model_overrides]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = tmp_path / "run" / "metrics.jsonl"
    deadline = time.monotonic() + 90
    while not (metrics.is_file() and metrics.read_text().count("\n") >= 3) and time.monotonic() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 0
    state = load_checkpoint(tmp_path / "run", load_training_state=True).training_state
    assert 3 <= state["step"] < 100000


def test_a_non_finite_loss_ends_the_run_naming_the_step_and_keeps_the_last_good_checkpoint(
        dataset, tmp_path, monkeypatch, capsys):
    from meco_policy.pipeline import training as train_mod
    from meco_policy.cli import run_cli
    from meco_policy.errors import TrainingDiverged

    real = train_mod.model_step

    def diverges_at_step_6(model, batch, step, action_only=0):
        loss, logs = real(model, batch, step, action_only)
        return (loss * float("nan") if step == 5 else loss), logs

    monkeypatch.setattr(train_mod, "model_step", diverges_at_step_6)
    with pytest.raises(TrainingDiverged, match=r"diverged at step 6 of 8: loss nan.*no checkpoint was written"):
        train(small_train_config(dataset, tmp_path / "run"), quiet=True)
    ckpts = sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir())
    assert ckpts == ["latest", "step_000004"]
    good = load_checkpoint(tmp_path / "run")  # the step-4 checkpoint is intact and finite
    assert all(torch.isfinite(v).all() for v in good.state_dict.values())
    cfg = small_train_config(dataset, tmp_path / "cli")
    argv = ["--dataset", cfg.dataset, "--out", cfg.out, "--steps", "8", "--batch-size", "4", "--ckpt-every", "4",
            "--tokenizer-steps", "4", "--num-threads", "1", "--eval-episodes", "0",
            "--model-overrides", cfg.model_overrides]
    with pytest.raises(SystemExit) as info:
        run_cli("python -m meco_policy.train", main, argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert info.value.code == 2 and err[-1].startswith("python -m meco_policy.train: error: training diverged at step 6")


def test_non_finite_weights_are_never_checkpointed(dataset, tmp_path, monkeypatch):
    from meco_policy.pipeline import training as train_mod
    from meco_policy.errors import TrainingDiverged

    real_step = torch.optim.AdamW.step

    def poisons_weights(self, *a, **kw):  # a finite loss and gradient, but an update that overflows
        out = real_step(self, *a, **kw)
        if self.state and next(iter(self.state.values()))["step"] == 3:
            with torch.no_grad():
                self.param_groups[0]["params"][0].fill_(float("inf"))
        return out

    monkeypatch.setattr(torch.optim.AdamW, "step", poisons_weights)
    with pytest.raises(TrainingDiverged, match="diverged"):
        train(small_train_config(dataset, tmp_path / "run", steps=3, ckpt_every=3), quiet=True)
    assert not (tmp_path / "run" / "checkpoints").exists() or \
        not list((tmp_path / "run" / "checkpoints").glob("step_*"))
    assert train_mod  # module imported for the monkeypatch target above


def _tree_digest(folder):
    import hashlib

    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_resume_after_a_kill_during_the_first_checkpoint_write(dataset, tmp_path):
    from meco_policy.pipeline.checkpoint import CheckpointWarning

    straight = train(small_train_config(dataset, tmp_path / "a", steps=4, ckpt_every=4), quiet=True)
    run = tmp_path / "b"
    run.mkdir()
    shutil.copy(tmp_path / "a" / "train_config.json", run)
    # A kill while the first checkpoint was being written: only its temporary folder exists, no `latest`.
    half = run / "checkpoints" / ".tmp-step_000004-x1y2"
    shutil.copytree(straight.checkpoint, half)
    (half / "manifest.json").unlink()
    with pytest.warns(CheckpointWarning, match="no intact checkpoint; --resume starts from step 0"):
        resumed = train(small_train_config(dataset, run, steps=4, ckpt_every=4, resume=True), quiet=True)
    assert resumed.steps_done == 4 and not half.exists()
    a, b = load_checkpoint(straight.checkpoint), load_checkpoint(resumed.checkpoint)
    assert all(torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict)
    # Killed after the rename but before `latest` was written: resume continues from that checkpoint.
    (run / "checkpoints" / "latest").unlink()
    again = train(small_train_config(dataset, run, steps=6, ckpt_every=4, resume=True), quiet=True)
    state = load_checkpoint(again.checkpoint, load_training_state=True).training_state
    assert again.steps_done == 6 and state["step"] == 6
    # Restarting without --resume is refused only because intact checkpoints are there.
    with pytest.raises(CheckpointMismatch, match="--resume"):
        train(small_train_config(dataset, run, steps=6), quiet=True)


def test_resume_falls_back_past_a_corrupt_latest_and_tolerates_a_torn_metrics_line(dataset, tmp_path):
    from meco_policy.pipeline.checkpoint import CheckpointWarning

    straight = train(small_train_config(dataset, tmp_path / "a"), quiet=True)  # checkpoints at 4 and 8
    run = tmp_path / "b"
    shutil.copytree(tmp_path / "a", run)
    newest = run / "checkpoints" / "step_000008"
    data = bytearray((newest / "model.safetensors").read_bytes())
    data[-3] ^= 0xFF
    (newest / "model.safetensors").write_bytes(bytes(data))
    stale = run / "checkpoints" / ".tmp-step_000012-abcd"
    stale.mkdir()
    (stale / "model.safetensors").write_bytes(b"\0" * 1000)
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 10, "loss": 0.')  # a kill mid-write
    step4 = _tree_digest(run / "checkpoints" / "step_000004")
    with pytest.warns(CheckpointWarning) as caught:
        resumed = train(small_train_config(dataset, run, resume=True), quiet=True)
    messages = [str(w.message) for w in caught]
    assert any("skipping checkpoint" in m and "step_000008" in m and "sha256" in m for m in messages), messages
    assert any("torn line" in m for m in messages) and any(".tmp-step_000012-abcd" in m for m in messages)
    assert not stale.exists() and resumed.steps_done == 8
    assert _tree_digest(run / "checkpoints" / "step_000004") == step4  # the intact checkpoint is untouched
    a, b = load_checkpoint(straight.checkpoint), load_checkpoint(resumed.checkpoint)
    assert all(torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict)  # step 8 rebuilt exactly
    steps = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [2, 4, 6, 8]


KILL_RUN = dict(steps=10, ckpt_every=2, keep_checkpoints=100)


@pytest.fixture(scope="module")
def straight_kill_run(dataset, tmp_path_factory):
    """The final weights of the uninterrupted run the kill -9 cases are compared with."""
    out = tmp_path_factory.mktemp("straight") / "run"
    return load_checkpoint(train(small_train_config(dataset, out, **KILL_RUN), quiet=True).checkpoint).state_dict


@pytest.mark.timeout(180)
@pytest.mark.parametrize("seed", [0, 1])
def test_kill_9_at_a_random_moment_then_resume_finishes_and_keeps_complete_checkpoints(
        dataset, straight_kill_run, tmp_path, seed):
    import random
    import signal
    import subprocess
    import sys
    import time

    from meco_policy.errors import CheckpointError
    from meco_policy.pipeline.checkpoint import list_checkpoints, verify_checkpoint

    kw = KILL_RUN
    cfg = small_train_config(dataset, tmp_path / "run", **kw)
    cmd = [sys.executable, "-m", "meco_policy.train", "--dataset", cfg.dataset, "--out", cfg.out, "--steps", "10",
           "--ckpt-every", "2", "--keep-checkpoints", "100", "--batch-size", "4",
           "--action-windows", str(cfg.action_windows), "--log-every", "2",
           "--warmup-steps", "2", "--holdout-episodes", "0.3", "--tokenizer-steps", "4", "--num-threads", "1",
           "--eval-episodes", "0", "--time-budget-min", "none", "--model-overrides", cfg.model_overrides]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = tmp_path / "run" / "metrics.jsonl"
    deadline = time.monotonic() + 90
    while not metrics.is_file() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.01)
    time.sleep(random.Random(seed).uniform(0.0, 0.4))  # somewhere among the first checkpoint writes
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    complete = {}
    for ck in list_checkpoints(tmp_path / "run"):
        try:
            verify_checkpoint(ck)
        except CheckpointError:
            continue
        complete[ck.name] = _tree_digest(ck)
    resumed = train(small_train_config(dataset, tmp_path / "run", resume=True, **kw), quiet=True)
    assert resumed.steps_done == 10
    b = load_checkpoint(resumed.checkpoint).state_dict
    assert all(torch.equal(straight_kill_run[k], b[k]) for k in straight_kill_run)  # as if never killed
    for name, digest in complete.items():  # nothing complete before the kill was lost or rewritten
        assert _tree_digest(tmp_path / "run" / "checkpoints" / name) == digest, name
    assert not list((tmp_path / "run" / "checkpoints").glob(".tmp-*"))


def test_placement_noise_names_its_own_dataset_and_reaches_the_collector(tmp_path, monkeypatch):
    from meco_policy.errors import ConfigError
    from meco_policy.pipeline import run_assets
    from meco_policy.pipeline.configuration_policy import TrainConfig

    assert TrainConfig().dataset_dir() == "data/MecoStackCubes-v0"
    assert TrainConfig(place_noise_m=0.004).dataset_dir() == "data/MecoStackCubes-v0-place4mm"
    assert TrainConfig(place_noise_m=0.004, dataset="d").dataset_dir() == "d"
    with pytest.raises(ConfigError, match="place_noise_m"):
        TrainConfig(place_noise_m=-0.001)
    seen = []
    monkeypatch.setattr(run_assets, "collect", lambda cfg: seen.append(cfg))
    run_assets.ensure_dataset(tmp_path / "new", "MecoStackCubes-v0", 3, 0, quiet=True, place_noise_m=0.004)
    assert seen[0].place_noise_m == 0.004 and seen[0].episodes == 3


def test_a_dataset_from_another_expert_version_is_refused_and_kept(tmp_path, monkeypatch, capsys):
    import h5py

    from meco_envs.collect import collect
    from meco_envs.dataset import DatasetError
    from meco_envs.expert import EXPERT_VERSION
    from meco_policy.pipeline import run_assets

    out = tmp_path / "old"
    collect(episodes=2, out=str(out), seed=3, image_size=16)
    assert run_assets.ensure_dataset(out, "MecoStackCubes-v0", 2, 0, quiet=True) == out
    monkeypatch.setattr(run_assets, "collect", lambda cfg: pytest.fail("an existing dataset is never topped up"))
    assert run_assets.ensure_dataset(out, "MecoStackCubes-v0", 5, 0) == out  # fewer than asked: said, then used
    assert "training on its 2 episodes, fewer than the 5 asked for" in capsys.readouterr().out
    with h5py.File(out / "episode_000001.h5", "r+") as f:
        f.attrs["expert_version"] = EXPERT_VERSION - 1
    before = sorted((p.name, p.stat().st_size) for p in out.iterdir())
    monkeypatch.setattr(run_assets, "collect", lambda cfg: pytest.fail("must not collect over it"))
    refusal = rf"expert version {EXPERT_VERSION - 1}.*version {EXPERT_VERSION}.*--overwrite"
    with pytest.raises(DatasetError, match=refusal):
        run_assets.ensure_dataset(out, "MecoStackCubes-v0", 2, 0, quiet=True)
    assert sorted((p.name, p.stat().st_size) for p in out.iterdir()) == before
    with h5py.File(out / "episode_000001.h5", "r+") as f:  # as recorded on the arm: no scripted expert, no version
        del f.attrs["expert_version"]
        f.attrs["seed"] = -1
    assert run_assets.ensure_dataset(out, "MecoStackCubes-v0", 2, 0, quiet=True) == out


def test_action_windows_widen_the_batch_and_only_the_action_loss(dataset, tmp_path, monkeypatch):
    from meco_policy.model.modeling_meco import MecoWAM

    seen = []
    forward = MecoWAM.forward

    def spy(self, batch, step=0, generator=None, read_edge=None, action_only=0):
        seen.append((batch.batch_size, action_only))
        return forward(self, batch, step, generator, read_edge, action_only)

    monkeypatch.setattr(MecoWAM, "forward", spy)
    run = train(small_train_config(dataset, tmp_path / "a", variant="fastwam", action_windows=3, steps=4), quiet=True)
    assert seen and all(s == (4 + 3, 3) for s in seen)  # batch_size joint windows plus 3 action-only ones
    assert load_checkpoint(run.checkpoint) is not None
    with pytest.raises(CheckpointMismatch, match="action_windows: checkpoint 3 vs now 0"):
        train(small_train_config(dataset, tmp_path / "a", variant="fastwam", steps=6, resume=True), quiet=True)
