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
