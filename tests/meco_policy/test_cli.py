"""The commands turn bad input into one `prog: error: ...` line and exit code 2, and write nothing."""
import os
import subprocess
import sys

import pytest

from meco_envs.collect import CollectConfig
from meco_envs.errors import CollectError


def _run(args, cwd):
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


def test_train_with_an_unknown_env_fails_cleanly_before_collecting(tmp_path):
    proc = _run(["meco_policy.train", "--env", "Nope-v0", "--out", str(tmp_path / "run")], cwd=tmp_path)
    assert proc.returncode == 2
    assert "python -m meco_policy.train: error: env_id: unknown task id 'Nope-v0'" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "data").exists() and not (tmp_path / "run").exists()


def test_evaluate_with_a_corrupt_checkpoint_fails_cleanly(tmp_path):
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "model.safetensors").write_bytes(b"not a safetensors file")
    proc = _run(["meco_policy.evaluate", "--ckpt", str(ckpt), "--env", "MecoStackCubes-v0", "--episodes", "1"],
                cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("python -m meco_policy.evaluate: error:") and str(ckpt) in proc.stderr


def test_collect_config_rejects_an_unknown_env():
    with pytest.raises(CollectError, match="unknown task id 'Stack-v0'"):
        CollectConfig(env_id="Stack-v0")


@pytest.mark.parametrize("argv, message", [
    (["--steps", "0"], "steps: expected >= 1, got 0"),
    (["--batch-size", "0"], "batch_size: expected >= 1, got 0"),
    (["--lr", "-1"], "lr: expected finite and > 0, got -1.0"),
    (["--lr", "inf"], "lr: expected finite and > 0, got inf"),
    (["--lr", "nan"], "lr: expected finite and > 0, got nan"),
    (["--grad-clip", "nan"], "grad_clip: expected finite and > 0, got nan"),
    (["--weight-decay", "-5"], "weight_decay: expected finite and >= 0, got -5.0"),
    (["--warmup-steps", "-3"], "warmup_steps: expected >= 0, got -3"),
    (["--time-budget-min", "nan"], "time_budget_min: expected finite and > 0, or None, got nan"),
    (["--deadline-min", "0"], "deadline_min: expected finite and > 0, or None, got 0.0"),
    (["--device", "tpu"], "device: expected auto, cpu or cuda, got 'tpu'"),
    (["--model-overrides", "{bad"], "model_overrides: expected a JSON object, got '{bad'"),
    (["--model-overrides", "[1]"], "model_overrides: expected a JSON object, got '[1]'"),
    (["--num-threads", "-1"], "num_threads: expected >= 0, got -1"),
])
def test_train_bad_values_are_one_error_line_with_exit_2(argv, message, tmp_path, capsys):
    from meco_policy.train import main

    with pytest.raises(SystemExit) as info:
        main([*argv, "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert info.value.code == 2 and err.startswith(f"python -m meco_policy.train: error: {message}"), err
    assert err.count("\n") == 1 and "Traceback" not in err  # one line, no usage block
    assert not (tmp_path / "run").exists()


def test_train_refuses_more_episodes_than_the_dataset_and_an_unwritable_out(tmp_path, capsys):
    from _policy_fixtures import write_synthetic_dataset
    from meco_policy.train import main

    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=2, length=6)
    (tmp_path / "a_file").write_text("x")
    for argv, message in [(["--episodes", "5", "--out", str(tmp_path / "run")],
                           f"--episodes 5: {dataset} holds only 2 episodes"),
                          (["--out", str(tmp_path / "a_file" / "run")],
                           f"--out {tmp_path / 'a_file' / 'run'}: cannot create it, {tmp_path / 'a_file'} is not a folder")]:
        with pytest.raises(SystemExit) as info:
            main(["--dataset", str(dataset), *argv])
        err = capsys.readouterr().err
        assert info.value.code == 2 and err.startswith(f"python -m meco_policy.train: error: {message}"), err
        assert err.count("\n") == 1
    assert not (tmp_path / "run").exists()


def test_evaluate_bad_values_are_one_error_line(capsys):
    from meco_policy.evaluate import main

    with pytest.raises(SystemExit) as info:
        main(["--ckpt", "x", "--episodes", "0"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and err == "python -m meco_policy.evaluate: error: episodes and workers must be " \
                                           ">= 1, got 0, 1\n"


@pytest.mark.parametrize("module, flag, words", [
    ("meco_policy.train", "--time-budget-min", "wall-clock minutes"),
    ("meco_policy.train", "--lr", "(default: 0.001)"),
    ("meco_policy.train", "--grad-clip", "max global gradient norm (the paper's 1.0). (default: 1.0)"),
    ("meco_policy.evaluate", "--episodes", "number of evaluation episodes; episode i uses seed `seed + i`. "
                                           "(default: 20)"),
    ("meco_envs.collect", "--image-size", "square image side (px) (default: 96)"),
])
def test_help_describes_every_flag_with_its_default(module, flag, words, capsys):
    import importlib
    import re

    mod = importlib.import_module(module)
    with pytest.raises(SystemExit) as info:
        mod.main(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert info.value.code == 0 and flag in out and words in out, out[:2000]
    flags = {tok.strip("[]|") for tok in out.split()}
    flags = {f for f in flags if re.fullmatch(r"--[a-z][a-z-]*", f)} - {"--help"}
    assert out.count("(default:") == len(flags), sorted(flags)  # one default per flag


def test_an_optional_bool_flag_parses_true_false_none_and_rejects_the_rest(capsys):
    import argparse

    from meco_policy.cli import add_dataclass_args, parse_config
    from meco_policy.pipeline.configuration_policy import EvalConfig

    parser = argparse.ArgumentParser(prog="p")
    add_dataclass_args(parser, EvalConfig)
    assert parse_config(parser, EvalConfig, ["--cube-memory", "false"]).cube_memory is False
    assert parse_config(parser, EvalConfig, ["--cube-memory", "True"]).cube_memory is True
    assert parse_config(parser, EvalConfig, ["--cube-memory", "none"]).cube_memory is None
    assert parse_config(parser, EvalConfig, []).cube_memory is None
    with pytest.raises(SystemExit) as info:
        parse_config(parser, EvalConfig, ["--cube-memory", "maybe"])
    assert info.value.code == 2 and "expected true, false or none" in capsys.readouterr().err


def test_ctrl_c_is_one_line_and_exit_130_not_a_traceback(capsys):
    from meco_policy.cli import run_cli

    def interrupted(argv):
        raise KeyboardInterrupt

    with pytest.raises(SystemExit) as info:
        run_cli("python -m meco_policy.ablate", interrupted, [])
    assert info.value.code == 130
    assert capsys.readouterr().err == "python -m meco_policy.ablate: interrupted\n"
