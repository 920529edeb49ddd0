"""Evaluation: metric aggregation, the paper-format table, vector-env rollouts, results.json."""
import json

import numpy as np
import pytest
import torch

from meco_policy.pipeline.configuration_policy import EvalConfig, PolicyConfig
from meco_policy.pipeline.episode_metrics import EpisodeResult, aggregate, format_table
from meco_policy.pipeline.evaluation import evaluate, write_video


def _eps():
    return [EpisodeResult(1, True, 1.0, 2, 25.5, 260), EpisodeResult(2, False, 0.5, 1, None, 300),
            EpisodeResult(3, True, 1.0, 0, 20.5, 210)]


def test_aggregate_means_and_ct_over_successes_only():
    res = aggregate(_eps())
    assert res["success_rate"]["mean"] == pytest.approx(200 / 3)
    assert res["progress_rate"]["mean"] == pytest.approx(250 / 3)
    assert res["corrections"]["mean"] == pytest.approx(1.0)
    assert res["completion_time"]["mean"] == pytest.approx(23.0)
    assert res["completion_time"]["per_episode"] == [25.5, None, 20.5]
    none_solved = aggregate([EpisodeResult(1, False, 0.0, 0, None, 300)])
    assert none_solved["completion_time"]["mean"] is None
    with pytest.raises(ValueError):
        aggregate([])


def test_table_has_paper_layout_and_dashes_for_failed_tests():
    table = format_table({"MECo-WAM": aggregate(_eps())}, task="Stack", max_tests=3)
    header, row = table.splitlines()[2], table.splitlines()[4]
    assert header.count("Avg") == 4 and "SR (%) ↑ T1" in header and "CT (s) ↓ T3" in header
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == "MECo-WAM" and cells[1:5] == ["100", "0", "100", "66.7"]
    assert cells[9:13] == ["2", "--", "0", "1.00"] and cells[13:17] == ["25.50", "--", "20.50", "23.00"]


class _HoldPolicy:
    """Holds the first observed joint targets: a policy with the batched API and no model."""

    config = PolicyConfig()

    def __init__(self):
        self.resets, self.hold = 0, None

    def reset(self):
        self.resets += 1
        self.hold = None

    def select_action(self, obs):
        if self.hold is None:
            self.hold = np.asarray(obs["agent_pos"], dtype=np.float32).copy()
        return self.hold


def test_vector_rollouts_and_results_json(tmp_path):
    cfg = EvalConfig(ckpt=str(tmp_path), env="MecoStackCubes-v0", episodes=3, workers=2, max_steps=12,
                     videos=1, out=str(tmp_path / "eval"), label="hold")
    policy = _HoldPolicy()
    res = evaluate(cfg, policy=policy, quiet=True)
    saved = json.loads((tmp_path / "eval" / "results.json").read_text())
    for key in ("success_rate", "progress_rate", "corrections", "completion_time"):
        assert len(saved[key]["per_episode"]) == 3 and "mean" in saved[key]
    assert saved["success_rate"]["mean"] == 0.0  # holding still never stacks
    assert [e["seed"] for e in saved["episodes"]] == [100000, 100001, 100002]
    assert all(e["steps"] == 12 for e in saved["episodes"])
    assert policy.resets == 2  # two rounds of two envs
    assert res["label"] == "hold" and len(list((tmp_path / "eval").glob("*.mp4"))) == 1


class _CameraPosePolicy(_HoldPolicy):
    reads_camera_pose = True

    def select_action(self, obs):
        self.poses = np.asarray(obs["camera"]["front"]["extrinsics"])
        return super().select_action(obs)


def test_a_policy_that_reads_camera_poses_gets_them_from_the_vector_env(tmp_path):
    cfg = EvalConfig(ckpt=str(tmp_path), env="MecoStackCubesRandomized-v0", episodes=2, workers=2, max_steps=3,
                     videos=0, out=str(tmp_path / "eval"))
    policy = _CameraPosePolicy()
    evaluate(cfg, policy=policy, quiet=True)
    assert policy.poses.shape == (2, 4, 4) and not np.allclose(policy.poses[0], policy.poses[1])  # jittered


class _NoisyPolicy(_HoldPolicy):
    """Records the first number it draws from torch's global generator, as the action flow's noise does."""

    def select_action(self, obs):
        if not hasattr(self, "draw"):
            self.draw = float(torch.rand(()))
        return super().select_action(obs)


def test_the_policy_noise_is_seeded_by_the_evaluation_seed(tmp_path):
    draws = []
    for seed in (100000, 100000, 100050):
        torch.rand(7)  # whatever ran before must not matter
        policy = _NoisyPolicy()
        before = torch.get_rng_state()
        evaluate(EvalConfig(ckpt=str(tmp_path), episodes=1, max_steps=2, videos=0, seed=seed,
                            out=str(tmp_path / "eval")), policy=policy, quiet=True)
        assert torch.equal(torch.get_rng_state(), before)  # the caller's stream is left where it was
        draws.append(policy.draw)
    assert draws[0] == draws[1] and draws[0] != draws[2]


def test_write_video_rejects_empty(tmp_path):
    with pytest.raises(ValueError):
        write_video(tmp_path / "x.mp4", [])
    write_video(tmp_path / "x.mp4", [np.zeros((8, 8, 3), np.uint8)] * 3)
    assert (tmp_path / "x.mp4").stat().st_size > 0


def test_evaluate_cli_on_a_trained_checkpoint_writes_the_four_metrics(tmp_path):
    from _policy_fixtures import small_train_config, write_synthetic_dataset

    from meco_policy.evaluate import main
    from meco_policy.pipeline.training import train

    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=3, length=40)
    run = train(small_train_config(dataset, tmp_path / "run", steps=4), quiet=True).run_dir
    main(["--ckpt", str(run), "--env", "MecoStackCubes-v0", "--episodes", "2", "--max-steps", "10",
          "--videos", "1", "--seed", "7", "--num-inference-steps", "3"])
    saved = json.loads((run / "eval" / "MecoStackCubes-v0" / "results.json").read_text())
    assert saved["policy_config"]["num_inference_steps"] == 3  # the override reached the policy
    assert {"success_rate", "progress_rate", "corrections", "completion_time"} <= set(saved)
    assert [e["seed"] for e in saved["episodes"]] == [7, 8]
    assert all(0.0 <= p <= 100.0 for p in saved["progress_rate"]["per_episode"])
    assert len(list((run / "eval" / "MecoStackCubes-v0").glob("*.mp4"))) == 1


def test_eval_config_refuses_zero_euler_steps():
    from meco_policy.errors import ConfigError

    with pytest.raises(ConfigError, match="num_inference_steps"):
        EvalConfig(num_inference_steps=0)
