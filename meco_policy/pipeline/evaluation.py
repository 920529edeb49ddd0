"""Closed-loop evaluation in (vector) gymnasium envs: rollouts, results.json and a few mp4 videos.

Episode i runs with env seed `seed + i`, so two checkpoints evaluated with the same arguments face
the same initial scenes. The policy's sampling noise is seeded from `seed` too, so the same checkpoint evaluated
twice with the same arguments gives the same results. The metrics are those of `episode_metrics`; the command
line is `python -m meco_policy.evaluate`.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import meco_envs  # noqa: F401  (registers the env ids with gymnasium)
from meco_envs.progress import refresh_interval
from meco_policy.pipeline.atomic import atomic_write_json
from meco_policy.pipeline.configuration_policy import EvalConfig
from meco_policy.pipeline.episode_metrics import EpisodeResult, aggregate, format_table
from meco_policy.pipeline.modeling_policy import load_policy


def write_video(path: Path, frames: Sequence[np.ndarray], fps: float = 10.0, min_size: int = 256) -> None:
    """Write RGB uint8 frames (H, W, 3) to an mp4 with OpenCV, upscaled to at least `min_size` px."""
    if not frames:
        raise ValueError("frames: expected at least one frame")
    h, w = frames[0].shape[:2]
    scale = max(1, math.ceil(min_size / min(h, w)))
    size = (w * scale, h * scale)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV could not open an mp4 writer for {path}")
    try:
        for frame in frames:
            big = cv2.resize(np.ascontiguousarray(frame), size, interpolation=cv2.INTER_NEAREST)
            writer.write(cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()


def _info_value(info: dict, key: str, k: int):
    """Value of `key` for sub-env k in a vector-env info dict (None when absent for that env)."""
    if key not in info:
        return None
    mask = info.get("_" + key)
    if mask is not None and not bool(mask[k]):
        return None
    return info[key][k]


def _episode_from_info(info: dict, k: int, seed: int, steps: int) -> EpisodeResult:
    ct = _info_value(info, "completion_time", k)
    success = bool(_info_value(info, "is_success", k))
    return EpisodeResult(
        seed=seed,
        success=success,
        progress=float(_info_value(info, "progress", k) or 0.0),
        corrections=float(_info_value(info, "corrections", k) or 0.0),
        completion_time=None if ct is None or not success else float(ct),
        steps=steps,
    )


def _with_task(obs: dict, info: dict) -> dict:
    """`obs` plus ``task``: each sub-env's instruction (randomized stack episodes name their own order)."""
    if "task" in info:
        obs = dict(obs)
        obs["task"] = [str(t) for t in info["task"]]
    return obs


def _frame(obs: dict, camera: str, k: int) -> np.ndarray:
    return np.asarray(obs["pixels"][camera][k])


def run_rollouts(
    make_vec: Callable[[int], "object"],
    policy,
    seeds: Sequence[int],
    workers: int,
    max_steps: int,
    video_episodes: int = 0,
    camera: str = "front",
    progress: Callable[[int], None] | None = None,
) -> tuple[list[EpisodeResult], list[list[np.ndarray]]]:
    """Run one episode per seed, `workers` at a time, with a batched policy.

    Each round resets all sub-envs with the next seeds and steps until every sub-env has ended its
    first episode; steps after a sub-env ended (gymnasium autoresets it) are ignored.

    Args:
        make_vec: builds a vector env with the given number of sub-envs.
        policy: object with `reset()` and batched `select_action(obs) -> (K, 7)`.
        seeds: one env seed per episode.
        workers: sub-envs per round.
        max_steps: step cap per episode; an episode hitting it counts as ended.
        video_episodes: record the first this many episodes' camera frames.
        progress: called with the number of finished episodes.

    Returns:
        (per-episode results in seed order, recorded frame lists).
    """
    k_envs = max(1, min(workers, len(seeds)))
    venv = make_vec(k_envs)
    results: list[EpisodeResult] = []
    videos: list[list[np.ndarray]] = []
    try:
        for start in range(0, len(seeds), k_envs):
            chunk = list(seeds[start:start + k_envs])
            # Pad the last round with fresh seeds; their episodes are run but not recorded.
            round_seeds = chunk + [seeds[-1] + 1 + i for i in range(k_envs - len(chunk))]
            obs, info = venv.reset(seed=round_seeds)
            obs = _with_task(obs, info)
            policy.reset()
            done = np.zeros(k_envs, dtype=bool)
            done[len(chunk):] = True
            ended: dict[int, EpisodeResult] = {}
            frames = {k: [_frame(obs, camera, k)] for k in range(len(chunk)) if start + k < video_episodes}
            steps = 0
            while not done.all():
                action = np.asarray(policy.select_action(obs), dtype=np.float32)
                obs, _, terminated, truncated, info = venv.step(action)
                obs = _with_task(obs, info)
                steps += 1
                for k in range(len(chunk)):
                    if done[k]:
                        continue
                    if k in frames:
                        frames[k].append(_frame(obs, camera, k))
                    if terminated[k] or truncated[k] or steps >= max_steps:
                        ended[k] = _episode_from_info(info, k, chunk[k], steps)
                        done[k] = True
                        if progress:
                            progress(start + len(ended))
            results += [ended[k] for k in range(len(chunk))]
            videos += [frames[k] for k in sorted(frames)]
    finally:
        venv.close()
    return results, videos


def make_vec_factory(env_id: str, max_steps: int | None, camera: str,
                     **env_kwargs: Any) -> Callable[[int], gym.vector.VectorEnv]:
    """A function num_envs -> vector env of `env_id` (sync for one sub-env, spawned async workers otherwise)."""
    def make(num_envs: int):
        kwargs = dict(env_kwargs) if max_steps is None else {"max_episode_steps": max_steps, **env_kwargs}
        if num_envs == 1:
            return gym.make_vec(env_id, num_envs=1, vectorization_mode="sync", **kwargs)
        # Spawned workers: a forked one inherits no usable GL state if this process already rendered.
        return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="async",
                            vector_kwargs={"context": "spawn"}, **kwargs)

    return make


def _obs_kwargs(policy) -> dict[str, str]:
    """Env kwargs for what the policy reads: the simulator's cube poses too for ``object_source='privileged'``,
    the camera poses for a camera-frame localiser."""
    config = getattr(policy, "config", None)
    if getattr(config, "object_source", None) == "privileged":
        return {"obs_type": "pixels_agent_pos_state"}
    return {"obs_type": "pixels_camera_agent_pos"} if getattr(policy, "reads_camera_pose", False) else {}


def registered_max_steps(env_id: str) -> int:
    """The step limit `env_id` is registered with (300 when it has none)."""
    spec = gym.spec(env_id)
    return int(spec.max_episode_steps or 300)


def default_out(cfg: EvalConfig) -> Path:
    """`<ckpt>/eval/<env>`, with `-priv` for the exact cube poses (the report tells them apart by their config)."""
    return Path(cfg.ckpt) / "eval" / (cfg.env + ("-priv" if cfg.object_source == "privileged" else ""))


def evaluate(cfg: EvalConfig, policy=None, quiet: bool = False) -> dict:
    """Evaluate a checkpoint (or a given policy) and write results.json plus a few mp4 rollouts.

    Returns:
        The results dict that was written (metrics, per-episode values, config, timing).
    """
    if policy is None:
        policy = load_policy(cfg.ckpt, chunked=cfg.chunked, n_action_steps=cfg.n_action_steps,
                             ensemble_decay=cfg.ensemble_decay,
                             object_source=cfg.object_source, noise_scale=cfg.noise_scale,
                             num_inference_steps=cfg.num_inference_steps, cube_memory=cfg.cube_memory,
                             follow_grasp=cfg.follow_grasp, anchor_grasp=cfg.anchor_grasp)
    camera = policy.config.camera
    out = Path(cfg.out or default_out(cfg))
    max_steps = cfg.max_steps or registered_max_steps(cfg.env)
    seeds = [cfg.seed + i for i in range(cfg.episodes)]
    bar = tqdm(total=cfg.episodes, desc=f"eval {cfg.env}", disable=quiet,
               mininterval=refresh_interval())
    t0 = time.monotonic()
    with torch.random.fork_rng(devices=[]):  # the caller's stream goes on as if no evaluation had drawn from it
        # without this the flow's initial noise differs per call: one checkpoint gave 38 % and 48 % on the same seeds
        torch.manual_seed(cfg.seed)
        episodes, videos = run_rollouts(
            make_vec_factory(cfg.env, cfg.max_steps, camera, **_obs_kwargs(policy)), policy, seeds, cfg.workers,
            max_steps, video_episodes=cfg.videos, camera=camera, progress=lambda n: bar.update(n - bar.n))
    bar.close()
    results = aggregate(episodes)
    results.update({
        "env": cfg.env, "ckpt": str(cfg.ckpt), "label": cfg.label or Path(cfg.ckpt).name,
        "episodes": [asdict(e) for e in episodes], "config": asdict(cfg),
        "policy_config": asdict(policy.config) if is_dataclass(getattr(policy, "config", None)) else None,
        "wall_time_s": time.monotonic() - t0,
    })
    out.mkdir(parents=True, exist_ok=True)
    for i, frames in enumerate(videos):
        write_video(out / f"rollout_{i:02d}_seed{seeds[i]}.mp4", frames)
    atomic_write_json(out / "results.json", results)
    if not quiet:
        print(format_table({results["label"]: results}, task=cfg.env))
        print(f"wrote {out / 'results.json'}")
    return results
