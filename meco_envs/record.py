"""Save an mp4 of one scripted-expert rollout (OpenCV writer).

    python -m meco_envs.record --env MecoStackCubes-v0 --out expert.mp4 \
        [--seed 0] [--camera front] [--size 480 640] [--noise 0] [--frames-dir DIR]

``--frames-dir`` also saves every 10th frame as PNG, handy for a quick look.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Sequence

import cv2
import gymnasium as gym
import numpy as np

import meco_envs
from meco_envs.errors import MecoEnvError
from meco_envs.rollout import rollout_expert
from meco_envs.scene import CONTROL_HZ


def record_expert(
    env_id: str, out: str | os.PathLike, seed: int = 0, camera: str = "front",
    size: tuple[int, int] = (480, 640), noise: float = 0.0, frames_dir: str | None = None,
) -> dict:
    """Roll the expert out once and write the `camera` view to `out` (mp4, `CONTROL_HZ` fps).

    Returns:
        The final info dict plus ``frames`` (number written) and ``path``.
    """
    env = gym.make(env_id, obs_type="state")
    expert = meco_envs.make_expert(env, noise=noise)
    height, width = size
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), CONTROL_HZ, (width, height))
    if not writer.isOpened():
        raise MecoEnvError(f"OpenCV cannot open an mp4 writer for {out}")
    frames: list[np.ndarray] = []

    def grab(obs, action, info, executed) -> None:
        frames.append(env.unwrapped.render_camera(camera, height, width))

    try:
        result = rollout_expert(env, expert, seed=seed, on_step=grab)
        frames.append(env.unwrapped.render_camera(camera, height, width))
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
        env.close()
    if frames_dir is not None:
        Path(frames_dir).mkdir(parents=True, exist_ok=True)
        for k in range(0, len(frames), 10):
            cv2.imwrite(str(Path(frames_dir) / f"frame_{k:04d}.png"), cv2.cvtColor(frames[k], cv2.COLOR_RGB2BGR))
    return {**result.final_info, "frames": len(frames), "path": str(out)}


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point."""
    p = argparse.ArgumentParser(prog="python -m meco_envs.record", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="MecoStackCubes-v0")
    p.add_argument("--out", default="expert.mp4")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--camera", default="front")
    p.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    p.add_argument("--noise", type=float, default=0.0)
    p.add_argument("--frames-dir", default=None)
    a = p.parse_args(argv)
    info = record_expert(a.env, a.out, a.seed, a.camera, tuple(a.size), a.noise, a.frames_dir)
    print(f"wrote {info['frames']} frames to {info['path']}: success={info['is_success']} "
          f"progress={info['progress']} corrections={info['corrections']}")


if __name__ == "__main__":
    main()
