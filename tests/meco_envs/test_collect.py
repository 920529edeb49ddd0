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
from meco_envs.expert import EXPERT_VERSION
from meco_envs.record import record_expert


def test_collect_writes_episodes_summary_and_reads_back(tmp_path: Path) -> None:
    out = tmp_path / "stack"
    summary = collect(env_id="MecoStackCubes-v0", episodes=2, out=str(out), seed=0, image_size=32)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["episode_000000.h5", "episode_000001.h5", "summary.json"]
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == summary and on_disk["episodes"] == 2 and on_disk["success_rate"] == 1.0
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
                      "--workers", "2", "--noise", "0.5", "--place-noise", "0.004", "--image-size", "64"])
    assert cfg == CollectConfig(env_id="MecoSortCubes-v0", episodes=7, out="d", seed=3, workers=2,
                                noise=0.5, place_noise_m=0.004, image_size=64)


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


SMALL = dict(env_id="MecoStackCubes-v0", image_size=16)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() if p.is_file() else None for p in sorted(folder.iterdir())}


def test_overwrite_refuses_a_folder_with_foreign_files_and_deletes_nothing(tmp_path: Path) -> None:
    (tmp_path / "episode_000000.h5").write_bytes(b"old episode")
    (tmp_path / "summary.json").write_text("{}")
    (tmp_path / "thesis.txt").write_text("four years of work")
    (tmp_path / "notes").mkdir()
    before = _snapshot(tmp_path)
    with pytest.raises(CollectError, match=r"did not write.*'notes', 'thesis.txt'"):
        collect(episodes=1, out=str(tmp_path), overwrite=True, **SMALL)
    assert _snapshot(tmp_path) == before


def test_bad_arguments_are_refused_before_the_disk_is_touched(tmp_path: Path) -> None:
    (tmp_path / "episode_000000.h5").write_bytes(b"old episode")
    before = _snapshot(tmp_path)
    for bad, match in [(dict(cameras=("Front",)), r"cameras: .*\['front', 'wrist'\].*\['Front'\]"),
                       (dict(image_size=4000), r"image_size must be <= 480"),
                       (dict(noise=float("nan")), "noise must be a finite number"),
                       (dict(noise=-1.0), "noise must be a finite number"),
                       (dict(place_noise_m=float("inf")), "place_noise_m must be a finite number"),
                       (dict(workers=0), "workers must be an integer >= 1"),
                       (dict(seed=-1), "seed must be an integer >= 0"),
                       (dict(env_id="MecoStack-v9"), "unknown task id 'MecoStack-v9'"),
                       (dict(cameras=()), "cameras must be a non-empty tuple"),
                       (dict(resume=True), "overwrite and resume exclude each other")]:
        kw = {**SMALL, "episodes": 1, "out": str(tmp_path), "overwrite": True, **bad}
        with pytest.raises(CollectError, match=match):
            collect(**kw)
        assert _snapshot(tmp_path) == before, bad


def test_overwrite_replaces_only_what_the_collector_wrote(tmp_path: Path) -> None:
    for name in ("episode_000000.h5", "episode_000007.h5", "summary.json", ".seed_00000003.h5.part",
                 ".episode_000001.h5.4242.part"):
        (tmp_path / name).write_bytes(b"stale")
    collect(episodes=1, out=str(tmp_path), overwrite=True, seed=4, **SMALL)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode_000000.h5", "summary.json"]
    with h5py.File(tmp_path / "episode_000000.h5") as f:
        assert f.attrs["seed"] == 4


def test_resume_tops_up_keeping_episodes_and_seeds(tmp_path: Path) -> None:
    collect(episodes=1, out=str(tmp_path), seed=10, **SMALL)
    first = (tmp_path / "episode_000000.h5").read_bytes()
    (tmp_path / "summary.json").unlink()  # as a killed run leaves it
    (tmp_path / ".episode_000001.h5.999.part").write_bytes(b"half")
    with pytest.raises(CollectError, match="--resume"):
        collect(episodes=2, out=str(tmp_path), seed=10, **SMALL)
    summary = collect(episodes=2, out=str(tmp_path), seed=10, resume=True, **SMALL)
    assert (tmp_path / "episode_000000.h5").read_bytes() == first
    assert summary["seeds"] == [10, 11] and summary["resumed_episodes"] == 1 and summary["episodes"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode_000000.h5", "episode_000001.h5",
                                                          "summary.json"]
    with h5py.File(tmp_path / "episode_000001.h5") as f:
        assert f.attrs["seed"] == 11 and f.attrs["episode_index"] == 1
    again = collect(episodes=2, out=str(tmp_path), seed=10, resume=True, **SMALL)  # complete: nothing to do
    assert again["seeds"] == [10, 11] and again["timing"]["per_attempt_s"] is None
    with pytest.raises(CollectError, match=r"recorded with .*noise=0.0.*asks for .*noise=0.5"):
        collect(episodes=3, out=str(tmp_path), seed=10, resume=True, noise=0.5, **SMALL)
    with pytest.raises(CollectError, match=r"recorded with .*place_noise_m=0.0.*asks for .*place_noise_m=0.004"):
        collect(episodes=3, out=str(tmp_path), seed=10, resume=True, place_noise_m=0.004, **SMALL)
    with h5py.File(tmp_path / "episode_000001.h5", "r+") as f:
        assert f.attrs["expert_version"] == EXPERT_VERSION
        del f.attrs["expert_version"]  # as an episode from before versions were recorded
    mismatch = rf"recorded with .*expert version 1.*asks for .*expert version {EXPERT_VERSION}"
    with pytest.raises(CollectError, match=mismatch):
        collect(episodes=3, out=str(tmp_path), seed=10, resume=True, **SMALL)


def test_full_disk_is_one_collect_error_and_leaves_no_part_file(tmp_path: Path, monkeypatch) -> None:
    import errno

    from meco_envs import dataset

    real_write, calls = dataset.os.write, []

    def fills_up(fd, data):
        calls.append(len(data))
        if len(calls) > 1:  # the first episode fits, the second does not
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    monkeypatch.setattr(dataset.os, "write", fills_up)
    with pytest.raises(CollectError, match=r"episode_000001.h5: disk full; the 1 complete episode\(s\)"):
        collect(episodes=2, out=str(tmp_path), **SMALL)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode_000000.h5"]
    with h5py.File(tmp_path / "episode_000000.h5") as f:
        assert f["action"].shape[0] > 0


def _can_mount_tmpfs() -> bool:
    import shutil
    import subprocess

    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt"],
                           capture_output=True)
    return probe.returncode == 0


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="needs `unshare -m` and mount rights for a small tmpfs")
def test_full_tmpfs_ends_in_one_line_error_without_segfault(tmp_path: Path) -> None:
    import subprocess
    import sys

    mnt = tmp_path / "mnt"
    mnt.mkdir()
    script = (f"mount -t tmpfs -o size=3m tmpfs {mnt} && "
              f"{sys.executable} -m meco_envs.collect --episodes 5 --out {mnt}/d --image-size 96 "
              f"2>{tmp_path}/err; echo rc=$?; ls -a {mnt}/d")
    proc = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=120)
    rc_line, *listing = proc.stdout.split()
    err_lines = [ln for ln in (tmp_path / "err").read_text().splitlines() if "error" in ln]
    assert rc_line == "rc=2", proc.stdout  # not 139 (the segfault of h5py's close after ENOSPC)
    assert len(err_lines) == 1 and "disk full" in err_lines[0], err_lines
    files = [n for n in listing if n not in (".", "..")]
    assert files and all(n.startswith("episode_") for n in files), files  # no .part, no summary


def test_sigterm_with_workers_leaves_no_part_files_and_resume_completes(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "termed"
    cmd = [sys.executable, "-m", "meco_envs.collect", "--episodes", "30", "--out", str(out),
           "--image-size", "16", "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list(out.glob("episode_*.h5"))) < 1:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "terminated by SIGTERM" in err
    names = sorted(p.name for p in out.iterdir())
    assert names and all(n.startswith("episode_") for n in names), names  # no .part, no summary
    kept = {n: (out / n).read_bytes() for n in names}
    summary = collect(episodes=len(names) + 1, out=str(out), resume=True, image_size=16)
    assert all((out / n).read_bytes() == b for n, b in kept.items())
    assert summary["episodes"] == len(names) + 1 and len(set(summary["seeds"])) == len(names) + 1


def test_cli_errors_are_one_line_with_exit_2(tmp_path: Path, capsys) -> None:
    from meco_envs.collect import main

    for argv, match in [(["--env", "Nope-v0"], "unknown task id 'Nope-v0'"),
                        (["--episodes", "0"], "episodes must be an integer >= 1"),
                        (["--cameras", "Front", "--out", str(tmp_path / "d")], "cameras:"),
                        (["--overwrite", "--resume"], "not allowed with argument")]:
        with pytest.raises(SystemExit) as info:
            main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert info.value.code == 2 and "error: " in err[-1] and match in err[-1], (argv, err)
        assert not any("Traceback" in ln for ln in err)
    assert not (tmp_path / "d").exists()


def test_help_gives_description_and_default_per_flag(capsys) -> None:
    from meco_envs.collect import build_parser

    text = build_parser().format_help()
    for flag, words in [("--image-size", "(px) (default: 96)"), ("--workers", "(default: 1)"),
                        ("--resume", "top the dataset up")]:
        assert flag in text and words in " ".join(text.split()), flag


@pytest.mark.parametrize("seed", [0, 1])
def test_kill_9_at_a_random_moment_then_resume_keeps_every_complete_episode(tmp_path: Path, seed: int) -> None:
    import random
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "meco_envs.collect", "--episodes", "30", "--out", str(out),
                             "--image-size", "16", "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(out.glob("episode_*.h5")):
        time.sleep(0.01)
    time.sleep(random.Random(seed).uniform(0.0, 1.0))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = {p.name: p.read_bytes() for p in out.glob("episode_*.h5")}
    summary = collect(episodes=len(kept) + 1, out=str(out), resume=True, image_size=16)
    assert all((out / name).read_bytes() == data for name, data in kept.items())  # nothing complete changed
    assert sorted(p.name for p in out.iterdir()) == sorted([*kept, f"episode_{len(kept):06d}.h5", "summary.json"])
    assert summary["seeds"] == sorted(summary["seeds"]) and len(set(summary["seeds"])) == len(kept) + 1
