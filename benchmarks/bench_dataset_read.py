"""Milliseconds per episode to read every `stride`-th frame, as the localiser's frame loading does.

Usage: python benchmarks/bench_dataset_read.py [--episodes 40] [--steps 94] [--stride 2]

Writes synthetic episodes in the collector's layout (96x96 pixels and depth, lzf chunks of 4 steps) to a
temporary folder, then times `read_episode` with a strided `steps` slice against h5py's own strided selection
of the same frames, in one run. Each pass reads the files once more after a warm-up pass, so both read from the
page cache. Target: `read_episode` at least 3x faster than h5py's strided selection.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from meco_envs.dataset import EpisodeBuffer, episode_filename, read_episode

TARGET_RATIO = 3.0


def write_episodes(root: Path, episodes: int, steps: int) -> list[Path]:
    """`episodes` synthetic episode files of `steps` steps under `root`."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:96, 0:96]
    paths = []
    for index in range(episodes):
        buf = EpisodeBuffer(cameras=("front",))
        for t in range(steps):
            shade = ((xx + yy + 3 * t + rng.integers(0, 4, (96, 96))) % 256).astype(np.uint8)
            obs = {"agent_pos": np.zeros(7, np.float32), "environment_state": np.zeros(24, np.float32),
                   "pixels": {"front": np.stack([shade] * 3, axis=-1)},
                   "depth": {"front": np.full((96, 96), 0.5, np.float32)},
                   "camera": {"front": {"intrinsics": np.eye(3), "extrinsics": np.eye(4)}}}
            buf.add(obs, np.zeros(7, np.float32), {"progress": 0.0, "is_success": False, "corrections": 0})
        paths.append(buf.write(root / episode_filename(index), {"task": "bench", "episode_index": index}))
    return paths


def ms_per_episode(paths: list[Path], read) -> float:
    """Mean ms to `read` one of `paths`, after one warm-up pass."""
    for path in paths:
        read(path)
    t0 = time.perf_counter()
    for path in paths:
        read(path)
    return 1000.0 * (time.perf_counter() - t0) / len(paths)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--steps", type=int, default=94)
    parser.add_argument("--stride", type=int, default=2)
    args = parser.parse_args()
    every = slice(None, None, args.stride)

    def h5py_strided(path: Path) -> np.ndarray:
        with h5py.File(path, "r") as f:
            return f["obs/pixels/front"][every]

    with tempfile.TemporaryDirectory() as tmp:
        paths = write_episodes(Path(tmp), args.episodes, args.steps)
        ours = ms_per_episode(paths, lambda p: read_episode(p, ("pixels",), steps=every))
        theirs = ms_per_episode(paths, h5py_strided)
    ratio = theirs / ours
    print(f"load average: {', '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    print(f"stride {args.stride} over {args.steps} frames, {args.episodes} episodes: read_episode {ours:.1f} ms, "
          f"h5py strided selection {theirs:.1f} ms per episode: {ratio:.1f}x (target >= {TARGET_RATIO:g}x: "
          f"{'met' if ratio >= TARGET_RATIO else 'NOT met'})")


if __name__ == "__main__":
    main()
