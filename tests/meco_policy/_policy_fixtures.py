"""Small synthetic demonstration datasets in the env's HDF5 format, for fast policy tests.

Each episode moves a bright square across a 96x96 image while the joints follow a smooth ramp, so
frames, depth, state and actions are consistent and learnable but cost nothing to generate.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from meco_envs.dataset import EpisodeBuffer, episode_filename
from meco_envs.expert import EXPERT_VERSION

TASK = "Stack the three sponge cubes vertically."
HW = 96


def _intrinsics(hw: int = HW) -> np.ndarray:
    f = hw * 1.2
    return np.array([[f, 0, hw / 2], [0, f, hw / 2], [0, 0, 1]], dtype=np.float64)


def looking_down_pose() -> np.ndarray:
    """A camera-to-base pose (OpenCV axes) 0.6 m behind the workspace and 0.5 m up, pitched down at it."""
    eye, target = np.array([0.3, -0.6, 0.5]), np.array([0.3, 0.0, 0.0])
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, np.cross(forward, right), forward], axis=1)  # x right, y down, z forward
    pose[:3, 3] = eye
    return pose


def write_synthetic_dataset(root: Path, episodes: int = 3, length: int = 40, seed: int = 0,
                            camera_pose: np.ndarray | None = None) -> Path:
    """Write `episodes` episodes of `length` steps under `root`; returns `root`. `camera_pose` is the recorded
    camera-to-base extrinsics (default: an identity rotation at (0, -0.6, 0.5))."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    extr = np.eye(4)
    extr[:3, 3] = [0.0, -0.6, 0.5]
    if camera_pose is not None:
        extr = np.asarray(camera_pose, dtype=np.float64)
    for e in range(episodes):
        buf = EpisodeBuffer(cameras=("front",), with_depth=True)
        start = rng.uniform(-0.5, 0.5, size=7).astype(np.float32)
        goal = rng.uniform(-0.5, 0.5, size=7).astype(np.float32)
        start[6], goal[6] = 0.04, 0.0
        for t in range(length):
            a = min(1.0, (t + 1) / (length - 5))
            pos = start + (goal - start) * min(1.0, t / (length - 5))
            action = start + (goal - start) * a
            img = np.full((HW, HW, 3), 40, dtype=np.uint8)
            cx = int(20 + 50 * (pos[0] + 0.5))
            cy = int(20 + 50 * (pos[1] + 0.5))
            img[cy:cy + 16, cx:cx + 16] = (230, 60 + 30 * e, 40)
            depth = np.full((HW, HW), 1.0, dtype=np.float32)
            depth[cy:cy + 16, cx:cx + 16] = 0.8
            cube = np.r_[0.2 + 0.2 * (pos[0] + 0.5), 0.3 * pos[1], 0.022, 1.0, 0.0, 0.0, 0.0, 0.044]
            obs = {"agent_pos": pos, "pixels": {"front": img}, "depth": {"front": depth},
                   "camera": {"front": {"intrinsics": _intrinsics(), "extrinsics": extr}},
                   "environment_state": np.tile(cube, 3).astype(np.float32)}
            info = {"progress": 0.5 * (t > length // 2), "is_success": t == length - 1, "corrections": 0}
            buf.add(obs, action, info)
        buf.write(root / episode_filename(e), {
            "task": TASK, "episode_index": e, "env_id": "MecoStackCubes-v0", "seed": e, "success": True,
            "control_hz": 10, "expert_version": EXPERT_VERSION})
    return root


# A model small enough that tens of optimisation steps take about a second on one CPU core.
SMALL_MODEL = {
    "transformer.num_layers": 2, "transformer.num_heads": 2, "transformer.head_dim": 8,
    "transformer.video_width": 32, "transformer.action_width": 32, "transformer.geo_width": 16,
    "transformer.cond_dim": 32, "transformer.time_freq_dim": 32,
    "tokenizer.hidden_channels": [8, 8, 8], "tokenizer.latent_channels": 4,
    "language.embed_dim": 16, "distill.align_dim": 16, "distill.relevance_dim": 16,
    "localiser.enabled": False,  # on by default; tests/meco_policy/test_localiser.py covers it
}


def small_train_config(dataset: Path, out: Path, **kw):
    """A TrainConfig for tests: small model, few steps, 1 thread."""
    import json

    from meco_policy.pipeline.configuration_policy import TrainConfig

    base = dict(dataset=str(dataset), out=str(out), steps=8, batch_size=4, action_windows=0, log_every=2, ckpt_every=4,
                keep_checkpoints=5, tokenizer_steps=4, num_threads=1, warmup_steps=2, time_budget_min=None,
                deadline_min=None, model_overrides=json.dumps(SMALL_MODEL),
                holdout_episodes=0.3)  # no budget and no deadline: the LR is clock-free
    base.update(kw)
    return TrainConfig(**base)
