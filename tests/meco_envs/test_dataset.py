"""Episode writer and window reader on synthetic episodes."""
from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from meco_envs.dataset import (
    EpisodeBuffer,
    EpisodeDataset,
    episode_filename,
    episode_info,
    list_episodes,
    read_episode,
)
from meco_envs.errors import DatasetError

H, W = 8, 10


def _obs(t: int, cams: tuple[str, ...]) -> dict:
    extr = np.eye(4)
    extr[0, 3] = t  # a per-step marker to check the time alignment
    return {
        "agent_pos": np.full(7, t, dtype=np.float32),
        "pixels": {c: np.full((H, W, 3), (t + 10 * k) % 256, dtype=np.uint8) for k, c in enumerate(cams)},
        "depth": {c: np.full((H, W), 0.5 + t, dtype=np.float32) for c in cams},
        "camera": {c: {"intrinsics": np.diag([50.0, 50.0, 1.0]), "extrinsics": extr} for c in cams},
    }


def _write(root: Path, index: int, length: int, cams=("front",)) -> Path:
    buf = EpisodeBuffer(cameras=cams)
    for t in range(length):
        info = {"progress": t / length, "is_success": t == length - 1, "corrections": 0}
        buf.add(_obs(t, cams), np.full(7, 100 + t, dtype=np.float32), info)
    attrs = {"task": "Stack it.", "episode_index": index, "env_id": "X-v0", "seed": index,
             "success": True, "control_hz": 10.0}
    return buf.write(root / episode_filename(index), attrs)


def test_roundtrip_layout(tmp_path: Path) -> None:
    path = _write(tmp_path, 0, 20)
    with h5py.File(path) as f:
        assert f["obs/pixels/front"].shape == (20, H, W, 3)
        assert f["obs/pixels/front"].compression == "lzf"
        assert f["obs/depth/front"].dtype == np.float32
        assert f["camera/front/extrinsics"].shape == (20, 4, 4)
        assert f["info/is_success"][-1] and not f["info/is_success"][0]
        assert f.attrs["task"] == "Stack it."
    assert [p.name for p in tmp_path.iterdir()] == ["episode_000000.h5"]


def test_windows_align_and_pad(tmp_path: Path) -> None:
    _write(tmp_path, 0, 20)
    _write(tmp_path, 1, 5)
    ds = EpisodeDataset(tmp_path, window=8)
    assert len(ds) == 25 and ds.num_episodes == 2
    item = ds[3]
    np.testing.assert_array_equal(item["action"][:, 0], 103 + np.arange(8))
    np.testing.assert_array_equal(item["agent_pos"][:, 0], 3 + np.arange(8))
    np.testing.assert_array_equal(item["extrinsics"][:, 0, 3], 3 + np.arange(8))
    assert item["pixels"].shape == (8, H, W, 3) and item["depth"].shape == (8, H, W)
    assert item["intrinsics"].shape == (3, 3)
    # Window starting 2 steps before the end of episode 1: the last step repeats.
    last = ds[20 + 3]
    assert last["episode_index"] == 1
    np.testing.assert_array_equal(last["action"][:, 0], [103, 104] + [104] * 6)
    np.testing.assert_array_equal(last["valid"], [True, True] + [False] * 6)
    with pytest.raises(IndexError):
        ds[25]


def test_image_cache_returns_identical_windows(tmp_path: Path) -> None:
    _write(tmp_path, 0, 20)
    plain, cached = EpisodeDataset(tmp_path, window=8), EpisodeDataset(tmp_path, window=8, cache_images=True)
    for i in (0, 7, 19):
        a, b = plain[i], cached[i]
        for key in ("pixels", "depth", "action", "extrinsics"):
            np.testing.assert_array_equal(a[key], b[key])


def test_image_offsets_select_frames(tmp_path: Path) -> None:
    _write(tmp_path, 0, 20)
    ds = EpisodeDataset(tmp_path, window=8, image_offsets=(0, 3, 7))
    item = ds[16]  # steps 16..19 real, then padding with step 19
    assert item["pixels"].shape == (3, H, W, 3) and item["action"].shape == (8, 7)
    np.testing.assert_array_equal(item["pixels"][:, 0, 0, 0], [16, 19, 19])
    np.testing.assert_array_equal(item["extrinsics"][:, 0, 3], [16, 19, 19])
    with pytest.raises(DatasetError, match="image_offsets"):
        EpisodeDataset(tmp_path, window=8, image_offsets=(8,))


def test_multi_camera_axis_and_sampling(tmp_path: Path) -> None:
    _write(tmp_path, 0, 12, cams=("front", "wrist"))
    ds = EpisodeDataset(tmp_path, window=4, cameras=("front", "wrist"))
    item = ds[0]
    assert item["pixels"].shape == (4, 2, H, W, 3)
    assert item["pixels"][0, 1, 0, 0, 0] == 10  # wrist marker
    assert item["intrinsics"].shape == (2, 3, 3)
    batch = ds.sample_windows(np.random.default_rng(0), 5)
    assert batch["pixels"].shape == (5, 4, 2, H, W, 3)
    assert batch["episode_index"].dtype == np.int64 and len(batch["task"]) == 5


def test_subset_and_errors(tmp_path: Path) -> None:
    for i in range(3):
        _write(tmp_path, i, 4)
    assert EpisodeDataset(tmp_path, window=2, episodes=[2]).num_episodes == 1
    with pytest.raises(DatasetError, match="camera 'wrist'"):
        EpisodeDataset(tmp_path, cameras=("wrist",))
    with pytest.raises(DatasetError, match="does not exist"):
        EpisodeDataset(tmp_path / "nope")
    with pytest.raises(DatasetError, match="empty"):
        EpisodeBuffer(cameras=("front",)).write(tmp_path / "episode_000009.h5", {})


def test_partial_files_are_ignored(tmp_path: Path) -> None:
    _write(tmp_path, 0, 4)
    (tmp_path / ".episode_000001.h5.123.part").write_bytes(b"half an episode")
    assert [p.name for p in list_episodes(tmp_path)] == ["episode_000000.h5"]


def test_failed_write_leaves_no_file(tmp_path: Path) -> None:
    buf = EpisodeBuffer(cameras=("front",))
    buf.add(_obs(0, ("front",)), np.zeros(7), {"progress": 0, "is_success": False, "corrections": 0})
    with pytest.raises(TypeError):
        buf.write(tmp_path / "episode_000000.h5", {"bad": object()})
    assert os.listdir(tmp_path) == []


def test_truncated_episode_file_is_a_dataset_error_naming_it(tmp_path: Path) -> None:
    _write(tmp_path, 0, 4)
    path = _write(tmp_path, 1, 4)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="episode_000001.h5 is unreadable"):
        EpisodeDataset(tmp_path, window=2)


def test_flipped_byte_in_a_dataset_is_caught_by_its_checksum(tmp_path: Path) -> None:
    path = _write(tmp_path, 0, 6)
    with h5py.File(path) as f:  # where the raw bytes of the first action chunk sit in the file
        info = f["action"].id.get_chunk_info(0)
        offset, original = info.byte_offset, f["action"][()]
    data = bytearray(path.read_bytes())
    data[offset + 5] ^= 0xFF
    path.write_bytes(bytes(data))
    with h5py.File(path) as f:  # the corruption is real: h5py itself refuses the chunk
        with pytest.raises(OSError, match="filter returned failure"):
            f["action"][()]
    with pytest.raises(DatasetError, match=r"episode_000000.h5: dataset 'action' is corrupt"):
        EpisodeDataset(tmp_path, window=2)
    assert original.shape == (6, 7)


def test_corrupt_image_chunk_is_named_when_first_read(tmp_path: Path) -> None:
    path = _write(tmp_path, 0, 8)
    with h5py.File(path) as f:
        offset = f["obs/pixels/front"].id.get_chunk_info(1).byte_offset
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))
    ds = EpisodeDataset(tmp_path, window=2, load_depth=False)  # the small arrays are intact
    ds[0]  # frames 0-1 sit in the intact chunk 0
    with pytest.raises(DatasetError, match="episode_000000.h5: dataset 'obs/pixels/front' is corrupt"):
        ds[4]
    ds.close()


def test_write_bytes_atomic_leaves_nothing_on_a_full_disk(tmp_path: Path, monkeypatch) -> None:
    import errno

    from meco_envs import dataset

    def full(fd, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(dataset.os, "write", full)
    with pytest.raises(OSError) as info:
        dataset.write_bytes_atomic(b"x" * 100, tmp_path / "episode_000000.h5")
    assert info.value.errno == errno.ENOSPC and os.listdir(tmp_path) == []


def test_read_episode_reads_named_fields_at_the_given_steps(tmp_path: Path) -> None:
    path = _write(tmp_path, 3, 12, cams=("front", "wrist"))
    info = episode_info(path)
    assert info.length == 12 and info.cameras == ("front", "wrist") and info.depth_cameras == ("front", "wrist")
    assert info.attrs["task"] == "Stack it." and info.attrs["episode_index"] == 3 and info.attrs["seed"] == 3
    arrays = read_episode(path, ("pixels", "action", "intrinsics"), "wrist", steps=slice(1, None, 5))
    np.testing.assert_array_equal(arrays["action"][:, 0], [101, 106, 111])
    np.testing.assert_array_equal(arrays["pixels"][:, 0, 0, 0], [11, 16, 21])  # the wrist camera's marker
    assert arrays["intrinsics"].shape == (3, 3)  # no time axis: not sliced


def test_strided_reads_match_numpy_slicing(tmp_path: Path) -> None:
    path = _write(tmp_path, 0, 13)
    full = read_episode(path, ("pixels", "agent_pos"))
    for steps in (slice(None, None, 2), slice(3, None, 4), slice(2, 11, 3), slice(None, -2, 5), slice(20, None, 2)):
        part = read_episode(path, ("pixels", "agent_pos"), steps=steps)
        for name in ("pixels", "agent_pos"):
            np.testing.assert_array_equal(part[name], full[name][steps])


def test_read_episode_optional_fields_and_errors(tmp_path: Path) -> None:
    path = _write(tmp_path, 0, 4)
    arrays = read_episode(path, ("agent_pos",), optional=("environment_state",))
    assert set(arrays) == {"agent_pos"}  # written without the privileged state
    with pytest.raises(DatasetError, match="no dataset 'obs/environment_state'"):
        read_episode(path, ("environment_state",))
    with pytest.raises(DatasetError, match="unknown"):
        read_episode(path, ("images",))
