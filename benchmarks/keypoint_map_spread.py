"""How peaked a trained localiser's keypoint maps are: each map's soft-argmax weight near its own peak.

A map that holds all its weight within a few cells of its peak reads one place; one that spreads it reads an
average over the image, which backgrounds can pull. Frames are every `--stride`-th step of the last `--episodes`
episodes of the dataset (held-out episodes are a seeded tenth; the last ones are a fixed, comparable set).

Usage: python benchmarks/keypoint_map_spread.py --localiser FOLDER_OR_FILE [--dataset data/MecoStackCubesRandomized-v0]
       [--episodes 20] [--stride 10] [--radius 2]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from meco_envs.dataset import list_episodes, read_episode  # noqa: E402
from meco_policy.model.localiser import WEIGHTS_FILE, around_peak, frames_to_input, load_localiser, stored_config  # noqa: E402,E501


def mass_near_peak(log_maps: torch.Tensor, radius: int) -> torch.Tensor:
    """(B, K, gh, gw) log-softmax maps -> (B, K) weight within `radius` cells (either axis) of each map's peak."""
    gh, gw = log_maps.shape[2:]
    logs = log_maps.flatten(2)
    near = torch.isfinite(around_peak(logs, gh, gw, radius))  # the window a peak-window localiser reads
    return (logs.exp() * near).sum(-1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--localiser", type=Path, required=True)
    parser.add_argument("--dataset", type=Path, default=Path("data/MecoStackCubesRandomized-v0"))
    parser.add_argument("--camera", default="front")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--stride", type=int, default=10)
    parser.add_argument("--radius", type=int, default=2)
    args = parser.parse_args(argv)
    path = args.localiser / WEIGHTS_FILE if args.localiser.is_dir() else args.localiser
    cfg = stored_config(path)
    net = load_localiser(path, cfg)
    episodes = list_episodes(args.dataset)[-args.episodes:]
    if not episodes:
        print(f"{args.dataset}: no episodes", file=sys.stderr)
        return 2
    frames = np.concatenate([read_episode(e, ("pixels",), args.camera, steps=slice(None, None, args.stride))["pixels"]
                             for e in episodes])
    with torch.no_grad():
        mass = mass_near_peak(net.read(frames_to_input(frames))[1], args.radius).numpy()
    median = np.median(mass, axis=0)
    print(f"{path}: {len(frames)} frames, weight within {args.radius} cells of each map's peak (median over frames)")
    if cfg.cube_keypoints:
        print("  cube keypoints 0-2: " + " ".join(f"{m:.2f}" for m in median[:3]))
    print("  every map: " + " ".join(f"{m:.2f}" for m in median))
    print(f"  maps above 0.9: {int((median > 0.9).sum())} of {len(median)}; median map {np.median(median):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
