"""Demonstration collection end to end on a tiny dataset, and the mp4 recorder."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from meco_envs.collect import CollectConfig, collect, parse_args
from meco_envs.dataset import EpisodeDataset, list_episodes
from meco_envs.errors import CollectError
from meco_envs.record import record_expert


def test_collect_writes_episodes_summary_and_reads_back(tmp_path: Path) -> None:
    out = tmp_path / "stack"
    summary = collect(env_id="MecoStackCubes-v0", episodes=2, out=str(out), seed=0, image_size=32)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["episode_000000.h5", "episode_000001.h5", "summary.json"]
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["episodes"] == 2 and on_disk["success_rate"] == 1.0
    assert on_disk["seeds"] == [0, 1] and on_disk["timing"]["wall_s"] > 0
    with h5py.File(out / "episode_000001.h5") as f:
        assert f.attrs["episode_index"] == 1 and f.attrs["seed"] == 1 and f.attrs["success"]
        assert f.attrs["task"] == "Stack the red cube on the green cube, then the blue cube on the red cube."
        assert f["obs/pixels/front"].shape[1:] == (32, 32, 3)
        assert f["info/is_success"][-1] and not f["info/is_success"][0]
        depth = f["obs/depth/front"][()]
        assert np.all(depth > 0.1) and np.all(depth < 5.0)
    ds = EpisodeDataset(out, window=33)
    item = ds[0]
    assert item["pixels"].shape == (33, 32, 32, 3) and item["action"].shape == (33, 7)
    # Action t is the target the arm moves towards from observation t: time alignment check.
    act, pos = item["action"][:-1, :6], item["agent_pos"][:, :6]
    assert np.abs(act - pos[1:]).mean() < 0.5 * np.abs(act - pos[:-1]).mean()


def test_collect_refuses_to_overwrite(tmp_path: Path) -> None:
    (tmp_path / "keep.txt").write_text("x")
    with pytest.raises(CollectError, match="not empty"):
        collect(env_id="MecoStackCubes-v0", episodes=1, out=str(tmp_path))
    with pytest.raises(CollectError, match="episodes"):
        CollectConfig(episodes=0)


def test_cli_parses_into_config() -> None:
    cfg = parse_args(["--env", "MecoSortCubes-v0", "--episodes", "7", "--out", "d", "--seed", "3",
                      "--workers", "2", "--noise", "0.5", "--image-size", "64"])
    assert cfg == CollectConfig(env_id="MecoSortCubes-v0", episodes=7, out="d", seed=3, workers=2,
                                noise=0.5, image_size=64)


def test_record_writes_readable_mp4(tmp_path: Path) -> None:
    path = tmp_path / "expert.mp4"
    info = record_expert("MecoStackCubes-v0", path, seed=0, size=(96, 128))
    assert info["is_success"]
    cap = cv2.VideoCapture(str(path))
    frames = 0
    ok, frame = cap.read()
    while ok:
        assert frame.shape == (96, 128, 3)
        frames += 1
        ok, frame = cap.read()
    assert frames == info["frames"] > 50


def test_killed_collection_leaves_only_complete_episodes(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "meco_envs.collect", "--env", "MecoStackCubes-v0",
                             "--episodes", "50", "--out", str(out), "--image-size", "32"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(list(out.glob("episode_*.h5"))) < 1:
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    episodes = sorted(out.glob("episode_*.h5"))
    assert len(episodes) >= 1 and not (out / "summary.json").exists()
    for path in episodes:
        with h5py.File(path) as f:  # every visible episode is complete and readable
            assert f["action"].shape[0] == f["obs/pixels/front"].shape[0] > 0
    assert len(EpisodeDataset(out, window=4)) > 0


def test_environment_state_and_dart_labels_round_trip(tmp_path: Path) -> None:
    import gymnasium as gym

    from meco_envs.dataset import load_low_dim
    from meco_envs.errors import DatasetError

    out = tmp_path / "stack"
    collect(env_id="MecoStackCubesRandomized-v0", episodes=1, out=str(out), seed=5, image_size=16, noise=1.0)
    env = gym.make("MecoStackCubesRandomized-v0", obs_type="state")
    obs, info = env.reset(seed=5)
    ds = EpisodeDataset(out, window=4, load_depth=False, load_environment_state=True)
    np.testing.assert_array_equal(ds[0]["environment_state"][0], obs["environment_state"])
    ds.close()
    low = load_low_dim(out)[0]
    assert low.environment_state.shape == (len(low.action), 24) and low.task == info["task"]
    np.testing.assert_allclose(low.environment_state[0, 7::8], 0.044)  # edge lengths
    with h5py.File(list_episodes(out)[0]) as f:
        assert f.attrs["noise"] == 1.0 and list(f.attrs["stack_order"]) == list(env.unwrapped.stack_order)
        executed, label = f["action_executed"][()], f["action"][()]
        assert np.abs(executed - label).max() > 0.005  # recovery data: the label is not what was executed
    with h5py.File(list_episodes(out)[0], "r+") as f:
        del f["obs/environment_state"]  # an episode recorded before the state was stored
    with pytest.raises(DatasetError, match="no obs/environment_state"):
        EpisodeDataset(out, window=4, load_depth=False, load_environment_state=True)
    with pytest.raises(DatasetError, match="re-collect"):
        load_low_dim(out)
