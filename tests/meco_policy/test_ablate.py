"""Ablation sweep (smoke budget), its metrics and CI table; the depth probe; the README report."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from _policy_fixtures import SMALL_MODEL, write_synthetic_dataset
from meco_policy.errors import ConfigError
from meco_policy.pipeline.ablation import ablate
from meco_policy.pipeline.confidence import mean_ci95
from meco_policy.pipeline.configuration_policy import AblateConfig
from meco_policy.pipeline.image_metrics import psnr, ssim


def test_psnr_ssim_and_ci_against_hand_values():
    a = torch.zeros(1, 3, 16, 16)
    b = torch.full((1, 3, 16, 16), 0.1)
    assert float(psnr(a, b)) == pytest.approx(20.0, abs=1e-4)  # mse 0.01 -> 20 dB
    img = torch.rand(2, 3, 24, 24, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(ssim(img, img), torch.ones(2), atol=1e-5)
    noisy = (img + 0.2 * torch.randn(img.shape, generator=torch.Generator().manual_seed(1))).clamp(0, 1)
    assert float(ssim(img, noisy).max()) < 0.9
    m, h = mean_ci95([1.0, 2.0, 3.0])
    assert m == pytest.approx(2.0) and h == pytest.approx(4.303 * 1.0 / np.sqrt(3), rel=1e-4)
    assert mean_ci95([5.0]) == (5.0, 0.0)


def test_sweep_collects_its_data_with_the_data_seed_not_the_first_runs_seed(tmp_path, monkeypatch):
    collected = []

    class Collected(Exception):
        pass

    def fake_collect(dataset_dir, env_id, episodes, seed, quiet=False):
        collected.append((str(dataset_dir), env_id, episodes, seed))
        raise Collected

    monkeypatch.setattr("meco_policy.pipeline.ablation.ensure_dataset", fake_collect)
    cfg = AblateConfig(variants="meco", seeds="2,1", dataset=str(tmp_path / "ds"), out=str(tmp_path / "abl"))
    with pytest.raises(Collected):
        ablate(cfg)
    with pytest.raises(Collected):
        ablate(dataclasses.replace(cfg, data_seed=7))
    assert collected == [(str(tmp_path / "ds"), "MecoStackCubes-v0", 1000, 0),
                         (str(tmp_path / "ds"), "MecoStackCubes-v0", 1000, 7)]


@pytest.mark.timeout(240)
def test_smoke_sweep_and_depth_probe_and_report(tmp_path, monkeypatch):
    from meco_policy.depth_probe import main as probe_main
    from meco_policy.report import main as report_main

    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=4, length=40)
    cfg = AblateConfig(variants="fastwam,meco", seeds="0", dataset=str(dataset), steps=3, batch_size=4,
                       action_windows=2, model_overrides=json.dumps(SMALL_MODEL), tokenizer_steps=4, eval_episodes=1,
                       eval_workers=1, eval_max_steps=4, windows=6, out=str(tmp_path / "abl"),
                       archive=str(tmp_path / "archive"), jobs=1)
    out = ablate(cfg)
    assert [r["variant"] for r in out["runs"]] == ["fastwam", "meco"]
    saved = json.loads((tmp_path / "abl" / "meco" / "s0" / "train_config.json").read_text())
    assert saved["action_windows"] == 2  # the sweep's training budget reaches every run
    for r in out["runs"]:
        assert np.isfinite(r["video_psnr"]) and 0 < r["video_psnr"] < 60 and -1 <= r["video_ssim"] <= 1
        assert r["action_mse_x10"] > 0 and r["windows"] == 6 and r["sr_clean"] == 0.0
    assert "| fastwam | 1 |" in out["table_markdown"] and (tmp_path / "abl" / "ablation.md").is_file()
    fastwam_row = next(line for line in out["table_markdown"].splitlines() if line.startswith("| fastwam |"))
    assert "±" not in fastwam_row and "one seed: no interval" in out["table_markdown"]

    # a second call (a sweep restarted into the same folder) reads each run's saved values: nothing retrains
    def no_training(*_args, **_kwargs):
        raise AssertionError("a measured run was trained again")
    monkeypatch.setattr("meco_policy.pipeline.ablation.train", no_training)
    assert ablate(dataclasses.replace(cfg, eval_workers=2))["runs"] == out["runs"]  # workers change no value
    assert sorted(p.name for p in (tmp_path / "archive").iterdir()) == ["fastwam-s0.json", "meco-s0.json"]
    # the archive alone carries the sweep on when the run folders are gone (another machine)
    assert ablate(dataclasses.replace(cfg, out=str(tmp_path / "elsewhere")))["runs"] == out["runs"]
    with pytest.raises(ConfigError, match="eval_episodes"):  # values measured otherwise are not mixed in
        ablate(dataclasses.replace(cfg, eval_episodes=2))
    run_copy = tmp_path / "abl" / "meco" / "s0" / "ablation_metrics.json"
    archive_copy = tmp_path / "archive" / "meco-s0.json"
    for saved, sweep in ((run_copy, dataclasses.replace(cfg, archive="")), (archive_copy, cfg)):
        intact = saved.read_text()
        saved.write_text(intact[:20])
        with pytest.raises(ConfigError, match="unreadable"):
            ablate(sweep)
        saved.write_text(intact)
    monkeypatch.undo()

    runs = [str(tmp_path / "abl" / "fastwam" / "s0"), str(tmp_path / "abl" / "meco" / "s0")]
    probe = probe_main(["--runs", *runs, "--steps", "20", "--every", "8", "--out", str(tmp_path / "probe.json")])
    assert [r["variant"] for r in probe["runs"]] == ["fastwam", "meco"]
    assert all(r["rmse_m"] > 0 and r["test_frames"] > 0 for r in probe["runs"])

    readme = tmp_path / "README.md"
    readme.write_text("# Title\n\n<!-- meco-results:start -->\nold\n<!-- meco-results:end -->\n\nTail\n")
    report_main(["--runs", *runs, "--readme", str(readme), "--ablation", str(tmp_path / "abl" / "ablation.json"),
                 "--depth-probe", str(tmp_path / "probe.json")])
    text = readme.read_text()
    assert "old" not in text and text.endswith("Tail\n") and "| MecoStackCubes-v0 | meco" in text
    assert "Depth probe" in text and "### Ablation" in text
    # the archive folder gives the same table as the sweep's own file
    from meco_policy.pipeline.report_tables import ablation_markdown, read_sweep
    assert ablation_markdown(*read_sweep(tmp_path / "archive")) == ablation_markdown(
        *read_sweep(tmp_path / "abl" / "ablation.json"))


def test_one_job_trains_each_seeds_localiser_before_its_first_run(tmp_path, monkeypatch):
    calls = []

    class Done(Exception):
        pass

    def fake_localiser(cfg, variant, seed, quiet):
        calls.append(("localiser", seed))

    def fake_run(cfg, variant, seed, quiet=True):
        calls.append((variant, seed))
        if len(calls) == 6:
            raise Done

    monkeypatch.setattr("meco_policy.pipeline.ablation.ensure_dataset", lambda *a, **k: None)
    monkeypatch.setattr("meco_policy.pipeline.ablation._start_localiser", fake_localiser)
    monkeypatch.setattr("meco_policy.pipeline.ablation.run_one", fake_run)
    with pytest.raises(Done):
        ablate(AblateConfig(variants="fastwam,meco", seeds="0,1", out=str(tmp_path / "abl"), jobs=1))
    # otherwise the first run of a seed trains its WAM beside the localiser, on half the cores the others get
    assert calls == [("localiser", 0), ("fastwam", 0), ("meco", 0), ("localiser", 1), ("fastwam", 1), ("meco", 1)]


@pytest.mark.timeout(300)
def test_two_jobs_train_side_by_side_on_one_thread_each_and_a_failed_run_is_retried(tmp_path):
    from meco_policy.errors import SweepRunFailed

    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=4, length=40)
    cfg = AblateConfig(variants="fastwam,meco", seeds="0", dataset=str(dataset), steps=3, batch_size=4,
                       action_windows=2, model_overrides=json.dumps(SMALL_MODEL), tokenizer_steps=4, eval_episodes=1,
                       eval_workers=2, eval_max_steps=4, windows=6, out=str(tmp_path / "abl"), jobs=2,
                       random_env="NoSuchEnv-v0")
    with pytest.raises(SweepRunFailed, match="fastwam seed 0.*meco seed 0|meco seed 0.*fastwam seed 0"):
        ablate(cfg)  # both train, then fail to make the randomized env, each in its own process
    logs = tmp_path / "abl" / "logs"
    assert "NoSuchEnv-v0" in (logs / "meco-s0.log").read_text()
    out = ablate(dataclasses.replace(cfg, random_env=""))  # the retry resumes both from their checkpoints
    assert sorted(r["variant"] for r in out["runs"]) == ["fastwam", "meco"]
    for variant in ("fastwam", "meco"):
        run = tmp_path / "abl" / variant / "s0"
        assert json.loads((run / "train_config.json").read_text())["num_threads"] == 1
        saved = json.loads((run / "ablation_metrics.json").read_text())
        assert saved["measured_under"]["threads_per_run"] == 1 and saved["metrics"]["steps"] == 3
    with pytest.raises(ConfigError, match="threads_per_run"):  # all cores per run would be another budget
        ablate(dataclasses.replace(cfg, random_env="", jobs=1))


def test_a_run_stopped_by_a_signal_is_not_measured(tmp_path, monkeypatch):
    from meco_policy.errors import SweepRunFailed
    from meco_policy.pipeline.training import TrainResult

    def stopped(cfg, quiet=True):
        return TrainResult(tmp_path / "run", tmp_path / "run" / "ckpt", 120, 0.5, True, 60.0, interrupted=True)

    def no_measuring(*_args, **_kwargs):
        raise AssertionError("a stopped run was measured")

    monkeypatch.setattr("meco_policy.pipeline.ablation.ensure_dataset", lambda *a, **k: None)
    monkeypatch.setattr("meco_policy.pipeline.ablation._start_localiser", lambda *a, **k: None)
    monkeypatch.setattr("meco_policy.pipeline.ablation.train", stopped)
    monkeypatch.setattr("meco_policy.pipeline.ablation.offline_metrics", no_measuring)
    cfg = AblateConfig(variants="meco", seeds="0", out=str(tmp_path / "abl"), archive=str(tmp_path / "archive"),
                       jobs=1)
    with pytest.raises(SweepRunFailed, match="stopped at step 120"):
        ablate(cfg)
    assert not (tmp_path / "archive").exists()
